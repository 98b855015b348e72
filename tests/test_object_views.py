"""Looking inside objects: a box that is gone is seen through, one seen at a grazing angle is
not; association reports "missing" / "emptied" only when the view agrees."""

from __future__ import annotations

import numpy as np
import pytest

from octodiff.common.association import WorldIndex, associate
from octodiff.common.change_detection import compare_maps
from octodiff.common.change_report import ChangeKind, ChangeReport
from octodiff.common.object_views import ObjectView, touched, view_objects
from octodiff.common.occupancy_map import OccupancyMap
from octodiff.sim_feeds.world_model import sample_world_model

RES = 0.05
BOX_LO, BOX_HI = np.array([1.0, -0.3, -0.3]), np.array([1.5, 0.3, 0.3])


def _grid(x: float, y0: float, y1: float, z0: float, z1: float, step: float = 0.01
          ) -> np.ndarray:
    y, z = np.meshgrid(np.arange(y0, y1, step), np.arange(z0, z1, step), indexing="ij")
    return np.stack([np.full(y.size, x), y.ravel(), z.ravel()], axis=1)


def _scene(box: bool, origin: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> OccupancyMap:
    """A wall at x = 3 m seen from ``origin``; with ``box``, a box's front face at x = 1.0
    hides the wall behind it (and the box's inside)."""
    wall = _grid(3.0, -1.0, 1.0, -0.8, 0.8)
    if box:
        hidden = ((np.abs(wall[:, 1] * 1.0 / 3.0) < 0.3) & (np.abs(wall[:, 2] / 3.0) < 0.3))
        wall = np.concatenate([wall[~hidden], _grid(1.0, -0.3, 0.3, -0.3, 0.3)])
    m = OccupancyMap(RES)
    for _ in range(3):
        m.insert_point_cloud(wall, np.asarray(origin))
    return m


MODEL = _scene(True)


def _view(target: OccupancyMap) -> ObjectView:
    (v,) = view_objects(MODEL, target, {"box": (BOX_LO, BOX_HI)})
    return v


def test_a_box_that_is_gone_is_seen_through_and_empty() -> None:
    v = _view(_scene(False))
    assert v.id == "box" and v.cells == 8 * 10 * 10  # the 0.5 x 0.6 x 0.6 m box less a cell
    assert v.seen_through_share > 0.6
    assert v.occupied == 0


def test_a_box_still_there_is_not_seen_through() -> None:
    v = _view(_scene(True))
    assert v.seen_through == 0
    # seen along its face from the side: its inside stays unknown, not seen through
    side = _view(_scene(True, origin=(1.2, -2.5, 0.0)))
    assert side.seen_through_share < 0.1


def test_leaf_sets_and_maps_give_the_same_views() -> None:
    # the comparator passes LeafSets (its replica), the situations OccupancyMaps
    target = _scene(False, origin=(0.0, 0.3, 0.1))
    boxes = {"box": (BOX_LO, BOX_HI), "wall": (np.array([2.8, -1.0, -0.8]),
                                               np.array([3.2, 1.0, 0.8]))}
    a = view_objects(MODEL, target, boxes)
    b = view_objects(MODEL.to_leaves(), target.to_leaves(), boxes)
    assert a == b and len(a) == 2 and a[1].occupied > 0


def test_boxes_without_an_interior_are_left_out_and_bad_boxes_named() -> None:
    thin = (np.array([1.0, -0.3, -0.3]), np.array([1.06, 0.3, 0.3]))  # ~1 cell thick
    assert view_objects(MODEL, MODEL, {"thin": thin}) == []
    with pytest.raises(ValueError, match="box of 'bad'"):
        view_objects(MODEL, MODEL, {"bad": (BOX_HI, BOX_LO)})
    with pytest.raises(ValueError, match="box of 'nan'"):
        view_objects(MODEL, MODEL, {"nan": (np.array([np.nan, 0, 0]), BOX_HI)})
    with pytest.raises(ValueError, match="resolutions differ"):
        view_objects(MODEL, OccupancyMap(0.1), {"box": (BOX_LO, BOX_HI)})
    with pytest.raises(ValueError, match="shrink"):
        view_objects(MODEL, MODEL, {"box": (BOX_LO, BOX_HI)}, shrink=-1)


def test_views_validate_their_counts() -> None:
    with pytest.raises(ValueError, match="occupied <= known <= cells"):
        ObjectView(id="x", cells=10, known=3, occupied=4, seen_through=0)
    with pytest.raises(ValueError, match="exceeds the free cells"):
        ObjectView(id="x", cells=10, known=5, occupied=2, seen_through=4)
    v = ObjectView(id="x", cells=10, known=0, occupied=0, seen_through=0)
    assert v.occupied_share == 0.0 and v.seen_through_share == 0.0


def test_touched_names_the_boxes_holding_missing_cells() -> None:
    cells = compare_maps(MODEL, _scene(False))
    assert cells.of_kind(ChangeKind.MISSING).kind.size > 0
    far = (np.array([5.0, 5.0, 0.0]), np.array([5.5, 5.5, 0.5]))
    assert touched({"far": far, "box": (BOX_LO, BOX_HI)}, cells) == ["box"]
    assert touched({}, cells) == []


# ---------------------------------------------------------------- association uses the view
G = sample_world_model()
IDX = WorldIndex.of(G)
BOX = "rack-1/L1/box-01"


def _rep(lo: np.ndarray, hi: np.ndarray) -> ChangeReport:
    return ChangeReport(kind=ChangeKind.MISSING, center=tuple((lo + hi) / 2),
                        volume=float(np.prod(hi - lo)), bbox_min=tuple(lo), bbox_max=tuple(hi),
                        cells=10, confidence=0.5)


def _kinds(views: dict[str, ObjectView] | None, report: ChangeReport
           ) -> tuple[list[str], int]:
    r = associate([report], IDX, source="r1", stamp=1.0, views=views)
    return [e.kind.value for e in r.events], r.not_seen_through


@pytest.mark.parametrize(("through", "occupied", "expect"), [
    (60, 0, ["missing"]),  # seen through, empty: gone
    (2, 0, []),  # a sheet of free cells on a face: not seen through
    (60, 30, []),  # seen through in part, but still occupied inside
])
def test_missing_needs_the_view_to_agree(through: int, occupied: int, expect: list[str]
                                          ) -> None:
    b = G.world_box(BOX)
    assert b is not None
    lo, hi = b
    v = ObjectView(id=BOX, cells=100, known=90, occupied=occupied, seen_through=through)
    got, dropped = _kinds({BOX: v}, _rep(lo + 0.01, hi - 0.01))
    assert got == expect and dropped == (0 if expect else 1)
    # without a view the report alone decides (as before views existed)
    assert _kinds(None, _rep(lo + 0.01, hi - 0.01)) == (["missing"], 0)


def test_emptied_needs_the_content_seen_through() -> None:
    b = G.world_box(BOX)
    assert b is not None
    lo, hi = b
    inner = _rep(np.array([lo[0] + 0.06, lo[1] + 0.06, (lo[2] + hi[2]) / 2]),
                 np.array([hi[0] - 0.06, hi[1] - 0.06, hi[2] - 0.01]))
    empty = ObjectView(id=BOX, cells=100, known=90, occupied=9, seen_through=40)
    assert _kinds({BOX: empty}, inner) == (["emptied"], 0)  # a few wall cells inside
    full = ObjectView(id=BOX, cells=100, known=90, occupied=40, seen_through=40)
    assert _kinds({BOX: full}, inner) == ([], 1)
    sheet = ObjectView(id=BOX, cells=100, known=20, occupied=1, seen_through=3)
    assert _kinds({BOX: sheet}, inner) == ([], 1)
