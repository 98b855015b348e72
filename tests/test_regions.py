"""The regions model and file (mode 2), and regions-vs-map comparison."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from octodiff.common.change_detection import compare_regions, detect_changes
from octodiff.common.change_report import ChangeKind, ComparisonParams
from octodiff.common.leaves import LeafSet
from octodiff.common.occupancy_map import OccupancyMap
from octodiff.common.octomap_io import CLAMPING_MAX_LOG_ODDS, CLAMPING_MIN_LOG_ODDS
from octodiff.common.octree_keys import KEY_OFFSET, TREE_DEPTH
from octodiff.common.regions import Expect, Region, RegionModel, RegionsFileError, SearchRegion

RES = 0.05
FREE_S, OCC_S = 1, 2


def room(shape: tuple[int, int, int] = (32, 32, 16)) -> np.ndarray:
    g = np.full(shape, FREE_S, dtype=np.int8)
    g[:, :, 0] = OCC_S
    return g


def cells(grid: np.ndarray) -> LeafSet:
    idx = np.argwhere(grid > 0)
    lo = np.where(grid[tuple(idx.T)] == OCC_S, CLAMPING_MAX_LOG_ODDS, CLAMPING_MIN_LOG_ODDS)
    return LeafSet(RES, (idx + KEY_OFFSET).astype(np.uint16),
                   np.full(len(idx), TREE_DEPTH, np.uint8), lo.astype(np.float32))


def pruned(ls: LeafSet) -> LeafSet:
    return OccupancyMap.from_leaves(ls).leaves()


def region(rid: str | int, lo: tuple[int, int, int], hi: tuple[int, int, int], expect: str,
           yaw: float = 0.0) -> Region:
    """A region covering grid cells lo..hi-1 exactly."""
    a, b = np.asarray(lo) * RES, np.asarray(hi) * RES
    return Region(id=rid, center=tuple((a + b) / 2), size=tuple(b - a),  # type: ignore[arg-type]
                  expect=Expect(expect), yaw=yaw)


SAMPLE = """\
search_region: [0.0, 0.0, 0.0, 1.6, 1.6, 0.8]
regions:
  - id: shelf_a1
    center: [0.5, 0.5, 0.15]
    size: [0.3, 0.3, 0.2]
    expect: occupied
  - id: 7
    center: [1.2, 1.2, 0.3]
    size: [0.4, 0.2, 0.2]
    expect: free
    yaw: 0.5
"""


# ---------------------------------------------------------------------- the file
def test_yaml_and_json_round_trip(tmp_path: Path) -> None:
    m = RegionModel.from_text(SAMPLE)
    assert m.search_region == SearchRegion(min=(0, 0, 0), max=(1.6, 1.6, 0.8))
    assert m.ids() == ["shelf_a1", 7]  # ids keep their type
    assert m.get(7).yaw == 0.5 and m.get("shelf_a1").expect is Expect.OCCUPIED
    for name in ("r.yaml", "r.yml", "r.json"):
        m.save(tmp_path / name)
        back = RegionModel.load(tmp_path / name)
        assert back == m
    data = json.loads((tmp_path / "r.json").read_text())
    assert data["search_region"] == [0.0, 0.0, 0.0, 1.6, 1.6, 0.8]
    assert data["regions"][0] == {"id": "shelf_a1", "center": [0.5, 0.5, 0.15],
                                  "size": [0.3, 0.3, 0.2], "expect": "occupied", "yaw": 0.0}
    # no search region: the key is left out and reads back as None
    m.search_region = None
    m.save(tmp_path / "r2.yaml")
    assert "search_region" not in (tmp_path / "r2.yaml").read_text()
    assert RegionModel.load(tmp_path / "r2.yaml").search_region is None


@pytest.mark.parametrize(("text", "field", "what"), [
    ("regions:\n  - {id: a, size: [1, 1, 1], expect: free}\n", "regions[0].center",
     "Field required"),
    ("regions:\n  - {id: a, center: [0, 0, 0], size: [1, -1, 1], expect: free}\n",
     "regions[0].size[1]", "greater than 0"),
    ("regions:\n  - {id: a, center: [0, 0, 0], size: [1, 1, 1], expect: maybe}\n",
     "regions[0].expect", "'free' or 'occupied'"),
    ("regions:\n  - {id: a, center: [0, 0], size: [1, 1, 1], expect: free}\n",
     "regions[0].center[2]", "Field required"),
    ("regions:\n  - {id: a, centre: [0, 0, 0], size: [1, 1, 1], expect: free}\n",
     "regions[0].centre", "Extra inputs"),
    ("regions:\n  - {id: a, center: [0, 0, .nan], size: [1, 1, 1], expect: free}\n",
     "regions[0].center[2]", "finite"),
    ("search_region: [0, 0, 0, 1, 1]\nregions: []\n", "search_region", "6 numbers"),
    ("search_region: [0, 0, 0, 1, 0, 1]\nregions: []\n", "search_region",
     "empty search region"),
    ("regions:\n  - {id: a, center: [0, 0, 0], size: [1, 1, 1], expect: free}\n"
     "  - {id: a, center: [1, 0, 0], size: [1, 1, 1], expect: free}\n", "regions",
     "unique"),
    ("search_region: [0, 0, 0, 1, 1, 1]\n", "regions", "Field required"),
])  # fmt: skip
def test_malformed_files_name_the_field(tmp_path: Path, text: str, field: str,
                                        what: str) -> None:
    p = tmp_path / "bad.yaml"
    p.write_text(text)
    with pytest.raises(RegionsFileError) as e:
        RegionModel.load(p)
    msg = str(e.value)
    assert "\n" not in msg and msg.startswith(str(p))
    assert f"{field}:" in msg and what in msg


def test_unreadable_or_wrong_files(tmp_path: Path) -> None:
    with pytest.raises(RegionsFileError, match="cannot read"):
        RegionModel.load(tmp_path / "nope.yaml")
    (tmp_path / "x.yaml").write_text("regions: [\n")
    with pytest.raises(RegionsFileError, match="not valid YAML"):
        RegionModel.load(tmp_path / "x.yaml")
    (tmp_path / "x.json").write_text("{'regions': []}")
    with pytest.raises(RegionsFileError, match="not valid JSON"):
        RegionModel.load(tmp_path / "x.json")
    (tmp_path / "y.yaml").write_text("- 1\n- 2\n")
    with pytest.raises(RegionsFileError, match="expected a mapping"):
        RegionModel.load(tmp_path / "y.yaml")
    with pytest.raises(RegionsFileError, match=r"must end in \.yaml"):
        RegionModel.load(tmp_path / "r.txt")


def test_runtime_edits_are_validated() -> None:
    m = RegionModel(regions=[])
    m.add({"id": "a", "center": [0, 0, 0], "size": [1, 1, 1], "expect": "free"})
    m.add(Region(id="b", center=(2, 0, 0), size=(1, 1, 1), expect=Expect.OCCUPIED))
    with pytest.raises(ValueError, match="already exists"):
        m.add({"id": "a", "center": [0, 0, 0], "size": [1, 1, 1], "expect": "free"})
    assert m.update("a", expect="occupied", size=(2, 2, 2)).expect is Expect.OCCUPIED
    assert m.get("a").size == (2, 2, 2)
    with pytest.raises(ValueError, match="greater than 0"):
        m.update("a", size=(0, 1, 1))
    assert m.get("a").size == (2, 2, 2)  # unchanged by the failed update
    with pytest.raises(ValueError, match="unique"):
        m.regions = [m.get("a"), m.get("a")]
    assert m.ids() == ["a", "b"]  # unchanged by the failed assignment
    m.remove("b")
    assert m.ids() == ["a"]
    with pytest.raises(KeyError):
        m.remove("b")
    m.search_region = [0, 0, 0, 1, 1, 1]  # type: ignore[assignment]  # validated
    assert m.search_region == SearchRegion(min=(0, 0, 0), max=(1, 1, 1))


def test_region_geometry() -> None:
    r = Region(id=1, center=(0, 0, 0), size=(2, 1, 1), expect=Expect.FREE, yaw=np.pi / 2)
    lo, hi = r.aabb()
    np.testing.assert_allclose(lo, [-0.5, -1, -0.5], atol=1e-12)
    np.testing.assert_allclose(hi, [0.5, 1, 0.5], atol=1e-12)
    assert r.contains([[0, 0.9, 0], [0.9, 0, 0]]).tolist() == [True, False]
    assert r.volume == 2.0


# ---------------------------------------------------------------------- mode 2
def scene() -> tuple[np.ndarray, RegionModel]:
    """A room with a box at cells (4..9, 20..25, 1..6); regions: the box (occupied), the
    space above it (free), an empty spot (free) and an empty spot expected occupied."""
    g = room()
    g[4:9, 20:25, 1:6] = OCC_S
    model = RegionModel(regions=[
        region("box", (4, 20, 1), (9, 25, 6), "occupied"),
        region("above_box", (4, 20, 6), (9, 25, 12), "free"),
        region("spot", (20, 4, 1), (26, 8, 4), "free"),
        region("slot", (20, 20, 1), (25, 25, 6), "occupied"),
    ])  # fmt: skip
    return g, model


def test_free_region_with_object_is_exceeding_and_occupied_empty_is_missing() -> None:
    g, model = scene()
    g[20:26, 4:8, 1:3] = OCC_S  # an object appeared in the free spot (6 x 4 x 2 cells)
    res = detect_changes(model, pruned(cells(g)))
    by_region = {c.region: c for c in res.changes}
    assert set(by_region) == {"spot", "slot"}  # "box" is there, "above_box" is free
    ex = by_region["spot"]
    assert ex.kind is ChangeKind.EXCEEDING and ex.cells == 48
    np.testing.assert_allclose(ex.center, np.array([23, 6, 2]) * RES, atol=1e-9)
    assert ex.volume == pytest.approx(48 * RES**3)
    mi = by_region["slot"]
    assert mi.kind is ChangeKind.MISSING
    np.testing.assert_allclose(mi.center, np.array([22.5, 22.5, 3.5]) * RES, atol=1e-9)
    np.testing.assert_allclose(mi.bbox_min, np.array([20, 20, 1]) * RES, atol=1e-9)
    assert mi.volume == pytest.approx(125 * RES**3)  # the region's box
    assert mi.cells == 125  # all of it observed (free)
    # fully observed, all free, .bt clamping values: q(free) * 1 * 1
    assert mi.confidence == pytest.approx(np.tanh(-CLAMPING_MIN_LOG_ODDS / 2), rel=1e-5)
    assert res.changes[0].kind is ChangeKind.EXCEEDING  # exceeding first


def test_removed_box_is_missing_and_pruned_target_is_the_same() -> None:
    g, model = scene()
    g[4:9, 20:25, 1:6] = FREE_S
    a = detect_changes(model, cells(g))
    b = detect_changes(model, pruned(cells(g)))
    c = detect_changes(model, OccupancyMap.from_leaves(cells(g)))
    assert [(r.kind, r.region, r.cells) for r in a.changes] == \
        [(ChangeKind.MISSING, "box", 125), (ChangeKind.MISSING, "slot", 125)]
    assert a.changes == b.changes == c.changes


def test_unknown_region_is_inconclusive() -> None:
    g, model = scene()
    g[20:25, 20:25, 1:6] = 0  # the "slot" region never observed
    g[20:26, 4:8, 1:4] = 0  # nor the "spot"
    assert detect_changes(model, cells(g)).changes == []
    # partly observed: missing, but with confidence scaled by the observed fraction...
    g[20:25, 20:25, 1:2] = FREE_S
    (c,) = detect_changes(model, cells(g)).changes
    assert c.region == "slot" and c.cells == 25
    assert c.confidence == pytest.approx(np.tanh(-CLAMPING_MIN_LOG_ODDS / 2) / 5, rel=1e-5)
    # ...and inconclusive below min_known_fraction
    p = ComparisonParams(min_known_fraction=0.5)
    assert detect_changes(model, cells(g), p).changes == []


def test_region_thresholds() -> None:
    g, model = scene()
    g[20:26, 4:8, 1:3] = OCC_S  # 48 of the spot's 72 cells occupied: ratio 2/3
    g[20:25, 20:25, 1:2] = OCC_S  # the slot: 25 of 125 cells occupied: ratio 0.2

    def kinds(**kw: float) -> dict[object, str]:
        res = detect_changes(model, cells(g), ComparisonParams(**kw))  # type: ignore[arg-type]
        return {c.region: c.kind.value for c in res.changes}

    assert kinds() == {"spot": "exceeding"}  # defaults: exceeding > 0.0, missing < 0.1
    assert kinds(exceeding_ratio=0.6) == {"spot": "exceeding"}
    assert kinds(exceeding_ratio=0.7) == {}
    assert kinds(exceeding_ratio=0.7, missing_ratio=0.25) == {"slot": "missing"}
    assert kinds(exceeding_ratio=0.7, missing_ratio=0.2) == {}  # strict "<"
    assert kinds(min_volume=50 * RES**3) == {}  # the 48-cell cluster is dropped


def test_search_region_limits_regions() -> None:
    g, model = scene()
    g[20:26, 4:8, 1:3] = OCC_S
    g[4:9, 20:25, 1:6] = FREE_S
    everything = {c.region for c in detect_changes(model, cells(g)).changes}
    assert everything == {"spot", "slot", "box"}
    model.search_region = SearchRegion(min=(0.0, 0.9, 0.0), max=(1.6, 1.6, 0.8))
    assert {c.region for c in detect_changes(model, cells(g)).changes} == {"slot", "box"}
    # the params' search region overrides the model's
    p = ComparisonParams(search_region=[0.9, 0.1, 0.0, 1.4, 0.5, 0.3])
    assert {c.region for c in detect_changes(model, cells(g), p).changes} == {"spot"}
    with pytest.raises(ValueError, match="empty search region"):
        compare_regions(model, cells(g), ComparisonParams(
            search_region=[0.0, 0.0, 0.0, 0.01, 1.0, 1.0]))  # fmt: skip


def test_regions_changed_at_runtime() -> None:
    g, model = scene()
    g[20:26, 4:8, 1:3] = OCC_S
    target = cells(g)
    assert {c.region for c in detect_changes(model, target).changes} == {"spot", "slot"}
    model.update("spot", expect="occupied")  # the object is expected there now
    model.remove("slot")
    model.add(region("new", (12, 12, 1), (14, 14, 3), "occupied"))
    res = detect_changes(model, target)
    assert [(c.region, c.kind.value) for c in res.changes] == [("new", "missing")]


def test_yawed_region_counts_only_cells_inside_the_rotated_box() -> None:
    g = room()
    # two single cells, both inside the axis-aligned bounds of a 45-degree diamond, one in it
    g[16, 16, 4] = OCC_S  # the centre cell
    g[12, 12, 4] = OCC_S  # in a corner of the bounds, outside the rotated box
    c = (16.5 * RES, 16.5 * RES, 4.5 * RES)
    diamond = Region(id="d", center=c, size=(0.3, 0.3, 0.1), expect=Expect.FREE, yaw=np.pi / 4)
    assert not diamond.contains([[12.5 * RES, 12.5 * RES, 4.5 * RES]])[0]
    res = detect_changes(RegionModel(regions=[diamond]), cells(g))
    (ch,) = res.changes
    assert ch.cells == 1
    np.testing.assert_allclose(ch.center, np.array(c), atol=1e-9)
    # the known cells counted are those whose centres are inside the rotated box
    inside = compare_regions(RegionModel(regions=[diamond]), cells(g))
    assert len(inside) == 1
    square = diamond.model_copy(update={"yaw": 0.0})
    res = detect_changes(RegionModel(regions=[square]), cells(g))
    assert [c.cells for c in res.changes] == [1]  # the corner cell is outside the square too
    big = Region(id="b", center=c, size=(0.45, 0.45, 0.1), expect=Expect.FREE)
    assert sorted(c.cells for c in detect_changes(RegionModel(regions=[big]),
                                                   cells(g)).changes) == [1, 1]
