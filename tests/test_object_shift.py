"""Registration of an object's cells against the model map (common/object_shift.py), on
hand-made maps: rack-like structures made of cuboids, rasterised at 4 cm after a continuous
shift (so a 4 cm move is not a whole number of cells on every surface)."""

from __future__ import annotations

import numpy as np
import numpy.typing as npt
import pytest

from octodiff.common.leaves import LeafSet
from octodiff.common.object_shift import (
    ObjectShift,
    ShiftCache,
    ShiftParams,
    estimate_shift,
    estimate_shifts,
    parse_fixed,
)
from octodiff.common.occupancy_map import OccupancyMap
from octodiff.common.octree_keys import KEY_OFFSET
from octodiff.common.scene_graph import BoundingVolume, SceneGraph, SceneNode, box_polyline
from octodiff.common.worldmodel_regions import fixed_from_worldmodel

RES = 0.04
F64 = npt.NDArray[np.float64]
Cuboid = tuple[tuple[float, float, float], tuple[float, float, float]]  # (lo, hi)


def rack_cuboids(x0: float, y0: float, seed: int) -> list[Cuboid]:
    """A flow rack's parts (1.3 x 1.2 x 1.8 m at (x0, y0) on the floor): four uprights, three
    boards and boxes queued on them (seeded sizes and places, each face jittered by up to
    2 cm). No back panel: one big face would make the rack's cells move in one jump, when
    that face crosses a cell border (from the aisle it is mostly hidden by the boxes)."""
    rng = np.random.default_rng(seed)
    w, d, h, p = 1.3, 1.2, 1.8, 0.08
    out: list[Cuboid] = []
    for sx in (0, 1):
        for sy in (0, 1):
            ax, ay = x0 + sx * (w - p), y0 + sy * (d - p)
            out.append(((ax, ay, 0.0), (ax + p, ay + p, h)))
    for z in (0.45, 0.95, 1.45):
        out.append(((x0 + p, y0 + p, z), (x0 + w - p, y0 + d - p, z + 0.04)))
        x = x0 + p + 0.02
        while True:
            bw = float(rng.uniform(0.2, 0.4))
            if x + bw > x0 + w - p:
                break
            bd, bh = float(rng.uniform(0.2, 0.4)), float(rng.uniform(0.12, 0.3))
            yb = y0 + p + float(rng.uniform(0.0, 0.5))  # queued somewhere along the lane
            out.append(((x, yb, z + 0.04), (x + bw, yb + bd, z + 0.04 + bh)))
            x += bw + float(rng.uniform(0.03, 0.1))
    # every face a little off the others (uprights and boards are never exactly a whole
    # number of cells apart): without that a rack's faces share a few places in their cells
    # and its cells jump between shifts instead of following them
    j = rng.uniform(-0.02, 0.02, size=(len(out), 2, 3))
    return [(tuple(float(v) for v in np.asarray(lo) + j[i, 0]),
             tuple(float(v) for v in np.asarray(hi) + j[i, 1]))  # type: ignore[misc]
            for i, (lo, hi) in enumerate(out)]


def cells_of(cuboids: list[Cuboid], shift: tuple[float, float, float] = (0.0, 0.0, 0.0)
             ) -> npt.NDArray[np.int64]:
    """Keys of the cells a depth sensor would mark on the cuboids moved by ``shift``: the
    cells holding a point of their faces (sampled every 1 cm), a skin, not solid blocks."""
    s = np.asarray(shift, np.float64)
    pts = []
    for lo, hi in cuboids:
        a, b = np.asarray(lo) + s, np.asarray(hi) + s
        axes = [np.linspace(a[i], b[i], max(int(np.ceil((b[i] - a[i]) / 0.01)), 1) + 1)
                for i in range(3)]
        for ax in range(3):  # the two faces across axis ax
            u, v = [axes[i] for i in range(3) if i != ax]
            uu, vv = np.meshgrid(u, v, indexing="ij")
            for w in (a[ax], b[ax]):
                p = np.empty((uu.size, 3))
                p[:, ax] = w
                p[:, [i for i in range(3) if i != ax]] = np.column_stack([uu.ravel(),
                                                                          vv.ravel()])
                pts.append(p)
    k = np.floor(np.concatenate(pts) / RES).astype(np.int64)
    return np.unique(k, axis=0) + KEY_OFFSET


def floor_cells(lo: tuple[float, float], hi: tuple[float, float]) -> npt.NDArray[np.int64]:
    """One layer of floor cells (just below z = 0) under [lo, hi] in x-y."""
    xs = np.arange(int(np.floor(lo[0] / RES)), int(np.ceil(hi[0] / RES)))
    ys = np.arange(int(np.floor(lo[1] / RES)), int(np.ceil(hi[1] / RES)))
    g = np.stack(np.meshgrid(xs, ys, [-1], indexing="ij"), axis=-1).reshape(-1, 3)
    return g + KEY_OFFSET


def leafset(occupied: npt.NDArray[np.int64], free: npt.NDArray[np.int64] | None = None
            ) -> LeafSet:
    f = np.zeros((0, 3), np.int64) if free is None else free
    keys = np.concatenate([occupied, f]).astype(np.uint16)
    lo = np.concatenate([np.full(len(occupied), 2.0), np.full(len(f), -2.0)]).astype(np.float32)
    return LeafSet(RES, keys, np.full(len(keys), 16, np.uint8), lo)


def rack_box(x0: float, y0: float) -> list[float]:
    return [x0, y0, 0.0, x0 + 1.3, y0 + 1.2, 1.8]


#: where the test rack stands: off the cell grid, so its faces fall at arbitrary places in
#: their cells, as real surfaces do (on the grid a half-cell shift would be a tie everywhere)
X0, Y0 = 0.013, 0.027


def maps(shift: tuple[float, float, float], seed: int = 0) -> tuple[LeafSet, LeafSet]:
    parts = rack_cuboids(X0, Y0, seed)
    floor = floor_cells((-0.5, -0.5), (1.8, 1.7))
    model = leafset(np.concatenate([cells_of(parts), floor]))
    live = leafset(np.concatenate([cells_of(parts, shift), floor]))
    return model, live


@pytest.mark.parametrize("shift", [(0.035, -0.02, 0.0), (-0.04, 0.0, 0.0), (0.01, 0.042, 0.0),
                                   (-0.03, -0.03, 0.0)])
def test_a_rack_shifted_by_about_4_cm_is_estimated_within_1_cm(
        shift: tuple[float, float, float]) -> None:
    model, live = maps(shift)
    s = estimate_shift(model, live, "rack", rack_box(X0, Y0))
    assert s is not None
    err = np.asarray(s.delta) - np.asarray(shift)
    assert float(np.linalg.norm(err[:2])) < 0.01, (s.delta, shift)
    assert abs(s.delta[2]) < 0.01
    assert s.points > 1000 and 0.5 < s.quality <= 1.0
    assert s.reference is None and s.relative is None  # no group given


def test_an_unshifted_rack_gives_about_zero() -> None:
    model, live = maps((0.0, 0.0, 0.0), seed=3)
    s = estimate_shift(model, live, "rack", rack_box(X0, Y0))
    assert s is not None
    assert float(np.linalg.norm(s.delta)) < 0.005
    assert s.quality > 0.99  # every cell where it was
    np.testing.assert_allclose(s.center, (X0 + 0.65, Y0 + 0.6, 0.9))


def test_a_vertical_offset_is_estimated_and_does_not_leak_into_x_y() -> None:
    model, live = maps((0.03, 0.0, 0.025))
    s = estimate_shift(model, live, "rack", rack_box(X0, Y0))
    assert s is not None
    assert abs(s.delta[0] - 0.03) < 0.01 and abs(s.delta[1]) < 0.01
    assert abs(s.delta[2] - 0.025) < 0.01


def test_too_few_cells_or_no_match_give_no_estimate() -> None:
    model, live = maps((0.03, 0.0, 0.0))
    # a box around one upright only: a few hundred cells, fewer than min_points
    post = [X0 - 0.05, Y0 - 0.05, 0.0, X0 + 0.15, Y0 + 0.15, 1.8]
    assert estimate_shift(model, live, "post", post) is None
    s = estimate_shift(model, live, "post", post, ShiftParams(min_points=100))
    assert s is not None and 100 <= s.points < 500  # with a lower bar it is measured
    # a live map that has not seen the rack: nothing near the model's cells
    empty = leafset(floor_cells((-0.5, -0.5), (1.8, 1.7)))
    assert estimate_shift(model, empty, "rack", rack_box(X0, Y0)) is None
    # unrelated clutter where the rack was: no consistent match
    rng = np.random.default_rng(7)
    junk = np.unique(rng.integers(0, [33, 30, 45], size=(6000, 3)), axis=0) + KEY_OFFSET
    assert estimate_shift(model, leafset(junk), "rack", rack_box(X0, Y0)) is None


def test_a_shift_beyond_the_search_window_gives_no_estimate() -> None:
    model, live = maps((0.2, 0.0, 0.0))
    assert estimate_shift(model, live, "rack", rack_box(X0, Y0)) is None


def test_the_floor_under_the_rack_is_not_used() -> None:
    """The floor in the box's bottom layers matches at every horizontal shift: it adds points
    and quality that say nothing about where the rack is."""
    parts = [((lo[0], lo[1], lo[2] + 0.08), (hi[0], hi[1], hi[2]))  # the rack on its feet
             for lo, hi in rack_cuboids(X0, Y0, 4)]
    floor = cells_of([((X0 - 0.3, Y0 - 0.3, 0.0), (X0 + 1.6, Y0 + 1.5, 0.03))])  # in the box
    shift = (0.04, 0.015, 0.0)
    model = leafset(np.unique(np.concatenate([cells_of(parts), floor]), axis=0))
    live = leafset(np.unique(np.concatenate([cells_of(parts, shift), floor]), axis=0))
    s = estimate_shift(model, live, "rack", rack_box(X0, Y0))
    assert s is not None
    assert float(np.linalg.norm(np.asarray(s.delta[:2]) - shift[:2])) < 0.01, s.delta
    s0 = estimate_shift(model, live, "rack", rack_box(X0, Y0), ShiftParams(floor_clearance=0))
    assert s0 is not None and s0.points > s.points + 900  # its ~990 floor cells came in
    # it matches wherever the rack went: more points, a better quality, for nothing
    assert s0.quality > s.quality


def test_only_the_part_the_live_map_has_seen_counts() -> None:
    """The live map has seen the lower shelves so far (z < 1 m): the model's upper part has
    nothing near it in the live map and is left out, not counted as a mismatch. (Where the
    seen part ends across the direction of the shift, the model cells just beyond that edge
    still pull the estimate towards it: a partly seen rack can be off by a cell.)"""
    parts = rack_cuboids(X0, Y0, 1)
    model = leafset(cells_of(parts))
    shift = (0.03, 0.02, 0.0)
    full = cells_of(parts, shift)
    lower = full[full[:, 2] < KEY_OFFSET + 25]
    s_full = estimate_shift(model, leafset(full), "rack", rack_box(X0, Y0))
    s_low = estimate_shift(model, leafset(lower), "rack", rack_box(X0, Y0))
    assert s_full is not None and s_low is not None
    assert s_low.points < 0.7 * s_full.points
    assert s_low.quality > 0.8
    for s in (s_full, s_low):
        assert float(np.linalg.norm(np.asarray(s.delta[:2]) - shift[:2])) < 0.01, s.delta


def test_row_reference_cancels_a_shift_all_racks_share() -> None:
    """Four racks of a row all appear 3 cm off (the recording's calibration error); one of
    them was also nudged 4 cm. Relative to the row it alone is shifted."""
    calib, nudge = (0.03, -0.01, 0.0), (-0.035, -0.02, 0.0)
    xs = [X0, X0 + 1.4, X0 + 2.8, X0 + 4.2]
    model_k, live_k, boxes = [], [], {}
    for i, x in enumerate(xs):
        parts = rack_cuboids(x, Y0, seed=10 + i)
        move = np.asarray(calib) + (np.asarray(nudge) if i == 2 else 0.0)
        model_k.append(cells_of(parts))
        live_k.append(cells_of(parts, tuple(float(v) for v in move)))
        boxes[f"rack-{i + 1}"] = rack_box(x, Y0)
    model, live = leafset(np.concatenate(model_k)), leafset(np.concatenate(live_k))
    groups = dict.fromkeys(boxes, "row:rack-1")
    out = {s.object_id: s for s in estimate_shifts(model, live, boxes, groups=groups)}
    assert list(out) == list(boxes)  # in boxes order, all estimated
    for oid, s in out.items():
        rel = s.relative
        assert rel is not None and s.group == "row:rack-1"
        want = np.asarray(nudge[:2]) if oid == "rack-3" else np.zeros(2)
        assert float(np.linalg.norm(np.asarray(rel[:2]) - want)) < 0.012, (oid, rel)
        # against the model map each one carries the calibration shift too
        assert float(np.linalg.norm(np.asarray(s.delta[:2]))) > 0.02
    # a group of two is too small for a reference (the median of two is their mean)
    two = {k: boxes[k] for k in ("rack-1", "rack-2")}
    for s in estimate_shifts(model, live, two, groups=groups):
        assert s.reference is None
    # min_group lowered: a reference again
    got = estimate_shifts(model, live, two, ShiftParams(min_group=2), groups=groups)
    assert all(s.reference is not None for s in got)


def test_occupancy_map_and_leafset_inputs_agree_and_pruned_leaves_count() -> None:
    model, live = maps((0.03, 0.01, 0.0), seed=5)
    a = estimate_shift(model, live, "rack", rack_box(X0, Y0))
    b = estimate_shift(OccupancyMap.from_leaves(model), OccupancyMap.from_leaves(live), "rack",
                       rack_box(X0, Y0))
    assert a is not None and b is not None
    np.testing.assert_allclose(a.delta, b.delta, atol=1e-9)
    assert a.points == b.points
    # a solid block as 8-cell leaves (depth 15) counts as its 8 finest cells
    blk = np.stack(np.meshgrid(np.arange(0, 20, 2), np.arange(0, 20, 2), np.arange(4, 24, 2),
                               indexing="ij"), axis=-1).reshape(-1, 3) + KEY_OFFSET
    cube = np.stack(np.meshgrid([0, 1], [0, 1], [0, 1], indexing="ij"), -1).reshape(-1, 3)
    fine = (blk[:, None, :] + cube[None]).reshape(-1, 3)
    coarse = LeafSet(RES, blk.astype(np.uint16), np.full(len(blk), 15, np.uint8),
                     np.full(len(blk), 2.0, np.float32))
    box = [0.0, 0.0, 0.0, 0.8, 0.8, 0.96]
    shifted = fine + np.array([1, 0, 0])
    sa = estimate_shift(leafset(fine), leafset(shifted), "block", box, ShiftParams(min_points=50))
    sb = estimate_shift(coarse, leafset(shifted), "block", box, ShiftParams(min_points=50))
    assert sa is not None and sb is not None
    assert sa.points == sb.points and sa.delta == sb.delta


def test_free_cells_are_not_structure() -> None:
    model, live = maps((0.03, 0.0, 0.0))
    rng = np.random.default_rng(2)
    free = np.unique(rng.integers(-5, 40, size=(20000, 3)), axis=0) + KEY_OFFSET
    occ_keys = {tuple(k) for k in live.keys.tolist()}
    free = np.array([k for k in free.tolist() if tuple(k) not in occ_keys], np.int64)
    noisy = leafset(live.keys.astype(np.int64), free)
    a = estimate_shift(model, live, "rack", rack_box(X0, Y0))
    b = estimate_shift(model, noisy, "rack", rack_box(X0, Y0))
    assert a is not None and b is not None and a.delta == b.delta


def test_bad_input_errors_name_what_was_wrong() -> None:
    model, live = maps((0.0, 0.0, 0.0))
    with pytest.raises(ValueError, match="box of 'r1'.*6 finite numbers"):
        estimate_shifts(model, live, {"r1": [0, 0, 0, 1, 1]})
    with pytest.raises(ValueError, match="box of 'r1'.*6 finite numbers"):
        estimate_shifts(model, live, {"r1": [0, 0, 0, 1, 1, float("nan")]})
    with pytest.raises(ValueError, match="box of 'r2'.*not above min"):
        estimate_shifts(model, live, {"r2": [0, 0, 0, 1, -1, 1]})
    with pytest.raises(ValueError, match="box of 'r3'"):
        estimate_shifts(model, live, {"r3": "1 2 3 4 5 6"})
    other = LeafSet(0.05, live.keys, live.depth, live.log_odds)
    with pytest.raises(ValueError, match="resolution 0.04 differs from the target's 0.05"):
        estimate_shifts(model, other, {"r": rack_box(0, 0)})
    with pytest.raises(ValueError):
        ShiftParams(min_quality=1.5)
    with pytest.raises(ValueError):
        ShiftParams(search=0.0)
    assert estimate_shifts(model, live, {}) == []


def test_parse_fixed_reads_both_forms_and_rejects_bad_documents() -> None:
    boxes, groups = parse_fixed({"a": [0, 0, 0, 1, 1, 1],
                                 "b": {"box": [1, 1, 0, 2, 2, 1], "group": "row:a"}})
    assert set(boxes) == {"a", "b"} and groups == {"b": "row:a"}
    np.testing.assert_allclose(boxes["b"][0], (1, 1, 0))
    with pytest.raises(ValueError, match="need a mapping"):
        parse_fixed([1, 2, 3])
    with pytest.raises(ValueError, match="fixed object 'a': need keys box"):
        parse_fixed({"a": {"boxes": [0, 0, 0, 1, 1, 1]}})
    with pytest.raises(ValueError, match="group must be a string"):
        parse_fixed({"a": {"box": [0, 0, 0, 1, 1, 1], "group": 3}})
    with pytest.raises(ValueError, match="id 5 is not a non-empty string"):
        parse_fixed({5: [0, 0, 0, 1, 1, 1]})
    with pytest.raises(ValueError, match="box of 'a'"):
        parse_fixed({"a": [0, 0, 0, 1, 1]})


def test_fixed_from_worldmodel_groups_racks_by_row() -> None:
    """Two rows back to back (facing away from each other) of three racks, plus one rack
    elsewhere facing the first row's way: three groups."""
    nodes = []
    for k, (x, y, yaw) in enumerate([(-1.4, -0.65, 0.0), (0.0, -0.65, 0.0), (1.4, -0.65, 0.0),
                                     (-1.4, 0.65, np.pi), (0.0, 0.65, np.pi),
                                     (1.4, 0.65, np.pi), (0.0, 6.0, 0.0)], start=1):
        nodes.append(SceneNode(id=f"rack-{k}", name="rack",
                               origin={"xyz": (x, y, 0.9), "rpy": (0.0, 0.0, float(yaw))},
                               bounding_volume=BoundingVolume(polyline=box_polyline(1.3, 1.2),
                                                              height=1.8)))
    nodes.append(SceneNode(id="pallet-1", name="pallet", origin={"xyz": (3.0, 3.0, 0.1)},
                           bounding_volume=BoundingVolume(polyline=box_polyline(1.2, 0.8),
                                                          height=0.2)))
    doc = fixed_from_worldmodel(SceneGraph(nodes))
    assert set(doc) == {f"rack-{k}" for k in range(1, 8)}
    groups = {k: v["group"] for k, v in doc.items()}
    assert groups["rack-1"] == groups["rack-2"] == groups["rack-3"] == "row:rack-1"
    assert groups["rack-4"] == groups["rack-5"] == groups["rack-6"] == "row:rack-4"
    assert groups["rack-7"] == "row:rack-7"
    boxes, g = parse_fixed(doc)  # what the comparator reads back
    np.testing.assert_allclose(boxes["rack-2"][0], (-0.65, -1.25, 0.0), atol=1e-9)
    np.testing.assert_allclose(boxes["rack-2"][1], (0.65, -0.05, 1.8), atol=1e-9)
    assert g == groups


def test_object_shift_relative_and_validation() -> None:
    s = ObjectShift(object_id="r", delta=(0.05, 0.0, 0.01), center=(0, 0, 0), points=10,
                    quality=0.8, reference=(0.01, 0.01, 0.0))
    rel = s.relative
    assert rel is not None
    np.testing.assert_allclose(rel, (0.04, -0.01, 0.01))
    with pytest.raises(ValueError):
        ObjectShift(object_id="", delta=(0, 0, 0), center=(0, 0, 0), points=1, quality=0.5)
    with pytest.raises(ValueError):
        ObjectShift(object_id="r", delta=(0, 0, float("inf")), center=(0, 0, 0), points=1,
                    quality=0.5)


def _random_racks(seed: int) -> tuple[LeafSet, list[LeafSet], dict[str, list[float]],
                                      dict[str, str]]:
    """Six racks in two rows at seeded places, each moved by a seeded shift of up to 5 cm
    (plus a shared calibration offset); live maps: all of it, and only the lower shelves."""
    rng = np.random.default_rng(seed)
    calib = rng.uniform(-0.02, 0.02, 3) * np.array([1.0, 1.0, 0.5])
    model_k, live_k, boxes, groups = [], [], {}, {}
    for i in range(6):
        x = X0 + 1.45 * (i % 3) + float(rng.uniform(-0.05, 0.05))
        y = Y0 + 3.1 * (i // 3) + float(rng.uniform(-0.05, 0.05))
        parts = rack_cuboids(x, y, seed=int(rng.integers(1000)))
        move = calib + np.r_[rng.uniform(-0.05, 0.05, 2), 0.0]
        model_k.append(cells_of(parts))
        live_k.append(cells_of(parts, tuple(float(v) for v in move)))
        boxes[f"rack-{i}"] = rack_box(x, y)
        groups[f"rack-{i}"] = f"row-{i // 3}"
    floor = floor_cells((-0.5, -0.5), (4.8, 4.5))
    model = leafset(np.unique(np.concatenate([*model_k, floor]), axis=0))
    full = np.unique(np.concatenate([*live_k, floor]), axis=0)
    lower = full[full[:, 2] < KEY_OFFSET + 25]
    return model, [leafset(lower), leafset(full)], boxes, groups


@pytest.mark.parametrize("seed", [1, 2])
def test_the_cached_path_gives_exactly_the_uncached_shifts(seed: int) -> None:
    model, lives, boxes, groups = _random_racks(seed)
    cache = ShiftCache()
    n = 0
    for params in (ShiftParams(min_group=2), ShiftParams(min_group=2, search_z=0.0)):
        for live in lives:  # as the cycles of a drive: the same cache, new live maps
            plain = estimate_shifts(model, live, boxes, params, groups)
            cached = estimate_shifts(model, live, boxes, params, groups, cache=cache)
            assert cached == plain  # every field, exactly
            n += len(plain)
        # an OccupancyMap target (drive) and model: the same again
        big = OccupancyMap.from_leaves(lives[1])
        assert estimate_shifts(model, big, boxes, params, groups, cache=cache) == \
            estimate_shifts(model, big, boxes, params, groups)
    assert n >= 18  # most racks were estimated: the comparison is not of empty lists
    assert cache.builds == 2  # once per params: search_z is part of the model's side's key


def test_a_cache_is_not_reused_for_another_model_map_boxes_or_params() -> None:
    model, lives, boxes, groups = _random_racks(3)
    live = lives[1]
    cache = ShiftCache()
    a = estimate_shifts(model, live, boxes, groups=groups, cache=cache)
    # another model map (the racks recorded 4 cm further along x): its own shifts, not the
    # first map's from a stale cache
    moved = leafset(model.keys.astype(np.int64) + np.array([1, 0, 0]))
    b = estimate_shifts(moved, live, boxes, groups=groups, cache=cache)
    assert b == estimate_shifts(moved, live, boxes, groups=groups)
    assert b != a and cache.builds == 2
    da = {s.object_id: s.delta[0] for s in a}
    for s in b:
        assert s.delta[0] == pytest.approx(da[s.object_id] - 0.04, abs=0.012)
    # an equal map in a new object is a new map too (changes in place are not noticed)
    again = leafset(model.keys.astype(np.int64))
    assert estimate_shifts(again, live, boxes, groups=groups, cache=cache) == a
    assert cache.builds == 3
    # other boxes, or a parameter the model's side depends on: made again
    fewer = {k: boxes[k] for k in list(boxes)[:4]}
    got = estimate_shifts(again, live, fewer, groups=groups, cache=cache)
    assert got == estimate_shifts(again, live, fewer, groups=groups)
    assert [s.delta for s in got] == [s.delta for s in a[:4]] and cache.builds == 4
    p = ShiftParams(floor_clearance=0.2)
    assert estimate_shifts(again, live, fewer, p, groups, cache=cache) == \
        estimate_shifts(again, live, fewer, p, groups)
    assert cache.builds == 5
    # a parameter only the live side uses: kept
    estimate_shifts(again, live, fewer, p.model_copy(update={"min_quality": 0.7}), groups,
                    cache=cache)
    assert cache.builds == 5
    cache.prepare(model, boxes)
    assert cache.builds == 6
    with pytest.raises(TypeError, match="cache: need a ShiftCache, got dict"):
        estimate_shifts(model, live, boxes, cache={})  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="box of 'site'.*too large to register"):
        estimate_shifts(model, live, {"site": [0, 0, 0, 80, 80, 10]}, cache=cache)
