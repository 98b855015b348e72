"""Evidence as a calibrated robot sees it: thinner and steadier than through a mount error.
Rules that leaned on the smear of a mount error (docs/quality.md, situations rules 15-18): a new
box's front face seen as a thin slab in the middle of a shelf is no shelf surface; one new box
seen as two clusters is one box; the shelf board under a gone box, seen a cell high, is not
the box; a trolley seen more fully keeps the glimpses before (test_object_moves)."""

from __future__ import annotations

import numpy as np

from octodiff.common.association import WorldIndex, associate
from octodiff.common.change_report import ChangeKind, ChangeReport
from octodiff.common.object_views import view_objects
from octodiff.common.occupancy_map import OccupancyMap
from octodiff.common.worldmodel_messages import EventKind, ObjectEvent
from octodiff.sim_feeds.world_model import sample_world_model

G = sample_world_model()
IDX = WorldIndex.of(G)


def rep(lo: object, hi: object, kind: str = "exceeding") -> ChangeReport:
    a, b = np.asarray(lo, float), np.asarray(hi, float)
    return ChangeReport(kind=ChangeKind(kind), center=tuple((a + b) / 2),
                        volume=float(np.prod(b - a)), bbox_min=tuple(a), bbox_max=tuple(b),
                        cells=10, confidence=0.5)


def run(reports: list[ChangeReport]) -> list[ObjectEvent]:
    return associate(reports, IDX, source="r1", stamp=1.0).events


def test_a_thin_slab_is_a_shelf_surface_only_along_one_of_its_faces() -> None:
    # rack-7's top level (the inclined "evac" shelf: y 0.1-1.2, z 1.34-1.48) is free at
    # x 0.1-0.77; a new box stands there, 0.5 m deep in the level, only its front face seen
    face = rep([0.28, 0.68, 1.48], [0.68, 0.76, 1.64])
    assert [(e.kind, e.parent) for e in run([face])] == [(EventKind.EXTRA, "rack-7")]
    # the shelf's own front edge seen a few cm off, and an upright's face: the rack itself
    edge = rep([0.2, 1.16, 1.36], [0.7, 1.24, 1.5])
    upright = rep([0.02, 1.18, 0.9], [0.1, 1.26, 1.3])
    assert run([edge]) == [] and run([upright]) == []


def test_one_new_box_seen_as_two_clusters_is_one_extra_box() -> None:
    a = rep([0.15, 0.6, 1.5], [0.40, 0.9, 1.7])
    b = rep([0.44, 0.6, 1.5], [0.70, 0.9, 1.72])
    ev = run([a, b])
    assert [(e.kind, e.parent) for e in ev] == [(EventKind.EXTRA, "rack-7")]
    assert np.allclose(ev[0].size, (0.55, 0.3, 0.22))
    assert np.isclose(ev[0].volume, a.volume + b.volume)
    # farther apart than same_thing_gap: two boxes
    c = rep([0.15, 0.6, 1.5], [0.28, 0.9, 1.7])
    d = rep([0.50, 0.6, 1.5], [0.70, 0.9, 1.7])
    assert [e.kind for e in run([c, d])] == [EventKind.EXTRA, EventKind.EXTRA]


RES = 0.05
BOX_LO, BOX_HI = np.array([0.0, 0.0, 0.0]), np.array([0.6, 0.6, 0.4])
ABOVE = np.array([0.3, 0.3, 2.0])  # the sensor, looking down into the box


def _plane(z: float) -> np.ndarray:
    x, y = np.meshgrid(np.arange(0.01, 0.6, 0.01), np.arange(0.01, 0.6, 0.01))
    return np.stack([x.ravel(), y.ravel(), np.full(x.size, z)], axis=1)


def _seen(z: float) -> OccupancyMap:
    m = OccupancyMap(RES)
    for _ in range(3):
        m.insert_point_cloud(_plane(z), ABOVE)
    return m


def test_the_board_under_a_gone_box_seen_a_cell_high_is_not_the_box() -> None:
    # model: the box's content top (interior's top layer) hid the rest; live: the box gone,
    # the board under it seen at 6 cm, in the interior's bottom layer (z 0.05-0.10)
    model = _seen(0.33)
    gone = _seen(0.06)
    (v,) = view_objects(model, gone, {"b": (BOX_LO, BOX_HI)})
    assert v.occupied == 0
    assert v.seen_through_share > 0.6
    # content down to the bottom layer, there in both maps: occupied
    low = _seen(0.06)
    (w,) = view_objects(low, low, {"b": (BOX_LO, BOX_HI)})
    assert w.occupied == 10 * 10  # the bottom layer of the 10 x 10 interior columns


def test_a_trolley_s_two_sides_are_one_obstacle_a_walker_s_trail_is_not_joined() -> None:
    b = G.world_box("aisle-south")
    assert b is not None
    c = (b[0] + b[1]) / 2
    c[2] = 0.0
    # a wire trolley with its middle seen through: two side panels 10 cm apart
    left = rep(c + [-0.33, -0.44, 0.05], c + [-0.05, 0.44, 1.0])
    right = rep(c + [0.05, -0.44, 0.05], c + [0.33, 0.44, 0.95])
    ev = run([left, right])
    assert [e.kind for e in ev] == [EventKind.OBSTACLE]
    assert np.allclose(ev[0].size, (0.66, 0.88, 0.95))
    # three blobs a walker left, touching: together 1.6 m long, more than a trolley
    trail = [rep(c + [x - 0.25, -0.2, 0.05], c + [x + 0.25, 0.2, 1.7]) for x in (-0.55, 0.0, 0.55)]
    ev = run(trail)
    assert [e.kind for e in ev] == [EventKind.OBSTACLE] * 3
    assert all(e.size[0] <= 0.5 + 1e-9 for e in ev)


def test_a_repeated_report_is_no_new_observation_whatever_rounding_made_of_it() -> None:
    from octodiff.common.association import _join
    from octodiff.common.confirmation import ConfirmationParams, Confirmer

    b = G.world_box("aisle-south")
    assert b is not None
    c = (b[0] + b[1]) / 2
    c[2] = 0.0
    blob = run([rep(c + [-0.18, -0.1, 0.1], c + [0.18, 0.1, 0.46])])
    walker = run([rep(c + [1.0, -0.2, 0.05], c + [1.3, 0.2, 1.7]),
                  rep(c + [1.35, -0.2, 0.05], c + [1.6, 0.2, 1.7])])
    # joining another thing's parts passes this one on as it came
    (same,) = [e for e in _join(blob + walker, EventKind.OBSTACLE, 0.15, 1.0)
               if np.allclose(e.center, blob[0].center)]
    assert same is blob[0]
    conf = Confirmer(ConfirmationParams(min_observations=3, min_seconds=0.0))
    for i in range(6):  # the same weak blob, its size a float's breadth off now and then
        size = tuple(v + (1e-15 if i % 2 else 0.0) for v in blob[0].size)
        conf.observe("r1", float(i), [blob[0].model_copy(update={"size": size})])
    (t,) = conf.tracks.values()
    assert t.observations == 1 and not t.emitted
