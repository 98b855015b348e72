"""World Model sync over Zenoh: bytes of a delta against the full model, and how long an
update takes from one robot's report to every other robot's replica, with N simulated robots.

    .venv/bin/python bench/worldmodel.py [--robots 10,100] [--seconds 20] [--rate 2]
        [--change-period 20] [--procs 2] [--replicas K] [--repeats 1] [--quick]
        [--no-gc-freeze] [--profile FILE] [--markdown | --json]

The setup is what a site deployment runs (``deploy/profiles/server.yaml``, ``robot.yaml``),
on loopback: a **site router** (a router-mode Zenoh session of this process on a free
127.0.0.1 port), the **planner** (``WorldModelService`` in a process of its own, a client of
the router, with its SQLite store in a temp dir: WAL, ``synchronous=FULL``, the sample
supermarket World Model of 182 nodes), and N **robots**, each its own client session of the
router with a ``WorldModelReplica`` on it. The robots live in ``--procs`` processes (N client
sessions in one process are light: 100 open in 0.3 s and 45 MB; 100 peer sessions mesh and
do not open. What costs is every replica decoding and applying every delta, which real
robots do on their own CPUs and the simulation does on this machine's cores, one replica
after another per process). ``--replicas K`` keeps a replica on K robots only; the others
still get every delta from the router but into a Rust channel, counted at the end: the
planner's load and the router's fan-out stay, the simulation's serial replica work goes.
One process also means one heap for all its robots: Python's full garbage collections scan
every robot's replica at once (160-320 ms pauses of all of them, measured), where a robot's
own process scans one. So, once set up, the robots' processes ``gc.freeze()`` what the setup
made (the loaded models, the prepared messages: never garbage); what the run makes is still
collected as usual. ``--no-gc-freeze`` leaves it out.

Every robot publishes ``ChangeReports`` at ``--rate`` Hz on ``octodiff/<fleet>/<robot>/changes``
(phases spread evenly, stamps increasing). Most cycles are nothing new: none, one or a few
small clusters on rack uprights, which association explains as the rack's own surface. Every
``--change-period`` s a robot sees a real change for a few cycles (a box of the sample taken
away, or, on the box's next turn, put back), so the planner confirms it (``PLANNER_PARAMS``:
``min_observations`` 3 over ``min_seconds`` 1, shorter than the service's 4 s default so a
short run holds many updates: this bench measures propagation, not confirmation) and writes
one update; the fleet makes N / change-period updates per second.

Measured (one clock, ``CLOCK_MONOTONIC``, shared by every process of the machine):

* **latency**: from the put of the report that confirmed an update (the planner records
  which message made each revision) to the moment each *other* robot's replica had applied
  that revision; median / p90 / p99 / max over all (update, replica) pairs, split into
  report -> planner handler start, handler, handler end -> replica callback, and the
  replica's decode + apply;
* **bandwidth**: the encoded ``WorldModelDelta`` of one update against the encoded
  ``WorldModelState``, robots -> planner and planner -> robots bytes per second;
* **planner**: wall and CPU time per ``changes`` message, the CPU of its service thread and
  of its process (cores), messages dropped from its queue;
* **delivery**: (update, replica) pairs applied from the delta, repaired by a ``since``
  query, or never; replicas at the final revision;
* **replica CPU**: the thread CPU time of each delta callback's Python part (decode +
  apply), and the garbage collector's runs and pauses in the robots' and the planner's
  processes.

``--markdown`` prints the tables for docs/performance.md, ``--json`` one JSON line per run;
``--profile FILE`` cProfiles the planner's handler (``python -m pstats FILE``).
"""

from __future__ import annotations

import argparse
import cProfile
import gc
import json
import math
import multiprocessing as mp
import os
import sys
import tempfile
import threading
import time
import uuid
from dataclasses import asdict, dataclass
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Any

import numpy as np

SENSOR_EPOCH = 1_000_000.0  # sensor time of the first cycle, s
PHASE_QUANTUM = 1.0 / 1024  # phases on a binary grid: stamp differences are exact
BACKGROUND_SIZE = (0.04, 0.04, 0.10)  # a rack upright's surface seen as exceeding, m
CELL = 0.05  # map resolution the reports' cell counts assume, m
STEP_TIMEOUT = 60.0  # any one coordination step of a child process


# ---- the scenario (pure, the same in every process) -------------------------------------

@dataclass(frozen=True)
class Scenario:
    robots: int
    rate: float  # cycles per second per robot
    seconds: float  # publishing window
    change_period: float  # each robot sees a real change this often, s
    seed: int = 0
    warmup: float = 1.0  # no real change before, s
    #: boxes no real change of the scenario touches (another part of a bench changes them)
    reserved: tuple[str, ...] = ()

    def names(self) -> list[str]:
        return [f"r{i:03d}" for i in range(self.robots)]

    def boxes(self) -> list[str]:
        """The sample's boxes the real changes take turns on (sorted, minus ``reserved``)."""
        return [b for b in _sample_boxes() if b not in set(self.reserved)]

    def phase(self, i: int) -> float:
        return round(i / (self.robots * self.rate) / PHASE_QUANTUM) * PHASE_QUANTUM

    def cycles(self, i: int) -> int:
        """Cycles robot ``i`` publishes in the window."""
        return max(0, math.ceil((self.seconds - self.phase(i)) * self.rate))

    def offset(self, i: int, k: int) -> float:
        """Publish time of robot ``i``'s cycle ``k`` after the start, s (also its stamp's)."""
        return self.phase(i) + k / self.rate


@dataclass(frozen=True)
class Episode:
    robot: int
    box: str
    kind: str  # missing | returned
    first_cycle: int
    cycles: int
    confirms: bool  # the window is long enough for the planner to confirm it


#: the planner's confirmation in this bench (see the module docstring)
PLANNER_PARAMS: dict[str, float] = {"min_observations": 3, "min_seconds": 1.0}


def confirm_cycles(rate: float) -> int:
    """Cycles a change needs before the bench planner's confirmation takes it."""
    from octodiff.services.worldmodel import WorldModelParams

    p = WorldModelParams.model_validate(PLANNER_PARAMS)
    return max(p.min_observations, math.ceil(p.min_seconds * rate - 1e-9) + 1)


def episodes(sc: Scenario, boxes: list[str]) -> list[Episode]:
    """The real changes: the fleet takes turns (robot j % N), one box after another in a
    shuffled order; a box's first turn takes it away, its next puts it back."""
    from octodiff.services.worldmodel import WorldModelParams

    need = confirm_cycles(sc.rate)
    length = need + 2  # and a couple more cycles still seeing it (then nothing new)
    if sc.change_period * sc.rate < length + 1:
        raise ValueError(f"--change-period {sc.change_period:g} s is shorter than one change "
                         f"({length} cycles at {sc.rate:g} Hz) and a cycle")
    recur = 2 * len(boxes) * sc.change_period / sc.robots  # same box, same kind again after
    forget = WorldModelParams().expire_seconds + (length + 1) / sc.rate
    if recur <= forget:
        raise ValueError(f"--change-period {sc.change_period:g} s with {sc.robots} robots "
                         f"repeats a box's change every {recur:.1f} s, before the planner "
                         f"forgets the last one ({forget:.1f} s): use a longer period")
    order = [boxes[i] for i in np.random.default_rng(sc.seed).permutation(len(boxes))]
    out = []
    j = 0
    while True:
        start = sc.warmup + j * sc.change_period / sc.robots
        if start >= sc.seconds:
            return out
        i = j % sc.robots
        k = max(0, math.ceil((start - sc.phase(i)) * sc.rate - 1e-9))
        kind = "missing" if (j // len(boxes)) % 2 == 0 else "returned"
        out.append(Episode(i, order[j % len(boxes)], kind, k, length,
                           confirms=k + need - 1 < sc.cycles(i)))
        j += 1


class Reports:
    """The ``ChangeReports`` of every robot cycle, from the sample World Model's geometry."""

    def __init__(self, sc: Scenario) -> None:
        from octodiff.common.association import AssociationParams
        from octodiff.sim_feeds.world_model import sample_world_model

        self.sc = sc
        g = sample_world_model()
        self.graph = g
        self.boxes = sc.boxes()
        self.episodes = episodes(sc, self.boxes)
        by: dict[tuple[int, int], Episode] = {}
        for e in self.episodes:
            for k in range(e.first_cycle, e.first_cycle + e.cycles):
                by[(e.robot, k)] = e
        self._by_cycle = by
        # background: uprights whose surface is nowhere near a box or pallet (so a box
        # taken away next to one never makes the surface look like something new)
        _, up_lo, up_hi = g.world_boxes([n.id for n in g.of_name("upright")])
        _, so_lo, so_hi = g.world_boxes([n.id for n in g.of_name("box", "pallet")])
        m = AssociationParams().margin + 0.05
        near = np.all((up_lo[:, None] - m < so_hi[None]) & (up_hi[:, None] + m > so_lo[None]),
                      axis=2).any(axis=1)
        self.uprights = np.flatnonzero(~near)
        self._up_lo, self._up_hi = up_lo, up_hi

    def background(self, i: int, k: int) -> list[tuple[np.ndarray, np.ndarray]]:
        """None to three small exceeding clusters on robot ``i``'s three uprights."""
        view = np.random.default_rng((self.sc.seed, i)).choice(self.uprights, 3, replace=False)
        rng = np.random.default_rng((self.sc.seed, i, k))
        out = []
        for u in view[: int(rng.choice(4, p=(0.4, 0.3, 0.2, 0.1)))]:
            lo, hi = self._up_lo[u], self._up_hi[u]
            c = (lo + hi) / 2
            c[2] = rng.uniform(lo[2] + 0.1, hi[2] - 0.1)
            half = np.asarray(BACKGROUND_SIZE) / 2
            out.append((c - half, c + half))
        return out

    def episode_at(self, i: int, k: int) -> Episode | None:
        return self._by_cycle.get((i, k))

    def message(self, i: int, k: int) -> Any:
        from octodiff.common.change_messages import ChangeReports
        from octodiff.common.change_report import ChangeKind, ChangeReport

        def report(kind: ChangeKind, lo: np.ndarray, hi: np.ndarray) -> ChangeReport:
            return ChangeReport(kind=kind, center=tuple((lo + hi) / 2),
                                volume=float(np.prod(hi - lo)), bbox_min=tuple(lo),
                                bbox_max=tuple(hi),
                                cells=max(1, round(float(np.prod(hi - lo)) / CELL ** 3)),
                                confidence=0.9)

        reps = [report(ChangeKind.EXCEEDING, lo, hi) for lo, hi in self.background(i, k)]
        e = self.episode_at(i, k)
        if e is not None:
            b = self.graph.world_box(e.box)
            assert b is not None
            reps.append(report(ChangeKind.MISSING if e.kind == "missing" else ChangeKind.EXCEEDING,
                               b[0], b[1]))
        name = self.sc.names()[i]
        return ChangeReports.of(reps, stamp=SENSOR_EPOCH + self.sc.offset(i, k), source=name,
                                cycle=k)


# ---- garbage-collector pauses -----------------------------------------------------------------

class GcPauses:
    """The cyclic garbage collector's runs in this process (``gc.callbacks``): count per
    generation, total and longest pause, from :meth:`start` on. A full (generation 2) run
    scans every tracked object of the process and holds the GIL meanwhile: with 50
    simulated robots' replicas in one process it scans 50 robots' heaps."""

    def __init__(self) -> None:
        self.runs = [0, 0, 0]
        self.total = self.longest = self.longest_cpu = 0.0
        self._t = self._c = 0.0
        self._on = False
        gc.callbacks.append(self._cb)

    def start(self) -> None:
        self.runs, self._on = [0, 0, 0], True
        self.total = self.longest = self.longest_cpu = 0.0

    def _cb(self, phase: str, info: dict[str, Any]) -> None:
        # a collection runs in the thread that triggered it, start to stop
        if phase == "start":
            self._t, self._c = time.monotonic(), time.thread_time()
        elif self._on and self._t:
            dt = time.monotonic() - self._t
            self.runs[info["generation"]] += 1
            self.total += dt
            self.longest = max(self.longest, dt)
            self.longest_cpu = max(self.longest_cpu, time.thread_time() - self._c)

    def result(self) -> dict[str, Any]:
        self._on = False
        return {"runs": self.runs, "total_s": self.total, "max_s": self.longest,
                "max_cpu_s": self.longest_cpu, "tracked": len(gc.get_objects()),
                "frozen": gc.get_freeze_count()}


# ---- the planner process ------------------------------------------------------------------

def _client(ep: str) -> Any:
    import zenoh

    from octodiff.services.session import zenoh_config

    return zenoh.open(zenoh_config(mode="client", connect=[ep], multicast_scouting=False))


def _planner_main(conn: Connection, ep: str, fleet: str, workdir: str,
                  profile: str | None) -> None:
    """The planner: WorldModelService with a store, timed per message (and profiled into
    ``profile`` if given); driven over ``conn``."""
    from octodiff.services.base import ServiceThread
    from octodiff.services.worldmodel import WorldModelService, WorldModelSettings
    from octodiff.sim_feeds.world_model import sample_world_model

    class TimedWorldModelService(WorldModelService):
        """Records, per ``changes`` message, the wall and CPU time of the handler and its
        source, stamp, start and end, and per revision the message that made it."""

        def setup(self) -> None:
            self.handler_wall: list[float] = []
            self.handler_cpu: list[float] = []
            self.handled: list[tuple[str, float, float, float]] = []
            self.made: list[tuple[int, str, float, float, float]] = []
            self.profiler = cProfile.Profile() if profile else None
            self.append_wall: list[float] = []
            super().setup()
            if self.store is not None:  # time the durable write (its fsync) of each update
                append = self.store.append

                def timed_append(u: Any) -> None:
                    t = time.monotonic()
                    append(u)
                    self.append_wall.append(time.monotonic() - t)

                self.store.append = timed_append  # type: ignore[method-assign]

        def on_changes(self, msg: Any, key: str) -> None:
            t0, c0, rev0 = time.monotonic(), time.thread_time(), self.wm.revision
            if self.profiler is not None:
                self.profiler.runcall(super().on_changes, msg, key)
            else:
                super().on_changes(msg, key)
            t1 = time.monotonic()
            self.handler_wall.append(t1 - t0)
            self.handler_cpu.append(time.thread_time() - c0)
            self.handled.append((msg.source, msg.stamp, t0, t1))
            for r in range(rev0 + 1, self.wm.revision + 1):
                self.made.append((r, msg.source, msg.stamp, t0, t1))

    gcp = GcPauses()
    wm_file = Path(workdir) / "worldmodel.json"
    sample_world_model().save(wm_file)
    store = Path(workdir) / "worldmodel.sqlite"
    with _client(ep) as session:
        svc = TimedWorldModelService(WorldModelSettings(
            fleet=fleet, zenoh_mode="client", connect=[ep], multicast_scouting=False,
            worldmodel_file=str(wm_file), store=str(store), params=dict(PLANNER_PARAMS)),
            session=session)
        th = ServiceThread(svc).start()
        assert th.thread.ident is not None
        clock = time.pthread_getcpuclockid(th.thread.ident)
        conn.send(("ready", None))
        marks: dict[str, tuple[float, float, float]] = {}
        try:
            while True:
                cmd, _ = conn.recv()
                if cmd == "mark":
                    marks["start"] = (time.monotonic(), time.clock_gettime(clock),
                                      time.process_time())
                    gcp.start()
                    conn.send(("marked", None))
                elif cmd == "status":
                    st = svc.status()
                    ch = [c for c in st.keys if c.key.endswith("/changes")]
                    conn.send(("status", {
                        "revision": svc.wm.revision,
                        "received": sum(c.received for c in ch),
                        "handled": sum(c.handled for c in ch),
                        "dropped": sum(c.dropped for c in ch),
                        "errors": sum(c.decode_errors + c.handler_errors for c in ch),
                        "queued": sum(c.queued for c in ch)}))
                elif cmd == "stop":
                    end = (time.monotonic(), time.clock_gettime(clock), time.process_time())
                    st = svc.status()
                    metrics = dict(st.metrics)
                    break
        finally:
            th.stop()
    if svc.profiler is not None and profile:
        svc.profiler.dump_stats(profile)
    w0, c0, p0 = marks.get("start", end)
    wall = max(end[0] - w0, 1e-9)
    conn.send(("result", {
        "handler_wall": svc.handler_wall, "handler_cpu": svc.handler_cpu, "made": svc.made,
        "handled": svc.handled, "append_wall": svc.append_wall,
        "events": {u.revision: u.event.describe() if u.event is not None else "edit"
                   for u in svc.wm.recent()},
        "thread_cores": (end[1] - c0) / wall, "process_cores": (end[2] - p0) / wall,
        "window_s": wall, "metrics": metrics, "gc": gcp.result(),
        "store_bytes": sum(p.stat().st_size for p in Path(workdir).glob("worldmodel.sqlite*")),
    }))


# ---- the robot processes --------------------------------------------------------------------

def _robots_main(conn: Connection, ep: str, fleet: str, sc_fields: dict[str, Any],
                 robots: list[int], with_replica: list[int], gc_freeze: bool = True) -> None:
    """Robots ``robots`` of the scenario: a client session and a publisher each, and a timed
    replica (those in ``with_replica``) or else a delta subscriber that only counts (a Rust
    channel: no Python work per delta); one thread publishes every robot's cycles on
    schedule. ``gc_freeze``: once set up, move every object made so far (the replicas'
    loaded models, the prepared messages) out of the garbage collector's scans
    (``gc.freeze``): each real robot's collector scans its own heap only, here one process
    carries many robots' heaps."""
    import zenoh

    from octodiff.common.codec import ZENOH_ENCODING, encode
    from octodiff.common.keys import RobotKeys, WorldModelKeys
    from octodiff.services.session import CallbackThreads, close, undeclare
    from octodiff.services.worldmodel import WorldModelReplica

    class TimedReplica(WorldModelReplica):
        """Notes when each revision reached the delta callback and when it was applied."""

        def __init__(self, session: Any, fleet: str) -> None:
            super().__init__(session, fleet)
            self.arrived: dict[int, float] = {}
            self.applied: dict[int, float] = {}
            self.repaired: set[int] = set()  # applied from a since-query, not a delta
            self.delta_bytes: list[int] = []
            self.cpu: list[float] = []  # thread CPU of each delta callback's Python part
            self._seen: int | None = None  # None until started
            self._note_lock = threading.Lock()

        def _on_delta(self, sample: zenoh.Sample) -> None:
            t, c = time.monotonic(), time.thread_time()
            super()._on_delta(sample)
            self.cpu.append(time.thread_time() - c)
            self.delta_bytes.append(len(sample.payload))
            self._note(t, repaired=False)

        def sync(self) -> bool:
            t = time.monotonic()
            ok = super().sync()
            self._note(t, repaired=True)
            return ok

        def started(self) -> None:
            with self._note_lock:
                self._seen = self.revision

        def _note(self, t_in: float, repaired: bool) -> None:
            now = time.monotonic()
            with self._note_lock:
                if self._seen is None:
                    return
                rev = self.revision
                for r in range(self._seen + 1, rev + 1):
                    self.arrived[r], self.applied[r] = t_in, now
                    if repaired:
                        self.repaired.add(r)
                self._seen = max(self._seen, rev)

    gcp = GcPauses()
    sc = Scenario(**sc_fields)
    gen = Reports(sc)
    names = sc.names()
    enc = zenoh.Encoding(ZENOH_ENCODING)
    # the messages are made before the clock starts: the robots' CPUs would make them
    plan = sorted((sc.offset(i, k), i, k, encode(gen.message(i, k)))
                  for i in robots for k in range(sc.cycles(i)))
    sessions: list[Any] = []
    pubs: dict[int, Any] = {}
    replicas: dict[int, TimedReplica] = {}
    listeners: dict[int, Any] = {}
    cbt = CallbackThreads()
    conn.send(("prepared", None))
    conn.recv()  # the planner is up
    try:
        for i in robots:
            s = _client(ep)
            sessions.append(s)
            pubs[i] = s.declare_publisher(RobotKeys(fleet, names[i]).changes, encoding=enc)
            if i not in with_replica:
                # room for every delta of the run, so the channel never blocks the session
                listeners[i] = s.declare_subscriber(
                    WorldModelKeys(fleet).delta,
                    zenoh.handlers.FifoChannel(len(gen.episodes) + 64))
                continue
            rep = TimedReplica(s, fleet)
            cbt.declare(rep.start)
            rep.started()
            replicas[i] = rep
        if gc_freeze:
            gc.collect()
            gc.freeze()
        conn.send(("ready", None))
        _, t0 = conn.recv()
        cpu0 = time.process_time()
        gcp.start()
        log: list[tuple[int, float, float, int, float]] = []  # robot, stamp, put at, bytes, late
        for off, i, k, data in plan:
            due = t0 + off
            wait = due - time.monotonic()
            if wait > 0:
                time.sleep(wait)
            t = time.monotonic()
            pubs[i].put(data)
            log.append((i, SENSOR_EPOCH + sc.offset(i, k), t, len(data), t - due))
        conn.send(("published", None))
        cpu1, t1 = time.process_time(), time.monotonic()
        _, final = conn.recv()
        deadline = time.monotonic() + 20.0
        for rep in replicas.values():
            rep.wait_revision(final, timeout=max(0.0, deadline - time.monotonic()))
        time.sleep(0.3)  # the listeners' last deltas
        heard = {}
        for i, sub in listeners.items():
            n = nbytes = 0
            while (sample := sub.try_recv()) is not None:
                n, nbytes = n + 1, nbytes + len(sample.payload)
            heard[i] = (n, nbytes)
        result = {"log": log, "listeners": heard, "cores": (cpu1 - cpu0) / (t1 - t0),
                  "gc": gcp.result(),
                  "replicas": {i: {
            "applied": r.applied, "arrived": r.arrived, "repaired": sorted(r.repaired),
            "delta_bytes": r.delta_bytes, "cpu": r.cpu, "revision": r.revision,
            "resyncs": r.resyncs, "full_syncs": r.full_syncs, "errors": r.errors}
            for i, r in replicas.items()}}
    finally:
        for rep in replicas.values():
            rep.close()
        for p in [*pubs.values(), *listeners.values()]:
            undeclare(p)
        cbt.join()
        for s in sessions:
            close(s)
    conn.send(("result", result))


# ---- one run -------------------------------------------------------------------------------

def _expect(conn: Connection, what: str, procs: list[Any]) -> Any:
    """The next message on ``conn``, which must be ``what`` (a clear error otherwise)."""
    deadline = time.monotonic() + STEP_TIMEOUT
    while not conn.poll(0.2):
        dead = [p for p in procs if p.exitcode not in (None, 0)]
        if dead:
            raise RuntimeError(f"{dead[0].name} ended with {dead[0].exitcode} while the "
                               f"bench waited for {what!r}")
        if time.monotonic() > deadline:
            raise TimeoutError(f"no {what!r} from a child process within {STEP_TIMEOUT:g} s")
    tag, value = conn.recv()
    if tag != what:
        raise RuntimeError(f"expected {what!r} from a child process, got {tag!r}")
    return value


def _pct(xs: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(xs), q)) if xs else float("nan")


def _dist(xs: list[float]) -> dict[str, float]:
    """median / p90 / p99 / max in ms."""
    return {"n": len(xs), "median": 1e3 * _pct(xs, 50), "p90": 1e3 * _pct(xs, 90),
            "p99": 1e3 * _pct(xs, 99), "max": 1e3 * max(xs) if xs else float("nan")}


def free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def run_once(sc: Scenario, procs: int, replicas: int | None = None,
             profile: str | None = None, gc_freeze: bool = True) -> dict[str, Any]:
    """One run of scenario ``sc`` with the robots in ``procs`` processes; ``replicas``: how
    many robots (spread over the fleet) keep a replica, the others only count the deltas
    (``None``: all); ``gc_freeze``: see :func:`_robots_main`."""
    raw = run_processes(sc, procs, replicas, profile, gc_freeze=gc_freeze)
    return _figures(sc, raw["procs"], raw["state_bytes"], raw["status"], raw["planner"],
                    raw["robots"], raw["load"])


#: another child of a run: ``target(conn, endpoint, fleet, *args)``, its name; it talks the
#: robots' protocol over ``conn`` (see :func:`run_processes`)
Child = tuple[Any, tuple[Any, ...], str]


def run_processes(sc: Scenario, procs: int, replicas: int | None = None,
                  profile: str | None = None, others: list[Child] | None = None,
                  gc_freeze: bool = True) -> dict[str, Any]:
    """Run scenario ``sc``: the router here, the planner and the robots (in ``procs``
    processes) as children; the raw results of every process. ``others``: more children
    that follow the robots' protocol (send ``prepared``; on ``connect`` join the router and
    send ``ready``; on ``("start", t0)`` run from monotonic time ``t0`` and send
    ``published`` when all they send is out; on ``("final", revision)`` send
    ``("result", ...)``); their results come back in order as ``others``."""
    import zenoh

    from octodiff.common.keys import WorldModelKeys
    from octodiff.services.session import zenoh_config

    ctx = mp.get_context("spawn")  # zenoh sessions do not survive a fork
    fleet = "bench" + uuid.uuid4().hex[:8]
    ep = f"tcp/127.0.0.1:{free_port()}"
    n_proc = max(1, min(procs, sc.robots))
    groups = [list(range(g, sc.robots, n_proc)) for g in range(n_proc)]  # phases interleave
    k = sc.robots if replicas is None else max(1, min(replicas, sc.robots))
    with_replica = sorted({int(x) for x in np.linspace(0, sc.robots - 1, k).round()})
    children: list[Any] = []
    load0 = os.getloadavg()
    with tempfile.TemporaryDirectory(prefix="octodiff-wmbench-") as workdir, \
            zenoh.open(zenoh_config(mode="router", listen=[ep],
                                    multicast_scouting=False)) as router:
        try:
            p_conn, c_conn = ctx.Pipe()
            planner = ctx.Process(target=_planner_main,
                                  args=(c_conn, ep, fleet, workdir, profile),
                                  name="planner", daemon=True)
            planner.start()
            children.append(planner)
            r_conns = []  # the robots start (import, make their messages) meanwhile
            for n, g in enumerate(groups):
                a, b = ctx.Pipe()
                p = ctx.Process(target=_robots_main, args=(b, ep, fleet, asdict(sc), g,
                                                           with_replica, gc_freeze),
                                name=f"robots-{n}", daemon=True)
                p.start()
                children.append(p)
                r_conns.append(a)
            for target, args, name in others or []:
                a, b = ctx.Pipe()
                p = ctx.Process(target=target, args=(b, ep, fleet, *args), name=name,
                                daemon=True)
                p.start()
                children.append(p)
                r_conns.append(a)
            _expect(p_conn, "ready", children)
            state_bytes, deadline = 0, time.monotonic() + 10.0
            while not state_bytes and time.monotonic() < deadline:
                # the planner's queryable reaches the router a moment after it is declared
                for r in router.get(WorldModelKeys(fleet).state, timeout=2.0):
                    if r.ok is not None:
                        state_bytes = len(r.ok.payload)
                time.sleep(0.05)
            if not state_bytes:
                raise RuntimeError("the planner does not answer worldmodel/state")
            for c in r_conns:
                _expect(c, "prepared", children)
                c.send(("connect", None))
            for c in r_conns:
                _expect(c, "ready", children)
            t0 = time.monotonic() + 0.5
            p_conn.send(("mark", None))
            _expect(p_conn, "marked", children)
            for c in r_conns:
                c.send(("start", t0))
            for c in r_conns:
                _expect(c, "published", children)
            # drain: every report the planner received is handled
            deadline, last, st = time.monotonic() + 30.0, None, None
            while time.monotonic() < deadline:
                p_conn.send(("status", None))
                st = _expect(p_conn, "status", children)
                key = (st["received"], st["handled"])
                if st["queued"] == 0 and key == last:
                    break
                last = key
                time.sleep(0.3)
            assert st is not None
            for c in r_conns:
                c.send(("final", st["revision"]))
            results = [_expect(c, "result", children) for c in r_conns]
            p_conn.send(("stop", None))
            planner_result = _expect(p_conn, "result", children)
            for p in children:
                p.join(10)
        finally:
            for p in children:
                if p.is_alive():
                    p.terminate()
                    p.join(5)
    return {"procs": n_proc, "state_bytes": state_bytes, "status": st,
            "planner": planner_result, "robots": results[:len(groups)],
            "others": results[len(groups):], "load": load0}


def _figures(sc: Scenario, procs: int, state_bytes: int, status: dict[str, Any],
             planner: dict[str, Any], robots: list[dict[str, Any]],
             load0: tuple[float, float, float]) -> dict[str, Any]:
    log = [x for r in robots for x in r["log"]]
    names = sc.names()
    put_at = {(names[i], stamp): t for i, stamp, t, _, _ in log}
    replicas: dict[int, dict[str, Any]] = {}
    heard: dict[int, int] = {}
    for r in robots:
        replicas.update(r["replicas"])
        heard.update(r["listeners"])
    deltas = len({(source, stamp) for _, source, stamp, _, _ in planner["made"]})
    heard_bytes = sum(b for _, b in heard.values())
    total, first, last, to_planner, handling, fanout, apply = [], [], [], [], [], [], []
    pairs = repaired = never = 0
    for rev, source, stamp, h0, h1 in planner["made"]:
        t_rep = put_at[(source, stamp)]
        to_planner.append(h0 - t_rep)
        handling.append(h1 - h0)
        lat = []
        for i, rr in replicas.items():
            if names[i] == source:
                continue  # its own robot's copy is not "the other robots"
            pairs += 1
            if rev not in rr["applied"]:
                never += 1
                continue
            if rev in rr["repaired"]:
                repaired += 1
            lat.append(rr["applied"][rev] - t_rep)
            fanout.append(rr["arrived"][rev] - h1)
            apply.append(rr["applied"][rev] - rr["arrived"][rev])
        total += lat
        if lat:
            first.append(min(lat))
            last.append(max(lat))
    bytes_1 = [b for rr in replicas.values() for b in rr["delta_bytes"]]
    delta_bytes = int(np.median(bytes_1)) if bytes_1 else 0
    up = sum(x[3] for x in log) / sc.seconds
    revs = len(planner["made"])
    expected = sum(1 for e in episodes(sc, sc.boxes()) if e.confirms)
    return {
        "robots": sc.robots, "rate": sc.rate, "seconds": sc.seconds, "procs": procs,
        "change_period": sc.change_period, "cpus": os.cpu_count(),
        "load": [round(x, 2) for x in load0], "load_end": round(os.getloadavg()[0], 2),
        "reports": len(log), "report_bytes_median": int(np.median([x[3] for x in log])),
        "publish_late_p99_ms": 1e3 * _pct([x[4] for x in log], 99),
        "planner_received": status["received"], "planner_dropped": status["dropped"],
        "planner_errors": status["errors"],
        "updates_expected": expected, "revision": status["revision"], "updates_timed": revs,
        "delta_bytes": delta_bytes, "state_bytes": state_bytes,
        "state_per_delta": state_bytes / delta_bytes if delta_bytes else float("nan"),
        "uplink_bytes_per_s": up,
        "downlink_bytes_per_s": (sum(bytes_1) + heard_bytes) / sc.seconds,
        "downlink_if_full_state_per_s": state_bytes * (
            len(bytes_1) + sum(n for n, _ in heard.values())) / sc.seconds,
        "latency": _dist(total), "first_replica": _dist(first),
        "updates_over_50ms": sum(1 for x in last if x > 0.05),
        "store_append": _dist(planner["append_wall"]),
        "to_planner": _dist(to_planner), "handling": _dist(handling),
        "fanout": _dist(fanout), "apply": _dist(apply),
        "apply_cpu": _dist([c for rr in replicas.values() for c in rr.get("cpu", [])]),
        "pairs": pairs, "repaired": repaired, "never": never,
        "replicas": len(replicas), "gaps": sum(rr["resyncs"] for rr in replicas.values()),
        "listeners": len(heard), "listener_deltas": sum(n for n, _ in heard.values()),
        "listener_deltas_expected": deltas * len(heard),
        "replicas_final": sum(1 for rr in replicas.values() if rr["revision"] >= status[
            "revision"]),
        "replicas_full_syncs": sum(rr["full_syncs"] for rr in replicas.values()),
        "replica_errors": sum(rr["errors"] for rr in replicas.values()),
        "planner_msg_wall": _dist(planner["handler_wall"]),
        "planner_msg_cpu": _dist(planner["handler_cpu"]),
        "planner_thread_cores": planner["thread_cores"],
        "planner_process_cores": planner["process_cores"],
        "planner_busy": sum(planner["handler_wall"]) / planner["window_s"],
        "robots_cores": sum(r["cores"] for r in robots),
        "store_bytes": planner["store_bytes"],
        "robots_gc": _gc_sum([r["gc"] for r in robots if "gc" in r]),
        "planner_gc": _gc_sum([planner["gc"]] if "gc" in planner else []),
    }


def _gc_sum(parts: list[dict[str, Any]]) -> dict[str, Any]:
    """Garbage-collector runs of some processes: full runs, total and longest pause (ms)."""
    return {"full_runs": sum(p["runs"][2] for p in parts),
            "runs": sum(sum(p["runs"]) for p in parts),
            "total_ms": 1e3 * sum(p["total_s"] for p in parts),
            "max_ms": 1e3 * max((p["max_s"] for p in parts), default=0.0),
            "max_cpu_ms": 1e3 * max((p.get("max_cpu_s", 0.0) for p in parts), default=0.0),
            "tracked": sum(p["tracked"] for p in parts),
            "frozen": sum(p["frozen"] for p in parts)}


def _sample_boxes() -> list[str]:
    """The sample World Model's boxes, sorted (every process orders them alike)."""
    from octodiff.sim_feeds.world_model import sample_world_model

    return sorted(n.id for n in sample_world_model().of_name("box"))


# ---- output ----------------------------------------------------------------------------------

def _ms(d: dict[str, float], keys: tuple[str, ...] = ("median", "p90", "p99", "max"),
        digits: int = 1) -> str:
    return " / ".join(f"{d[k]:.{digits}f}" for k in keys)


def table(r: dict[str, Any]) -> str:
    """One run as a Markdown table."""
    lat = r["latency"]
    return "\n".join([
        f"`bench/worldmodel.py`: {r['robots']} robots x {r['rate']:g} reports/s for "
        f"{r['seconds']:g} s ({r['replicas']} with a replica; robots in {r['procs']} "
        f"processes), a real change per robot every {r['change_period']:g} s; {r['cpus']} "
        f"cores, load {r['load'][0]} at the start, {r['load_end']} at the end", "",
        "| measure | value |", "|---|---|",
        f"| delta of one update / full state, bytes | {r['delta_bytes']:,} / "
        f"{r['state_bytes']:,} ({r['state_per_delta']:.0f}x smaller) |",
        f"| robots -> planner: reports, bytes each (median), fleet kB/s | {r['reports']:,}, "
        f"{r['report_bytes_median']}, {r['uplink_bytes_per_s'] / 1e3:.1f} |",
        f"| planner -> robots: deltas kB/s (a full state per update instead) | "
        f"{r['downlink_bytes_per_s'] / 1e3:.1f} ({r['downlink_if_full_state_per_s'] / 1e3:,.0f}) |",
        f"| updates made (designed) | {r['revision']} ({r['updates_expected']}) |",
        f"| report -> every other replica applied: median / p90 / p99 / max ms "
        f"({lat['n']:,} pairs) | {_ms(lat)} |",
        f"| ... first replica of each update: median / p99 ms | "
        f"{_ms(r['first_replica'], ('median', 'p99'))} |",
        f"| ... updates not at every other replica within 50 ms | {r['updates_over_50ms']} of "
        f"{r['updates_timed']} |",
        f"| ... report -> planner handler: median / p99 ms | "
        f"{_ms(r['to_planner'], ('median', 'p99'))} |",
        f"| ... planner handler (confirming message): median / p99 ms | "
        f"{_ms(r['handling'], ('median', 'p99'))} |",
        f"| ... of it the store's durable write (fsync): median / p99 / max ms | "
        f"{_ms(r['store_append'], ('median', 'p99', 'max'))} |",
        f"| ... handler end -> replica callback: median / p99 ms | "
        f"{_ms(r['fanout'], ('median', 'p99'))} |",
        f"| ... replica decode + apply: median / p99 ms (its thread's CPU: median / p99 ms) "
        f"| {_ms(r['apply'], ('median', 'p99'), 2)} "
        f"({_ms(r['apply_cpu'], ('median', 'p99'), 2)}) |",
        f"| applied from the delta / from a since-query (poll or gap) / never (pairs) | "
        f"{r['pairs'] - r['repaired'] - r['never']:,} / {r['repaired']} / {r['never']} "
        f"({r['pairs']:,}) |",
        f"| replicas at the final revision (full-state loads, gaps repaired) | "
        f"{r['replicas_final']} of {r['replicas']} ({r['replicas_full_syncs']}, {r['gaps']}) |",
        f"| robots without a replica: deltas heard / sent to them | {r['listener_deltas']} / "
        f"{r['listener_deltas_expected']} |",
        f"| planner per message, wall: median / p90 / p99 / max ms | "
        f"{_ms(r['planner_msg_wall'])} |",
        f"| planner per message, CPU: median / p99 ms | "
        f"{_ms(r['planner_msg_cpu'], ('median', 'p99'))} |",
        f"| planner CPU, cores: service thread / process (handler busy share) | "
        f"{r['planner_thread_cores']:.2f} / {r['planner_process_cores']:.2f} "
        f"({100 * r['planner_busy']:.0f} %) |",
        f"| planner: reports received / dropped from its queue | {r['planner_received']:,} / "
        f"{r['planner_dropped']} |",
        f"| robots' processes: CPU, cores / puts later than scheduled, p99 ms | "
        f"{r['robots_cores']:.2f} / {r['publish_late_p99_ms']:.1f} |",
        f"| robots' processes: garbage collections (full) / pause total, longest ms (its "
        f"CPU ms; objects frozen) | {_gc_cell(r['robots_gc'])} |",
        f"| planner process: garbage collections (full) / pause total, longest ms (its CPU "
        f"ms) | {_gc_cell(r['planner_gc'])} |",
    ])


def _gc_cell(g: dict[str, Any]) -> str:
    frozen = f"; {g['frozen']:,} frozen" if g.get("frozen") else ""
    return (f"{g['runs']} ({g['full_runs']}) / {g['total_ms']:.0f}, {g['max_ms']:.1f} "
            f"({g.get('max_cpu_ms', 0.0):.1f}{frozen})")


SUMMARY_COLS: list[tuple[str, Any]] = [
    ("robots", lambda r: r["robots"]),
    ("load", lambda r: r["load"][0]),
    ("updates", lambda r: r["revision"]),
    ("median ms", lambda r: r["latency"]["median"]),
    ("p90 ms", lambda r: r["latency"]["p90"]),
    ("p99 ms", lambda r: r["latency"]["p99"]),
    ("max ms", lambda r: r["latency"]["max"]),
    ("first replica p99 ms", lambda r: r["first_replica"]["p99"]),
    ("updates > 50 ms", lambda r: r["updates_over_50ms"]),
    ("fsync p99 ms", lambda r: r["store_append"]["p99"]),
    ("planner msg p99 ms", lambda r: r["planner_msg_wall"]["p99"]),
    ("planner cores", lambda r: r["planner_process_cores"]),
    ("robots' cores", lambda r: r["robots_cores"]),
    ("robots' longest GC pause ms", lambda r: r["robots_gc"]["max_ms"]),
    ("dropped", lambda r: r["planner_dropped"]),
    ("never", lambda r: r["never"]),
]


def summary(runs: list[dict[str, Any]]) -> str:
    """Every run's headline figures, and per fleet size their medians (the machine is shared
    and noisy)."""
    out = ["| run | " + " | ".join(c for c, _ in SUMMARY_COLS) + " |",
           "|---" * (len(SUMMARY_COLS) + 1) + "|"]

    def row(label: str, vals: list[float]) -> str:
        return f"| {label} | " + " | ".join(
            f"{x:.2f}" if abs(x) < 10 and x != int(x) else f"{x:.0f}" for x in vals) + " |"

    for i, r in enumerate(runs, 1):
        out.append(row(str(i), [float(f(r)) for _, f in SUMMARY_COLS]))
    for n in sorted({r["robots"] for r in runs}):
        vals = np.asarray([[float(f(r)) for _, f in SUMMARY_COLS] for r in runs
                           if r["robots"] == n])
        out.append(row(f"**median, {n} robots**", list(np.median(vals, axis=0))))
    return "\n".join(out)


def text(r: dict[str, Any]) -> str:
    """One run in a few plain lines."""
    lat = r["latency"]
    return (f"{r['robots']} robots ({r['replicas']} replicas) x {r['rate']:g} Hz, "
            f"{r['seconds']:g} s, load "
            f"{r['load'][0]}: {r['revision']} updates ({r['updates_expected']} designed); "
            f"delta {r['delta_bytes']} B vs state {r['state_bytes']} B "
            f"({r['state_per_delta']:.0f}x); latency median {lat['median']:.1f} p90 "
            f"{lat['p90']:.1f} p99 {lat['p99']:.1f} max {lat['max']:.1f} ms over {lat['n']} "
            f"pairs (first replica p99 {r['first_replica']['p99']:.1f}); never {r['never']}, "
            f"repaired {r['repaired']}; planner per message p99 "
            f"{r['planner_msg_wall']['p99']:.1f} ms, {r['planner_process_cores']:.2f} cores, "
            f"dropped {r['planner_dropped']}")


def add_output_options(ap: argparse.ArgumentParser) -> None:
    """``--markdown`` / ``--json`` (one of them), as both fleet benches print."""
    out = ap.add_mutually_exclusive_group()
    out.add_argument("--markdown", action="store_true", help="Markdown tables for the docs")
    out.add_argument("--json", action="store_true", help="one JSON line per run")


def fleet_sizes(ap: argparse.ArgumentParser, text: str, example: str) -> list[int]:
    """The ``--robots`` fleet sizes (``ap.error`` on bad input)."""
    try:
        sizes = [int(x) for x in text.split(",") if x.strip()]
    except ValueError:
        ap.error(f"--robots {text!r}: expected numbers like {example}")
    if not sizes or min(sizes) < 2:
        ap.error("--robots: every fleet needs at least 2 robots (one reports, one listens)")
    return sizes


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=(__doc__ or "").split("\n\n")[0])
    ap.add_argument("--robots", default="10,100", help="fleet sizes, comma separated")
    ap.add_argument("--seconds", type=float, default=None,
                    help="publishing window per run (default 20, --quick 6)")
    ap.add_argument("--rate", type=float, default=2.0, help="reports per second per robot")
    ap.add_argument("--change-period", type=float, default=20.0,
                    help="each robot sees a real change this often, s")
    ap.add_argument("--procs", type=int, default=2, help="processes carrying the robots")
    ap.add_argument("--replicas", type=int, default=None,
                    help="robots keeping a replica (spread over the fleet; the others only "
                    "count deltas, no Python work per delta); default: all")
    ap.add_argument("--repeats", type=int, default=1, help="runs per fleet size")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--profile", metavar="FILE", default=None,
                    help="cProfile the planner's changes handler into FILE (the last run's; "
                    "read with python -m pstats FILE); slows the planner down")
    ap.add_argument("--quick", action="store_true", help="a short window (6 s)")
    ap.add_argument("--no-gc-freeze", dest="gc_freeze", action="store_false",
                    help="leave the robots' processes' setup objects in the garbage "
                    "collector's scans (by default frozen: one process carries many robots' "
                    "heaps, a real robot's collector scans only its own)")
    add_output_options(ap)
    a = ap.parse_args(argv)
    sizes = fleet_sizes(ap, a.robots, "10,100")
    if a.rate <= 0 or a.procs < 1 or a.repeats < 1 or (a.replicas is not None
                                                        and a.replicas < 1):
        ap.error("--rate must be positive, --procs, --repeats and --replicas at least 1")
    seconds = a.seconds if a.seconds is not None else (6.0 if a.quick else 20.0)
    runs = []
    for n in sizes:
        sc = Scenario(robots=n, rate=a.rate, seconds=seconds, change_period=a.change_period,
                      seed=a.seed)
        try:
            episodes(sc, sc.boxes())
        except ValueError as e:
            ap.error(str(e))
        for _ in range(a.repeats):
            r = run_once(sc, a.procs, a.replicas, a.profile, a.gc_freeze)
            runs.append(r)
            if a.json:
                print(json.dumps(r), flush=True)
            elif a.markdown:
                print(table(r) + "\n", flush=True)
            else:
                print(text(r), flush=True)
    if a.markdown and len(runs) > 1:
        print(summary(runs))
    return 0


if __name__ == "__main__":
    sys.exit(main())
