"""Mapping speed and agreement: octodiff's OccupancyMap against OctoMap (octomap-python), the
same frames in the same run.

    .venv/bin/python bench/mapping.py [--frames 20] [--octomap-frames 4] [--repeats 3]

Frames: synthetic 640x480 depth frames of the lab rack (sim_feeds: noisy Kinect model, arm
sweep), a flat wall at 3 m (the set-up of the project's reference timings) and the three real
Kinect frames in tests/data. Per resolution (0.02 m, 0.05 m; max range 4 m) it prints ms per
frame (median over frames and repeats), points per second, the speed ratio to OctoMap, map
memory, and the state agreement with OctoMap's map built from the same frames.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path

import numba as nb
import numpy as np

from octodiff.common import octomap_reference as ref
from octodiff.common.agreement import state_agreement
from octodiff.common.camera import Intrinsics, depth_to_points, transform_points
from octodiff.common.occupancy_map import OccupancyMap

ROOT = Path(__file__).resolve().parents[1]
MAX_RANGE = 4.0
# "exact 1 thread": the exact mode with numba on one thread, for the ratio per core
MODES = ("exact", "exact 1 thread", "fast", "discretize")


# A frame: (organised world cloud H x W x 3 with NaN holes, sensor origin, focal length px)


def rack_frames(n: int) -> list[tuple[np.ndarray, np.ndarray, float]]:
    from octodiff.sim_feeds.camera import render_sequence
    from octodiff.sim_feeds.scene import lab_rack
    from octodiff.sim_feeds.trajectory import ArmSweep

    out = []
    # spread n frames over the 90 s sweep
    for f in render_sequence(lab_rack(0), ArmSweep(), fps=n / 90.0):
        out.append(_world_grid(f.depth, f.intrinsics, f.believed_pose, 1000.0))
        if len(out) == n:
            break
    return out


def wall_frames(n: int) -> list[tuple[np.ndarray, np.ndarray, float]]:
    intr = Intrinsics.kinect_vga()
    rng = np.random.default_rng(0)
    out = []
    for i in range(n):
        depth = (3000 + rng.normal(0, 8, (intr.height, intr.width))).astype(np.uint16)
        pose = np.eye(4)
        pose[:3, :3] = [[0, 0, 1], [-1, 0, 0], [0, -1, 0]]  # optical z along world x
        pose[:3, 3] = [0.0, 0.02 * i, 1.0]
        out.append(_world_grid(depth, intr, pose, 1000.0))
    return out


def kinect_frames() -> list[tuple[np.ndarray, np.ndarray, float]]:
    from octodiff.common.cloud_io import read_cloud

    files = sorted((ROOT / "tests/data/pcl_kinect_sequence").glob("*.pcd"))
    return [(read_cloud(f).points.reshape(480, 640, 3), np.zeros(3), 525.0) for f in files]


def _world_grid(depth, intr, pose, scale):  # type: ignore[no-untyped-def]
    cam = depth_to_points(depth, intr, scale)
    grid = transform_points(cam, pose).reshape(intr.height, intr.width, 3)
    return grid, pose[:3, 3], min(intr.fx, intr.fy)


def _valid(grid):  # type: ignore[no-untyped-def]
    p = grid.reshape(-1, 3)
    return np.ascontiguousarray(p[np.isfinite(p).all(axis=1)])


def _insert(m, frame, mode):  # type: ignore[no-untyped-def]
    grid, o, focal = frame
    if mode == "fast":
        m.insert_organized_cloud(grid, o, MAX_RANGE, focal=focal)
    else:
        m.insert_point_cloud(_valid(grid), o, MAX_RANGE, discretize=mode == "discretize")


def time_ours(frames, res, mode, repeats):  # type: ignore[no-untyped-def]
    threads = nb.get_num_threads()
    if mode == "exact 1 thread":
        nb.set_num_threads(1)
    try:
        return _time_ours(frames, res, mode, repeats)
    finally:
        nb.set_num_threads(threads)


def _time_ours(frames, res, mode, repeats):  # type: ignore[no-untyped-def]
    _insert(OccupancyMap(res), frames[0], mode)  # JIT warm-up
    times = []
    m = OccupancyMap(res)
    for _ in range(repeats):
        m = OccupancyMap(res)
        for fr in frames:
            if mode != "fast":  # input preparation, not timed (OctoMap gets it ready too)
                pts = _valid(fr[0])
                t = time.perf_counter()
                m.insert_point_cloud(pts, fr[1], MAX_RANGE, discretize=mode == "discretize")
            else:
                t = time.perf_counter()
                m.insert_organized_cloud(fr[0], fr[1], MAX_RANGE, focal=fr[2])
            times.append(time.perf_counter() - t)
    return times, m


def time_octomap(frames, res, discretize):  # type: ignore[no-untyped-def]
    tree = ref.new_tree(res)
    times = []
    for grid, o, _ in frames:
        p64 = np.ascontiguousarray(_valid(grid), dtype=np.float64)
        t = time.perf_counter()
        tree.insertPointCloud(p64, np.asarray(o, dtype=np.float64), maxrange=MAX_RANGE,
                              discretize=discretize)
        times.append(time.perf_counter() - t)
    return times, tree


def octomap_leaves(tree):  # type: ignore[no-untyped-def]
    """OctoMap's leaves via its own .ot writer and our reader (fast for large trees)."""
    import tempfile

    from octodiff.common.octomap_io import load_octomap

    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / "t.ot"
        tree.write(str(p).encode())
        return load_octomap(p).leaves


def run(name, frames, res, n_oct, repeats, rows):  # type: ignore[no-untyped-def]
    npts = statistics.median(len(_valid(g)) for g, _, _ in frames)
    sub = frames[:n_oct]
    # Round-robin over the implementations in every repeat, so that a load change on a
    # shared machine hits all of them alike.
    oct_t: list[float] = []
    octd_t: list[float] = []
    times: dict[str, list[float]] = {mode: [] for mode in MODES}
    maps = {}
    for _ in range(repeats):
        t, tree = time_octomap(sub, res, False)
        oct_t += t
        t, tree_d = time_octomap(sub, res, True)
        octd_t += t
        for mode in MODES:
            t, maps[mode] = time_ours(frames, res, mode, 1)
            times[mode] += t
    timed = {mode: (times[mode], maps[mode]) for mode in MODES}
    # agreement with OctoMap's map of the frames both integrated
    L = octomap_leaves(tree)
    agree = {}
    for mode in MODES:
        m = OccupancyMap(res)
        for fr in sub:
            _insert(m, fr, mode)
        agree[mode] = state_agreement(m.leaves(), L).fraction
    agree_d = state_agreement(octomap_leaves(tree_d), L).fraction
    o_ms = statistics.median(oct_t) * 1e3
    for label, t, ag, mem in [
        ("octomap", oct_t, 1.0, tree.memoryUsage()),
        ("octomap discretize", octd_t, agree_d, tree_d.memoryUsage()),
        *[(f"octodiff {mode}", timed[mode][0], agree[mode],
           timed[mode][1].memory_bytes() + timed[mode][1].scratch_bytes())
          for mode in MODES],
    ]:
        ms = statistics.median(t) * 1e3
        rows.append({
            "scene": name, "resolution": res, "impl": label, "frames": len(t),
            "ms_per_frame": round(ms, 1), "points_per_s": round(npts / (ms / 1e3)),
            "speedup_vs_octomap": round(o_ms / ms, 1),
            "agreement_vs_octomap": None if ag is None else round(100 * ag, 3),
            "map_memory_mb": None if mem is None else round(mem / 1e6, 2),
        })
        r = rows[-1]
        print(f"{name:8s} {res:5.2f} {label:20s} {r['ms_per_frame']:9.1f} ms  "
              f"{r['points_per_s']:>11,d} pts/s  x{r['speedup_vs_octomap']:<6} "
              f"agree {r['agreement_vs_octomap']}%  mem {r['map_memory_mb']} MB", flush=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=20, help="synthetic rack frames")
    ap.add_argument("--octomap-frames", type=int, default=4, help="frames OctoMap integrates")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--resolutions", default="0.02,0.05")
    ap.add_argument("--json", type=Path, help="also write the rows here")
    ap.add_argument("--markdown", type=Path, help="also write a markdown table here")
    a = ap.parse_args()
    sets = {
        "rack": rack_frames(a.frames),
        "wall3m": wall_frames(max(a.octomap_frames, 4)),
        "kinect": kinect_frames(),
    }
    rows: list[dict[str, object]] = []
    load_before = os.getloadavg()
    print(f"{'scene':8s} {'res':>5s} {'impl':20s} {'per frame':>12s}")
    for res in (float(r) for r in a.resolutions.split(",")):
        for name, frames in sets.items():
            run(name, frames, res, min(a.octomap_frames, len(frames)), a.repeats, rows)
    if a.json:
        a.json.write_text(json.dumps(rows, indent=1))
    if a.markdown:
        a.markdown.write_text(markdown(rows, a, load_before, os.getloadavg()))


def markdown(rows, args, load_before, load_after):  # type: ignore[no-untyped-def]
    head = (f"`bench/mapping.py --frames {args.frames} --octomap-frames {args.octomap_frames} "
            f"--repeats {args.repeats}`, {time.strftime('%Y-%m-%d')}, {os.cpu_count()} cores "
            f"({nb.get_num_threads()} numba threads), load average {load_before[0]:.2f} before / "
            f"{load_after[0]:.2f} after.\n\n")
    lines = ["| scene | res m | implementation | ms / frame | points / s | x OctoMap | "
             "agreement with OctoMap % | map + scratch MB |", "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        ag = "" if r["agreement_vs_octomap"] is None else f"{r['agreement_vs_octomap']:.3f}"
        mem = "" if r["map_memory_mb"] is None else f"{r['map_memory_mb']:.2f}"
        lines.append(f"| {r['scene']} | {r['resolution']} | {r['impl']} | {r['ms_per_frame']} | "
                     f"{r['points_per_s']:,} | {r['speedup_vs_octomap']} | {ag} | {mem} |")
    return head + "\n".join(lines) + "\n"


if __name__ == "__main__":
    sys.exit(main())
