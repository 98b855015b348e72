"""Mode 1 (map vs map): exceeding and missing cells, pruning invariance, thresholds, the search
region, and the same change found on OctoMap's own `.bt` maps (octomap-python)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from octodiff.common.change_detection import (
    InconsistentCells,
    cluster_changes,
    compare_maps,
    detect_changes,
)
from octodiff.common.change_report import ChangeKind, ChangeReport, ComparisonParams
from octodiff.common.leaves import LeafSet
from octodiff.common.occupancy_map import OccupancyMap
from octodiff.common.octomap_io import CLAMPING_MAX_LOG_ODDS, CLAMPING_MIN_LOG_ODDS
from octodiff.common.octree_keys import KEY_OFFSET, TREE_DEPTH

# The seed's plain per-cell comparison: these tests check the comparison itself on toy maps,
# so the false-alarm filters (window, min volume, neck split, thickness; their defaults are
# tuned on realistic maps, see test_detection_quality.py) are off.
PLAIN = {"ratio_window": 0, "min_volume": 0.0, "neck_ratio": 0.0, "min_thickness": 0.0}


def plain(**kw: object) -> ComparisonParams:
    return ComparisonParams(**{**PLAIN, **kw})  # type: ignore[arg-type]

RES = 0.05
OCC = CLAMPING_MAX_LOG_ODDS
FREE = CLAMPING_MIN_LOG_ODDS
FREE_S, OCC_S = 1, 2


# ---------------------------------------------------------------------- scene helpers
def room(shape: tuple[int, int, int] = (32, 32, 16)) -> np.ndarray:
    """A known block of cells (grid index 0 = key KEY_OFFSET = 0 m): free, floor occupied."""
    g = np.full(shape, FREE_S, dtype=np.int8)
    g[:, :, 0] = OCC_S
    return g


def cells(grid: np.ndarray, lo_occ: float = OCC, lo_free: float = FREE) -> LeafSet:
    """One depth-16 leaf per known grid cell (unpruned)."""
    idx = np.argwhere(grid > 0)
    lo = np.where(grid[tuple(idx.T)] == OCC_S, lo_occ, lo_free).astype(np.float32)
    return LeafSet(RES, (idx + KEY_OFFSET).astype(np.uint16),
                   np.full(len(idx), TREE_DEPTH, np.uint8), lo)


def pruned(ls: LeafSet) -> LeafSet:
    return OccupancyMap.from_leaves(ls).leaves()


def expand(ls: LeafSet) -> LeafSet:
    """Every leaf as its depth-16 cells."""
    sizes = np.left_shift(1, TREE_DEPTH - ls.depth.astype(np.int64))
    ks, vs = [], []
    for s in np.unique(sizes):
        sel = sizes == s
        off = np.stack(np.meshgrid(*[np.arange(s)] * 3, indexing="ij"), -1).reshape(-1, 3)
        ks.append((ls.keys[sel].astype(np.int64)[:, None, :] + off[None]).reshape(-1, 3))
        vs.append(np.repeat(ls.log_odds[sel], len(off)))
    k = np.concatenate(ks)
    return LeafSet(ls.resolution, k.astype(np.uint16), np.full(len(k), TREE_DEPTH, np.uint8),
                   np.concatenate(vs).astype(np.float32))


def box_center(lo: tuple[int, int, int], hi: tuple[int, int, int]) -> np.ndarray:
    """Centre in metres of grid cells lo..hi-1."""
    return (np.asarray(lo) + np.asarray(hi)) * 0.5 * RES


def cell_set(c: InconsistentCells) -> set[tuple[int, float, float, float]]:
    return {(int(k), *np.round(b / RES).astype(int).tolist())
            for k, b in zip(c.kind, c.box_min, strict=True)}


def as_tuple(r: ChangeReport) -> tuple[object, ...]:
    return (r.kind, np.round(r.center, 9).tolist(), round(r.volume, 12), r.cells,
            round(r.confidence, 6), r.bbox_min, r.bbox_max)


def scene_pair() -> tuple[np.ndarray, np.ndarray]:
    """Model and target grids: one box added, one removed, one solid aligned 8^3 cube removed
    (a pruned occupied leaf in the model) and one added (pruned in the target)."""
    m, t = room(), room()
    m[4:9, 20:25, 1:6] = OCC_S  # removed in the target
    m[16:24, 16:24, 8:16] = OCC_S  # aligned 8^3 cube, removed
    t[8:16, 0:8, 8:16] = OCC_S  # aligned 8^3 cube, added
    t[20:26, 4:8, 1:4] = OCC_S  # box added on the floor
    return m, t


# ---------------------------------------------------------------------- basic verdicts
def test_added_box_is_exceeding_with_right_centre_and_volume() -> None:
    m, t = room(), room()
    t[20:26, 4:8, 1:4] = OCC_S
    res = detect_changes(pruned(cells(m)), pruned(cells(t)), plain())
    assert len(res.changes) == 1
    c = res.changes[0]
    assert c.kind is ChangeKind.EXCEEDING and c.region is None
    np.testing.assert_allclose(c.center, box_center((20, 4, 1), (26, 8, 4)), atol=RES)
    assert c.volume == pytest.approx(6 * 4 * 3 * RES**3, rel=0.10)
    assert c.cells == 72
    np.testing.assert_allclose(c.bbox_min, [1.0, 0.2, 0.05], atol=1e-9)
    np.testing.assert_allclose(c.bbox_max, [1.3, 0.4, 0.2], atol=1e-9)
    # .bt clamping values: q(occupied) * q(free) = tanh(3.48/2) * tanh(1.99/2)
    assert c.confidence == pytest.approx(np.tanh(OCC / 2) * np.tanh(-FREE / 2), rel=1e-5)


def test_removed_box_is_missing() -> None:
    m, t = room(), room()
    m[4:9, 20:25, 1:6] = OCC_S
    res = detect_changes(OccupancyMap.from_leaves(cells(m)), OccupancyMap.from_leaves(cells(t)),
                         plain())
    assert [c.kind for c in res.changes] == [ChangeKind.MISSING]
    c = res.changes[0]
    np.testing.assert_allclose(c.center, box_center((4, 20, 1), (9, 25, 6)), atol=RES)
    assert c.volume == pytest.approx(125 * RES**3, rel=0.10)


def test_both_directions_at_once_and_never_merged() -> None:
    m, t = room(), room()
    m[10:14, 10:14, 1:5] = OCC_S  # the box moved by 4 cells in x: touching footprints
    t[14:18, 10:14, 1:5] = OCC_S
    res = detect_changes(cells(m), cells(t), plain())
    kinds = sorted(c.kind.value for c in res.changes)
    assert kinds == ["exceeding", "missing"]
    for c in res.changes:
        assert c.cells == 64


def test_unchanged_map_gives_no_changes() -> None:
    m, _ = scene_pair()
    ls = cells(m)
    assert len(compare_maps(ls, ls, plain())) == 0
    assert len(compare_maps(pruned(ls), ls, plain())) == 0
    assert detect_changes(OccupancyMap.from_leaves(ls), pruned(ls), plain()).changes == []


def test_unknown_on_either_side_gives_nothing() -> None:
    m, t = room(), room()
    t[20:26, 4:8, 1:4] = OCC_S  # added, but the model never saw that space
    m[18:28, 2:10, 1:6] = 0
    assert detect_changes(cells(m), cells(t), plain()).changes == []
    m, t = room(), room()
    m[4:9, 20:25, 1:6] = OCC_S  # removed, but the target never saw that space
    t[3:10, 19:26, 1:7] = 0
    assert detect_changes(cells(m), cells(t), plain()).changes == []
    # ...and half of it unknown: only the observed half is reported
    m, t = room(), room()
    m[4:9, 20:25, 1:6] = OCC_S
    t[4:9, 20:25, 3:6] = 0
    (c,) = detect_changes(cells(m), cells(t), plain()).changes
    assert c.kind is ChangeKind.MISSING and c.cells == 5 * 5 * 2


def test_pruned_and_unpruned_copies_give_identical_answers() -> None:
    m, t = scene_pair()
    mc, tc = cells(m), cells(t)
    mp, tp = pruned(mc), pruned(tc)
    assert len(mp) < len(mc) / 4 and (mp.depth < 14).any()  # really pruned, incl. 8^3 leaves
    assert set(map(tuple, expand(mp).keys.tolist())) == set(map(tuple, mc.keys.tolist()))
    ref = compare_maps(mc, tc, plain())
    assert {int(k) for k in ref.kind} == {0, 1}
    variants = [(mp, tc), (mc, tp), (mp, tp), (expand(mp), expand(tp)),
                (OccupancyMap.from_leaves(mc), OccupancyMap.from_leaves(tp))]
    for model, target in variants:
        got = compare_maps(model, target, plain())
        assert cell_set(got) == cell_set(ref)
        assert [as_tuple(r) for r in cluster_changes(got)] == \
            [as_tuple(r) for r in cluster_changes(ref)]
    # the roles swapped: every exceeding becomes missing and vice versa
    swapped = compare_maps(tp, mp, plain())
    assert cell_set(swapped) == {(1 - k, x, y, z) for k, x, y, z in cell_set(ref)}
    # with a neighbourhood window too
    p = plain(ratio_window=1)
    assert cell_set(compare_maps(mp, tp, p)) == cell_set(compare_maps(mc, tc, p))
    reports = cluster_changes(ref)
    assert sorted((r.kind.value, r.cells) for r in reports) == [
        ("exceeding", 72), ("exceeding", 512), ("missing", 125), ("missing", 512)]


# ---------------------------------------------------------------------- thresholds
def test_thresholds_change_results_as_documented() -> None:
    m, t = room(), room()
    m[10:20, 10:20, 1:4] = OCC_S
    t[10:20, 10:20, 1:4] = OCC_S
    t[10:20, 10:20, 4] = OCC_S  # the block grew by one layer on top (10 x 10 cells)
    t[2:5, 2:5, 5:8] = OCC_S  # and a floating 3^3 box appeared

    def sizes(**kw: float) -> list[int]:  # cluster volumes in cells
        got = detect_changes(cells(m), cells(t), plain(**kw))
        return sorted(round(c.volume / RES**3) for c in got.changes)

    # window 0: the ratio of a cell is 0 or 1, so every threshold in (0, 1] is the same...
    for r in (0.01, 0.1, 1.0):
        assert sizes(exceeding_ratio=r) == [27, 100]
    # ...and 0 finds nothing ("ratio < 0" never holds)
    assert sizes(exceeding_ratio=0.0) == []
    # window 1: the new layer's cells see the old block below them: 9 of their 27 neighbours
    # occupied in the model (ratio 1/3), 6 on the layer's edges, 4 at its corners. A cell is
    # excused when the ratio reaches the threshold; the floating box (ratio 0) never is.
    assert sizes(ratio_window=1, exceeding_ratio=0.1) == [27]
    assert sizes(ratio_window=1, exceeding_ratio=0.2) == [1, 1, 1, 1, 27]  # the 4 corners
    assert sizes(ratio_window=1, exceeding_ratio=0.3) == [27, 36]  # the whole rim
    assert sizes(ratio_window=1, exceeding_ratio=0.4) == [27, 100]
    # min_volume drops the clusters smaller than it
    assert sizes(min_volume=50 * RES**3) == [100]
    assert sizes(min_volume=27 * RES**3 - 1e-12) == [27, 100]
    # missing_ratio: a removed box is missing for any threshold > 0, never for 0
    m2 = room()
    m2[4:9, 20:25, 1:6] = OCC_S
    assert len(detect_changes(cells(m2), cells(room()), plain()).changes) == 1
    none = detect_changes(cells(m2), cells(room()), plain(missing_ratio=0.0))
    assert none.changes == []


def test_search_region_excludes_a_change_outside_it() -> None:
    m, t = scene_pair()
    everything = detect_changes(cells(m), cells(t), plain())
    assert len(everything.changes) == 4
    # only the box added on the floor at x 1.0..1.3, y 0.2..0.4
    p = plain(search_region=[0.9, 0.1, 0.0, 1.4, 0.5, 0.3])
    (c,) = detect_changes(cells(m), cells(t), p).changes
    assert c.kind is ChangeKind.EXCEEDING and c.cells == 72
    # a region cutting the box in half reports the half whose cell centres are inside
    p = plain(search_region=[0.9, 0.1, 0.0, 1.15, 0.5, 0.3])
    (c,) = detect_changes(cells(m), cells(t), p).changes
    assert c.cells == 3 * 4 * 3 and c.bbox_max[0] == pytest.approx(1.15)
    # a region with nothing in it: no changes, no error
    p = plain(search_region=[-5, -5, -5, -4, -4, -4])
    assert detect_changes(cells(m), cells(t), p).changes == []


def test_bad_inputs_raise_clear_errors() -> None:
    m, t = scene_pair()
    with pytest.raises(ValueError, match="empty search region"):
        plain(search_region=[0, 0, 0, 1, 0, 1])
    # valid box, but no cell centre inside it (thinner than a cell, between two centres)
    p = plain(search_region=[0.0, 0.0, 0.0, 0.01, 1.0, 1.0])
    with pytest.raises(ValueError, match="empty search region"):
        compare_maps(cells(m), cells(t), p)
    other = LeafSet(0.1, cells(t).keys, cells(t).depth, cells(t).log_odds)
    with pytest.raises(ValueError, match="resolutions differ: model 0.05 m, target 0.1 m"):
        compare_maps(cells(m), other, plain())
    with pytest.raises(ValueError):
        ComparisonParams(exceeding_ratio=1.5)
    with pytest.raises(ValueError, match="extra"):
        ComparisonParams(exceding_ratio=0.2)  # type: ignore[call-arg]


def test_large_region_is_tiled_with_the_same_answer(monkeypatch: pytest.MonkeyPatch) -> None:
    from octodiff.common import change_detection as cd

    m, t = scene_pair()
    ref = compare_maps(pruned(cells(m)), pruned(cells(t)), plain(ratio_window=1))
    monkeypatch.setattr(cd, "TILE_CELLS", 1000)
    got = compare_maps(pruned(cells(m)), pruned(cells(t)), plain(ratio_window=1))
    assert cell_set(got) == cell_set(ref)
    np.testing.assert_allclose(np.sort(got.confidence), np.sort(ref.confidence), rtol=1e-6)


# ---------------------------------------------------------------------- real scans
def _scan(origin: np.ndarray, box: tuple[np.ndarray, np.ndarray] | None,
          n: int = 90) -> np.ndarray:
    """End points of a fan of rays from ``origin`` hitting the floor z=0, the wall x=3 and
    optionally an axis-aligned box (slab test), nearest hit first."""
    az = np.linspace(-0.6, 0.6, n)
    el = np.linspace(-0.75, 0.15, n)
    a, e = np.meshgrid(az, el)
    d = np.stack([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)], -1).reshape(-1, 3)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.full(len(d), np.inf)
        t_floor = -origin[2] / d[:, 2]
        t = np.where((t_floor > 0), np.minimum(t, t_floor), t)
        t_wall = (3.0 - origin[0]) / d[:, 0]
        t = np.where(t_wall > 0, np.minimum(t, t_wall), t)
        if box is not None:
            lo, hi = box
            t1, t2 = (lo - origin) / d, (hi - origin) / d
            tn = np.minimum(t1, t2).max(axis=1)
            tf = np.maximum(t1, t2).min(axis=1)
            hit = (tn <= tf) & (tn > 0)
            t = np.where(hit, np.minimum(t, tn), t)
    pts = origin + d * t[:, None]
    return pts[np.isfinite(t) & (t < 4.0)]


ORIGINS = [np.array([0.0, y, 1.0]) for y in (-0.4, 0.0, 0.4)]
BOX = (np.array([1.8, -0.2, 0.0]), np.array([2.1, 0.1, 0.3]))


def _octomap_bt(path: Path, box: tuple[np.ndarray, np.ndarray] | None) -> Path:
    octomap = pytest.importorskip("octomap")
    tree = octomap.OcTree(RES)
    for o in ORIGINS:
        pts = np.ascontiguousarray(_scan(o, box), dtype=np.float64)
        tree.insertPointCloud(pts, o.astype(np.float64), maxrange=5.0)
    tree.writeBinary(str(path).encode())
    return path


def _our_map(box: tuple[np.ndarray, np.ndarray] | None) -> OccupancyMap:
    m = OccupancyMap(RES)
    for o in ORIGINS:
        m.insert_point_cloud(_scan(o, box), o, max_range=5.0)
    return m


def test_same_change_found_on_octomaps_own_bt_maps(tmp_path: Path) -> None:
    model = OccupancyMap.load(_octomap_bt(tmp_path / "model.bt", None))
    target = OccupancyMap.load(_octomap_bt(tmp_path / "target.bt", BOX))
    p = plain(min_volume=5 * RES**3)
    res = detect_changes(model, target, p)
    exceeding = [c for c in res.changes if c.kind is ChangeKind.EXCEEDING]
    assert len(exceeding) == 1
    c = exceeding[0]
    # the visible faces of the box (front and top): centre inside the box's bounds (+1 cell)
    assert np.all(np.asarray(c.center) > BOX[0] - RES)
    assert np.all(np.asarray(c.center) < BOX[1] + RES)
    assert np.all(np.asarray(c.bbox_min) >= BOX[0] - 2 * RES)
    assert np.all(np.asarray(c.bbox_max) <= BOX[1] + 2 * RES)
    assert c.volume > 30 * RES**3  # at least the front face (6 x 6 cells)
    # the reverse comparison finds the box as missing
    back = detect_changes(target, model, p)
    (m,) = [r for r in back.changes if r.kind is ChangeKind.MISSING]
    assert m.cells == c.cells
    np.testing.assert_allclose(m.center, c.center, atol=1e-9)
    # ...and our own map, built from the same scans, finds the same cells (OctoMap's maps and
    # ours agree cell for cell); its confidence is lower: it keeps the real log-odds of a few
    # scans where a .bt file keeps only the clamping values. Through a .bt file it is equal.
    ours_model, ours_target = _our_map(None), _our_map(BOX)
    live = detect_changes(ours_model, ours_target, p)
    ex_live = [r for r in live.changes if r.kind is ChangeKind.EXCEEDING]
    assert [as_tuple(r)[:4] for r in ex_live] == [as_tuple(r)[:4] for r in exceeding]
    assert 0 < ex_live[0].confidence < c.confidence
    ours_model.save(tmp_path / "our_model.bt")
    ours_target.save(tmp_path / "our_target.bt")
    via_bt = detect_changes(OccupancyMap.load(tmp_path / "our_model.bt"),
                            OccupancyMap.load(tmp_path / "our_target.bt"), p)
    assert [as_tuple(r) for r in via_bt.changes] == [as_tuple(r) for r in res.changes]
