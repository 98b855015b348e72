"""A box still there but seen through above its content is not missing: only its upper layers
are seen through. Held-out situation seed 6: unchanged upper-level boxes were written missing
with 0.25-0.39 of their interior seen through, none of it in the lower half; boxes really gone
are seen through at every height the rays cross them (docs/quality.md)."""

from __future__ import annotations

import numpy as np
import pytest

from octodiff.common.association import WorldIndex, associate
from octodiff.common.change_report import ChangeKind, ChangeReport
from octodiff.common.object_views import ObjectView, view_objects
from octodiff.common.occupancy_map import OccupancyMap
from octodiff.sim_feeds.world_model import sample_world_model

RES = 0.05
BOX_LO, BOX_HI = np.array([1.0, -0.3, -0.3]), np.array([1.5, 0.3, 0.3])


def _grid(x: float, y0: float, y1: float, z0: float, z1: float) -> np.ndarray:
    y, z = np.meshgrid(np.arange(y0, y1, 0.01), np.arange(z0, z1, 0.01), indexing="ij")
    return np.stack([np.full(y.size, x), y.ravel(), z.ravel()], axis=1)


def _scene(top: float | None) -> OccupancyMap:
    """A wall at x = 3 m seen from the origin; with ``top``, a box's front face at x = 1.0
    from z = -0.3 up to ``top`` hides the wall behind it (and the box's inside below the
    rays that pass over it)."""
    wall = _grid(3.0, -1.0, 1.0, -0.8, 0.8)
    if top is not None:
        hidden = (np.abs(wall[:, 1] / 3.0) < 0.3) & (wall[:, 2] / 3.0 > -0.3) \
            & (wall[:, 2] / 3.0 < top)
        wall = np.concatenate([wall[~hidden], _grid(1.0, -0.3, 0.3, -0.3, top)])
    m = OccupancyMap(RES)
    for _ in range(3):
        m.insert_point_cloud(wall, np.zeros(3))
    return m


MODEL = _scene(0.3)


def _view(target: OccupancyMap) -> ObjectView:
    (v,) = view_objects(MODEL, target, {"box": (BOX_LO, BOX_HI)})
    return v


def test_a_gone_box_is_seen_through_low_down_a_top_read_low_is_not() -> None:
    gone = _view(_scene(None))
    assert gone.low_cells == 8 * 10 * 5  # the lower 5 of its 10 interior layers
    share = gone.seen_through_low_share
    assert share is not None and share > 0.5
    # its front face seen 25 cm lower at the top: rays pass over it, through the box's
    # upper part (seen through, as much as a gone box's upper part), not its lower half
    low_top = _view(_scene(0.05))
    assert low_top.seen_through_share > 0.25 and low_top.occupied == 0
    assert low_top.seen_through_low_share == 0.0
    # association: missing only for the gone box
    g = sample_world_model()
    idx = WorldIndex.of(g)
    oid = "rack-1/L1/box-01"
    b = g.world_box(oid)
    assert b is not None
    lo, hi = b
    rep = ChangeReport(kind=ChangeKind.MISSING, center=tuple((lo + hi) / 2), volume=0.01,
                       bbox_min=tuple(lo + 0.01), bbox_max=tuple(hi - 0.01), cells=10,
                       confidence=0.5)

    def kinds(v: ObjectView) -> list[str]:
        seen = {oid: v.model_copy(update={"id": oid})}
        return [e.kind.value for e in associate([rep], idx, source="r1", stamp=1.0,
                                                views=seen).events]

    assert kinds(gone) == ["missing"]
    assert kinds(low_top) == []
    # an emptied box is seen through above where its content was, not low down (its walls
    # hide the rest): its content missing needs no lower half
    inner = ChangeReport(kind=ChangeKind.MISSING, center=tuple((lo + hi) / 2), volume=0.005,
                         bbox_min=(lo[0] + 0.06, lo[1] + 0.06, (lo[2] + hi[2]) / 2),
                         bbox_max=(hi[0] - 0.06, hi[1] - 0.06, hi[2] - 0.01), cells=10,
                         confidence=0.5)
    ev = associate([inner], idx, source="r1", stamp=1.0,
                   views={oid: low_top.model_copy(update={"id": oid})}).events
    assert [e.kind.value for e in ev] == ["emptied"]
    # a view from an older sender (no lower-half counts) is judged as before
    old = low_top.model_copy(update={"low_cells": None, "seen_through_low": None,
                                     "wall_cells": None, "walls_kept": None})
    assert old.seen_through_low_share is None and kinds(old) == ["missing"]


def test_lower_half_counts_are_validated() -> None:
    with pytest.raises(ValueError, match="come together"):
        ObjectView(id="x", cells=10, known=5, occupied=0, seen_through=4, low_cells=5)
    with pytest.raises(ValueError, match="seen_through_low <= low_cells"):
        ObjectView(id="x", cells=10, known=5, occupied=0, seen_through=4, low_cells=5,
                   seen_through_low=5)
    with pytest.raises(ValueError, match="seen_through_low <= low_cells"):
        ObjectView(id="x", cells=10, known=5, occupied=0, seen_through=4, low_cells=11,
                   seen_through_low=1)
    v = ObjectView(id="x", cells=10, known=5, occupied=0, seen_through=4, low_cells=5,
                   seen_through_low=2)
    assert v.seen_through_low_share == pytest.approx(0.4)
