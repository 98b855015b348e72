"""Moves read from partial evidence (association rules 4 and 6) and a new thing seen more
fully while it is confirmed. Failure modes of the held-out situation seeds (docs/quality.md):
the new place seen as two clusters, only one face of it seen, a box slid towards the aisle
seen by its new front alone, a trolley first glimpsed as a sliver of one side, a pallet
pushed seen by the part that now sticks out."""

from __future__ import annotations

import numpy as np
import pytest

from octodiff.common.association import AssociationParams, WorldIndex, associate
from octodiff.common.change_report import ChangeKind, ChangeReport
from octodiff.common.confirmation import ConfirmationParams, Confirmer
from octodiff.common.object_views import ObjectView
from octodiff.common.worldmodel import WorldModel
from octodiff.common.worldmodel_messages import EventKind, ObjectEvent
from octodiff.sim_feeds.world_model import sample_world_model

G = sample_world_model()
IDX = WorldIndex.of(G)


def rep(kind: str, lo: object, hi: object, confidence: float = 0.9,
        volume: float | None = None) -> ChangeReport:
    a, b = np.asarray(lo, float), np.asarray(hi, float)
    v = float(np.prod(b - a)) if volume is None else volume
    return ChangeReport(kind=ChangeKind(kind), center=tuple((a + b) / 2),
                        volume=v, bbox_min=tuple(a), bbox_max=tuple(b),
                        cells=10, confidence=confidence)


def box(oid: str) -> tuple[np.ndarray, np.ndarray]:
    b = G.world_box(oid)
    assert b is not None
    return b


def run(reports: list[ChangeReport]) -> list[ObjectEvent]:
    return associate(reports, IDX, source="r1", stamp=1.0).events


def test_a_new_place_seen_as_two_clusters_is_one_move_and_no_extra_box() -> None:
    oid = "rack-1/L1/box-01"  # its lane runs along y
    lo, hi = box(oid)
    mid = (lo[0] + hi[0]) / 2
    strip = rep("missing", lo, [hi[0], lo[1] + 0.2, hi[2]])
    # the 20 cm it took beyond its old back end, as two clusters side by side
    a = rep("exceeding", [lo[0], hi[1], lo[2]], [mid, hi[1] + 0.2, hi[2]])
    b = rep("exceeding", [mid, hi[1], lo[2] + 0.04], [hi[0], hi[1] + 0.16, hi[2]])
    ev = run([strip, a, b])
    assert [(e.kind, e.object_id) for e in ev] == [(EventKind.MOVED, oid)]
    assert ev[0].delta is not None
    np.testing.assert_allclose(ev[0].delta, [0.0, 0.2, 0.0], atol=1e-9)


def test_a_move_along_x_seen_by_one_face_has_no_sideways_part() -> None:
    lo, hi = box("pallet-1")
    d = -0.46
    # the strip it uncovered (its surfaces seen free: 0.08 m^3 of cells) and, of its new
    # place, only the front face
    strip = rep("missing", [hi[0] + d, lo[1], lo[2]], hi, volume=0.08)
    face = rep("exceeding", [lo[0] + d, lo[1], lo[2] + 0.1], [lo[0], lo[1] + 0.08, hi[2]],
               volume=0.025)
    ev = run([strip, face])
    assert [(e.kind, e.object_id) for e in ev] == [(EventKind.MOVED, "pallet-1")]
    assert ev[0].delta is not None
    # the centres differ by ~0.48 m along y; the pallet did not move along y
    np.testing.assert_allclose(ev[0].delta, [d, 0.0, 0.0], atol=1e-9)


def test_a_box_slid_to_the_aisle_is_moved_by_its_new_front() -> None:
    oid = "rack-1/evac/box-04"  # front box of its lane, facing the aisle (-y)
    lo, hi = box(oid)
    front = lo[1] - 0.15
    face = rep("exceeding", [lo[0] - 0.02, front - 0.04, 1.54], [hi[0] + 0.01, front + 0.04,
                                                                  hi[2]])
    ev = run([face])
    assert [(e.kind, e.object_id) for e in ev] == [(EventKind.MOVED, oid)]
    assert ev[0].delta is not None
    np.testing.assert_allclose(ev[0].delta, [0.0, -0.15, 0.0], atol=1e-9)
    # a cell of blur beyond one edge (6 cm past the side) is still its face
    blur = rep("exceeding", [lo[0] - 0.02, front - 0.04, 1.54], [hi[0] + 0.06, front + 0.04,
                                                                  hi[2]])
    assert [(e.kind, e.object_id) for e in run([blur])] == [(EventKind.MOVED, oid)]
    # a box slid back (room behind it): the top of its new back end, 12 cm beyond the old
    blo, bhi = box("rack-1/L1/box-01")
    back = rep("exceeding", [blo[0], bhi[1] + 0.08, bhi[2] - 0.12], [bhi[0], bhi[1] + 0.16,
                                                                      bhi[2] + 0.04])
    ev = run([back])
    assert [(e.kind, e.object_id) for e in ev] == [(EventKind.MOVED, "rack-1/L1/box-01")]
    assert ev[0].delta is not None and ev[0].delta[1] == pytest.approx(0.12)
    # a slab of another width there is a new box, not this one moved
    other = rep("exceeding", [lo[0] + 0.1, front - 0.04, 1.54], [hi[0], front + 0.04, hi[2]])
    assert [(e.kind, e.parent) for e in run([other])] == [(EventKind.EXTRA, "rack-1")]
    # the same face 5 cm off is calibration error, not a move
    near = rep("exceeding", [lo[0], lo[1] - 0.09, 1.54], [hi[0], lo[1] - 0.01, hi[2]])
    assert all(e.kind is not EventKind.MOVED for e in run([near]))
    # nor a slab as thick as a box
    thick = rep("exceeding", [lo[0], front - 0.2, 1.54], [hi[0], front + 0.04, hi[2]])
    assert all(e.kind is not EventKind.MOVED for e in run([thick]))


def test_a_trolley_seen_more_fully_is_confirmed_one_sliding_away_is_not() -> None:
    alo, ahi = box("aisle-south")
    c = (alo + ahi) / 2
    c[2] = 0.0  # on the floor
    params = ConfirmationParams(min_observations=3, min_seconds=2.0)
    # first a sliver of one side, then the whole trolley: its centre is 0.31 m off the
    # sliver's, and its box holds the sliver
    sliver = rep("exceeding", c + [-0.44, -0.16, 0.2], c + [-0.36, 0.16, 0.4], 0.4)
    # seen whole twice (growing a little), then the same report while the robot drives on:
    # the repeats are no new observations, the glimpse before was of the same trolley
    whole = [rep("exceeding", c + [-0.4, -0.45, 0.0], c + [0.15, 0.45, 0.9 + 0.01 * i], 0.4)
             for i in (0, 1, 1, 1, 1)]
    conf = Confirmer(params)
    out = conf.observe("r1", 0.0, run([sliver]))
    for i, w in enumerate(whole):
        out += conf.observe("r1", 1.0 + i, run([w]))
    assert [e.kind for e in out] == [EventKind.OBSTACLE]
    assert (out[0].first_seen, out[0].last_seen, out[0].observations) == (0.0, 2.0, 3)
    # a blob of the same size that slides 0.3 m off its earlier box each cycle waits (and,
    # beyond person_motion, is a person)
    conf = Confirmer(params)
    out = []
    for i in range(5):
        p = c + [0.3 * i, 0.0, 0.0]
        out += conf.observe("r1", float(i), run([rep(
            "exceeding", p - [0.1, 0.2, 0.0], p + [0.1, 0.2, 0.9 + 0.01 * i], 0.4)]))
    assert [e.kind for e in out] == [EventKind.PERSON]


def test_a_face_seen_free_and_a_slab_a_shelf_higher_are_no_slide() -> None:
    oid = "rack-1/L2/box-02"
    lo, hi = box(oid)
    # its +x face seen free at a grazing angle, and a slab beside the rack at the height
    # of the shelf above: 20 cm along x and 34 cm up, within the box's move radius in 3D
    face = rep("missing", [hi[0] - 0.04, -1.1, 0.88], [hi[0] + 0.04, -0.6, 1.04])
    above = rep("exceeding", [hi[0] + 0.12, -1.0, 1.32], [hi[0] + 0.2, -0.64, 1.40])
    assert all(e.kind is not EventKind.MOVED for e in run([face, above]))
    # the same slab at the box's own height is a slide along x
    level = rep("exceeding", [hi[0] + 0.12, -1.0, 0.9], [hi[0] + 0.2, -0.64, 0.98])
    ev = run([face, level])
    assert [(e.kind, e.object_id) for e in ev] == [(EventKind.MOVED, oid)]


def test_one_live_gap_joins_the_parts_of_a_new_thing() -> None:
    from octodiff.common.planner import Planner, WorldModelParams
    from octodiff.common.worldmodel import WorldModel

    alo, ahi = box("aisle-south")
    c = (alo + ahi) / 2
    c[2] = 0.0
    # two clusters of one trolley, 0.1 m apart, each its own track
    a = rep("exceeding", c + [-0.8, -0.2, 0.0], c + [-0.1, 0.2, 0.9])
    b = rep("exceeding", c + [0.0, -0.2, 0.0], c + [0.3, 0.2, 0.9])

    def written(**kw: float) -> int:
        planner = Planner(WorldModel(G.copy()), WorldModelParams(
            min_observations=1, min_seconds=0.0, **kw))  # type: ignore[arg-type]
        out = planner.cycle("r1", 1.0, [a, b], now=1.0)
        out2 = planner.cycle("r1", 2.0, [a, b], now=2.0)
        return sum(1 for u in out.updates + out2.updates
                   if u.event is not None and u.event.kind is EventKind.OBSTACLE)

    assert written() == 1
    assert written(same_thing_gap=0.0) == 2  # the planner's one parameter: both places


def test_a_box_put_on_the_inclined_top_level_is_an_extra_box() -> None:
    # the evacuation slope's box is tall (an inclined board): a box put on it lies about
    # 60 % inside it, and is still a box, not the board's surface
    new_box = rep("exceeding", [-2.64, -0.70, 1.36], [-2.26, -0.10, 1.64])
    assert [(e.kind, e.parent) for e in run([new_box])] == [(EventKind.EXTRA, "rack-1")]
    # the board itself seen a few cm off is its surface
    board = rep("exceeding", [-2.6, -1.1, 1.36], [-1.6, -0.2, 1.48])
    res = associate([board], IDX, source="r1", stamp=1.0)
    assert res.events == [] and res.explained == 1


def test_what_rests_on_a_cluster_on_the_floor_is_an_obstacle_what_hangs_waits() -> None:
    alo, ahi = box("aisle-south")
    c = (alo + ahi) / 2
    c[2] = 0.0
    low = rep("exceeding", c + [-0.3, -0.2, 0.08], c + [0.3, 0.2, 0.40])
    high = rep("exceeding", c + [-0.3, -0.2, 0.40], c + [0.3, 0.25, 1.5])
    both = run([low, high])  # resting on it: one thing, from the floor up
    assert [e.kind for e in both] == [EventKind.OBSTACLE]
    assert both[0].size[2] == pytest.approx(1.42) and both[0].grounded
    assert [e.grounded for e in run([high])] == [False]  # hangs: followed, not written


def test_a_move_needs_its_old_place_seen_through_and_told_the_same_way() -> None:
    oid = "rack-1/L1/box-01"
    lo, hi = box(oid)
    strip = rep("missing", lo, [hi[0], lo[1] + 0.2, hi[2]])
    new = rep("exceeding", [lo[0], hi[1], lo[2]], [hi[0], hi[1] + 0.2, hi[2]])

    def moved(view: ObjectView | None) -> list[ObjectEvent]:
        views = None if view is None else {oid: view}
        return [e for e in associate([strip, new], IDX, source="r1", stamp=1.0,
                                     views=views).events if e.kind is EventKind.MOVED]

    through = ObjectView(id=oid, cells=200, known=120, occupied=60, seen_through=40)
    nothing = ObjectView(id=oid, cells=200, known=0, occupied=0, seen_through=0)
    assert len(moved(through)) == 1 and len(moved(None)) == 1
    assert moved(nothing) == []  # nothing of its old place seen free: it is still there
    # a robot whose move flips from +18 cm to -16 cm between cycles tells no move
    ev = moved(through)[0]

    def with_delta(d: float) -> ObjectEvent:
        return ev.model_copy(update={"delta": (d, 0.0, 0.0)})

    params = ConfirmationParams(min_observations=3, min_seconds=2.0)
    conf = Confirmer(params)
    flips = [conf.observe("r1", float(t), [with_delta(0.18 if t % 2 else -0.16)])
             for t in range(8)]
    assert not any(flips)
    conf = Confirmer(params)
    steady = [conf.observe("r1", float(t), [with_delta(0.18 + 0.01 * (t % 2))])
              for t in range(4)]
    assert [len(o) for o in steady] == [0, 0, 1, 0]


def test_a_box_does_not_slide_through_the_box_in_front_of_it() -> None:
    front, back = box("rack-1/evac/box-02"), box("rack-1/evac/box-01")  # one lane, along y
    y = front[0][1] - 0.1  # a slab 10 cm before the front box, as wide as the lane's boxes
    slab = rep("exceeding", [front[0][0], y - 0.03, 1.42], [front[1][0], y + 0.03, 1.6])
    gone = rep("missing", front[0] + 0.01, front[1] - 0.01)  # the front box told about
    p = AssociationParams(move_radius={"box": 0.6, "pallet": 1.2, "obstacle": 1.0,
                                       "rack": 0.15})
    ev = associate([gone, slab], IDX, source="r1", stamp=1.0, params=p).events
    assert ("missing", "rack-1/evac/box-02") in [(e.kind.value, e.object_id) for e in ev]
    # 50 cm from the back box, within its reach: but the front box stands in the way
    assert all(e.object_id != "rack-1/evac/box-01" for e in ev)
    # once the front box is known gone, the way is clear
    wm = WorldModel(G.copy())
    wm.accept(ObjectEvent(kind=EventKind.MISSING, object_id="rack-1/evac/box-02",
                          center=(0, 0, 0), last_seen=1.0))
    ev = associate([slab], WorldIndex.of(wm.graph), source="r1", stamp=2.0, params=p).events
    moved = [e for e in ev if e.kind is EventKind.MOVED]
    assert [e.object_id for e in moved] == ["rack-1/evac/box-01"]
    assert moved[0].delta is not None and moved[0].delta[1] == pytest.approx(y - back[0][1])


def test_a_box_moves_along_its_lane() -> None:
    oid = "rack-1/L1/box-01"  # its lane runs along y
    lo, hi = box(oid)
    strip = rep("missing", lo, [hi[0], lo[1] + 0.2, hi[2]])
    # its new back end, blurred 8 cm past one side: the move is 20 cm along the lane
    new = rep("exceeding", [lo[0], hi[1], lo[2]], [hi[0] + 0.08, hi[1] + 0.2, hi[2]])
    (ev,) = run([strip, new])
    assert ev.kind is EventKind.MOVED and ev.object_id == oid and ev.delta is not None
    np.testing.assert_allclose(ev.delta, [0.0, 0.2, 0.0], atol=1e-9)
    # a slab facing across its lane (beside the box, as wide as it is deep) is no slide,
    # even with the way clear (its neighbour on that side gone)
    wm = WorldModel(G.copy())
    wm.accept(ObjectEvent(kind=EventKind.MISSING, object_id="rack-1/L1/box-02",
                          center=(0, 0, 0), last_seen=1.0))
    side = rep("exceeding", [hi[0] + 0.1, lo[1], lo[2]], [hi[0] + 0.14, hi[1], hi[2]])
    ev = associate([side], WorldIndex.of(wm.graph), source="r1", stamp=2.0).events
    assert all(e.kind is not EventKind.MOVED for e in ev)


def _pallet_view(oid: str, through: float) -> dict[str, ObjectView]:
    return {oid: ObjectView(id=oid, cells=1000, known=600, occupied=5,
                            seen_through=int(through * 1000))}


def test_a_pallet_pushed_is_seen_moved_by_the_part_that_sticks_out() -> None:
    # seed 21: a pallet pushed 54 cm along the floor; the strip it uncovered was hidden,
    # only what now reaches past its old end was reported: it was written as an obstacle
    oid = "pallet-1"
    lo, hi = box(oid)
    out = rep("exceeding", [hi[0] + 0.03, lo[1] + 0.02, 0.0], [hi[0] + 0.5, hi[1] - 0.03,
                                                              hi[2] - 0.04])

    def said(views: dict[str, ObjectView] | None, *reports: ChangeReport
             ) -> list[tuple[EventKind, str | None]]:
        ev = associate(list(reports) or [out], IDX, source="r1", stamp=1.0,
                       views=views).events
        return [(e.kind, e.object_id) for e in ev]

    ev = associate([out], IDX, source="r1", stamp=1.0, views=_pallet_view(oid, 0.2)).events
    assert [(e.kind, e.object_id) for e in ev] == [(EventKind.MOVED, oid)]
    assert ev[0].delta is not None
    np.testing.assert_allclose(ev[0].delta, [0.5, 0.0, 0.0], atol=1e-9)
    # the pallet's view must see through some of it: one that still stands where it was
    # with something put against its end is not moved, nor one nobody looked into
    assert said(_pallet_view(oid, 0.0)) == [(EventKind.OBSTACLE, None)]
    assert said(None) == [(EventKind.OBSTACLE, None)]
    # and it must see through a share of the strip a push that far uncovered: a new
    # pallet set against an unchanged one's end, seen a little into (a few cells of noise)
    uncovered = 0.5 / float(hi[0] - lo[0])
    assert 0.25 * uncovered > 0.06 > 0.03  # above move_seen_through, below the strip's
    assert said(_pallet_view(oid, 0.06)) == [(EventKind.OBSTACLE, None)]
    # narrower than the pallet (a thing beside it), or reaching further than its length
    narrow = rep("exceeding", [hi[0] + 0.03, lo[1] + 0.3, 0.0], [hi[0] + 0.5, hi[1] - 0.03,
                                                                hi[2]])
    assert said(_pallet_view(oid, 0.2), narrow) == [(EventKind.OBSTACLE, None)]
    far = rep("exceeding", [hi[0] + 0.03, lo[1], 0.0], [hi[0] + 1.4, hi[1], hi[2]])
    assert said(_pallet_view(oid, 0.2), far) == [(EventKind.OBSTACLE, None)]


def test_a_pallet_is_not_pushed_through_its_neighbour() -> None:
    lo, hi = box("pallet-3")  # pallet-4 stands 28 cm beyond its +x end
    out = rep("exceeding", [hi[0] + 0.03, lo[1], 0.0], [hi[0] + 0.5, hi[1], hi[2]])
    views = _pallet_view("pallet-3", 0.2)
    ev = associate([out], IDX, source="r1", stamp=1.0, views=views).events
    assert all(e.kind is not EventKind.MOVED for e in ev)
    # towards the free side it is
    back = rep("exceeding", [lo[0] - 0.5, lo[1], 0.0], [lo[0] - 0.03, hi[1], hi[2]])
    ev = associate([back], IDX, source="r1", stamp=1.0, views=views).events
    assert [(e.kind, e.object_id) for e in ev] == [(EventKind.MOVED, "pallet-3")]
    assert ev[0].delta is not None and ev[0].delta[0] == pytest.approx(-0.5)
