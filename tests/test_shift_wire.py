"""Registered rack shifts from the comparator to the World Model: the ``shifts`` field of the
cells and changes messages (round trip, old messages without it), the comparator and
clusterer passing them on (real Zenoh peers on 127.0.0.1), `shift_events` and the planner
turning a significant one into a confirmed rack move with its ``rack_nudged`` notification."""

from __future__ import annotations

import json
import queue
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import pytest
import zenoh
from netutil import free_port, wait_alive, wait_for
from test_object_shift import RES, Y0, cells_of, leafset, rack_box, rack_cuboids

from octodiff.common.association import (
    AssociationParams,
    WorldIndex,
    rack_registrations,
    shift_events,
)
from octodiff.common.change_detection import InconsistentCells
from octodiff.common.change_messages import ChangeReports, InconsistentCellsMessage
from octodiff.common.codec import ZENOH_ENCODING, DecodeError, decode, encode
from octodiff.common.keys import RobotKeys, WorldModelKeys
from octodiff.common.map_delta import block_ids, make_delta
from octodiff.common.object_shift import ObjectShift
from octodiff.common.occupancy_map import OccupancyMap
from octodiff.common.planner import Planner, WorldModelParams
from octodiff.common.worldmodel import WorldModel
from octodiff.common.worldmodel_messages import EventKind, Notification, ObjectEvent
from octodiff.common.worldmodel_regions import fixed_from_worldmodel
from octodiff.services.base import ServiceThread
from octodiff.services.clusterer import ClustererService
from octodiff.services.comparator import ComparatorService, ComparatorSettings, load_fixed
from octodiff.services.session import CallbackThreads, zenoh_config
from octodiff.services.worldmodel import WorldModelService, WorldModelSettings
from octodiff.sim_feeds.world_model import sample_world_model

WATCHDOG_SECONDS = 60  # see conftest._watchdog
ENC = zenoh.Encoding(ZENOH_ENCODING)
G = sample_world_model()
CALIB = np.array([0.02, -0.01, 0.005])  # what the recording's calibration error shifts by
NUDGE = np.array([-0.04, -0.015, 0.0])  # what rack-2 was pushed by


def shift(oid: str, delta: np.ndarray, reference: np.ndarray | None = CALIB) -> ObjectShift:
    lo, hi = G.world_box(oid)  # type: ignore[misc]
    c = (lo + hi) / 2
    return ObjectShift(object_id=oid, delta=tuple(float(v) for v in delta),
                       center=tuple(float(v) for v in c), points=5000, quality=0.8,
                       group="row:rack-1",
                       reference=None if reference is None else tuple(float(v) for v in reference))


def racks() -> list[str]:
    return sorted(n.id for n in G.of_name("rack"))


def cycle_shifts() -> list[ObjectShift]:
    """Every rack off by the calibration shift, rack-2 nudged as well."""
    return [shift(r, CALIB + (NUDGE if r == "rack-2" else 0.0)) for r in racks()]


# ------------------------------------------------------------------------------ the wire


def test_shifts_round_trip_on_both_messages() -> None:
    sh = tuple(cycle_shifts()) + (shift("rack-1", CALIB, reference=None),)
    cells = InconsistentCellsMessage.from_cells(InconsistentCells.empty(RES), stamp=3.0,
                                                source="r1", shifts=sh)
    back = decode(encode(cells), InconsistentCellsMessage)
    assert back == cells and back.shifts == sh and back.shifts[-1].reference is None
    rep = ChangeReports.of([], stamp=3.0, source="r1", shifts=back.shifts)
    back2 = decode(encode(rep), ChangeReports)
    assert back2.shifts == sh
    rel = back2.shifts[1].relative
    assert back2.shifts[1].object_id == "rack-2" and rel is not None
    np.testing.assert_allclose(rel, NUDGE, atol=1e-12)


def _without(payload: bytes, key: str) -> bytes:
    doc = msgpack.unpackb(payload, raw=False)
    assert key in doc
    del doc[key]
    return bytes(msgpack.packb(doc, use_bin_type=True))


def test_messages_without_shifts_still_decode() -> None:
    """A producer from before the field (no ``shifts`` key at all) is still understood."""
    old = _without(encode(ChangeReports.of([], stamp=1.0, source="r1")), "shifts")
    assert decode(old, ChangeReports).shifts == ()
    cells = InconsistentCellsMessage.from_cells(InconsistentCells.empty(RES), stamp=1.0)
    assert decode(_without(encode(cells), "shifts"), InconsistentCellsMessage).shifts == ()


def test_a_bad_shift_is_a_decode_error() -> None:
    good = encode(ChangeReports.of([], stamp=1.0, shifts=(shift("rack-1", CALIB),)))
    doc = msgpack.unpackb(good, raw=False)
    for field, value, why in (("quality", 1.5, "quality"), ("points", -1, "points"),
                              ("delta", [0.0, 0.1], "delta"), ("object_id", "", "object_id")):
        bad = dict(doc)
        bad["shifts"] = [{**doc["shifts"][0], field: value}]
        with pytest.raises(DecodeError, match=why):
            decode(bytes(msgpack.packb(bad, use_bin_type=True)), ChangeReports)


# ------------------------------------------------------------------------------ association


def test_shift_events_move_a_rack_nudged_against_its_row() -> None:
    idx = WorldIndex.of(G)

    def moves(shifts: list[ObjectShift], params: AssociationParams | None = None
              ) -> list[ObjectEvent]:
        return shift_events(rack_registrations(shifts, idx, params), idx, source="r1",
                            stamp=5.0)

    ev = moves(cycle_shifts())
    assert [e.object_id for e in ev] == ["rack-2"]
    e = ev[0]
    assert e.kind is EventKind.MOVED and e.name == "rack" and e.sources == ("r1",)
    assert e.delta is not None
    np.testing.assert_allclose(e.delta, (NUDGE[0], NUDGE[1], 0.0), atol=1e-12)  # z: slides
    lo, hi = G.world_box("rack-2")  # type: ignore[misc]
    np.testing.assert_allclose(e.center, (lo + hi) / 2)
    # below the threshold (relative or against the model map), no row reference, not a
    # rack, unknown id: nothing
    small = [shift("rack-2", CALIB + NUDGE * 0.5)]
    assert moves(small) == []
    cancelled = [shift("rack-2", np.zeros(3), reference=-NUDGE)]  # row moved, rack did not
    assert moves(cancelled) == []
    alone = [shift("rack-2", CALIB + NUDGE, reference=None)]
    assert moves(alone) == []
    box = sorted(n.id for n in G.of_name("box"))[0]
    assert moves([shift(box, CALIB + NUDGE)]) == []
    unknown = shift("rack-2", CALIB + NUDGE).model_copy(update={"object_id": "nowhere"})
    assert moves([unknown]) == []
    # a larger threshold, or a shift too large for a nudge
    assert moves(cycle_shifts(), AssociationParams(shift_min=0.05)) == []
    far = [shift("rack-2", CALIB + NUDGE * 4)]
    assert moves(far) == []


def test_planner_confirms_a_nudge_once_and_not_again() -> None:
    wm = WorldModel(G.copy())
    planner = Planner(wm, WorldModelParams())
    ups, notes = [], []
    for k in range(6):  # one cycle every 1.5 s: confirmed at the third
        out = planner.cycle("r1", 10.0 + 1.5 * k, [], now=10.0 + 1.5 * k,
                            shifts=cycle_shifts())
        ups += out.updates
        notes += out.notifications
    assert len(ups) == 1, [u.event for u in ups]
    e = ups[0].event
    assert e is not None and e.kind is EventKind.MOVED and e.object_id == "rack-2"
    assert [n.kind for n in notes] == ["rack_nudged"]
    before, after = G.world_box("rack-2"), wm.graph.world_box("rack-2")
    assert before is not None and after is not None
    np.testing.assert_allclose(after[0] - before[0], (NUDGE[0], NUDGE[1], 0.0), atol=1e-9)
    # the rack's boxes went with it
    box = next(n.id for n in G.of_name("box") if n.id.startswith("rack-2/"))
    b0, b1 = G.world_box(box), wm.graph.world_box(box)
    assert b0 is not None and b1 is not None
    np.testing.assert_allclose(b1[0] - b0[0], (NUDGE[0], NUDGE[1], 0.0), atol=1e-9)
    # a planner that restarts on the moved model (fresh tracks) hears the same shifts,
    # measured against the same model map: the move is already in, nothing new
    again = Planner(wm, WorldModelParams())
    for k in range(4):
        out = again.cycle("r1", 30.0 + 1.5 * k, [], now=30.0, shifts=cycle_shifts())
        assert out.events == [] and out.updates == []


def test_a_new_box_waits_until_its_rack_is_registered_in_place() -> None:
    """Seed 30: a rack nudged by 4 cm, seen end-on from afar before it could be registered,
    showed its own content as a new box, written 20 s before the nudge was."""
    from test_association import rep

    rlo, rhi = G.world_box("rack-2")  # type: ignore[misc]
    idx = WorldIndex.of(G)
    taken = idx.select(("box", "upright", "shelf", "slope", "back_panel", "stop"))
    rng = np.random.default_rng(5)
    for _ in range(500):  # a free place inside rack-2
        c = rlo + rng.random(3) * (rhi - rlo)
        lo, hi = c - 0.05, c + 0.05
        if not np.any(np.all(hi >= idx.lo[taken] - 0.05, axis=1)
                      & np.all(lo <= idx.hi[taken] + 0.05, axis=1)):
            break
    else:
        pytest.fail("no free place in rack-2")

    def written(shifts: list[list[ObjectShift]], params: WorldModelParams | None = None
                ) -> list[tuple[int, EventKind, str | None]]:
        planner = Planner(WorldModel(G.copy()), params or WorldModelParams())
        out = []
        for i, sh in enumerate(shifts):
            grow = 0.002 * i  # seen a little more fully each cycle
            r = rep("exceeding", lo - grow, hi + grow).model_copy(update={"confidence": 0.6})
            got = planner.cycle("r1", 1.5 * i, [r], now=1.5 * i, shifts=sh).updates
            out += [(i, u.event.kind, u.event.object_id or u.event.parent)
                    for u in got if u.event]
        return out

    unseen = [s for s in cycle_shifts() if s.object_id != "rack-2"]
    in_place = [shift(r, CALIB) for r in racks()]
    # nobody registers racks: the box is written once confirmed
    assert written([[]] * 6) == [(3, EventKind.EXTRA, "rack-2")]
    # the others are registered, rack-2 not yet: it waits, its observations counted
    assert written([unseen] * 8) == []
    assert written([unseen] * 5 + [in_place] * 2) == [(5, EventKind.EXTRA, "rack-2")]
    # ... at most rack_wait_seconds: a rack that is never registered gets its new boxes
    assert written([unseen] * 8, WorldModelParams(rack_wait_seconds=7.0)) == [
        (5, EventKind.EXTRA, "rack-2")]  # seen from 0 s, 7.5 s at cycle 5
    # rack-2 registered nudged: the nudge first; then the box, counted afresh (what was
    # seen before may have been the rack's own content)
    assert written([cycle_shifts()] * 8) == [(3, EventKind.MOVED, "rack-2"),
                                             (6, EventKind.EXTRA, "rack-2")]
    # registered in place, then seen nudged (more of it seen): it waits for the nudge
    # again; a cycle that does not register rack-2 leaves it as last registered
    assert written([in_place] * 2 + [cycle_shifts()] * 8) == [
        (5, EventKind.MOVED, "rack-2"), (8, EventKind.EXTRA, "rack-2")]
    assert written([in_place] + [unseen] * 5) == [(3, EventKind.EXTRA, "rack-2")]
    # shifts without a row reference (a fixed file without rows, or a row not seen yet)
    # put no rack in place: its new boxes wait out rack_wait_seconds
    alone = [shift(r, CALIB, reference=None) for r in racks()]
    assert written([alone] * 8) == []
    assert written([alone] * 8, WorldModelParams(rack_wait_seconds=7.0)) == [
        (5, EventKind.EXTRA, "rack-2")]
    # a refused nudge (below the World Model's move tolerance): the rack still reads
    # nudged, so its new boxes wait out rack_wait_seconds, counted from the refusal
    tol = WorldModelParams(move_tolerance=0.1, rack_wait_seconds=7.0)
    assert written([cycle_shifts()] * 10, tol) == [(8, EventKind.EXTRA, "rack-2")]


# ------------------------------------------------------------------------------ services


@pytest.fixture
def hub() -> Iterator[tuple[zenoh.Session, str]]:
    ep = f"tcp/127.0.0.1:{free_port()}"
    with zenoh.open(zenoh_config(mode="peer", multicast_scouting=False, listen=[ep])) as s:
        yield s, ep


def collect(s: zenoh.Session, key: str) -> tuple[queue.Queue[bytes], Any]:
    q: queue.Queue[bytes] = queue.Queue()
    sub = s.declare_subscriber(key, lambda smp: q.put(smp.payload.to_bytes()))
    return q, sub


def test_load_fixed_reads_the_worldmodel_document_and_names_bad_files(tmp_path: Path) -> None:
    doc = fixed_from_worldmodel(G)
    p = tmp_path / "fixed.json"
    p.write_text(json.dumps(doc))
    boxes, groups = load_fixed(p)
    assert sorted(boxes) == racks() and set(groups) == set(racks())
    (tmp_path / "bad.yaml").write_text("rack-1: [0, 0, 0, 1, 1]\n")
    with pytest.raises(ValueError, match=r"bad.yaml: box of 'rack-1'"):
        load_fixed(tmp_path / "bad.yaml")
    with pytest.raises(ValueError, match="cannot read"):
        load_fixed(tmp_path / "missing.json")
    with pytest.raises(ValueError, match="fixed_file is for mode 1"):
        ComparatorSettings(regions_file=str(p), fixed_file=str(p))


def test_comparator_and_clusterer_send_the_shifts(hub: tuple[zenoh.Session, str],
                                                  tmp_path: Path) -> None:
    """Four racks of a row, all seen 2 cm off (calibration), the third also pushed 4 cm:
    the comparator registers them, the clusterer passes the shifts on."""
    s, ep = hub
    common = dict(fleet="t" + uuid.uuid4().hex[:10], robot="r1", zenoh_mode="peer",
                  connect=[ep], multicast_scouting=False)
    rk = RobotKeys(str(common["fleet"]), "r1")
    xs = [0.013 + 1.4 * i for i in range(4)]
    calib, nudge = (0.02, -0.01, 0.0), (-0.03, -0.025, 0.0)
    mk, lk, fixed = [], [], {}
    for i, x in enumerate(xs):
        parts = rack_cuboids(x, Y0, seed=20 + i)
        mv = np.asarray(calib) + (np.asarray(nudge) if i == 2 else 0.0)
        mk.append(cells_of(parts))
        lk.append(cells_of(parts, (float(mv[0]), float(mv[1]), float(mv[2]))))
        fixed[f"rack-{i + 1}"] = {"box": rack_box(x, Y0), "group": "row:rack-1"}
    OccupancyMap.from_leaves(leafset(np.concatenate(mk))).save(tmp_path / "model.bt")
    (tmp_path / "fixed.json").write_text(json.dumps(fixed))
    live = OccupancyMap.from_leaves(leafset(np.concatenate(lk)))
    delta = make_delta(live, block_ids(live.leaves().keys), seq=1, stamp=5.0, scans=1)
    params = {"search_region": [-0.5, -0.5, -0.1, 6.0, 2.0, 2.0]}
    comp = ComparatorService(ComparatorSettings(**common, model_file=str(tmp_path / "model.bt"),
                                                fixed_file=str(tmp_path / "fixed.json"),
                                                period=0.1, sync_on_start=False,
                                                params=params))
    clus = ClustererService(ClustererService.Settings(**common, outbox=0, params=params))
    qc, subc = collect(s, rk.cells)
    q, sub = collect(s, rk.changes)
    with ServiceThread(clus), ServiceThread(comp):
        wait_alive(s, clus, comp, timeout=10)
        s.put(rk.map_delta, encode(delta), encoding=ENC)
        cells = decode(qc.get(timeout=15), InconsistentCellsMessage)
        rep = decode(q.get(timeout=15), ChangeReports)
        wait_for(lambda: comp.status().metrics.get("shifts") == 4.0, 5, "the shifts metric")
        assert comp.status().metrics.get("fixed_objects") == 4.0
        assert comp.status().handler_errors == 0 and clus.status().handler_errors == 0
    sub.undeclare()
    subc.undeclare()
    assert rep.shifts == cells.shifts and [x.object_id for x in rep.shifts] == list(fixed)
    for x in rep.shifts:
        rel = x.relative
        assert rel is not None and x.group == "row:rack-1"
        want = np.asarray(nudge[:2]) if x.object_id == "rack-3" else np.zeros(2)
        assert float(np.linalg.norm(np.asarray(rel[:2]) - want)) < 0.012, (x.object_id, rel)


def test_worldmodel_service_moves_the_rack_from_the_shifts(tmp_path: Path) -> None:
    fleet = "f" + uuid.uuid4().hex[:8]
    ep = f"tcp/127.0.0.1:{free_port()}"
    G.save(tmp_path / "wm.json")
    got: list[Notification] = []
    with zenoh.open(zenoh_config(mode="peer", multicast_scouting=False, listen=[ep])) as ss:
        svc = WorldModelService(WorldModelSettings(
            fleet=fleet, zenoh_mode="peer", multicast_scouting=False,
            worldmodel_file=str(tmp_path / "wm.json")), session=ss)
        with ServiceThread(svc), zenoh.open(zenoh_config(
                mode="peer", multicast_scouting=False, connect=[ep])) as cs:
            cb = CallbackThreads()
            sub = cb.declare(cs.declare_subscriber, WorldModelKeys(fleet).notify,
                             lambda smp: got.append(decode(smp.payload.to_bytes(),
                                                           Notification)))
            wait_alive(cs, svc, timeout=10)
            key = RobotKeys(fleet, "r1").changes
            for k in range(4):
                cs.put(key, encode(ChangeReports.of([], stamp=10.0 + 1.5 * k, source="r1",
                                                    shifts=tuple(cycle_shifts()))),
                       encoding=ENC)
            wait_for(lambda: got, 10, "the rack_nudged notification")
            sub.undeclare()
            cb.join()
        assert svc.wm.revision == 1
    n = got[0]
    assert n.kind == "rack_nudged" and n.object_id == "rack-2" and n.revision == 1
