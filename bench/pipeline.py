"""The service pipeline at camera rate: a recorded sim sweep replayed at 30 fps through
ingest -> mapper (fast mode) -> comparator -> clusterer -> worldmodel, in one process with one
Zenoh peer session (like ``octodiff demo``).

    .venv/bin/python bench/pipeline.py [--seconds 3] [--fps 30] [--qvga] [--resolution 0.05]
        [--delta-period 0.05] [--period 0.05] [--repeats 1]

1. Two rack scenes (``rack_scenarios``: the base scene and one with a box taken away and one
   added). The *model* map: the base scene's sweep integrated directly (``model.bt``).
2. The *target*: ``--seconds`` of the changed scene's arm sweep rendered at ``--fps`` (VGA by
   default, Kinect noise model) and recorded to an MCAP file in a temp dir
   (``record_frames``: ``tf`` + ``camera/depth`` per frame).
3. The services run in threads on one peer session (default queue sizes, so the drop counts
   are what a deployment would see); the recording is replayed on the recorded keys at its
   own pace (rate 1.0, deadlines from the start), with the wall-clock send time of every
   depth frame kept by its stamp.

Printed (stdout, a Markdown table): the frame rate achieved at the mapper (scans integrated
per second, from the ``map/delta`` messages' ``scans`` over their arrival times), latency from
a frame's send time to the first ``map/delta`` / ``cells`` / ``changes`` message whose stamp
covers it (median, p99, max; every message gives one sample: its stamp is the newest frame in
the map it was computed from), frames dropped or skipped per service (status counters),
and bytes/s per key (every sample on ``octodiff/<fleet>/**``, counted by a subscriber of the
same session, over the replay window), and the CPU the process used from the replay's start
to the last ``changes`` (cores: CPU seconds of all its threads / wall seconds; and CPU ms per
frame). ``--repeats N`` runs it N times (a shared
machine is noisy) and adds a table of every run's headline figures and their medians.
``--json`` prints the numbers as JSON lines instead (one per run).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import threading
import time
from bisect import bisect_left
from pathlib import Path
from typing import Any

import numpy as np

FLEET, ROBOT = "bench", "r1"


def _pct(xs: list[float], q: float) -> float:
    if not xs:
        return float("nan")
    return float(np.percentile(np.asarray(xs), q))


def build_model_map(scene: Any, trajectory: Any, intrinsics: Any, resolution: float,
                    seconds: float, path: Path, noise_seed: int = 1) -> None:
    """The *model* map: ``seconds`` of ``trajectory`` in ``scene`` rendered at 10 fps and
    integrated directly (fast mode, 4 m range), saved to ``path`` (``.bt``). Also warms up
    the integration code of this process."""
    from octodiff.common.occupancy_map import OccupancyMap
    from octodiff.sim_feeds.camera import NoiseConfig, PoseErrorConfig, render_sequence

    model = OccupancyMap(resolution)
    for f in render_sequence(scene, trajectory, intrinsics, NoiseConfig(seed=noise_seed),
                             fps=10.0, duration=seconds, pose_error=PoseErrorConfig.none(),
                             keep_render=False):
        model.insert_depth_image(f.depth, f.intrinsics, f.believed_pose, max_range=4.0,
                                 fast=True)
    model.save(path)


def record_sweep(scene: Any, trajectory: Any, intrinsics: Any, fps: float, seconds: float,
                 path: Path, fleet: str, robot: str, noise_seed: int = 101) -> int:
    """``seconds`` of ``trajectory`` in ``scene`` rendered at ``fps`` (Kinect noise, no pose
    error) and recorded to ``path`` (MCAP: ``tf`` + ``camera/depth`` per frame on ``robot``'s
    keys); returns the number of frames."""
    from octodiff.sim_feeds.camera import NoiseConfig, PoseErrorConfig, render_sequence
    from octodiff.sim_feeds.recording import RecordingWriter, record_frames

    with RecordingWriter(path) as w:
        return record_frames(
            render_sequence(scene, trajectory, intrinsics, NoiseConfig(seed=noise_seed),
                            fps=fps, duration=seconds, pose_error=PoseErrorConfig.none(),
                            keep_render=False),
            w, fleet, robot, color=False)


def run(seconds: float, fps: float, vga: bool, resolution: float, period: float,
        delta_period: float, timeout: float, out: Path) -> dict[str, Any]:
    import zenoh

    from octodiff.common.camera import Intrinsics
    from octodiff.common.change_messages import ChangeReports, InconsistentCellsMessage
    from octodiff.common.codec import ZENOH_ENCODING, decode
    from octodiff.common.keys import RobotKeys, WorldModelKeys
    from octodiff.common.map_messages import MapDelta
    from octodiff.common.worldmodel_messages import WorldModelDelta
    from octodiff.services.base import Service, ServiceThread
    from octodiff.services.clusterer import ClustererService
    from octodiff.services.comparator import ComparatorService, ComparatorSettings
    from octodiff.services.ingest import IngestService, IngestSettings
    from octodiff.services.mapper import MapperService, MapperSettings
    from octodiff.services.session import close, undeclare, zenoh_config
    from octodiff.services.worldmodel import WorldModelService, WorldModelSettings
    from octodiff.sim_feeds.recording import RecordingReader, replay
    from octodiff.sim_feeds.scenarios import rack_scenarios, rack_search_region
    from octodiff.sim_feeds.scene import ObjectKind
    from octodiff.sim_feeds.trajectory import ArmSweep
    from octodiff.sim_feeds.world_model import world_model_of

    rk, wk = RobotKeys(FLEET, ROBOT), WorldModelKeys(FLEET)
    wm_updates: list[str] = []
    k = Intrinsics.kinect_vga() if vga else Intrinsics.kinect_qvga()
    scenes, _ = rack_scenarios(0, 2, ((1, 1, 0),), views=4)
    base, target = scenes["scenario-0"], scenes["scenario-1"]
    traj = ArmSweep.for_rack(target)

    # ---- the model map (also warms up the integration code) -------------------------------
    t0 = time.perf_counter()
    model_path = out / "model.bt"
    build_model_map(base, ArmSweep.for_rack(base), k, resolution, seconds, model_path)
    t_model = time.perf_counter() - t0
    # the World Model starts with the base scene's graph (as in the demo), in memory
    wm_path = out / "worldmodel.json"
    world_model_of(base).save(wm_path)
    base_boxes = sorted(o.id for o in base.of_kind(ObjectKind.BOX))
    truth = {"missing": sorted(set(base_boxes) - {o.id for o in target.of_kind(ObjectKind.BOX)}),
             "exceeding": sorted({o.id for o in target.of_kind(ObjectKind.BOX)}
                                 - set(base_boxes))}

    # ---- the target sweep, recorded -------------------------------------------------------
    t0 = time.perf_counter()
    rec = out / "sweep.mcap"
    n_frames = record_sweep(target, traj, k, fps, seconds, rec, FLEET, ROBOT)
    t_render = time.perf_counter() - t0

    # ---- services on one peer session ----------------------------------------------------
    session = zenoh.open(zenoh_config(mode="peer", multicast_scouting=False,
                                      listen=["tcp/127.0.0.1:0"]))
    common: dict[str, Any] = dict(fleet=FLEET, robot=ROBOT, zenoh_mode="peer",
                                  multicast_scouting=False)
    cparams = {"search_region": list(rack_search_region(base))}
    ingest = IngestService(IngestSettings(**common), session=session)
    mapper = MapperService(MapperSettings(**common, resolution=resolution,
                                          delta_period=delta_period,
                                          params={"fast": True}), session=session)
    comp = ComparatorService(ComparatorSettings(**common, model_file=str(model_path),
                                                period=period, params=cparams),
                             session=session)
    clus = ClustererService(ClustererService.Settings(**common, params=cparams),
                            session=session)
    wm = WorldModelService(WorldModelSettings(**{**common, "robot": None},
                                              worldmodel_file=str(wm_path)), session=session)
    services: list[Service[Any, Any]] = [wm, clus, comp, mapper, ingest]

    lock = threading.Lock()
    sent: dict[int, float] = {}  # depth frame stamp (ns) -> wall send time
    arrivals: dict[str, list[tuple[float, int, int]]] = {"map/delta": [], "cells": [],
                                                         "changes": []}
    nbytes: dict[str, int] = {}
    nmsgs: dict[str, int] = {}
    last_changes: list[ChangeReports] = []
    done = threading.Event()

    def on_any(sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        n = len(sample.payload)
        with lock:
            nbytes[key] = nbytes.get(key, 0) + n
            nmsgs[key] = nmsgs.get(key, 0) + 1

    def watcher(name: str, typ: Any) -> Any:
        def cb(sample: zenoh.Sample) -> None:
            now = time.monotonic()
            try:
                msg = decode(sample.payload.to_bytes(), typ)
            except Exception:
                return
            stamp_ns = int(round(msg.stamp * 1e9))
            with lock:
                arrivals[name].append((now, stamp_ns, int(msg.scans)))
                if name == "changes":
                    last_changes[:] = [msg]
            if name == "changes" and msg.scans >= n_frames:
                done.set()
        return cb

    def on_wm(sample: zenoh.Sample) -> None:
        try:
            d = decode(sample.payload.to_bytes(), WorldModelDelta)
        except Exception:
            return
        with lock:
            wm_updates.extend(f"rev {u.revision} " + (u.event.describe() if u.event else "edit")
                              for u in d.updates)

    subs = [session.declare_subscriber(f"octodiff/{FLEET}/**", on_any),
            session.declare_subscriber(wk.delta, on_wm),
            session.declare_subscriber(rk.map_delta, watcher("map/delta", MapDelta)),
            session.declare_subscriber(rk.cells, watcher("cells", InconsistentCellsMessage)),
            session.declare_subscriber(rk.changes, watcher("changes", ChangeReports))]
    threads = [ServiceThread(s) for s in services]
    enc = zenoh.Encoding(ZENOH_ENCODING)
    try:
        for t in threads:
            t.start()
        reader = RecordingReader(rec)
        pubs = {key: session.declare_publisher(key, encoding=enc,
                                               congestion_control=zenoh.CongestionControl.BLOCK)
                for key in reader.keys()}
        time.sleep(0.3)

        def publish(key: str, data: bytes, stamp_ns: int) -> None:
            pubs[key].put(data)
            if key == rk.depth:
                sent[stamp_ns] = time.monotonic()

        t_replay0, cpu0 = time.monotonic(), time.process_time()
        stats = replay(reader, publish, rate=1.0)
        t_replay1 = time.monotonic()
        finished = done.wait(timeout)
        t_end, cpu1 = time.monotonic(), time.process_time()
        time.sleep(0.3)  # the World Model's update of the last cycle
        status = {s.instance_name: s.status() for s in services}
        for p in pubs.values():
            undeclare(p)
        reader.close()
    finally:
        for s in subs:
            undeclare(s)
        for t in reversed(threads):
            t.stop()
        close(session)

    # ---- numbers -------------------------------------------------------------------------
    stamps = sorted(sent)

    def latency(name: str) -> dict[str, float]:
        """Per message: arrival - send time of the newest frame its stamp covers; and, per
        frame, arrival of the first message covering it - its send time."""
        per_msg = []
        first_cover: dict[int, float] = {}
        for now, st, _ in arrivals[name]:
            i = bisect_left(stamps, st)
            if i == len(stamps) or abs(stamps[i] - st) > 1_000_000:
                i = max(0, min(i, len(stamps) - 1))
            per_msg.append(now - sent[stamps[i]])
            for s in stamps[:i + 1]:
                first_cover.setdefault(s, now)
        per_frame = [first_cover[s] - sent[s] for s in stamps if s in first_cover]
        return {"messages": len(per_msg),
                "median_ms": 1e3 * _pct(per_msg, 50), "p99_ms": 1e3 * _pct(per_msg, 99),
                "max_ms": 1e3 * max(per_msg) if per_msg else float("nan"),
                "frame_median_ms": 1e3 * _pct(per_frame, 50),
                "frame_p99_ms": 1e3 * _pct(per_frame, 99)}

    md = arrivals["map/delta"]
    if len(md) >= 2:
        (ta, _, sa), (tb, _, sb) = md[0], md[-1]
        mapper_fps = (sb - sa) / (tb - ta) if tb > ta else float("nan")
    else:
        mapper_fps = float("nan")
    window = max(t_end, t_replay1) - t_replay0
    per_key = {key.removeprefix(f"octodiff/{FLEET}/"): {
        "messages": nmsgs[key], "bytes_per_s": nbytes[key] / window,
        "kb_per_msg": nbytes[key] / nmsgs[key] / 1e3} for key in sorted(nbytes)}
    svc = {name: {"received": st.received, "published": st.published, "dropped": st.dropped,
                  "decode_errors": st.decode_errors, "handler_errors": st.handler_errors,
                  "metrics": {m: round(v, 2) for m, v in st.metrics.items()}}
           for name, st in status.items()}
    last = last_changes[0] if last_changes else None
    return {
        "frames": n_frames, "fps": fps, "camera": f"{k.width}x{k.height}",
        "resolution": resolution, "comparator_period": period, "delta_period": delta_period,
        "cpu_cores": (cpu1 - cpu0) / (t_end - t_replay0),
        "cpu_ms_per_frame": 1e3 * (cpu1 - cpu0) / n_frames,
        "render_s": round(t_render, 2), "model_s": round(t_model, 2),
        "replay_s": round(t_replay1 - t_replay0, 3), "replay_max_late_ms":
            round(1e3 * stats.max_late, 1),
        "send_fps": (len(stamps) - 1) / (sent[stamps[-1]] - sent[stamps[0]])
            if len(stamps) > 1 else float("nan"),
        "mapper_fps": mapper_fps,
        "mapper_scans": int(status["mapper"].metrics.get("scans", 0)),
        "all_frames_in_changes": finished,
        "latency": {n: latency(n) for n in arrivals},
        "services": svc, "keys": per_key,
        "changes": [] if last is None else [
            {"kind": c.kind.value, "center": [round(v, 2) for v in c.center],
             "volume_l": round(c.volume * 1e3, 1)} for c in last.changes],
        "worldmodel_revision": int(status["worldmodel"].metrics.get("revision", 0)),
        "truth": truth, "worldmodel_updates": wm_updates,
        "cpus": os.cpu_count(), "load": [round(x, 2) for x in os.getloadavg()],
    }


def table(r: dict[str, Any]) -> str:
    out = [f"`bench/pipeline.py`: {r['frames']} frames {r['camera']} at {r['fps']:g} fps "
           f"(replayed in {r['replay_s']:.2f} s, worst lateness {r['replay_max_late_ms']} ms), "
           f"map {r['resolution']} m fast mode, delta period {r['delta_period']} s, comparator "
           f"period {r['comparator_period']} s; {r['cpus']} cores, load {r['load'][0]}", "",
           "| measure | value |", "|---|---|",
           f"| frames sent / s | {r['send_fps']:.1f} |",
           f"| frames integrated / s at the mapper | {r['mapper_fps']:.1f} |",
           f"| frames integrated (of {r['frames']}) | {r['mapper_scans']} |",
           f"| every frame reached `changes` | {r['all_frames_in_changes']} |",
           f"| CPU of the process: cores / ms per frame | {r['cpu_cores']:.2f} / "
           f"{r['cpu_ms_per_frame']:.1f} |"]
    for name, lat in r["latency"].items():
        out.append(f"| frame -> `{name}`: median / p99 / max ms ({lat['messages']} msgs) | "
                   f"{lat['median_ms']:.0f} / {lat['p99_ms']:.0f} / {lat['max_ms']:.0f} |")
        out.append(f"| frame -> first `{name}` covering it, per frame: median / p99 ms | "
                   f"{lat['frame_median_ms']:.0f} / {lat['frame_p99_ms']:.0f} |")
    out += ["", "| service | received | published | dropped | errors | metrics |",
            "|---|---|---|---|---|---|"]
    for name, s in r["services"].items():
        m = ", ".join(f"{k}={v:g}" for k, v in s["metrics"].items())
        out.append(f"| {name} | {s['received']} | {s['published']} | {s['dropped']} | "
                   f"{s['decode_errors'] + s['handler_errors']} | {m} |")
    out += ["", "| key | messages | kB / msg | bytes / s |", "|---|---|---|---|"]
    for key, v in r["keys"].items():
        out.append(f"| `{key}` | {v['messages']} | {v['kb_per_msg']:.1f} | "
                   f"{v['bytes_per_s']:,.0f} |")
    out += ["", f"changes of the last cycle: {r['changes']}; World Model revision "
            f"{r['worldmodel_revision']} ({'; '.join(r['worldmodel_updates'])}); truth "
            f"(whole scene, not only the {r['replay_s']:.0f} s seen): {r['truth']}"]
    return "\n".join(out)


def summary(runs: list[dict[str, Any]]) -> str:
    """Every run's headline figures and their medians (the machine is shared and noisy)."""
    cols = [("load", lambda r: r["load"][0]),
            ("frames/s mapped", lambda r: r["mapper_fps"]),
            ("dropped", lambda r: sum(s["dropped"] for s in r["services"].values())),
            ("CPU ms / frame", lambda r: r["cpu_ms_per_frame"]),
            ("changes/msg median ms", lambda r: r["latency"]["changes"]["median_ms"]),
            ("changes/msg p99 ms", lambda r: r["latency"]["changes"]["p99_ms"]),
            ("changes/frame median ms", lambda r: r["latency"]["changes"]["frame_median_ms"]),
            ("changes/frame p99 ms", lambda r: r["latency"]["changes"]["frame_p99_ms"]),
            ("`changes` msgs", lambda r: r["latency"]["changes"]["messages"])]
    out = ["| run | " + " | ".join(c for c, _ in cols) + " |",
           "|---" * (len(cols) + 1) + "|"]
    def fmt(x: float) -> str:
        return f"{x:.0f}" if x >= 10 or x.is_integer() else f"{x:.2f}"

    vals = [[float(f(r)) for _, f in cols] for r in runs]
    for i, v in enumerate(vals, 1):
        out.append(f"| {i} | " + " | ".join(fmt(x) for x in v) + " |")
    med = np.median(np.asarray(vals), axis=0)
    out.append("| **median** | " + " | ".join(fmt(float(x)) for x in med) + " |")
    return "\n".join(out)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=3.0, help="sweep length replayed")
    ap.add_argument("--fps", type=float, default=30.0)
    ap.add_argument("--qvga", action="store_true", help="320x240 instead of 640x480")
    ap.add_argument("--resolution", type=float, default=0.05, help="map cell size, m")
    ap.add_argument("--delta-period", type=float, default=0.05,
                    help="mapper: shortest interval between two map deltas, s")
    ap.add_argument("--period", type=float, default=0.05,
                    help="comparator: shortest interval between two comparisons, s")
    ap.add_argument("--repeats", type=int, default=1, help="runs (medians over them)")
    ap.add_argument("--timeout", type=float, default=30.0,
                    help="seconds to wait after the replay for the last changes")
    ap.add_argument("--json", action="store_true", help="JSON lines instead of the tables")
    a = ap.parse_args(argv)
    runs = []
    for _ in range(max(1, a.repeats)):
        with tempfile.TemporaryDirectory(prefix="octodiff-bench-") as d:
            r = run(a.seconds, a.fps, not a.qvga, a.resolution, a.period, a.delta_period,
                    a.timeout, Path(d))
        runs.append(r)
        if a.json:
            print(json.dumps(r), flush=True)
    if not a.json:
        print(table(runs[-1]))
        if len(runs) > 1:
            print(f"\n{len(runs)} runs (the tables above: the last):\n")
            print(summary(runs))
    return 0


if __name__ == "__main__":
    sys.exit(main())
