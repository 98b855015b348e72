"""An obstacle first seen by its top (its lower part hidden) is followed while it hangs and
written once it is seen standing; new things are placed on their evidence's box."""

from __future__ import annotations

import numpy as np
import pytest

from octodiff.common.association import WorldIndex, associate
from octodiff.common.change_report import ChangeKind, ChangeReport
from octodiff.common.planner import Planner
from octodiff.common.worldmodel import WorldModel
from octodiff.common.worldmodel_messages import EventKind
from octodiff.sim_feeds.world_model import sample_world_model

G = sample_world_model()
IDX = WorldIndex.of(G)


def rep(lo: object, hi: object, centroid: object | None = None, volume: float = 0.05
        ) -> ChangeReport:
    a, b = np.asarray(lo, float), np.asarray(hi, float)
    c = (a + b) / 2 if centroid is None else np.asarray(centroid, float)
    return ChangeReport(kind=ChangeKind.EXCEEDING, center=tuple(c), volume=volume,
                        bbox_min=tuple(a), bbox_max=tuple(b), cells=100, confidence=0.45)


def aisle_floor() -> np.ndarray:
    b = G.world_box("aisle-south")
    assert b is not None
    c = (b[0] + b[1]) / 2
    c[2] = 0.0
    return c


def test_a_trolley_seen_first_by_its_top_is_written_once_seen_standing() -> None:
    c = aisle_floor()
    top = [rep(c + [-0.5, -0.45, 0.56], c + [0.5, 0.45, 1.04], volume=v)
           for v in (0.027, 0.047, 0.053, 0.053, 0.053)]  # seen growing, then again
    whole = rep(c + [-0.5, -0.45, 0.08], c + [0.5, 0.5, 1.04], volume=0.14)
    planner = Planner(WorldModel(G.copy()))
    stamp, written = 0.0, []
    for r in top:  # 6 s of its top alone: followed, never written
        stamp += 1.5
        out = planner.cycle("r1", stamp, [r], now=stamp)
        assert out.updates == [] and out.notifications == []
    (track,) = planner.confirmer.tracks.values()
    assert track.hung is not None and track.hung[1] == 3 and not track.grounded
    for _ in range(4):  # then whole, and again unchanged (the robot drove on)
        stamp += 1.5
        written += planner.cycle("r1", stamp, [whole], now=stamp).updates
    assert len(written) == 1  # at the first cycle that saw it standing
    e = written[0].event
    assert e is not None and e.kind is EventKind.OBSTACLE and e.first_seen == 1.5
    assert e.observations == 4  # its top's glimpses counted
    assert e.center == pytest.approx(tuple(c + [0.0, 0.025, 0.56]))


def test_what_never_comes_down_is_never_written_nor_a_person() -> None:
    c = aisle_floor()
    planner = Planner(WorldModel(G.copy()))
    out = []
    for i in range(12):  # a surface between two racks, seen more every cycle, still
        off = np.array([0.01 * (i % 3), 0.01 * (i % 2), 0.0])
        r = rep(c + off + [-0.3, -0.2, 0.5], c + off + [0.3, 0.2 + 0.005 * i, 1.2],
                volume=0.01 + 0.001 * i)
        out.append(planner.cycle("r1", 1.5 * (i + 1), [r], now=1.5 * (i + 1)))
    assert all(o.updates == [] for o in out)
    (track,) = planner.confirmer.tracks.values()
    assert track.hung is not None and track.hung[1] >= 3  # followed all along
    assert track.observations == 0 and not track.grounded
    # one that wanders off, still in the air, is not called a person either
    out = []
    for i in range(6):
        off = np.array([0.35 * i, 0.0, 0.0])
        r = rep(c + off + [-0.2, -0.2, 0.6], c + off + [0.2, 0.2, 1.4], volume=0.02)
        out.append(planner.cycle("r1", 30.0 + 1.5 * i, [r], now=30.0 + 1.5 * i))
    assert all(o.updates == [] and o.notifications == [] for o in out)


def test_new_things_are_placed_on_their_evidence_box_not_its_centroid() -> None:
    c = aisle_floor()
    lo, hi = c + [-0.4, -0.3, 0.0], c + [0.4, 0.3, 0.9]
    # the cells seen are its near face: their centroid sits 0.3 m off the box's centre
    r = rep(lo, hi, centroid=c + [-0.3, 0.0, 0.45])
    (e,) = associate([r], IDX, source="r1", stamp=1.0).events
    assert e.kind is EventKind.OBSTACLE and e.center == pytest.approx(tuple((lo + hi) / 2))
    wm = WorldModel(G.copy())
    u = wm.accept(e.model_copy(update={"last_seen": 5.0}), stamp=5.0)
    node = u.nodes[0]  # type: ignore[union-attr]
    wlo, whi = wm.graph.world_box(node.id)  # type: ignore[misc]
    assert np.allclose(wlo, lo, atol=1e-6) and np.allclose(whi, hi, atol=1e-6)


def test_what_hangs_beside_what_stands_is_no_growth() -> None:
    c = aisle_floor()
    legs = rep(c + [-0.2, -0.1, 0.12], c + [0.2, 0.1, 0.48], volume=0.006)  # left behind

    def torso(i: int) -> ChangeReport:  # the blob above: a little different every cycle,
        r = rep(c + [-0.3, -0.15, 0.7], c + [0.3, 0.15 + 0.02 * i, 1.45],  # and certain
                volume=0.02 + 0.002 * i)
        return r.model_copy(update={"confidence": 0.72})

    for legs_every in (1, 2):  # the legs seen every cycle, or every other one
        planner = Planner(WorldModel(G.copy()))
        out = []
        for i in range(8):
            reps = [legs, torso(i)] if i % legs_every == 0 else [torso(i)]
            out.append(planner.cycle("r1", 1.5 * (i + 1), reps, now=1.5 * (i + 1)))
        assert all(o.updates == [] for o in out), legs_every
        (track,) = planner.confirmer.tracks.values()
        assert track.observations <= 2  # the legs' report only repeated


def test_an_obstacle_is_written_where_it_stands_and_a_stack_in_the_air_hangs() -> None:
    c = aisle_floor()
    planner = Planner(WorldModel(G.copy()))
    written = []
    for i in range(5):  # a box on the floor seen more fully, a blob hanging above it
        base = rep(c + [-0.3, -0.2, 0.0], c + [0.3, 0.2 + 0.02 * i, 0.5], volume=0.05 + 0.01 * i)
        above = rep(c + [-0.2, -0.1, 0.8], c + [0.2, 0.1, 1.5], volume=0.01)
        written += planner.cycle("r1", 1.5 * (i + 1), [base, above], now=1.5 * (i + 1)).updates
    (u,) = written
    assert u.event is not None and u.event.center[2] == pytest.approx(0.25)
    assert u.event.size[2] == pytest.approx(0.5)
    # two clusters stacked in the air both hang: neither stands on the floor
    low = rep(c + [-0.3, -0.2, 0.6], c + [0.3, 0.2, 0.9])
    high = rep(c + [-0.3, -0.2, 0.92], c + [0.3, 0.2, 1.4])
    ev = associate([low, high], IDX, source="r1", stamp=1.0).events
    assert ev and all(not e.grounded for e in ev)
    # and the grounded flag stays off the wire (only standing events are ever sent)
    assert "grounded" not in ev[0].model_dump()
