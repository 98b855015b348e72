"""A fleet as separate processes on loopback through a router: the test is the router (a
router-mode Zenoh session listening on a free 127.0.0.1 port); `octodiff run worldmodel` and,
for each of three robots, `octodiff run clusterer` are client processes of it. Robot A's
comparison cycle (an :class:`InconsistentCellsMessage` of a box of exceeding cells) goes in
on ``octodiff/F/a/cells``; A's clusterer turns it into ``changes``, the worldmodel process
adds an object and publishes a delta, and the World Model replicas of robots B and C (their
own client sessions) receive it. Every wait is bounded; every process is killed at the end."""

from __future__ import annotations

import signal
import subprocess
import sys
import time
import uuid
from collections.abc import Callable, Sequence
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np
import zenoh
from netutil import free_port

from octodiff.common.change_messages import InconsistentCellsMessage
from octodiff.common.codec import ZENOH_ENCODING, decode, encode
from octodiff.common.keys import RobotKeys, WorldModelKeys
from octodiff.common.worldmodel_messages import WorldModelState
from octodiff.services.session import zenoh_config
from octodiff.services.worldmodel import WorldModelReplica

OCTODIFF = Path(sys.executable).parent / "octodiff"
ENC = zenoh.Encoding(ZENOH_ENCODING)
RES = 0.05
BOX_MIN = np.array([1.0, 0.2, 0.5])
BOX_CELLS = (6, 6, 6)  # a 0.3 m cube


WATCHDOG_SECONDS = 60  # see conftest._watchdog



def wait_for(pred: Callable[[], Any], timeout: float, what: str,
             procs: Sequence[subprocess.Popen[bytes]] = ()) -> Any:
    deadline = time.monotonic() + timeout
    while True:
        v = pred()
        if v:
            return v
        for p in procs:
            assert p.poll() is None, f"{p.args!r} ended with {p.returncode}"
        if time.monotonic() > deadline:
            raise AssertionError(f"{what}: not within {timeout} s")
        time.sleep(0.05)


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


def alive(s: zenoh.Session, key: str) -> bool:
    return any(r.ok is not None for r in s.liveliness().get(key, timeout=0.5))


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
            wait_for(lambda: alive(hub, wk.alive("worldmodel")), 20, "worldmodel alive", procs)
            for r in robots:
                key = RobotKeys(fleet, r).alive("clusterer")
                wait_for(partial(alive, hub, key), 20, f"clusterer {r} alive", procs)
            st0 = state(hub, fleet)
            assert st0 is not None and st0.revision == 0 and st0.objects == ()

            # robots B and C: World Model replicas on their own sessions
            for _ in ("b", "c"):
                s = client(ep)
                sessions.append(s)
                replicas.append(WorldModelReplica(s, fleet).start())
            assert all(rep.revision == 0 for rep in replicas)

            # robot A's comparator output: a box of exceeding cells
            ka = RobotKeys(fleet, "a")
            msg = encode(box_cells(stamp=12.5, source="a"))

            def published_and_merged() -> WorldModelState | None:
                hub.put(ka.cells, msg, encoding=ENC)  # idempotent: a repeat changes nothing
                st = state(hub, fleet)
                return st if st is not None and st.revision >= 1 else None

            st = wait_for(published_and_merged, 15, "worldmodel revision >= 1", procs)
            assert st.revision == 1 and len(st.objects) == 1, st
            obj = st.objects[0]
            assert obj.state == "present" and obj.source == "a" and obj.stamp == 12.5
            lo, hi = BOX_MIN, BOX_MIN + RES * np.array(BOX_CELLS)
            assert np.allclose(obj.center, (lo + hi) / 2, atol=RES)
            assert np.allclose(obj.size, hi - lo, atol=2 * RES)

            # (b) robots B and C got the delta (not a state re-query)
            for rep in replicas:
                assert rep.wait_revision(1, timeout=5.0), rep.revision
                assert rep.deltas >= 1 and rep.resyncs == 0
                assert set(rep.model.objects) == {obj.id}
                assert rep.model.objects[obj.id].center == obj.center
            time.sleep(0.3)  # a repeat of A's cycle is no new revision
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
