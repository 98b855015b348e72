"""Object-level situations (sim_feeds/situations.py): a robot driven through a supermarket
situation, live map + comparison cycles + association + confirmation + merge rule, must end
with the right World Model update; and the association / confirmation rules the situations
needed (moves shorter than the object, what is left of a moved object, an empty box's
content, repeated or fading evidence).

The drives run at a coarse resolution (8 cm, QVGA, 40 frames a lap) that still gives the right
answer for these situations; the full table at 4 cm is in docs/quality.md.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from octodiff.cli.main import app
from octodiff.common.association import WorldIndex, associate
from octodiff.common.change_report import ChangeKind, ChangeReport
from octodiff.common.confirmation import ConfirmationParams, Confirmer
from octodiff.common.planner import WorldModelParams
from octodiff.common.worldmodel import WorldModel
from octodiff.common.worldmodel_messages import EventKind, ObjectEvent
from octodiff.sim_feeds.scenarios import ScenarioSet, supermarket_situations
from octodiff.sim_feeds.situations import (
    SituationConfig,
    expectation_of,
    markdown_table,
    model_map,
    run_situations,
)
from octodiff.sim_feeds.world_model import sample_world_model

COARSE = SituationConfig(resolution=0.08, intrinsics="qvga", frames=40, model_frames=40,
                         cycle_frames=2)


@pytest.fixture(scope="module")
def sset() -> ScenarioSet:
    return supermarket_situations(0, views=6)  # fewer visibility renders: seconds, not tens


@pytest.fixture(scope="module")
def cache(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("situation-maps")


def test_situations_end_as_the_right_object_updates(sset: ScenarioSet, cache: Path) -> None:
    seen: dict[str, list[tuple[float, list[ChangeReport]]]] = {}
    results = {r.name: r for r in run_situations(
        sset, COARSE, cache, ["pallet-moved", "box-missing", "pallet-missing"],
        on_cycle=lambda n, t, reps: seen.setdefault(n, []).append((t, reps)))}
    # after the lap the robot stands: cycles go on at the same period on the final map
    stamps = np.array([t for t, _ in seen["box-missing"]])
    period = stamps[-1] - stamps[-2]
    lap = sset.sensor_for(sset.pairs[0]).make(sset.scenes["base"]).duration
    after = stamps[stamps > lap]
    assert len(after) == int(np.ceil(COARSE.settle_seconds / period)) >= 2
    np.testing.assert_allclose(np.diff(after), period, rtol=1e-6)
    last = [r.model_dump(exclude={"stamp"}) for r in seen["box-missing"][-1][1]]
    assert all([r.model_dump(exclude={"stamp"}) for r in reps] == last
               for t, reps in seen["box-missing"] if t > lap)
    # the pallet put down out of its area: one move of that pallet by about the truth
    pm = results["pallet-moved"]
    pair = next(p for p in sset.pairs if p.situation == "pallet-moved")
    truth = expectation_of(sset, pair)
    assert truth.object_id is not None and truth.object_id.startswith("pallet")
    assert truth.delta is not None and np.linalg.norm(truth.delta) > 0.3
    moves = [u.event for u in pm.run.updates
             if u.event is not None and u.event.kind is EventKind.MOVED]
    assert [e.object_id for e in moves] == [truth.object_id]
    assert moves[0].delta is not None
    assert np.linalg.norm(np.asarray(moves[0].delta) - truth.delta) <= 0.16  # 2 cells
    assert "pallet_out_of_area" in {n.kind for n in pm.run.notifications}
    assert pm.ok and pm.verdict == "correct"
    # the box taken from its rack: that box missing, nothing else
    bm = results["box-missing"]
    pair = next(p for p in sset.pairs if p.situation == "box-missing")
    gone = [e.id for e in pair.truth if e.status.value == "missing"]
    written = [(u.event.kind, u.event.object_id) for u in bm.run.updates if u.event]
    assert written == [(EventKind.MISSING, gone[0])]
    assert {n.id: n.state for n in bm.run.updates[0].nodes}[gone[0]] == "removed"
    # a pallet taken away: that pallet missing, and the operator told
    pg = results["pallet-missing"]
    pair = next(p for p in sset.pairs if p.situation == "pallet-missing")
    gone = [e.id for e in pair.truth if e.status.value == "missing"]
    assert [(u.event.kind, u.event.object_id) for u in pg.run.updates if u.event] == [
        (EventKind.MISSING, gone[0])]
    assert [n.kind for n in pg.run.notifications] == ["pallet_missing"]
    table = markdown_table(list(results.values()))
    assert table.count("\n") == 4 and "| box-missing |" in table and "correct" in table


def test_model_map_is_cached_and_bad_names_are_refused(sset: ScenarioSet, cache: Path
                                                        ) -> None:
    pair = sset.pairs[0]
    m1, cached1 = model_map(sset.scenes[pair.model], sset.sensor_for(pair), COARSE, cache)
    m2, cached2 = model_map(sset.scenes[pair.model], sset.sensor_for(pair), COARSE, cache)
    assert cached2 and len(m1.leaves()) == len(m2.leaves()) > 1000
    with pytest.raises(ValueError, match="unknown situations: nope"):
        run_situations(sset, COARSE, cache, ["nope"])


def test_cli_refuses_unknown_situations_and_keeps_the_protocol_form(tmp_path: Path) -> None:
    r = CliRunner().invoke(app, ["eval", "situations", "--only", "box-missing,nope",
                                 "--out", str(tmp_path)])
    assert r.exit_code == 2 and "unknown situations: nope" in r.output
    assert not (tmp_path / "set").exists()  # refused before anything was generated
    r = CliRunner().invoke(app, ["eval", "situations", "--resolution", "-1",
                                 "--out", str(tmp_path)])
    assert r.exit_code == 2 and "resolution" in r.output
    # `octodiff eval SET --out DIR` is still the protocol
    r = CliRunner().invoke(app, ["eval", "no-such-set", "--out", str(tmp_path)])
    assert r.exit_code == 2 and "neither a scenario set folder" in r.output


# ---- the rules the situations needed ------------------------------------------------------

G = sample_world_model()
IDX = WorldIndex.of(G)
BOX = "rack-1/L1/box-01"


def rep(kind: str, lo: np.ndarray, hi: np.ndarray, volume: float | None = None,
        confidence: float = 0.9) -> ChangeReport:
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    v = float(np.prod(hi - lo)) if volume is None else volume
    return ChangeReport(kind=ChangeKind(kind), center=tuple((lo + hi) / 2), volume=v,
                        bbox_min=tuple(lo), bbox_max=tuple(hi), cells=10,
                        confidence=confidence)


def box(oid: str) -> tuple[np.ndarray, np.ndarray]:
    b = G.world_box(oid)
    assert b is not None
    return b


@pytest.mark.parametrize("d", [0.12, 0.25, -0.2])
def test_a_move_shorter_than_the_object_has_the_true_displacement(d: float) -> None:
    lo, hi = box(BOX)  # the box is long along y
    assert hi[1] - lo[1] > 0.5
    # a shift by d along y uncovers a strip at one end and takes one beyond the other end
    if d > 0:
        mis = rep("missing", lo, np.array([hi[0], lo[1] + d, hi[2]]))
        exc = rep("exceeding", np.array([lo[0], hi[1], lo[2]]), np.array([hi[0], hi[1] + d,
                                                                          hi[2]]))
    else:
        mis = rep("missing", np.array([lo[0], hi[1] + d, lo[2]]), hi)
        exc = rep("exceeding", np.array([lo[0], lo[1] + d, lo[2]]), np.array([hi[0], lo[1],
                                                                              hi[2]]))
    # the strips' centres are one box length apart, whatever d
    assert abs(np.linalg.norm(np.asarray(exc.center) - mis.center) - (hi[1] - lo[1])) < 1e-9
    ev = associate([mis, exc], IDX, source="r1", stamp=1.0).events
    assert [(e.kind, e.object_id) for e in ev] == [(EventKind.MOVED, BOX)]
    np.testing.assert_allclose(ev[0].delta, [0.0, d, 0.0], atol=1e-9)  # type: ignore[arg-type]


def test_what_is_left_of_a_moved_object_is_part_of_the_move() -> None:
    lo, hi = box(BOX)
    d = 0.2
    strip = rep("missing", lo, np.array([hi[0], lo[1] + d, hi[2]]))
    side = rep("missing", np.array([lo[0], lo[1] + d, lo[2]]),
               np.array([lo[0] + 0.04, lo[1] + d + 0.08, hi[2]]))  # a second, small fragment
    exc = rep("exceeding", np.array([lo[0], hi[1], lo[2]]), np.array([hi[0], hi[1] + d, hi[2]]))
    res = associate([strip, side, exc], IDX, source="r1", stamp=1.0)
    # one story about the box (a move), not a move and a rival "missing" that would block it
    assert [(e.kind, e.object_id) for e in res.events] == [(EventKind.MOVED, BOX)]
    assert res.explained == 1


def test_an_empty_box_with_its_content_missing_is_not_missing() -> None:
    lo, hi = box(BOX)
    inner = rep("missing", np.array([lo[0] + 0.06, lo[1] + 0.06, (lo[2] + hi[2]) / 2]),
                np.array([hi[0] - 0.06, hi[1] - 0.06, hi[2] - 0.01]))
    wm = WorldModel(G.copy())
    assert [e.kind for e in associate([inner], IDX, source="r1", stamp=1.0).events] == [
        EventKind.EMPTIED]
    ev = associate([inner], IDX, source="r1", stamp=1.0).events[0]
    wm.accept(ev)
    res = associate([inner], WorldIndex.of(wm.graph), source="r1", stamp=2.0)
    assert res.events == [] and res.explained == 1


def _missing(volume: float, confidence: float) -> ObjectEvent:
    return ObjectEvent(kind=EventKind.MISSING, object_id=BOX, name="box", center=(0, 0, 0),
                       size=(0.4, 0.6, 0.2), volume=volume, confidence=confidence)


def _obstacle(volume: float, confidence: float) -> ObjectEvent:
    return ObjectEvent(kind=EventKind.OBSTACLE, name="obstacle", center=(1, 2, 0),
                       size=(0.3, 0.3, 0.6), volume=volume, confidence=confidence)


def test_repeated_evidence_of_a_known_object_counts_of_a_new_thing_not() -> None:
    p = ConfirmationParams(min_observations=3, min_seconds=1.0)
    # a box seen gone in one glimpse, its place not looked at again: the same report every
    # cycle; confirmed once it persisted (nothing contradicted it)
    c = Confirmer(p)
    out = [c.observe("r1", t, [_missing(0.003, 0.3)]) for t in range(4)]
    assert [len(o) for o in out] == [0, 0, 1, 0]
    # the same for a new thing is the trail of something that moved on: never confirmed
    c = Confirmer(p)
    assert all(c.observe("r1", t, [_obstacle(0.01, 0.3)]) == [] for t in range(10))


def _extra(volume: float, confidence: float) -> ObjectEvent:
    return ObjectEvent(kind=EventKind.EXTRA, name="box", parent="rack-1/L1", center=(1, 2, 1),
                       size=(0.3, 0.3, 0.2), volume=volume, confidence=confidence)


def test_a_confident_new_box_repeated_counts_a_trail_or_a_faint_one_not() -> None:
    p = ConfirmationParams(min_observations=3, min_seconds=1.0)
    # a box seen only as the lap ends: the robot stands, the same map is compared again
    c = Confirmer(p)
    out = [c.observe("r1", t, [_extra(0.004, 0.44)]) for t in range(4)]
    assert [[e.kind for e in o] for o in out] == [[], [], [EventKind.EXTRA], []]
    # as confident, an obstacle in the aisle repeated is still a trail: never confirmed
    c = Confirmer(p)
    assert all(c.observe("r1", t, [_obstacle(0.004, 0.44)]) == [] for t in range(10))
    # a faint new box repeated (a rack surface's edge seen a cell off) is not either
    c = Confirmer(p)
    assert all(c.observe("r1", t, [_extra(0.004, 0.30)]) == [] for t in range(10))
    # the threshold is the planner's to set
    c = Confirmer(WorldModelParams(min_observations=3, min_seconds=1.0,
                                   extra_certain=0.5).confirmation())
    assert all(c.observe("r1", t, [_extra(0.004, 0.44)]) == [] for t in range(10))


def test_repeated_or_fading_weak_evidence_is_no_new_observation() -> None:
    p = ConfirmationParams(min_observations=3, min_seconds=1.0,
                           repeats_count_for_objects=False)
    # the same weak report, cycle after cycle (a map region nobody looked at again)
    c = Confirmer(p)
    assert all(c.observe("r1", t, [_missing(0.003, 0.3)]) == [] for t in range(10))
    # fading evidence never counts, even where repeats do
    c = Confirmer(p.model_copy(update={"repeats_count_for_objects": True}))
    assert all(c.observe("r1", t, [_missing(0.003 - 0.0002 * t, 0.3)]) == []
               for t in range(10))
    # a report that fades (its cells cleared by new rays) confirms nothing either
    c = Confirmer(p)
    assert all(c.observe("r1", t, [_missing(0.003 - 0.0002 * t, 0.3)]) == []
               for t in range(10))
    # evidence that grows is new each cycle: confirmed at the third
    c = Confirmer(p)
    out = [c.observe("r1", t, [_missing(0.003 + 0.001 * t, 0.3 + 0.1 * t)])
           for t in range(4)]
    assert [len(o) for o in out] == [0, 0, 1, 0]
    # certain evidence counts even unchanged (a robot standing still in front of it)
    c = Confirmer(p)
    out = [c.observe("r1", t, [_missing(0.003, 0.7)]) for t in range(4)]
    assert [len(o) for o in out] == [0, 0, 1, 0]
