"""Faults on real processes and sessions: the router killed and restarted while a robot
keeps reporting (its clusterer's outbox holds the reports, bounded, and delivers them when
the planner is reachable again; duplicates are harmless); the whole robot pipeline under
`octodiff up` with each service SIGKILLed in turn while frames stream in; the planner's store
refusing writes (a full disk) and coming back."""

from __future__ import annotations

import os
import queue
import resource
import signal
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path
from typing import Any

import numpy as np
import yaml
import zenoh
from netutil import free_port, stop, wait_for
from test_worldmodel_service import missing_report

from octodiff.common.camera import Intrinsics
from octodiff.common.change_messages import ChangeReports, InconsistentCellsMessage
from octodiff.common.codec import ZENOH_ENCODING, decode, encode
from octodiff.common.keys import RobotKeys, WorldModelKeys
from octodiff.common.map_messages import MapSnapshot
from octodiff.common.messages import DepthImage, TFMessage
from octodiff.common.occupancy_map import OccupancyMap
from octodiff.common.worldmodel_messages import (
    WorldModelDelta,
    WorldModelState,
    WorldModelUpdate,
)
from octodiff.services.base import ServiceStatus, ServiceThread
from octodiff.services.clusterer import ClustererService, ClustererSettings
from octodiff.services.session import CallbackThreads, zenoh_config
from octodiff.sim_feeds.camera import NoiseConfig, PoseErrorConfig, render_sequence
from octodiff.sim_feeds.scenarios import rack_scenarios, rack_search_region
from octodiff.sim_feeds.trajectory import ArmSweep
from octodiff.sim_feeds.world_model import sample_world_model, world_model_of

WATCHDOG_SECONDS = 90
OCTODIFF = Path(sys.executable).parent / "octodiff"
ENC = zenoh.Encoding(ZENOH_ENCODING)
RES = 0.04
G = sample_world_model()


def box_missing_cells(oid: str, stamp: float) -> InconsistentCellsMessage:
    """A comparison cycle whose missing cells fill box ``oid``'s world box."""
    b = G.world_box(oid)
    assert b is not None
    k0, k1 = np.ceil(b[0] / RES).astype(int), np.floor(b[1] / RES).astype(int)
    idx = np.stack(np.meshgrid(*(np.arange(a, z) for a, z in zip(k0, k1, strict=True)),
                               indexing="ij"), -1).reshape(-1, 3)
    lo = idx * RES
    n = len(lo)
    return InconsistentCellsMessage(
        stamp=stamp, source="r1", map_seq=1, scans=10, resolution=RES, box_min=lo,
        box_max=lo + RES, kind=np.ones(n, np.int8), confidence=np.full(n, 0.9, np.float32),
        ratio=np.ones(n, np.float32), region=np.full(n, -1, np.int32),
        volume=np.full(n, RES ** 3), cells=np.ones(n, np.int64))


def revision(s: zenoh.Session, fleet: str) -> int:
    for r in s.get(WorldModelKeys(fleet).state, timeout=1.0):
        if r.ok is not None:
            return decode(r.ok.payload.to_bytes(), WorldModelState).revision
    return -1


def state(s: zenoh.Session, fleet: str) -> WorldModelState:
    for r in s.get(WorldModelKeys(fleet).state, timeout=2.0):
        if r.ok is not None:
            return decode(r.ok.payload.to_bytes(), WorldModelState)
    raise AssertionError("no state")


def test_router_restart_reports_wait_in_the_outbox_and_arrive(tmp_path: Path) -> None:
    fleet = "f" + uuid.uuid4().hex[:8]
    ep = f"tcp/127.0.0.1:{free_port()}"
    wm_file = tmp_path / "wm.json"
    G.save(wm_file)
    boxes = sorted(n.id for n in G.of_name("box"))
    router = lambda: zenoh.open(zenoh_config(mode="router", listen=[ep],  # noqa: E731
                                             multicast_scouting=False))
    hub = router()
    planner = subprocess.Popen(
        [str(OCTODIFF), "run", "worldmodel", "--fleet", fleet, "--mode", "client", "--connect",
         ep, "--no-multicast", "--log-level", "WARNING", "--set", f"worldmodel_file={wm_file}",
         "--set", f"store={tmp_path / 'wm.sqlite'}", "--param", "min_observations=2",
         "--param", "min_seconds=0"], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    rs = zenoh.open(zenoh_config(mode="client", connect=[ep], multicast_scouting=False))
    clus = ClustererService(ClustererSettings(fleet=fleet, robot="r1", zenoh_mode="client",
                                              outbox=5), session=rs)
    cells_key = RobotKeys(fleet, "r1").cells
    t = [100.0]

    def cycle(oid: str) -> None:
        t[0] += 0.5
        rs.put(cells_key, encode(box_missing_cells(oid, t[0])), encoding=ENC)

    try:
        with ServiceThread(clus):
            wait_for(lambda: revision(hub, fleet) == 0, 20, "planner up")
            ob = clus.outbox
            assert ob is not None
            wait_for(lambda: ob.reachable, 10, "the clusterer sees the planner")
            for _ in range(2):
                cycle(boxes[0])
            wait_for(lambda: revision(hub, fleet) == 1, 10, "first removal")

            hub.close()  # the router goes away
            wait_for(lambda: not ob.reachable, 10, "planner unreachable")
            done = clus.cycles
            for i in range(8):  # the robot goes on: another box gone, seen over 8 cycles
                cycle(boxes[1])
                wait_for(lambda i=i: clus.cycles >= done + i + 1, 10,  # type: ignore[misc]
                         "cycle clustered locally (same session, no router needed)")
            assert len(ob) == 5 and ob.dropped == 3  # bounded, oldest dropped

            hub = router()  # back: clients reconnect, the outbox delivers in order
            wait_for(lambda: revision(hub, fleet) == 2, 20, "the waiting reports arrive")
            assert ob.delivered_late == 5 and len(ob) == 0
            st = state(hub, fleet)
            gone = {n.id for n in st.nodes if n.state == "removed"}
            assert gone == {boxes[0], boxes[1]}
            # more of the same (and the same again) change nothing
            for _ in range(3):
                cycle(boxes[1])
            time.sleep(0.5)
            assert revision(hub, fleet) == 2
    finally:
        rs.close()
        stop(planner)
        hub.close()
    err = planner.stderr.read().decode(errors="replace") if planner.stderr else ""
    assert planner.returncode == 0 and "Traceback" not in err, err


# --------------------------------------------------------------------------------------------
# The whole robot pipeline under `octodiff up`, each service SIGKILLed in turn mid-stream
# --------------------------------------------------------------------------------------------

KILL_ORDER = ("ingest", "mapper", "comparator", "clusterer", "worldmodel")
PIPE_RES = 0.05
FRAMES = 12  # distinct target frames; the stream loops over them with fresh stamps
FPS = 8.0  # wall-clock pace of the stream (and the sensor time between two frames)
QVGA = Intrinsics.kinect_qvga()


def sweep(scene: Any, noise_seed: int) -> list[Any]:
    """A short QVGA arm sweep of ``scene`` (as ``octodiff demo`` makes them)."""
    traj = ArmSweep.for_rack(scene)
    return list(render_sequence(scene, traj, QVGA, NoiseConfig(seed=noise_seed),
                                fps=FRAMES / traj.duration, pose_error=PoseErrorConfig.none(),
                                keep_render=False))


class FrameStream:
    """Publishes the target frames (tf, then camera/depth) in a loop, paced in wall time,
    each with a new sensor stamp; ``sent`` is the stamp of the last frame put."""

    def __init__(self, s: zenoh.Session, rk: RobotKeys, frames: list[Any]) -> None:
        self.s, self.rk, self.frames = s, rk, frames
        self.sent = 0.0
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True, name="frame-stream")

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(10)

    def last_sent(self) -> float:
        with self._lock:
            return self.sent

    def _run(self) -> None:
        block = zenoh.CongestionControl.BLOCK
        k = 0
        while not self._stop.wait(1.0 / FPS):
            f = self.frames[k % len(self.frames)]
            stamp = 1.0 + k / FPS
            # every edge each frame, as recordings carry them: a restarted ingest needs no
            # transform it saw before
            tf = TFMessage(transforms=tuple(t.model_copy(update={"stamp": stamp})
                                            for t in f.transforms))
            self.s.put(self.rk.tf, encode(tf), encoding=ENC, congestion_control=block)
            self.s.put(self.rk.depth, encode(DepthImage(stamp=stamp, frame_id="camera",
                                                        depth=f.depth,
                                                        intrinsics=f.intrinsics)),
                       encoding=ENC, congestion_control=block)
            with self._lock:
                self.sent = stamp
            k += 1


def statuses(s: zenoh.Session, fleet: str) -> dict[str, ServiceStatus]:
    """The status of every service of the fleet that answers, by instance name."""
    out = {}
    for r in s.get(f"octodiff/{fleet}/*/status", timeout=1.0,
                   consolidation=zenoh.ConsolidationMode.NONE):
        if r.ok is not None:
            st = decode(r.ok.payload.to_bytes(), ServiceStatus)
            out[st.service] = st
    return out


def state_reply(s: zenoh.Session, selector: str) -> WorldModelState | WorldModelDelta | None:
    for r in s.get(selector, timeout=2.0):
        if r.ok is not None:
            msg = decode(r.ok.payload.to_bytes())
            assert isinstance(msg, WorldModelState | WorldModelDelta)
            return msg
    return None


def all_up(s: zenoh.Session, fleet: str, up: subprocess.Popen[bytes]
           ) -> dict[str, ServiceStatus] | None:
    """The statuses once every service of :data:`KILL_ORDER` runs (``up`` must live)."""
    assert up.poll() is None, "octodiff up ended"
    st = statuses(s, fleet)
    return st if all(n in st and st[n].state == "running" for n in KILL_ORDER) else None


def restarted(s: zenoh.Session, fleet: str, name: str, old_pid: int) -> ServiceStatus | None:
    """The status of service ``name`` once a process other than ``old_pid`` runs it (its
    status answers already while it starts)."""
    st = statuses(s, fleet).get(name)
    return st if st is not None and st.pid != old_pid and st.state == "running" else None


def metric(s: zenoh.Session, fleet: str, service: str, name: str) -> float:
    """A metric of ``service``'s status (0 if unset; -1 while it does not answer)."""
    st = statuses(s, fleet).get(service)
    return -1.0 if st is None else st.metrics.get(name, 0.0)


def map_full(s: zenoh.Session, rk: RobotKeys) -> MapSnapshot | None:
    for r in s.get(rk.map_full, timeout=3.0):
        if r.ok is not None:
            return decode(r.ok.payload.to_bytes(), MapSnapshot)
    return None


def test_pipeline_under_up_survives_each_service_killed_in_turn(tmp_path: Path) -> None:
    """ingest, mapper, comparator, clusterer and the planner run as processes of `octodiff
    up`; while depth frames stream in, each is SIGKILLed in turn and the supervisor restarts
    it. After every restart changes computed from frames sent after it arrive; the mapper
    comes back from its snapshot (not empty, its deltas numbered after the old ones); the
    planner's revision never goes back and every update it announced is in its history
    after the run, unchanged."""
    fleet = "f" + uuid.uuid4().hex[:8]
    rk, wk = RobotKeys(fleet, "r1"), WorldModelKeys(fleet)
    scenes, _ = rack_scenarios(0, 2, ((1, 1, 0),), views=4)  # one box taken, one added
    base, target = scenes["scenario-0"], scenes["scenario-1"]
    model = OccupancyMap(PIPE_RES)
    for f in sweep(base, 1):
        model.insert_depth_image(f.depth, f.intrinsics, f.believed_pose, max_range=4.0,
                                 fast=True)
    model_file, wm_file = tmp_path / "model.bt", tmp_path / "wm.json"
    model.save(model_file)
    world_model_of(base).save(wm_file)
    snapshot = tmp_path / "map.ot"
    region = {"search_region": list(rack_search_region(base))}
    ep = f"tcp/127.0.0.1:{free_port()}"
    prof = tmp_path / "robot.yaml"
    prof.write_text(yaml.safe_dump({
        "fleet": fleet, "robot": "r1", "zenoh_mode": "peer", "connect": [ep],
        "listen": ["tcp/127.0.0.1:0"], "multicast_scouting": False,
        "restart": {"initial_backoff": 0.1, "max_backoff": 1.0, "stable_after": 2.0,
                    "stop_timeout": 5.0},
        "services": [
            {"name": "ingest"},
            {"name": "mapper", "settings": {
                "resolution": PIPE_RES, "delta_period": 0.2, "snapshot_file": str(snapshot),
                "snapshot_period": 0.5, "params": {"fast": True}}},
            {"name": "comparator", "settings": {"model_file": str(model_file),
                                                "period": 0.3, "params": region}},
            {"name": "clusterer", "settings": {"params": region}},
            {"name": "worldmodel", "settings": {
                "robot": "worldmodel", "worldmodel_file": str(wm_file),
                "store": str(tmp_path / "wm.sqlite"),
                "params": {"min_observations": 2, "min_seconds": 0}}},
        ]}))
    frames = sweep(target, 101)
    hub = zenoh.open(zenoh_config(mode="peer", listen=[ep], multicast_scouting=False))
    cb = CallbackThreads()
    reports_q: queue.SimpleQueue[bytes] = queue.SimpleQueue()
    deltas_q: queue.SimpleQueue[bytes] = queue.SimpleQueue()
    subs = [cb.declare(hub.declare_subscriber, rk.changes,
                       lambda smp: reports_q.put(smp.payload.to_bytes())),
            cb.declare(hub.declare_subscriber, wk.delta,
                       lambda smp: deltas_q.put(smp.payload.to_bytes()))]
    newest = [0.0]  # stamp of the newest ChangeReports received

    def newest_report() -> float:
        while True:
            try:
                rep = decode(reports_q.get_nowait(), ChangeReports)
            except queue.Empty:
                return newest[0]
            newest[0] = max(newest[0], rep.stamp)

    revisions: list[int] = []  # the planner's revision, sampled all along
    watching = threading.Event()

    def watch_revision() -> None:
        while not watching.wait(0.2):
            r = revision(hub, fleet)
            if r >= 0:
                revisions.append(r)

    watcher = threading.Thread(target=watch_revision, daemon=True, name="revision-watch")
    stream = FrameStream(hub, rk, frames)
    log_file = tmp_path / "up.log"
    pids_seen: set[int] = set()
    with log_file.open("wb") as log:
        up = subprocess.Popen([str(OCTODIFF), "up", str(prof)], stdout=subprocess.DEVNULL,
                              stderr=log)
    try:
        first = wait_for(lambda: all_up(hub, fleet, up), 45, "all five services up")
        pids = {n: first[n].pid for n in KILL_ORDER}
        pids_seen |= set(pids.values())
        watcher.start()
        stream.start()
        wait_for(lambda: newest_report() > 0, 30, "first changes")
        for name in KILL_ORDER:
            snap0 = None
            if name == "mapper":
                wait_for(snapshot.exists, 10, "a mapper snapshot on disk")
                time.sleep(0.6)  # a snapshot period: the file holds most of the map now
                snap0 = map_full(hub, rk)
                assert snap0 is not None and snap0.scans > 0
            if name == "worldmodel":  # only meaningful once something was acknowledged
                wait_for(lambda: not deltas_q.empty(), 30, "an acknowledged update")
            os.kill(pids[name], signal.SIGKILL)
            back = wait_for(lambda n=name, old=pids[name]: restarted(  # type: ignore[misc]
                hub, fleet, n, old), 30, f"{name} restarted")
            pids[name] = back.pid
            pids_seen.add(back.pid)
            sent = stream.last_sent()
            if snap0 is not None:
                snap1 = map_full(hub, rk)
                assert snap1 is not None
                # from the snapshot: most of the map is there before any new frame counts
                assert snap1.scans > 0 and snap1.leaves >= 0.8 * snap0.leaves, (snap0, snap1)
                # consumers must not mistake the new run's deltas for ones they applied
                assert snap1.seq >= snap0.seq, (snap0.seq, snap1.seq)
            wait_for(lambda s=sent: newest_report() > s, 30,  # type: ignore[misc]
                     f"changes from frames sent after the {name} restart")
            if snap0 is not None:  # the comparator saw the new run as a gap and re-synced
                assert metric(hub, fleet, "comparator", "delta_gaps") >= 1
        # the clusterer held reports while the planner was down and delivered them
        wait_for(lambda: metric(hub, fleet, "clusterer", "outbox_late") >= 1, 10,
                 "reports held while the planner was down delivered")
        stream.stop()
        since = wait_for(lambda: (lambda x: x if isinstance(x, WorldModelDelta) else None)(
            state_reply(hub, f"{wk.state}?since=0")), 10, "the planner's history")
        final = state_reply(hub, wk.state)
        assert isinstance(final, WorldModelState)
    finally:
        stream.stop()
        watching.set()
        if watcher.is_alive():
            watcher.join(5)
        for sub in subs:
            sub.undeclare()
        cb.join()
        stop(up, 20)
        for pid in pids_seen:  # nothing of ours outlives the test (and nothing else is hit)
            try:
                if b"octodiff.services.runner" in Path(f"/proc/{pid}/cmdline").read_bytes():
                    os.kill(pid, signal.SIGKILL)
            except (FileNotFoundError, ProcessLookupError):
                pass
        hub.close()
    text = log_file.read_text(errors="replace")
    assert up.returncode == 0, text
    for name in KILL_ORDER:
        assert f"{name} ended (signal 9)" in text and f"stopped {name} (code 0)" in text, text
    assert "map from snapshot" in text and "recovered World Model at revision" in text, text
    assert "Traceback" not in text, text
    acked: dict[int, WorldModelUpdate] = {}
    while not deltas_q.empty():
        for u in decode(deltas_q.get_nowait(), WorldModelDelta).updates:
            acked[u.revision] = u
    assert acked, "no update acknowledged"
    assert revisions == sorted(revisions), revisions  # never backwards
    assert final.revision == since.to_revision >= max(acked)
    history = {u.revision: u for u in since.updates}
    assert sorted(history) == list(range(1, since.to_revision + 1))
    nodes = {n.id: n for n in final.nodes}
    for rev, u in acked.items():  # every acknowledged update survived, as announced
        assert history.get(rev) == u, rev
        for n in u.nodes:
            assert nodes[n.id].revision >= rev, (rev, n.id)


# --------------------------------------------------------------------------------------------
# The planner's store stops taking writes (a full disk)
# --------------------------------------------------------------------------------------------


def test_planner_store_write_failure_drops_the_update_and_recovers(tmp_path: Path) -> None:
    """While no file of the planner can grow (its file size limit lowered under it: what a
    full disk does to SQLite), an update it could not store is neither announced nor kept,
    and it keeps answering; once writes work again the change is confirmed anew and stored,
    and a restart recovers exactly what was announced."""
    fleet = "f" + uuid.uuid4().hex[:8]
    ep = f"tcp/127.0.0.1:{free_port()}"
    wm_file, store = tmp_path / "wm.json", tmp_path / "wm.sqlite"
    G.save(wm_file)
    boxes = sorted(n.id for n in G.of_name("box"))
    cmd = [str(OCTODIFF), "run", "worldmodel", "--fleet", fleet, "--mode", "peer",
           "--connect", ep, "--no-multicast", "--set", f"worldmodel_file={wm_file}",
           "--set", f"store={store}", "--param", "min_observations=2",
           "--param", "min_seconds=0"]
    wk = WorldModelKeys(fleet)
    hub = zenoh.open(zenoh_config(mode="peer", listen=[ep], multicast_scouting=False))
    cb = CallbackThreads()
    deltas_q: queue.SimpleQueue[bytes] = queue.SimpleQueue()
    sub = cb.declare(hub.declare_subscriber, wk.delta,
                     lambda smp: deltas_q.put(smp.payload.to_bytes()))
    changes_key = RobotKeys(fleet, "r1").changes
    t = [10.0]

    def cycle(oid: str) -> None:
        t[0] += 0.5
        hub.put(changes_key, encode(ChangeReports.of([missing_report(oid)], stamp=t[0],
                                                     source="r1")), encoding=ENC)

    def node_state(oid: str) -> str:
        st = state(hub, fleet)
        return next(n.state for n in st.nodes if n.id == oid)

    errs: list[bytes] = []
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        wait_for(lambda: revision(hub, fleet) == 0, 20, "planner up")
        for oid in boxes[:2]:
            cycle(oid)
            cycle(oid)
        wait_for(lambda: revision(hub, fleet) == 2, 10, "two removals")
        # no write at any offset past the first byte succeeds any more (SIGXFSZ: Python
        # ignores it, so writes fail with EFBIG)
        resource.prlimit(proc.pid, resource.RLIMIT_FSIZE, (1, resource.RLIM_INFINITY))
        for _ in range(3):
            cycle(boxes[2])
        wait_for(lambda: metric(hub, fleet, "worldmodel", "updates_dropped") >= 1, 10,
                 "an update dropped")
        assert revision(hub, fleet) == 2 and node_state(boxes[2]) == "present"
        assert metric(hub, fleet, "worldmodel", "store_errors") >= 1
        resource.prlimit(proc.pid, resource.RLIMIT_FSIZE,
                         (resource.RLIM_INFINITY, resource.RLIM_INFINITY))  # space again

        def removed_again() -> bool:
            cycle(boxes[2])
            time.sleep(0.2)
            return revision(hub, fleet) == 3

        wait_for(removed_again, 15, "the removal confirmed anew and stored")
        assert node_state(boxes[2]) == "removed"
        proc.send_signal(signal.SIGKILL)
        proc.wait(5)
        errs.append(proc.stderr.read() if proc.stderr else b"")
        proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        wait_for(lambda: revision(hub, fleet) == 3, 20, "recovered at revision 3")
        since = state_reply(hub, f"{wk.state}?since=0")
        assert isinstance(since, WorldModelDelta)
    finally:
        sub.undeclare()
        cb.join()
        stop(proc)
        hub.close()
    errs.append(proc.stderr.read() if proc.stderr else b"")
    text = b"".join(errs).decode(errors="replace")
    assert proc.returncode == 0 and "Traceback" not in text, text
    assert "store write failed" in text and "update 3 dropped" in text, text
    acked: dict[int, WorldModelUpdate] = {}
    while not deltas_q.empty():
        for u in decode(deltas_q.get_nowait(), WorldModelDelta).updates:
            acked[u.revision] = u
    assert sorted(acked) == [1, 2, 3]  # revision 3 announced once: the stored one
    assert {u.revision: u for u in since.updates} == acked
