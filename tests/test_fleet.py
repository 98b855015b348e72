"""A fleet as separate processes on loopback through a router: the test is the router (a
router-mode Zenoh session listening on a free 127.0.0.1 port); `octodiff run worldmodel` and,
for each of three robots, `octodiff run clusterer` are client processes of it. Robot A's
comparison cycle (an :class:`InconsistentCellsMessage` of a box of exceeding cells) goes in
on ``octodiff/F/a/cells``; A's clusterer turns it into ``changes``, the worldmodel process
confirms the unexplained box over a few cycles, adds it as an obstacle and publishes a
delta, and the World Model replicas of robots B and C (their own client sessions) receive
it. Every wait is bounded; every process is killed at the end."""

from __future__ import annotations

import signal
import subprocess
import sys
import time
import uuid
from functools import partial
from pathlib import Path

import numpy as np
import zenoh
from netutil import alive, free_port, wait_for

from octodiff.common.change_messages import InconsistentCellsMessage
from octodiff.common.codec import ZENOH_ENCODING, decode, encode
from octodiff.common.keys import RobotKeys, WorldModelKeys
from octodiff.common.worldmodel_messages import WorldModelState
from octodiff.services.session import zenoh_config
from octodiff.services.worldmodel import WorldModelReplica

OCTODIFF = Path(sys.executable).parent / "octodiff"
ENC = zenoh.Encoding(ZENOH_ENCODING)
RES = 0.05
BOX_MIN = np.array([1.0, 0.2, 0.05])  # on the floor: an obstacle stands on something
BOX_CELLS = (6, 6, 6)  # a 0.3 m cube


WATCHDOG_SECONDS = 60  # see conftest._watchdog



def box_cells(stamp: float, source: str) -> InconsistentCellsMessage:
    idx = np.stack(np.meshgrid(*(np.arange(n) for n in BOX_CELLS), indexing="ij"),
                   -1).reshape(-1, 3)
    lo = BOX_MIN + idx * RES
    n = len(lo)
    return InconsistentCellsMessage(
        stamp=stamp, source=source, map_seq=1, scans=30, resolution=RES,
        box_min=lo, box_max=lo + RES, kind=np.zeros(n, np.int8),
        confidence=np.full(n, 0.9, np.float32), ratio=np.ones(n, np.float32),
        region=np.full(n, -1, np.int32), volume=np.full(n, RES ** 3),
        cells=np.ones(n, np.int64))


def state(s: zenoh.Session, fleet: str) -> WorldModelState | None:
    for r in s.get(WorldModelKeys(fleet).state, timeout=1.0):
        if r.ok is not None:
            return decode(r.ok.payload.to_bytes(), WorldModelState)
    return None


def client(ep: str) -> zenoh.Session:
    return zenoh.open(zenoh_config(mode="client", connect=[ep], multicast_scouting=False))


def test_fleet_of_processes_through_a_router() -> None:
    t_start = time.monotonic()
    fleet = "f" + uuid.uuid4().hex[:10]
    ep = f"tcp/127.0.0.1:{free_port()}"
    robots = ("a", "b", "c")
    net = ["--fleet", fleet, "--mode", "client", "--connect", ep, "--no-multicast",
           "--log-level", "WARNING"]
    procs: list[subprocess.Popen[bytes]] = []
    sessions: list[zenoh.Session] = []
    replicas: list[WorldModelReplica] = []
    with zenoh.open(zenoh_config(mode="router", listen=[ep], multicast_scouting=False)) as hub:
        try:
            procs.append(subprocess.Popen([str(OCTODIFF), "run", "worldmodel", *net],
                                          stdout=subprocess.DEVNULL, stderr=subprocess.PIPE))
            for r in robots:
                procs.append(subprocess.Popen(
                    [str(OCTODIFF), "run", "clusterer", "--robot", r, *net],
                    stdout=subprocess.DEVNULL, stderr=subprocess.PIPE))
            wk = WorldModelKeys(fleet)
            wait_for(lambda: alive(hub, wk.alive("worldmodel")), 20, "worldmodel alive",
                     procs=procs)
            for r in robots:
                key = RobotKeys(fleet, r).alive("clusterer")
                wait_for(partial(alive, hub, key), 20, f"clusterer {r} alive", procs=procs)
            st0 = state(hub, fleet)
            assert st0 is not None and st0.revision == 0 and st0.nodes == ()

            # robots B and C: World Model replicas on their own sessions
            for _ in ("b", "c"):
                s = client(ep)
                sessions.append(s)
                replicas.append(WorldModelReplica(s, fleet).start())
            assert all(rep.revision == 0 for rep in replicas)

            # robot A's comparator output, cycle after cycle: a box of exceeding cells
            ka = RobotKeys(fleet, "a")
            stamps = iter(12.5 + 0.5 * i for i in range(1000))
            last = [0.0]

            def published_and_merged() -> WorldModelState | None:
                last[0] = next(stamps)
                hub.put(ka.cells, encode(box_cells(stamp=last[0], source="a")), encoding=ENC)
                time.sleep(0.05)
                st = state(hub, fleet)
                return st if st is not None and st.revision >= 1 else None

            st = wait_for(published_and_merged, 15, "worldmodel revision >= 1", procs=procs)
            assert st.revision == 1 and len(st.nodes) == 1, st
            obj = st.nodes[0]
            assert obj.name == "obstacle" and obj.state == "present" and obj.source == "a"
            # confirmed only after three cycles spanning a second of sensor time
            assert 13.5 <= obj.stamp <= last[0]
            lo, hi = BOX_MIN, BOX_MIN + RES * np.array(BOX_CELLS)
            assert np.allclose(obj.origin.xyz, (lo + hi) / 2, atol=RES)
            assert obj.bounding_volume is not None
            assert np.allclose(obj.bounding_volume.size(), hi - lo, atol=2 * RES)

            # (b) robots B and C got the delta (not a state re-query)
            for rep in replicas:
                assert rep.wait_revision(1, timeout=5.0), rep.revision
                assert rep.deltas >= 1 and rep.resyncs == 0 and rep.full_syncs == 1
                assert rep.model.graph.ids() == [obj.id]
                assert rep.model.graph[obj.id].origin == obj.origin
            # more cycles of the same thing, and a repeated message: no new revision
            for t in (last[0], last[0] + 0.5, last[0] + 1.0):
                hub.put(ka.cells, encode(box_cells(stamp=t, source="a")), encoding=ENC)
            time.sleep(0.5)
            st2 = state(hub, fleet)
            assert st2 is not None and st2.revision == 1
        finally:
            for rep in replicas:
                rep.close()
            for s in sessions:
                s.close()
            for p in procs:
                if p.poll() is None:
                    p.send_signal(signal.SIGTERM)
            for p in procs:
                try:
                    p.wait(5)
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait(5)
    errs = [p.communicate(timeout=5)[1].decode(errors="replace") for p in procs]
    assert all(p.returncode == 0 for p in procs), errs
    assert not any("Traceback" in e for e in errs), errs
    assert time.monotonic() - t_start < 40
