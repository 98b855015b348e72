"""Fleet load: N report-only robots and two camera robots on one site router, for a bounded
time; what the planner delivers, drops and spends, and how long updates take.

    .venv/bin/python bench/fleet.py [--robots 10,50,100] [--seconds 20] [--cameras 2]
        [--camera qvga|vga] [--camera-threads 0] [--omp-wait passive|unset|active] [--fps 30]
        [--sweep 6] [--rate 2] [--change-period 20]
        [--procs 2] [--replicas 10] [--repeats 1] [--quick] [--markdown | --json]

The World Model part is ``bench/worldmodel.py``'s (imported from it): a site router (a
router-mode session of this process on a free 127.0.0.1 port), the planner
(``WorldModelService`` with its SQLite store, a process of its own, client of the router)
and N robots as client sessions in ``--procs`` processes, each publishing ``ChangeReports``
at ``--rate`` Hz with that bench's content (0-3 rack-upright clusters a cycle, a real box
change per robot every ``--change-period`` s). ``--replicas K`` robots keep a
``WorldModelReplica``, the others receive every delta into a Rust channel (the router's
fan-out stays; the simulation's serial replica decoding does not, see that bench).

Plus ``--cameras`` (default 2) **camera robots**, each a process of its own with ONE client
session of the router carrying its ingest, mapper, comparator and clusterer in threads, with
the settings of ``deploy/profiles/robot.yaml`` (as ``octodiff up robot --threads`` runs them,
but with the map in memory only: no snapshot file), numba's kernels on ``--camera-threads``
threads that wait passively (``--omp-wait``). Camera robot ``c`` works in front of rack
``c + 1`` of the sim supermarket (the scene the planner's World Model describes) with the
rack's most visible box taken away: its model map is the full scene's sweep
(``bench/pipeline.py``'s ``build_model_map``), its feed a ``--sweep`` s recording of the
changed scene (``record_sweep``, Kinect noise) that its own "camera driver" thread puts on
``camera/depth`` + ``tf`` at ``--fps``, looped and re-stamped, on the same session. So camera
traffic stays on the robot (nothing behind the router subscribes it) and only ``changes`` and
``pose`` cross to the planner; the bytes each camera robot exchanged with the router are read
from the kernel (``ss -ti``) to show it. The boxes of the camera racks are left out of the
report robots' changes, so the camera robots' "box missing" is theirs.

Measured, on one clock (``CLOCK_MONOTONIC``, shared by the processes of the machine):

* **reports**: sent by the report robots and handled by the planner; of all ``changes``
  messages (reports and cameras'), those evicted from the planner's queue, those it could
  not decode, and those put but never received by its subscriber (lost in Zenoh);
* **planner**: CPU of its process (CPU seconds / wall seconds, cores), wall time per
  ``changes`` message (every source);
* **report -> replica**: from the put of the report that confirmed an update to each other
  robot's replica having applied it (p50 / p90 / p99 / max over (update, replica) pairs);
* **frames** per camera robot: put by its driver, integrated by its mapper, lost on the way
  (Zenoh, queue evictions, no pose), the rate integrated, how long the pipeline needed after
  the stream stopped to finish its backlog, and its process CPU;
* **frame -> changes**: for every camera ``changes`` message, the put time of the newest
  frame its map held (the message's stamp) to the message leaving the robot's clusterer and
  to the start of the planner's handler (p50 / p99); per frame, to the first message at the
  planner whose map held it; and the updates the camera robots' reports made.

``--repeats`` runs each fleet size several times; ``--markdown`` prints a table per run, per
fleet size the medians (the machine is shared and noisy: the load average is printed) and
what the camera robots' reports did; ``--json`` one JSON line per run.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import subprocess
import sys
import tempfile
import time
from dataclasses import asdict, dataclass
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Any

import numpy as np
import pipeline as pipeline_bench
import worldmodel as wm_bench

SENSOR_EPOCH = wm_bench.SENSOR_EPOCH  # the whole fleet's sensor time starts here, s
RESOLUTION = 0.05  # the robot profile's map cell, m
WARM_FRAMES = 8  # frames through an isolated copy of the pipeline before the clock starts
DRAIN_TIMEOUT = 40.0  # longest a camera robot may need to finish its backlog, s


# ---- camera robots: their scene and feed (made once, in the main process) -------------------

@dataclass(frozen=True)
class CameraSpec:
    name: str  # robot name
    rack: str  # the rack it sweeps
    box: str  # the box taken away in its feed
    vga: bool
    fps: float
    model: str  # model map (.bt) of the full scene
    recording: str  # MCAP of the changed scene's sweep
    search_region: tuple[float, float, float, float, float, float]


def most_visible_box(scene: Any, trajectory: Any, rack: str, seconds: float) -> str:
    """The box of ``rack`` that covers most pixels over a few QVGA views of the sweep."""
    from octodiff.common.camera import Intrinsics
    from octodiff.sim_feeds.camera import NoiseConfig, PoseErrorConfig, render_sequence
    from octodiff.sim_feeds.scene import ObjectKind

    boxes = {o.id for o in scene.of_kind(ObjectKind.BOX) if o.id.startswith(rack + "/")}
    px: dict[str, int] = {}
    for f in render_sequence(scene, trajectory, Intrinsics.kinect_qvga(),
                             NoiseConfig.ideal(seed=0), fps=5 / seconds, duration=seconds,
                             pose_error=PoseErrorConfig.none()):
        counts = np.bincount(f.object_index[f.object_index >= 0].ravel(),
                             minlength=len(f.object_ids))
        for oid, n in zip(f.object_ids, counts.tolist(), strict=True):
            if oid in boxes:
                px[oid] = px.get(oid, 0) + n
    if not px:
        raise RuntimeError(f"the sweep in front of {rack} sees none of its boxes")
    return max(sorted(px), key=lambda b: px[b])


def prepare_cameras(n: int, vga: bool, fps: float, sweep: float, out: Path) -> list[CameraSpec]:
    """Camera robot ``c`` in front of rack ``c + 1`` of ``supermarket(0)``: the model map of
    the full (static) scene and the recorded sweep of the scene without its rack's most
    visible box."""
    from octodiff.common.camera import Intrinsics
    from octodiff.sim_feeds.scenarios import rack_search_region
    from octodiff.sim_feeds.scene import ObjectKind, supermarket
    from octodiff.sim_feeds.trajectory import ArmSweep

    full = supermarket(0)
    # the World Model's static view: no people, no other robots driving by
    base = full.model_copy(update={"objects": [o for o in full.objects
                                               if not full.is_dynamic(o.id)]})
    racks = {o.id for o in base.of_kind(ObjectKind.RACK)}
    k = Intrinsics.kinect_vga() if vga else Intrinsics.kinect_qvga()
    specs = []
    for c in range(n):
        name, rack = f"cam{c}", camera_rack(c)
        if rack not in racks:
            raise ValueError(f"camera robot {c} needs {rack}: the supermarket has only "
                             f"{len(racks)} racks")
        traj = ArmSweep.for_rack(base, rack)
        box = most_visible_box(base, traj, rack, sweep)
        target = base.model_copy(update={"objects": [o for o in base.objects if o.id != box]})
        model, rec = out / f"{name}-model.bt", out / f"{name}-sweep.mcap"
        pipeline_bench.build_model_map(base, traj, k, RESOLUTION, sweep, model,
                                       noise_seed=1 + c)
        pipeline_bench.record_sweep(target, traj, k, fps, sweep, rec, "prep", name,
                                    noise_seed=101 + c)
        specs.append(CameraSpec(name, rack, box, vga, fps, str(model), str(rec),
                                tuple(float(v) for v in rack_search_region(base, rack))))
    return specs


def camera_rack(c: int) -> str:
    """The rack camera robot ``c`` works at."""
    return f"rack-{c + 1}"


def rack_boxes(racks: list[str]) -> tuple[str, ...]:
    """The sample World Model's boxes on ``racks`` (the report robots leave them alone)."""
    return tuple(b for b in wm_bench._sample_boxes() if b.split("/", 1)[0] in racks)


# ---- a camera robot's process ---------------------------------------------------------------

def robot_services(spec: dict[str, Any], name: str, fleet: str, session: Any,
                   outbox: bool = True) -> list[Any]:
    """The robot profile's services (``deploy/profiles/robot.yaml``) for robot ``name`` on
    ``session``, comparing against ``spec``'s model in its rack's search region; downstream
    first (so each is listening before its input starts)."""
    from octodiff.services.runner import load_profile, make_service

    prof = load_profile("robot")
    out = []
    for s in reversed(prof.services):
        st = prof.service_settings(s)
        st.update(fleet=fleet, robot=name, zenoh_config=None, zenoh_mode="client")
        if s.name == "mapper":  # the map starts empty each run and stays in memory
            st["snapshot_file"] = None
        if s.name == "comparator":
            st["model_file"] = spec["model"]
        if s.name in ("comparator", "clusterer"):
            st["params"] = {**st.get("params", {}),
                            "search_region": list(spec["search_region"])}
        if s.name == "clusterer" and not outbox:
            st["outbox"] = 0
        out.append(make_service(s.name, None, st, session=session))
    return out


def recorded_frames(path: str, robot: str) -> list[tuple[Any, Any]]:
    """The (TFMessage, DepthImage) pairs of a ``record_sweep`` recording, in order."""
    from octodiff.common.codec import decode
    from octodiff.common.keys import RobotKeys
    from octodiff.common.messages import DepthImage, TFMessage
    from octodiff.sim_feeds.recording import RecordingReader

    rk = RobotKeys("prep", robot)
    frames, tf = [], None
    with RecordingReader(path) as reader:
        for m in reader.messages():
            if m.key == rk.tf:
                tf = decode(m.data, TFMessage)
            elif m.key == rk.depth:
                if tf is None:
                    raise ValueError(f"{path}: a depth frame without a transform before it")
                frames.append((tf, decode(m.data, DepthImage)))
    if not frames:
        raise ValueError(f"{path}: no depth frames")
    return frames


def feed_plan(frames: list[tuple[Any, Any]], fps: float, seconds: float
              ) -> list[tuple[float, bytes, bytes]]:
    """``seconds`` of the recorded frames at ``fps``, looped, as (offset s, tf bytes, depth
    bytes): frame ``j`` stamped ``SENSOR_EPOCH + j / fps`` (transforms too). Encoded before
    the clock starts, as the robots' reports are."""
    from octodiff.common.codec import encode
    from octodiff.common.messages import TFMessage

    out = []
    for j in range(max(1, math.ceil(seconds * fps))):
        tf, depth = frames[j % len(frames)]
        stamp = SENSOR_EPOCH + j / fps
        out.append((j / fps,
                    encode(TFMessage(transforms=tuple(t.model_copy(update={"stamp": stamp})
                                                      for t in tf.transforms))),
                    encode(depth.model_copy(update={"stamp": stamp}))))
    return out


def frame_of(stamp: float, fps: float) -> int:
    """The feed index of the frame stamped ``stamp``."""
    return round((stamp - SENSOR_EPOCH) * fps)


def _statuses(svcs: list[Any]) -> dict[str, Any]:
    return {s.name: s.status() for s in svcs}


def _settled(svcs: list[Any], timeout: float) -> tuple[bool, dict[str, float]]:
    """Wait until every queue of ``svcs`` is empty and no counter moved for 0.5 s (True), or
    ``timeout`` s passed (False); and when each service's counters last moved (monotonic,
    to 0.05 s)."""
    deadline, still = time.monotonic() + timeout, 0
    last: dict[str, Any] = {}
    moved = {s.name: time.monotonic() for s in svcs}
    while time.monotonic() < deadline:
        now = time.monotonic()
        queued = 0
        quiet = True
        for s in svcs:
            st = s.status()
            queued += sum(k.queued for k in st.keys)
            key = (st.received, st.published, st.dropped, st.metrics.get("scans"))
            if key != last.get(s.name):
                moved[s.name], last[s.name], quiet = now, key, False
        still = still + 1 if (queued == 0 and quiet) else 0
        if still >= 10:
            return True, moved
        time.sleep(0.05)
    return False, moved


def _put_feed(rk: Any, session: Any, plan: list[tuple[float, bytes, bytes]], t0: float
              ) -> tuple[list[float], list[float]]:
    """The camera driver: put the plan's frames on ``rk``'s tf and camera/depth, each at
    ``t0`` + its offset; the put time and lateness of each depth frame."""
    import zenoh

    from octodiff.common.codec import ZENOH_ENCODING
    from octodiff.services.session import undeclare

    enc = zenoh.Encoding(ZENOH_ENCODING)
    pubs = [session.declare_publisher(k, encoding=enc) for k in (rk.tf, rk.depth)]
    sent, late = [], []
    try:
        for off, tf, depth in plan:
            due = t0 + off
            wait = due - time.monotonic()
            if wait > 0:
                time.sleep(wait)
            pubs[0].put(tf)
            t = time.monotonic()
            pubs[1].put(depth)
            sent.append(t)
            late.append(t - due)
    finally:
        for p in pubs:
            undeclare(p)
    return sent, late


def _warm_up(spec: dict[str, Any], frames: list[tuple[Any, Any]]) -> None:
    """A few frames through a copy of the pipeline on an isolated session, so the compiled
    kernels are loaded before the clock starts."""
    import zenoh

    from octodiff.common.keys import RobotKeys
    from octodiff.services.base import ServiceThread
    from octodiff.services.session import zenoh_config

    cfg = zenoh_config(mode="peer", multicast_scouting=False, listen=["tcp/127.0.0.1:0"])
    with zenoh.open(cfg) as s:
        svcs = robot_services(spec, "warm", "warm", s, outbox=False)
        threads = [ServiceThread(x).start() for x in svcs]
        try:
            plan = feed_plan(frames[:WARM_FRAMES], spec["fps"], WARM_FRAMES / spec["fps"])
            _put_feed(RobotKeys("warm", "warm"), s, plan, time.monotonic())
            _settled(svcs, 30.0)
        finally:
            for t in threads:
                t.stop()


def router_bytes(port: int) -> tuple[int, int] | None:
    """Bytes this process sent to / received from 127.0.0.1:``port`` over its open TCP
    connections (the kernel's counters, ``ss -ti``); None if ``ss`` cannot tell."""
    try:
        out = subprocess.run(["ss", "-tinpH", "state", "established", "dst",
                              f"127.0.0.1:{port}"], capture_output=True, text=True,
                             timeout=10).stdout
    except (OSError, subprocess.SubprocessError):
        return None
    sent = recv = 0
    mine = False
    found = False
    for line in out.splitlines():
        if not line.startswith((" ", "\t")):
            mine = f"pid={os.getpid()}," in line
            continue
        if mine:
            s = re.search(r"bytes_sent:(\d+)", line)
            r = re.search(r"bytes_received:(\d+)", line)
            sent += int(s.group(1)) if s else 0
            recv += int(r.group(1)) if r else 0
            found = True
    return (sent, recv) if found else None


def _numba_threads() -> int:
    import numba

    return int(numba.config.NUMBA_NUM_THREADS)


def _camera_main(conn: Connection, ep: str, fleet: str, spec: dict[str, Any],
                 seconds: float, kernel_threads: int, omp_wait: str) -> None:
    """One camera robot (``bench/worldmodel.py``'s child protocol): its four services on one
    client session of the router and a driver thread putting its feed on that session;
    ``kernel_threads``: numba's threads in this process (0: numba's default, one per core);
    ``omp_wait``: how idle OpenMP threads wait (numba's threading layer here is libgomp),
    ``unset``: as the environment says (libgomp: spin a while, then sleep)."""
    # both read when numba (and with it libgomp) is first loaded, below
    if kernel_threads > 0:
        os.environ["NUMBA_NUM_THREADS"] = str(kernel_threads)
    if omp_wait != "unset":
        os.environ["OMP_WAIT_POLICY"] = omp_wait.upper()
    from octodiff.common.change_messages import ChangeReports
    from octodiff.common.codec import decode
    from octodiff.common.keys import RobotKeys
    from octodiff.services.base import ServiceThread
    from octodiff.services.session import CallbackThreads, undeclare

    name, fps = spec["name"], spec["fps"]
    frames = recorded_frames(spec["recording"], name)
    plan = feed_plan(frames, fps, seconds)
    _warm_up(spec, frames)
    conn.send(("prepared", None))
    conn.recv()  # the planner is up
    port = int(ep.rsplit(":", 1)[1])
    cbt = CallbackThreads()
    out_at: list[tuple[float, bytes]] = []  # when each changes message left the clusterer
    with wm_bench._client(ep) as session:
        svcs = robot_services(spec, name, fleet, session)
        threads: list[ServiceThread] = []
        sub = None
        try:
            for s in svcs:
                threads.append(ServiceThread(s).start())
            sub = cbt.declare(session.declare_subscriber, RobotKeys(fleet, name).changes,
                              lambda smp: out_at.append((time.monotonic(),
                                                         smp.payload.to_bytes())))
            clusterer = next(s for s in svcs if s.name == "clusterer")
            deadline = time.monotonic() + 10.0
            while not clusterer.outbox.reachable:  # the planner's token came through
                if time.monotonic() > deadline:
                    raise RuntimeError(f"{name}: the planner's liveliness never arrived")
                time.sleep(0.05)
            conn.send(("ready", None))
            _, t0 = conn.recv()
            b0, cpu0 = router_bytes(port), time.process_time()
            sent, late = _put_feed(RobotKeys(fleet, name), session, plan, t0)
            t_end = time.monotonic()
            settled, moved = _settled(svcs, DRAIN_TIMEOUT)
            cpu1, t_cpu, b1 = time.process_time(), time.monotonic(), router_bytes(port)
            t_done = max(moved.values())  # the last output of the backlog
            conn.send(("published", None))
            conn.recv()  # final
            status = _statuses(svcs)
        finally:
            if sub is not None:
                undeclare(sub)
            for t in reversed(threads):
                t.stop()
            cbt.join()
    settings = {s.name: {k: getattr(s.settings, k) for k in ("delta_period", "period")
                         if hasattr(s.settings, k)} for s in svcs}
    svc = {n: {"received": st.received, "published": st.published, "dropped": st.dropped,
               "errors": st.decode_errors + st.handler_errors,
               "keys": {k.key.rsplit(f"/{name}/", 1)[-1]: {
                   "received": k.received, "handled": k.handled, "published": k.published,
                   "dropped": k.dropped} for k in st.keys},
               "metrics": dict(st.metrics), "settings": settings[n]}
           for n, st in status.items()}
    conn.send(("result", {
        "name": name, "rack": spec["rack"], "box": spec["box"], "fps": fps,
        "camera": "VGA" if spec["vga"] else "QVGA", "sent": sent,
        "out": [(t, decode(b, ChangeReports).stamp) for t, b in out_at],
        "kernel_threads": _numba_threads(),
        "late_p99_ms": 1e3 * wm_bench._pct(late, 99), "window_s": t_end - t0,
        "drain_s": max(0.0, t_done - t_end), "settled": settled,
        "mapper_busy_s": moved["mapper"] - t0,
        "cores": (cpu1 - cpu0) / max(t_cpu - t0, 1e-9),
        "router_bytes": None if b0 is None or b1 is None else
        [b1[0] - b0[0], b1[1] - b0[1]], "services": svc}))


# ---- one run --------------------------------------------------------------------------------

def run_once(sc: Any, procs: int, replicas: int | None, cameras: list[CameraSpec],
             kernel_threads: int = 0, omp_wait: str = "passive") -> dict[str, Any]:
    """One run: ``bench/worldmodel.py``'s processes plus a process per camera robot (numba
    threads in each: ``kernel_threads``, 0 = one per core; OpenMP wait policy ``omp_wait``)."""
    others = [(_camera_main, (asdict(c), sc.seconds, kernel_threads, omp_wait), c.name)
              for c in cameras]
    w0, c0 = time.monotonic(), time.process_time()
    raw = wm_bench.run_processes(sc, procs, replicas, others=others)
    main_cores = (time.process_time() - c0) / (time.monotonic() - w0)
    return figures(sc, raw, main_cores)


def _cam_figures(cam: dict[str, Any], handled: list[tuple[str, float, float, float]],
                 made: list[tuple[int, str, float, float, float]], events: dict[int, str]
                 ) -> dict[str, Any]:
    sent, fps = cam["sent"], cam["fps"]
    mine = [h for h in handled if h[0] == cam["name"]]
    lat = [t0 - sent[k] for _, stamp, t0, _ in mine
           if 0 <= (k := frame_of(stamp, fps)) < len(sent)]
    out = [t - sent[k] for t, stamp in cam["out"] if 0 <= (k := frame_of(stamp, fps)) < len(sent)]
    # per frame: the first message at the planner whose map held it (the periods show here)
    at = sorted((t0, frame_of(stamp, fps)) for _, stamp, t0, _ in mine)
    covered = np.maximum.accumulate(np.asarray([k for _, k in at], dtype=np.int64)) if at else \
        np.zeros(0, np.int64)
    first = np.searchsorted(covered, np.arange(len(sent)))  # index of the first covering msg
    ok = first < len(at)
    per_frame = (np.asarray([t for t, _ in at] + [np.nan])[first[ok]]
                 - np.asarray(sent)[ok]).tolist()
    s = cam["services"]
    depth_in = s["ingest"]["keys"].get("camera/depth", {})
    scans_in = s["mapper"]["keys"].get("scan/depth", {})
    integrated = int(s["mapper"]["metrics"].get("scans", 0))
    updates = []
    for rev, source, stamp, _, t1 in made:
        if source == cam["name"]:
            k = frame_of(stamp, fps)
            updates.append({"revision": rev, "event": events.get(rev, "?"),
                            "frame_to_update_ms": 1e3 * (t1 - sent[k])
                            if 0 <= k < len(sent) else float("nan")})
    found = any(cam["box"] in u["event"] and "missing" in u["event"] for u in updates)
    return {
        "name": cam["name"], "rack": cam["rack"], "box": cam["box"], "camera": cam["camera"],
        "fps": fps, "kernel_threads": cam["kernel_threads"], "frames_sent": len(sent),
        "frames_integrated": integrated,
        "frames_dropped": len(sent) - integrated,
        "lost_in_zenoh": len(sent) - depth_in.get("received", 0),
        "ingest_queue_dropped": depth_in.get("dropped", 0),
        "no_pose": int(s["ingest"]["metrics"].get("skipped_no_pose", 0)),
        "mapper_queue_dropped": scans_in.get("dropped", 0),
        # over the stream, or until the mapper's last scan if it fell behind
        "integrated_per_s": integrated / max(cam["window_s"], cam["mapper_busy_s"]),
        "integrate_ms": s["mapper"]["metrics"].get("integrate_ms_mean", float("nan")),
        "comparator_ms": s["comparator"]["metrics"].get("cycle_ms", float("nan")),
        "window_s": cam["window_s"], "drain_s": cam["drain_s"], "settled": cam["settled"],
        "cores": cam["cores"], "late_p99_ms": cam["late_p99_ms"],
        "changes_published": s["clusterer"]["keys"].get("changes", {}).get("published", 0),
        "changes_at_planner": len(mine), "frame_to_planner": wm_bench._dist(lat),
        "frame_to_robot_out": wm_bench._dist(out),
        "every_frame_to_planner": wm_bench._dist(per_frame),
        "router_bytes": cam["router_bytes"], "errors": sum(x["errors"] for x in s.values()),
        "updates": updates, "found_box": found,
    }


def zenoh_lost(r: dict[str, Any]) -> int:
    """``changes`` messages (reports and cameras') put but never received by the planner."""
    return int(r["reports"] + sum(c["changes_published"] for c in r["cameras"])
               - r["planner_received"])


def figures(sc: Any, raw: dict[str, Any], main_cores: float) -> dict[str, Any]:
    planner = raw["planner"]
    names = set(sc.names())
    # the report robots' updates give the report -> replica figures of bench/worldmodel.py
    by_reports = [m for m in planner["made"] if m[1] in names]
    r = wm_bench._figures(sc, raw["procs"], raw["state_bytes"], raw["status"],
                          {**planner, "made": by_reports}, raw["robots"], raw["load"])
    handled = planner["handled"]
    cams = [_cam_figures(c, handled, planner["made"], planner["events"]) for c in raw["others"]]
    r.update({
        # the listeners also hear the camera robots' updates
        "listener_deltas_expected": r["listeners"] * len({(m[1], m[2]) for m in planner["made"]}),
        "reports_handled": sum(1 for h in handled if h[0] in names),
        "messages_handled": len(handled), "updates_from_reports": len(by_reports),
        "updates_from_cameras": sum(len(c["updates"]) for c in cams),
        "planner_msg_per_s": len(handled) / sc.seconds,
        "main_process_cores": main_cores, "cameras": cams,
    })
    r["lost_in_zenoh"] = zenoh_lost(r)
    return r


# ---- output ---------------------------------------------------------------------------------

def _f(x: float) -> str:
    return "nan" if not math.isfinite(x) else (f"{x:.1f}" if abs(x) < 100 else f"{x:.0f}")


def _num(x: float) -> str:
    """A table cell: integers as such, small numbers with 2 decimals, others as :func:`_f`
    (none: -)."""
    if not math.isfinite(x):
        return "-"
    if x == int(x):
        return f"{int(x):,}"
    return f"{x:.2f}" if abs(x) < 10 else _f(x)


def text(r: dict[str, Any]) -> str:
    lat = r["latency"]
    out = [f"{r['robots']} robots x {r['rate']:g} Hz + {len(r['cameras'])} camera robots, "
           f"{r['seconds']:g} s, load {r['load'][0]}: reports sent {r['reports']}, handled "
           f"{r['reports_handled']}, queue-dropped {r['planner_dropped']}, errors "
           f"{r['planner_errors']}; updates {r['updates_from_reports']} from reports "
           f"({r['updates_expected']} designed) + {r['updates_from_cameras']} from cameras; "
           f"report -> replica p50/p90/p99/max {_f(lat['median'])}/{_f(lat['p90'])}/"
           f"{_f(lat['p99'])}/{_f(lat['max'])} ms; planner {r['planner_process_cores']:.2f} "
           f"cores, {_f(r['planner_msg_wall']['median'])} / {_f(r['planner_msg_wall']['p99'])} "
           f"ms per message (p50/p99)"]
    for c in r["cameras"]:
        fl = c["frame_to_planner"]
        out.append(f"  {c['name']} ({c['camera']} {c['fps']:g} fps, {c['rack']}): frames "
                   f"{c['frames_sent']} sent, {c['frames_integrated']} integrated "
                   f"({_f(c['integrated_per_s'])}/s), drain {c['drain_s']:.1f} s, "
                   f"{c['cores']:.2f} cores; frame -> changes out of the robot p50 "
                   f"{_f(c['frame_to_robot_out']['median'])} ms, at the planner p50/p99 "
                   f"{_f(fl['median'])}/{_f(fl['p99'])} ms ({c['changes_at_planner']} msgs); "
                   f"{c['box']} missing found: {c['found_box']}")
    return "\n".join(out)


def _cam_cell(r: dict[str, Any], f: Any) -> str:
    return " / ".join(f(c) for c in r["cameras"]) or "-"


COLUMNS: list[tuple[str, Any]] = [
    ("robots", lambda r: str(r["robots"])),
    ("load", lambda r: f"{r['load'][0]:.1f}"),
    ("reports sent / handled; all msgs queue-dropped / decode errors / lost in Zenoh",
     lambda r: f"{r['reports']:,} / {r['reports_handled']:,}; {r['planner_dropped']} / "
               f"{r['planner_errors']} / {zenoh_lost(r)}"),
    ("updates (designed) + by cameras",
     lambda r: f"{r['updates_from_reports']} ({r['updates_expected']}) + "
               f"{r['updates_from_cameras']}"),
    ("report -> replica p50 / p90 / p99 / max ms",
     lambda r: " / ".join(_f(r["latency"][k]) for k in ("median", "p90", "p99", "max"))),
    ("planner cores", lambda r: f"{r['planner_process_cores']:.2f}"),
    ("planner ms / msg p50 / p99",
     lambda r: f"{_f(r['planner_msg_wall']['median'])} / {_f(r['planner_msg_wall']['p99'])}"),
    ("frames sent / integrated per camera",
     lambda r: _cam_cell(r, lambda c: f"{c['frames_sent']}/{c['frames_integrated']}")),
    ("integrated / s", lambda r: _cam_cell(r, lambda c: _f(c["integrated_per_s"]))),
    ("frame -> changes at planner p50 / p99 ms",
     lambda r: _cam_cell(r, lambda c: f"{_f(c['frame_to_planner']['median'])}/"
                                      f"{_f(c['frame_to_planner']['p99'])}")),
    ("camera cores", lambda r: _cam_cell(r, lambda c: f"{c['cores']:.2f}")),
]


def table(runs: list[dict[str, Any]]) -> str:
    """Every run as a row of a Markdown table."""
    out = ["| " + " | ".join(c for c, _ in COLUMNS) + " |", "|---" * len(COLUMNS) + "|"]
    out += ["| " + " | ".join(f(r) for _, f in COLUMNS) + " |" for r in runs]
    return "\n".join(out)


def _cams(r: dict[str, Any], f: Any, pick: Any = max) -> float:
    """``pick`` (the worst, by default) of ``f`` over the run's camera robots."""
    return float(pick([f(c) for c in r["cameras"]])) if r["cameras"] else float("nan")


#: the columns of :func:`medians`: a header and the figures a cell shows (" / " between)
MEDIAN_COLUMNS: list[tuple[str, list[Any]]] = [
    ("load", [lambda r: r["load"][0]]),
    ("reports sent / not handled / queue-dropped (all msgs) / lost in Zenoh",
     [lambda r: r["reports"], lambda r: r["reports"] - r["reports_handled"],
      lambda r: r["planner_dropped"], zenoh_lost]),
    ("report -> replica p50 / p90 / p99 / max ms",
     [lambda r, k=k: r["latency"][k] for k in ("median", "p90", "p99", "max")]),
    ("planner msgs / s", [lambda r: r["planner_msg_per_s"]]),
    ("planner cores", [lambda r: r["planner_process_cores"]]),
    ("planner ms / msg p50 / p99",
     [lambda r: r["planner_msg_wall"]["median"], lambda r: r["planner_msg_wall"]["p99"]]),
    ("fsync p50 / p99 ms",
     [lambda r: r["store_append"]["median"], lambda r: r["store_append"]["p99"]]),
    ("router process cores", [lambda r: r["main_process_cores"]]),
    ("frames integrated / s (slowest camera), dropped (all)",
     [lambda r: _cams(r, lambda c: c["integrated_per_s"], min),
      lambda r: sum(c["frames_dropped"] for c in r["cameras"])]),
    ("frame -> changes out of the robot p50, at the planner p50 / p99 ms (worst camera)",
     [lambda r: _cams(r, lambda c: c["frame_to_robot_out"]["median"]),
      lambda r: _cams(r, lambda c: c["frame_to_planner"]["median"]),
      lambda r: _cams(r, lambda c: c["frame_to_planner"]["p99"])]),
    ("every frame -> first changes covering it at the planner p50 / p99 ms (worst camera)",
     [lambda r: _cams(r, lambda c: c["every_frame_to_planner"]["median"]),
      lambda r: _cams(r, lambda c: c["every_frame_to_planner"]["p99"])]),
    ("cores per camera robot", [lambda r: _cams(r, lambda c: c["cores"], np.mean)]),
]


def medians(runs: list[dict[str, Any]]) -> str:
    """Per fleet size, the medians over its runs."""
    out = ["| robots | runs | " + " | ".join(c for c, _ in MEDIAN_COLUMNS) + " |",
           "|---" * (len(MEDIAN_COLUMNS) + 2) + "|"]
    for n in sorted({r["robots"] for r in runs}):
        rs = [r for r in runs if r["robots"] == n]
        cells = [" / ".join(_num(float(np.median([f(r) for r in rs]))) for f in fs)
                 for _, fs in MEDIAN_COLUMNS]
        out.append(f"| {n} | {len(rs)} | " + " | ".join(cells) + " |")
    return "\n".join(out)


def camera_notes(runs: list[dict[str, Any]]) -> str:
    """What the camera robots' reports did at the planner, and their traffic to the router."""
    out = []
    for i, r in enumerate(runs, 1):
        for c in r["cameras"]:
            ups = "; ".join(f"rev {u['revision']} {u['event']} "
                            f"({_f(u['frame_to_update_ms'])} ms after the frame)"
                            for u in c["updates"]) or "no update"
            rb = c["router_bytes"]
            traffic = (f"{rb[0] / c['window_s'] / 1e3:.1f} kB/s to the router, "
                       f"{rb[1] / c['window_s'] / 1e3:.1f} kB/s from it"
                       if rb is not None else "router traffic unknown")
            out.append(f"- run {i} ({r['robots']} robots), {c['name']} ({c['box']} taken): "
                       f"{ups}; {traffic}; lost frames: {c['lost_in_zenoh']} in Zenoh, "
                       f"{c['ingest_queue_dropped']} + {c['mapper_queue_dropped']} evicted "
                       f"(ingest + mapper queues), {c['no_pose']} without pose; pipeline "
                       f"{'settled' if c['settled'] else 'NOT settled'} "
                       f"{c['drain_s']:.1f} s after the stream")
    return "\n".join(out)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=(__doc__ or "").split("\n\n")[0])
    ap.add_argument("--robots", default="10,50,100", help="fleet sizes, comma separated")
    ap.add_argument("--seconds", type=float, default=None,
                    help="publishing window per run (default 20, --quick 6)")
    ap.add_argument("--cameras", type=int, default=2, help="camera robots (0-8)")
    ap.add_argument("--camera", choices=("qvga", "vga"), default="qvga",
                    help="depth frames of 320x240 (default) or 640x480")
    ap.add_argument("--fps", type=float, default=30.0, help="camera frame rate")
    ap.add_argument("--camera-threads", type=int, default=0,
                    help="numba threads per camera robot process (0: numba's default, one "
                    "per core)")
    ap.add_argument("--omp-wait", choices=("passive", "unset", "active"), default="passive",
                    help="OMP_WAIT_POLICY of the camera robots: idle kernel threads sleep "
                    "(default), do what the environment says (libgomp without it: spin a "
                    "while, then sleep) or spin; two pipelines sharing the cores burn them "
                    "spinning")
    ap.add_argument("--sweep", type=float, default=None,
                    help="seconds of camera sweep recorded and looped (default 6, --quick 3)")
    ap.add_argument("--rate", type=float, default=2.0, help="reports per second per robot")
    ap.add_argument("--change-period", type=float, default=20.0,
                    help="each report robot sees a real change this often, s")
    ap.add_argument("--procs", type=int, default=2, help="processes carrying the robots")
    ap.add_argument("--replicas", type=int, default=10,
                    help="report robots keeping a replica (0: all; the others count deltas)")
    ap.add_argument("--repeats", type=int, default=1, help="runs per fleet size")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--quick", action="store_true", help="a short window (6 s)")
    wm_bench.add_output_options(ap)
    a = ap.parse_args(argv)
    sizes = wm_bench.fleet_sizes(ap, a.robots, "10,50,100")
    if not 0 <= a.cameras <= 8:
        ap.error(f"--cameras {a.cameras}: expected 0 to 8 (the supermarket has 8 racks)")
    if (a.rate <= 0 or a.fps <= 0 or a.procs < 1 or a.repeats < 1 or a.replicas < 0
            or a.camera_threads < 0
            or (a.seconds is not None and a.seconds <= 0)
            or (a.sweep is not None and a.sweep <= 0)):
        ap.error("--rate, --fps, --seconds and --sweep must be positive, --procs and "
                 "--repeats at least 1, --replicas and --camera-threads at least 0")
    seconds = a.seconds if a.seconds is not None else (6.0 if a.quick else 20.0)
    sweep = a.sweep if a.sweep is not None else (3.0 if a.quick else 6.0)
    reserved = rack_boxes([camera_rack(c) for c in range(a.cameras)])
    scenarios = []
    for n in sizes:
        sc = wm_bench.Scenario(robots=n, rate=a.rate, seconds=seconds,
                               change_period=a.change_period, seed=a.seed, reserved=reserved)
        try:
            wm_bench.episodes(sc, sc.boxes())
        except ValueError as e:
            ap.error(str(e))
        scenarios.append(sc)
    runs = []
    with tempfile.TemporaryDirectory(prefix="octodiff-fleet-") as d:
        t = time.monotonic()
        cams = prepare_cameras(a.cameras, a.camera == "vga", a.fps, sweep, Path(d))
        print(f"camera feeds prepared in {time.monotonic() - t:.1f} s: " + ", ".join(
            f"{c.name} {c.rack} without {c.box}" for c in cams), file=sys.stderr, flush=True)
        for sc in scenarios:
            for _ in range(a.repeats):
                r = run_once(sc, a.procs, a.replicas or None, cams, a.camera_threads,
                             a.omp_wait)
                runs.append(r)
                if a.json:
                    print(json.dumps(r), flush=True)
                elif not a.markdown:
                    print(text(r), flush=True)
    if a.markdown:
        print(f"`bench/fleet.py`: report robots x {a.rate:g} Hz for {seconds:g} s "
              f"({a.replicas or 'all'} with a replica, in {a.procs} processes), "
              f"{a.cameras} camera robots at {a.camera.upper()} {a.fps:g} fps "
              f"({a.camera_threads or 'default'} numba threads each, OpenMP wait "
              f"{a.omp_wait}); {os.cpu_count()} cores\n")
        print(table(runs) + "\n")
        print(medians(runs) + "\n")
        print(camera_notes(runs))
    return 0


if __name__ == "__main__":
    sys.exit(main())
