"""Change reports -> object answers (association) -> confirmed World Model events.

Reports here are made from the sample World Model's own geometry (as a comparison of the
situation would report them), so each rule is checked on its own; the whole chain on
simulated sweeps is in docs/quality.md and the services in tests/test_worldmodel_service.py.
"""

from __future__ import annotations

import numpy as np
import pytest

from octodiff.common.association import WorldIndex, associate
from octodiff.common.change_report import ChangeKind, ChangeReport
from octodiff.common.confirmation import ConfirmationParams, Confirmer
from octodiff.common.planner import Planner, WorldModelParams
from octodiff.common.worldmodel import Rejection, WorldModel
from octodiff.common.worldmodel_messages import EventKind, ObjectEvent
from octodiff.sim_feeds.world_model import sample_world_model

G = sample_world_model()
BOX = "rack-1/L1/box-01"


def rep(kind: str, lo: np.ndarray, hi: np.ndarray, volume: float | None = None
        ) -> ChangeReport:
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    v = float(np.prod(hi - lo)) if volume is None else volume
    return ChangeReport(kind=ChangeKind(kind), center=tuple((lo + hi) / 2), volume=v,
                        bbox_min=tuple(lo), bbox_max=tuple(hi), cells=10, confidence=0.9)


def box(oid: str) -> tuple[np.ndarray, np.ndarray]:
    b = G.world_box(oid)
    assert b is not None
    return b


def kinds(events: list[ObjectEvent]) -> list[tuple[str, str | None]]:
    return sorted((e.kind.value, e.object_id) for e in events)


IDX = WorldIndex.of(G)


def run(reports: list[ChangeReport], **kw: object) -> list[ObjectEvent]:
    return associate(reports, IDX, source="r1", stamp=1.0, **kw).events  # type: ignore[arg-type]


def test_box_missing_and_emptied() -> None:
    lo, hi = box(BOX)
    assert kinds(run([rep("missing", lo + 0.01, hi - 0.01)])) == [("missing", BOX)]
    # content only: inside the box's sides, the upper part
    inner_lo = np.array([lo[0] + 0.06, lo[1] + 0.06, (lo[2] + hi[2]) / 2])
    inner_hi = np.array([hi[0] - 0.06, hi[1] - 0.06, hi[2] - 0.01])
    assert kinds(run([rep("missing", inner_lo, inner_hi)])) == [("emptied", BOX)]


def test_box_shifted_is_one_move_with_its_delta() -> None:
    lo, hi = box(BOX)
    d = np.array([0.0, 0.2, 0.0])  # along the lane (this box is yawed 90 deg)
    slab_hi = np.array([hi[0], lo[1] + 0.04, hi[2]])
    ev = run([rep("missing", lo, slab_hi), rep("exceeding", lo + d, slab_hi + d)])
    assert kinds(ev) == [("moved", BOX)]
    np.testing.assert_allclose(ev[0].delta, d, atol=1e-9)  # type: ignore[arg-type]
    assert "moved 20 cm" in ev[0].describe()


def test_one_move_per_object_from_its_largest_old_place_report() -> None:
    # a box shifted 28 cm along y: the strip it uncovered (large) and a sliver of its old
    # top edge (small) are missing; the small one pairs with a sliver of the new place
    # inside the old box, which alone would say the opposite direction
    lo, hi = box(BOX)
    d = np.array([0.0, 0.2, 0.0])
    strip = rep("missing", lo, np.array([hi[0], lo[1] + 0.2, hi[2]]))
    new_strip = rep("exceeding", np.array([lo[0], hi[1], lo[2]]), hi + d)
    sliver_m = rep("missing", np.array([lo[0], hi[1] - 0.06, hi[2] - 0.04]), hi, 1e-4)
    sliver_e = rep("exceeding", np.array([lo[0], lo[1] + 0.2, hi[2] - 0.04]),
                   np.array([hi[0], lo[1] + 0.26, hi[2]]), 1e-4)
    ev = run([strip, new_strip, sliver_m, sliver_e])
    moves = [e for e in ev if e.kind is EventKind.MOVED]
    assert len(moves) == 1
    np.testing.assert_allclose(moves[0].delta, d, atol=1e-9)  # type: ignore[arg-type]


def test_pallet_moved_and_missing() -> None:
    lo, hi = box("pallet-1")
    d = np.array([0.5, 0.0, 0.0])
    ev = run([rep("missing", lo, hi), rep("exceeding", lo + d, hi + d)])
    assert kinds(ev) == [("moved", "pallet-1")]
    np.testing.assert_allclose(ev[0].delta, d, atol=1e-9)  # type: ignore[arg-type]
    assert kinds(run([rep("missing", lo, hi)])) == [("missing", "pallet-1")]


def test_extra_box_in_a_rack_and_obstacle_in_the_aisle() -> None:
    # an empty place inside rack-1's box: no box there
    rlo, rhi = box("rack-1")
    boxes = IDX.select(("box",))
    rng = np.random.default_rng(3)
    for _ in range(500):
        c = rlo + rng.random(3) * (rhi - rlo)
        lo, hi = c - 0.05, c + 0.05
        inside_any = np.any(np.all(hi >= IDX.lo[boxes] - 0.05, axis=1)
                            & np.all(lo <= IDX.hi[boxes] + 0.05, axis=1))
        struct = IDX.select(("upright", "shelf", "slope", "back_panel", "stop"))
        near_struct = np.any(np.all(hi >= IDX.lo[struct] - 0.05, axis=1)
                             & np.all(lo <= IDX.hi[struct] + 0.05, axis=1))
        if not inside_any and not near_struct:
            break
    else:
        pytest.fail("no free place in the rack")
    ev = run([rep("exceeding", lo, hi)])
    assert [(e.kind, e.parent) for e in ev] == [(EventKind.EXTRA, "rack-1")]
    # a place reported only faintly (cells hit a few times, as the edge of a rack surface
    # seen a cell off: seeds 8, 21 and 22 wrote such slivers as new boxes) is never
    # written, even growing; a new box whose first glimpses were faint is written once a
    # report of it is confident, its faint glimpses counted (seed 7: 0.32, 0.34, then 0.59)
    def written(confidences: list[float]) -> list[tuple[EventKind, str | None]]:
        planner = Planner(WorldModel(G.copy()), WorldModelParams())
        out = []
        for i, conf in enumerate(confidences):
            grow = 0.002 * i  # seen a little more fully each cycle
            r = rep("exceeding", lo - grow, hi + grow).model_copy(
                update={"confidence": conf})
            got = planner.cycle("r1", 1.5 * i, [r], now=1.5 * i).updates
            out += [(u.event.kind, u.event.parent) for u in got if u.event]
        return out

    assert written([0.3] * 8) == []
    assert written([0.32, 0.34, 0.59, 0.59]) == [(EventKind.EXTRA, "rack-1")]
    alo, ahi = box("aisle-south")
    c = (alo + ahi) / 2
    c[2] = 0.0  # on the floor
    ev = run([rep("exceeding", c - [0.3, 0.2, 0.0], c + [0.3, 0.2, 0.9])])
    assert [e.kind for e in ev] == [EventKind.OBSTACLE]
    # the same 0.5 m above the floor stands on nothing (yet): a candidate, not grounded
    ev = run([rep("exceeding", c - [0.3, 0.2, -0.5], c + [0.3, 0.2, 1.4])])
    assert [(e.kind, e.grounded) for e in ev] == [(EventKind.OBSTACLE, False)]


def test_returned_robot_and_explained_reports() -> None:
    lo, hi = box(BOX)
    wm = WorldModel(G.copy())
    wm.accept(ObjectEvent(kind=EventKind.MISSING, object_id=BOX, center=(0, 0, 0),
                          last_seen=1.0))
    idx = WorldIndex.of(wm.graph)
    res = associate([rep("exceeding", lo, hi)], idx, source="r1", stamp=2.0)
    assert kinds(res.events) == [("returned", BOX)]
    # the same missing report once the box is removed: explained, nothing new
    res = associate([rep("missing", lo, hi)], idx, source="r1", stamp=2.0)
    assert res.events == [] and res.unexplained_missing == 1
    # an exceeding blob on a present box's surface: explained
    res = associate([rep("exceeding", lo, hi)], IDX, source="r1", stamp=2.0)
    assert res.events == [] and res.explained == 1
    # another robot at its known pose
    rb = (np.array([0.0, -2.6, 0.0]), np.array([0.9, -2.0, 1.2]))
    res = associate([rep("exceeding", rb[0] + 0.05, rb[1] - 0.05)], IDX, source="r1",
                    stamp=2.0, robots={"robot-2": rb})
    assert kinds(res.events) == [("robot", "robot-2")]


def test_a_thin_slab_next_to_a_rack_part_is_its_surface_a_box_is_not() -> None:
    lo, hi = box("rack-2/upright-1")
    # an upright's face seen 7 cm off (calibration, or the rack nudged): a 4 cm slab
    slab = rep("exceeding", np.array([lo[0] - 0.11, lo[1], lo[2] + 0.2]),
               np.array([lo[0] - 0.07, hi[1] + 0.03, lo[2] + 0.8]))
    res = associate([slab], IDX, source="r1", stamp=1.0)
    assert res.events == [] and res.explained == 1
    # something 30 cm thick at the same place is new
    thick = rep("exceeding", np.array([lo[0] - 0.37, lo[1], lo[2] + 0.2]),
                np.array([lo[0] - 0.07, lo[1] + 0.3, lo[2] + 0.8]))
    assert len(associate([thick], IDX, source="r1", stamp=1.0).events) == 1


def test_rack_nudged_is_one_rack_move() -> None:
    d = np.array([0.04, 0.0, 0.0])
    reports = []
    for up in ("rack-2/upright-1", "rack-2/upright-3"):
        lo, hi = box(up)
        reports += [rep("missing", lo, hi), rep("exceeding", lo + d, hi + d)]
    ev = run(reports)
    assert kinds(ev) == [("moved", "rack-2")]
    np.testing.assert_allclose(ev[0].delta, d, atol=1e-9)  # type: ignore[arg-type]


def test_a_moved_box_s_old_place_is_explained_after_the_move() -> None:
    # the robots' model maps still show the box where it was: after the World Model took the
    # move, the same evidence must not move it a second time
    lo, hi = box(BOX)
    d = np.array([0.0, 0.12, 0.0])
    wm = WorldModel(G.copy())
    planner = Planner(wm, WorldModelParams(min_observations=1, min_seconds=0.0))
    # the uncovered strip, a little wider than the move (noise): it also overlaps the box's
    # new place
    reports = [rep("missing", lo - [0, 0.01, 0], np.array([hi[0], lo[1] + d[1] + 0.05, hi[2]])),
               rep("exceeding", np.array([lo[0], hi[1], lo[2]]), hi + d)]
    first = planner.cycle("r1", 1.0, reports, now=1.0)
    assert [(u.event.kind, u.event.object_id) for u in first.updates if u.event] == [
        (EventKind.MOVED, BOX)]
    assert BOX in planner.vacated
    again = [planner.cycle("r1", 1.0 + i, reports, now=1.0 + i) for i in (1, 2, 3)]
    assert [u for o in again for u in o.updates] == []
    # a fresh planner (no memory of the move) would move it again: the memory is the cause
    assert associate(reports, WorldIndex.of(wm.graph), source="r1", stamp=5.0).events


# ---- confirmation ------------------------------------------------------------------------


def test_a_change_is_confirmed_only_when_it_persists() -> None:
    lo, hi = box(BOX)
    c = Confirmer(ConfirmationParams(min_observations=3, min_seconds=1.0))
    out = []
    for t in (0.0, 0.5):
        out += c.observe("r1", t, run([rep("missing", lo, hi)]))
    assert out == []  # two cycles, 0.5 s: not yet
    out = c.observe("r1", 1.0, run([rep("missing", lo, hi)]))
    assert kinds(out) == [("missing", BOX)] and out[0].observations == 3
    assert out[0].first_seen == 0.0 and out[0].last_seen == 1.0
    assert c.observe("r1", 1.5, run([rep("missing", lo, hi)])) == []  # emitted once


def test_a_transient_never_enters_the_model() -> None:
    lo, hi = box(BOX)
    c = Confirmer(ConfirmationParams(min_observations=2, min_seconds=0.0, expire_seconds=2))
    assert c.observe("r1", 0.0, run([rep("missing", lo, hi)])) == []
    assert c.observe("r1", 0.5, []) == []  # gone in the next cycle: withdrawn
    assert c.observe("r1", 1.0, run([rep("missing", lo, hi)])) == []  # starts over
    assert c.observe("r1", 4.0, []) == [] and c.expired_unconfirmed == 1
    assert c.tracks == {}


def test_a_moving_blob_is_a_person_and_a_still_one_an_obstacle() -> None:
    alo, ahi = box("aisle-south")
    c0 = (alo + ahi) / 2
    c0[2] = 0.0  # on the floor
    conf = Confirmer(ConfirmationParams(min_observations=3, min_seconds=1.0))
    people, still = [], []
    for i in range(6):
        p = c0 + [0.25 * i, 0.0, 0.0]  # walks 25 cm per cycle
        people += conf.observe("r1", i * 0.5, run([rep("exceeding", p - [0.15, 0.25, 0.0],
                                                       p + [0.15, 0.25, 0.8])]))
    assert [e.kind for e in people] == [EventKind.PERSON]
    conf = Confirmer(ConfirmationParams(min_observations=3, min_seconds=1.0))
    for i in range(6):
        p = c0 + [0.01 * (i % 2), 0.0, 0.0]  # jitters in place
        still += conf.observe("r1", i * 0.5, run([rep("exceeding", p - [0.3, 0.2, 0.0],
                                                      p + [0.3, 0.2, 0.9])]))
    assert [e.kind for e in still] == [EventKind.OBSTACLE]


def test_two_clusters_of_one_new_thing_are_written_once() -> None:
    alo, ahi = box("aisle-south")
    c = (alo + ahi) / 2
    c[2] = 0.0  # on the floor
    # centres 0.6 m apart (two tracks), boxes 0.1 m apart (one trolley)
    a = rep("exceeding", c + [-0.8, -0.2, 0.0], c + [-0.1, 0.2, 0.9])
    b = rep("exceeding", c + [0.0, -0.2, 0.0], c + [0.3, 0.2, 0.9])
    far = rep("exceeding", c + [1.5, -0.2, 0.0], c + [1.8, 0.2, 0.9])
    conf = Confirmer(ConfirmationParams(min_observations=1, min_seconds=0.0))
    out = conf.observe("r1", 1.0, run([a, b, far]))
    xs = sorted(round(e.center[0] - c[0], 2) for e in out)
    assert len(xs) == 2 and xs[1] == 1.65 and xs[0] in (-0.45, 0.15)  # a or b, and far
    assert conf.same_thing == 1
    # once the first is in the World Model, the other part's report is more of it
    wm = WorldModel(G.copy())
    planner = Planner(wm, WorldModelParams(min_observations=1, min_seconds=0.0))
    first = planner.cycle("r1", 1.0, [a], now=1.0)
    assert [u.event.kind for u in first.updates if u.event] == [EventKind.OBSTACLE]
    assert planner.cycle("r1", 2.0, [a, b], now=2.0).updates == []
    # with no gap allowed both are written
    conf = Confirmer(ConfirmationParams(min_observations=1, min_seconds=0.0,
                                        same_thing_gap=0.0))
    assert len(conf.observe("r1", 1.0, run([a, b, far]))) == 3


def test_robots_must_agree() -> None:
    lo, hi = box("pallet-2")
    d = np.array([0.5, 0.0, 0.0])
    moved = [rep("missing", lo, hi), rep("exceeding", lo + d, hi + d)]
    conf = Confirmer(ConfirmationParams(min_observations=3, min_seconds=0.0))
    # r2 saw the move first, then stopped seeing it; r1 keeps seeing it: 1 vs 1, wait
    conf.observe("r2", 0.0, run(moved))
    conf.observe("r2", 0.5, [])
    out = []
    for t in (1.0, 1.5, 2.0):
        out += conf.observe("r1", t, run(moved))
    assert out == []
    # a third robot confirms: 2 supporters vs 1 withdrawn
    out = conf.observe("r3", 2.5, run(moved))
    assert kinds(out) == [("moved", "pallet-2")] and out[0].sources == ("r1", "r2", "r3")
    # robots whose deltas disagree by more than the tolerance do not confirm
    conf = Confirmer(ConfirmationParams(min_observations=2, min_seconds=0.0,
                                        agree_tolerance=0.05))
    d2 = np.array([0.9, 0.0, 0.0])
    conf.observe("r1", 0.0, run(moved))
    out = conf.observe("r2", 0.1, run([rep("missing", lo, hi),
                                      rep("exceeding", lo + d2, hi + d2)]))
    assert out == []


def test_confirmed_events_update_the_model_once_per_object() -> None:
    lo, hi = box(BOX)
    wm = WorldModel(G.copy())
    conf = Confirmer(ConfirmationParams(min_observations=2, min_seconds=0.0))
    accepted = []
    for t in range(6):
        idx = WorldIndex.of(wm.graph)
        for robot in ("r1", "r2"):
            res = associate([rep("missing", lo, hi)], idx, source=robot, stamp=float(t))
            for e in conf.observe(robot, float(t), res.events):
                u = wm.accept(e)
                if not isinstance(u, Rejection):
                    accepted.append(u)
    assert [u.revision for u in accepted] == [1] and wm.graph[BOX].state == "removed"
