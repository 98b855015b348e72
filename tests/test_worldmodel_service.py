"""The worldmodel service on real Zenoh sessions: durability under SIGKILL, gap repair by
``since``, a robot cut off catching up, notifications, duplicate messages, bad queries."""

from __future__ import annotations

import signal
import subprocess
import sys
import threading
import time
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zenoh
from netutil import free_port, stop, wait_for

from octodiff.common.change_messages import ChangeReports
from octodiff.common.change_report import ChangeKind, ChangeReport
from octodiff.common.codec import ZENOH_ENCODING, decode, encode
from octodiff.common.keys import RobotKeys, WorldModelKeys
from octodiff.common.worldmodel_messages import (
    Notification,
    WorldModelDelta,
    WorldModelState,
)
from octodiff.services.base import ServiceThread
from octodiff.services.session import CallbackThreads, zenoh_config
from octodiff.services.worldmodel import (
    WorldModelReplica,
    WorldModelService,
    WorldModelSettings,
)
from octodiff.sim_feeds.world_model import sample_world_model

WATCHDOG_SECONDS = 90  # see conftest._watchdog
OCTODIFF = Path(sys.executable).parent / "octodiff"
ENC = zenoh.Encoding(ZENOH_ENCODING)
G = sample_world_model()
BOXES = sorted(n.id for n in G.of_name("box"))


def missing_report(oid: str) -> ChangeReport:
    """One cluster filling box ``oid``'s world box, reported missing."""
    b = G.world_box(oid)
    assert b is not None
    lo, hi = b
    return ChangeReport(kind=ChangeKind.MISSING, center=tuple((lo + hi) / 2),
                        volume=float(np.prod(hi - lo)), bbox_min=tuple(lo), bbox_max=tuple(hi),
                        cells=20, confidence=0.9)


def peer(ep: str, listen: bool = False) -> zenoh.Session:
    kw = {"listen": [ep]} if listen else {"connect": [ep]}
    return zenoh.open(zenoh_config(mode="peer", multicast_scouting=False, **kw))


def get_state(s: zenoh.Session, fleet: str, params: str = "") -> Any:
    key = WorldModelKeys(fleet).state + (f"?{params}" if params else "")
    for r in s.get(key, timeout=2.0):
        if r.ok is not None:
            return decode(r.ok.payload.to_bytes())
        return r.err.payload.to_string()
    return None


class Robot:
    """Publishes ChangeReports cycles for one robot id with increasing stamps."""

    def __init__(self, s: zenoh.Session, fleet: str, name: str, t0: float = 10.0) -> None:
        self.s, self.name, self.t = s, name, t0
        self.key = RobotKeys(fleet, name).changes

    def cycle(self, reports: list[ChangeReport], dt: float = 0.5) -> None:
        self.t += dt
        self.s.put(self.key, encode(ChangeReports.of(reports, stamp=self.t, source=self.name)),
                   encoding=ENC)


@pytest.fixture
def fleet() -> str:
    return "f" + uuid.uuid4().hex[:8]


@pytest.fixture
def planner_service(tmp_path: Path, fleet: str) -> Iterator[tuple[zenoh.Session, str,
                                                                  WorldModelService]]:
    """An in-process worldmodel service; yields (client session, endpoint, service)."""
    ep = f"tcp/127.0.0.1:{free_port()}"
    wm_file = tmp_path / "wm.json"
    G.save(wm_file)
    with peer(ep, listen=True) as ss:
        svc = WorldModelService(WorldModelSettings(
            fleet=fleet, zenoh_mode="peer", multicast_scouting=False,
            worldmodel_file=str(wm_file), store=str(tmp_path / "wm.sqlite"),
            params={"min_observations": 2, "min_seconds": 0.0}), session=ss)
        with ServiceThread(svc), peer(ep) as cs:
            wait_for(lambda: isinstance(get_state(cs, fleet), WorldModelState), 5, "state")
            yield cs, ep, svc


@pytest.fixture
def planner(planner_service: tuple[zenoh.Session, str, WorldModelService]
            ) -> tuple[zenoh.Session, str]:
    """An in-process worldmodel service on its own peer session; (client, endpoint)."""
    return planner_service[0], planner_service[1]


def test_gap_is_repaired_with_since_not_a_full_reload(planner: tuple[zenoh.Session, str],
                                                      fleet: str) -> None:
    cs, _ = planner
    rep = WorldModelReplica(cs, fleet, poll_period=0)
    drop = {2}  # lose the delta of revision 2 on the way
    orig = rep._on_delta

    def lossy(sample: zenoh.Sample) -> None:
        d = decode(sample.payload.to_bytes(), WorldModelDelta)
        if d.to_revision in drop:
            drop.discard(d.to_revision)
            return
        orig(sample)

    rep._on_delta = lossy  # type: ignore[method-assign]
    rep.start()
    try:
        assert rep.revision == 0 and rep.full_syncs == 1
        r1 = Robot(cs, fleet, "r1")
        for oid in BOXES[:3]:  # three boxes missing, each confirmed in two cycles
            r1.cycle([missing_report(oid)])
            r1.cycle([missing_report(oid)])
            r1.cycle([])
        assert rep.wait_revision(3, timeout=10), rep.revision
        assert rep.resyncs == 1 and rep.full_syncs == 1  # repaired by since, no reload
        st = get_state(cs, fleet)
        assert isinstance(st, WorldModelState) and st.revision == 3
        assert rep.model.state().nodes == st.nodes
        assert all(rep.model.graph[o].state == "removed" for o in BOXES[:3])
    finally:
        rep.close()


def test_cut_off_robot_catches_up_and_duplicates_are_harmless(
        planner: tuple[zenoh.Session, str], fleet: str) -> None:
    cs, ep = planner
    r1 = Robot(cs, fleet, "r1")
    with peer(ep) as s2:
        rep = WorldModelReplica(s2, fleet, poll_period=0).start()
        r1.cycle([missing_report(BOXES[0])])
        r1.cycle([missing_report(BOXES[0])])
        assert rep.wait_revision(1, timeout=10)
        rep.close()
    kept = rep.model  # the robot keeps its copy while it is away
    for oid in BOXES[1:3]:
        r1.cycle([missing_report(oid)])
        r1.cycle([missing_report(oid)])
    wait_for(lambda: getattr(get_state(cs, fleet), "revision", 0) == 3, 10, "revision 3")
    # a duplicate of a message already taken (same stamp) and a report older than the
    # removal change nothing
    cs.put(r1.key, encode(ChangeReports.of([missing_report(BOXES[4])], stamp=r1.t,
                                           source="r1")), encoding=ENC)
    with peer(ep) as s3:
        back = WorldModelReplica(s3, fleet, poll_period=0.2, model=kept).start()
        try:
            assert back.wait_revision(3, timeout=5)
            assert back.full_syncs == 0  # caught up from revision 1 with a since-delta
            assert back.model.state().nodes == get_state(cs, fleet).nodes
        finally:
            back.close()
    assert get_state(cs, fleet).revision == 3


def test_notifications_and_bad_queries(planner: tuple[zenoh.Session, str], fleet: str) -> None:
    cs, _ = planner
    got: list[Notification] = []
    cb = CallbackThreads()
    sub = cb.declare(cs.declare_subscriber, WorldModelKeys(fleet).notify,
                     lambda s: got.append(decode(s.payload.to_bytes(), Notification)))
    try:
        lo, hi = G.world_box("pallet-1")  # type: ignore[misc]
        d = np.array([0.5, 0.0, 0.0])
        r1 = Robot(cs, fleet, "r1")

        def rep(kind: ChangeKind, a: np.ndarray, b: np.ndarray) -> ChangeReport:
            return ChangeReport(kind=kind, center=tuple((a + b) / 2),
                                volume=float(np.prod(b - a)), bbox_min=tuple(a),
                                bbox_max=tuple(b), cells=50, confidence=0.9)

        for _ in range(3):
            r1.cycle([rep(ChangeKind.MISSING, lo, hi), rep(ChangeKind.EXCEEDING, lo + d, hi + d)])
        wait_for(lambda: got, 5, "a notification")
        n = got[0]
        assert n.kind == "pallet_out_of_area" and n.object_id == "pallet-1"
        assert n.revision == 1 and n.severity == "warning" and "moved 50 cm" in n.text
        st = get_state(cs, fleet)
        np.testing.assert_allclose(
            np.asarray(st.nodes[[x.id for x in st.nodes].index("pallet-1")].origin.xyz)
            - np.asarray(G["pallet-1"].origin.xyz), d, atol=1e-6)
        # a bad since= is an error reply; the service keeps answering
        err = get_state(cs, fleet, "since=yesterday")
        assert isinstance(err, str) and "not a revision number" in err
        assert isinstance(get_state(cs, fleet, "since=0"), WorldModelDelta)
        assert isinstance(get_state(cs, fleet), WorldModelState)
    finally:
        sub.undeclare()
        cb.join()


def test_planner_killed_mid_stream_loses_no_acknowledged_update(tmp_path: Path,
                                                                fleet: str) -> None:
    """SIGKILL the planner process while robots report; every update it announced (the
    robots' acknowledgement) is in the store after a restart, and revisions go on."""
    ep = f"tcp/127.0.0.1:{free_port()}"
    wm_file = tmp_path / "wm.json"
    G.save(wm_file)
    store = tmp_path / "wm.sqlite"
    cmd = [str(OCTODIFF), "run", "worldmodel", "--fleet", fleet, "--mode", "peer",
           "--connect", ep, "--no-multicast", "--log-level", "WARNING",
           "--set", f"worldmodel_file={wm_file}", "--set", f"store={store}",
           "--param", "min_observations=2", "--param", "min_seconds=0"]
    acked: dict[int, WorldModelDelta] = {}
    lock = threading.Lock()

    def on_delta(sample: zenoh.Sample) -> None:
        d = decode(sample.payload.to_bytes(), WorldModelDelta)
        with lock:
            for u in d.updates:
                acked[u.revision] = d

    cb = CallbackThreads()
    with peer(ep, listen=True) as cs:
        sub = cb.declare(cs.declare_subscriber, WorldModelKeys(fleet).delta, on_delta)
        proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        try:
            wait_for(lambda: isinstance(get_state(cs, fleet), WorldModelState), 20, "planner")
            robots = [Robot(cs, fleet, f"r{i}") for i in range(3)]
            halt = threading.Event()

            def stream() -> None:  # each robot reports its own boxes going missing
                k = 0
                while not halt.is_set() and k < 40:
                    for i, r in enumerate(robots):
                        oid = BOXES[(3 * k + i) % len(BOXES)]
                        r.cycle([missing_report(oid)], dt=0.2)
                        r.cycle([missing_report(oid)], dt=0.2)
                    k += 1
                    time.sleep(0.02)

            t = threading.Thread(target=stream)
            t.start()
            wait_for(lambda: len(acked) >= 5, 20, "five acknowledged updates")
            proc.send_signal(signal.SIGKILL)  # mid-stream
            proc.wait(5)
            halt.set()
            t.join(10)
            with lock:
                acknowledged = dict(acked)
            assert acknowledged, "nothing acknowledged before the kill"
            # restart on the same store
            proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
            st = wait_for(lambda: (lambda x: x if isinstance(x, WorldModelState) else None)(
                get_state(cs, fleet)), 20, "planner after restart")
            assert st.revision >= max(acknowledged)
            nodes = {n.id: n for n in st.nodes}
            for rev, d in acknowledged.items():
                for u in d.updates:
                    if u.revision != rev:
                        continue
                    for n in u.nodes:
                        got = nodes[n.id]
                        assert got.revision >= rev and got.state == "removed", (rev, n.id)
            # the history survived too: a robot behind catches up by since
            since = get_state(cs, fleet, "since=0")
            assert isinstance(since, WorldModelDelta)
            assert [u.revision for u in since.updates] == list(range(1, st.revision + 1))
            # and new updates continue the revisions
            r = Robot(cs, fleet, "late", t0=1000.0)
            free = next(b for b in BOXES if nodes[b].state == "present")
            r.cycle([missing_report(free)])
            r.cycle([missing_report(free)])
            wait_for(lambda: getattr(get_state(cs, fleet), "revision", 0) == st.revision + 1,
                     10, "next revision")
        finally:
            sub.undeclare()
            cb.join()
            stop(proc)
    err = proc.stderr.read().decode(errors="replace") if proc.stderr else ""
    assert "Traceback" not in err, err


def test_another_robot_is_not_an_obstacle(planner: tuple[zenoh.Session, str],
                                          fleet: str) -> None:
    from octodiff.common.messages import RobotPose

    cs, _ = planner
    alo, ahi = G.world_box("aisle-south")  # type: ignore[misc]
    c = (alo + ahi) / 2
    pose = RobotPose(stamp=10.0, robot="r2", xyz=(float(c[0]), float(c[1]), 0.0), yaw=0.3)
    cs.put(RobotKeys(fleet, "r2").pose, encode(pose), encoding=ENC)
    lo, hi = pose.box()
    body = ChangeReport(kind=ChangeKind.EXCEEDING, center=tuple((lo + hi) / 2),
                        volume=0.3, bbox_min=tuple(lo + 0.05), bbox_max=tuple(hi - 0.05),
                        cells=100, confidence=0.9)
    r1 = Robot(cs, fleet, "r1")
    for _ in range(4):
        r1.cycle([body])
    time.sleep(0.5)
    assert get_state(cs, fleet).revision == 0  # r2's body, not a change
    # the same blob somewhere r2 has not been is an obstacle
    far = [3.0, 0.0, 0.0]  # further along the aisle
    ghost = body.model_copy(update={
        "center": tuple(np.asarray(body.center) + far),
        "bbox_min": tuple(np.asarray(body.bbox_min) + far),
        "bbox_max": tuple(np.asarray(body.bbox_max) + far)})
    for _ in range(3):
        r1.cycle([ghost])
    wait_for(lambda: get_state(cs, fleet).revision == 1, 5, "an obstacle")
    st = get_state(cs, fleet)
    assert [n.name for n in st.nodes if n.revision == 1] == ["obstacle"]


def test_hostile_reports_are_counted_and_change_nothing(
        planner_service: tuple[zenoh.Session, str, WorldModelService], fleet: str) -> None:
    cs, _, svc = planner_service
    key = RobotKeys(fleet, "r1").changes
    good = ChangeReports.of([missing_report(BOXES[0])], stamp=50.0, source="r1")
    raw = encode(good)
    bad = [b"", b"\x00" * 64, raw[: len(raw) // 2], raw.replace(b"ChangeReports", b"ChangeReportz"),
           encode(WorldModelState(revision=99))]  # a valid message of the wrong type
    for data in bad:
        cs.put(key, data, encoding=ENC)
    wait_for(lambda: sum(k.decode_errors for k in svc.status().keys) >= len(bad), 5,
             "every bad message counted")
    st = get_state(cs, fleet)
    assert st.revision == 0 and st.nodes == tuple(G)
    # the service goes on: good reports still make updates
    r1 = Robot(cs, fleet, "r1", t0=60.0)
    r1.cycle([missing_report(BOXES[0])])
    r1.cycle([missing_report(BOXES[0])])
    wait_for(lambda: get_state(cs, fleet).revision == 1, 5, "an update after the garbage")


def test_the_store_is_compacted_as_revisions_grow(tmp_path: Path, fleet: str) -> None:
    import sqlite3

    ep = f"tcp/127.0.0.1:{free_port()}"
    wm_file = tmp_path / "wm.json"
    G.save(wm_file)
    store = tmp_path / "wm.sqlite"
    with peer(ep, listen=True) as ss:
        svc = WorldModelService(WorldModelSettings(
            fleet=fleet, zenoh_mode="peer", multicast_scouting=False,
            worldmodel_file=str(wm_file), store=str(store), compact_every=2, history=1,
            params={"min_observations": 1, "min_seconds": 0.0}), session=ss)
        with ServiceThread(svc), peer(ep) as cs:
            wait_for(lambda: isinstance(get_state(cs, fleet), WorldModelState), 5, "state")
            r1 = Robot(cs, fleet, "r1")
            for oid in BOXES[:5]:
                r1.cycle([missing_report(oid)])
            wait_for(lambda: get_state(cs, fleet).revision == 5, 5, "five updates")
            final = get_state(cs, fleet)
    con = sqlite3.connect(store)
    base_rev = con.execute("SELECT revision FROM base").fetchone()[0]
    kept = [r for (r,) in con.execute("SELECT revision FROM updates ORDER BY revision")]
    con.close()
    assert base_rev >= 3 and kept == list(range(base_rev + 1, 6)) and len(kept) <= 2
    from octodiff.common.worldmodel_store import WorldModelStore

    with WorldModelStore(store) as st:
        assert st.load().state().nodes == final.nodes
