"""Rack registration speed: `estimate_shifts` per comparison cycle, live map vs model map.

    .venv/bin/python bench/shifts.py [--cache DIR] [--points 3] [--repeats 9] [--synthetic]
        [--json]

The case is the supermarket's ``rack-nudged`` situation of seed 0 (what
``octodiff.sim_feeds.situations.drive`` runs): the model map from the base scene (75 VGA
frames at 0.04 m, ``model_map``), the World Model racks from
``fixed_from_worldmodel(world_model_of(base))`` through ``parse_fixed`` (8 racks in 4 rows),
and the live map of the situation's drive at ``--points`` cycles spread over the drive (the
last is the whole drive). The scenario set, the model map and the live snapshots are built
into ``--cache`` (default: a temp dir, thrown away; the first build renders ~150 frames,
a minute or two here) and reused from there on the next run. ``--synthetic`` skips the scene
for a small hand-made case (8 racks of ``tests/test_object_shift.py``'s cuboids, one nudged,
a few seconds).

At every point it times, as median (and minimum: on a shared machine the median moves with
the load) of ``--repeats`` runs after a warm-up:

* ``uncached``: ``estimate_shifts(model, live, boxes, groups=groups)``, each call reading
  the model's cells again (what a caller without a cache pays; the code before
  ``ShiftCache`` paid more, see docs/performance.md);
* ``cached``: the same with ``cache=ShiftCache()`` kept for the run, as the comparator and
  ``drive`` keep it (the one-off time of making its model side is printed apart);

on the live map as an ``OccupancyMap`` (``drive``) and as a ``LeafSet`` (the comparator's
replica), checks that both paths give the same shifts, and prints ms per cycle and the ratio.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import statistics
import sys
import tempfile
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from octodiff.common.leaves import LeafSet
from octodiff.common.object_shift import Box, ObjectShift, ShiftCache, estimate_shifts, parse_fixed
from octodiff.common.occupancy_map import OccupancyMap

MapLike = OccupancyMap | LeafSet
SITUATION = "rack-nudged"


# ------------------------------------------------------------------------------ the cases


def _save_leaves(path: Path, lv: LeafSet) -> None:
    tmp = path.with_suffix(".tmp.npz")
    np.savez(tmp, resolution=lv.resolution, keys=lv.keys, depth=lv.depth, log_odds=lv.log_odds)
    tmp.replace(path)


def _load_leaves(path: Path) -> LeafSet:
    with np.load(path) as z:
        return LeafSet(float(z["resolution"]), z["keys"], z["depth"], z["log_odds"])


def scene_case(cache: Path, points: int, say: Callable[[str], None]
               ) -> tuple[OccupancyMap, list[tuple[str, OccupancyMap]], dict[str, Box],
                          dict[str, str]]:
    """Model map, live maps at ``points`` cycles of the drive, boxes and groups of the
    rack-nudged situation (seed 0), built into ``cache`` or read back from it."""
    from octodiff.common.worldmodel_regions import fixed_from_worldmodel
    from octodiff.sim_feeds.scenarios import open_set
    from octodiff.sim_feeds.situations import SituationConfig, _frames, model_map
    from octodiff.sim_feeds.world_model import world_model_of

    say("scenario set")
    sset = open_set("supermarket", cache, seed=0)
    cfg = SituationConfig(seed=0)
    pair = next((p for p in sset.pairs if str(p.situation) == SITUATION), None)
    if pair is None:
        raise SystemExit(f"no {SITUATION!r} situation in the supermarket set")
    sensor = sset.sensor_for(pair)
    say("model map")
    model, _ = model_map(sset.scenes[pair.model], sensor, cfg, cache / "maps", pair.model)
    boxes, groups = parse_fixed(fixed_from_worldmodel(world_model_of(sset.scenes[pair.model])))
    # the cycles to time: evenly over the drive, the last one at its end
    ncyc = -(-cfg.frames // cfg.cycle_frames)
    at = sorted({max(1, round(ncyc * (i + 1) / points)) for i in range(points)})
    key = hashlib.sha1(json.dumps({
        "scene": sset.scenes[pair.target].model_dump(mode="json"),
        "sensor": sensor.model_dump(mode="json"), "cfg": cfg.model_dump(mode="json"),
        "at": at}, sort_keys=True).encode()).hexdigest()[:12]
    files = [cache / "maps" / f"shifts-live-{key}-{c}.npz" for c in at]
    if not all(f.is_file() for f in files):
        say(f"driving ({cfg.frames} frames, snapshots at cycles {at})")
        live = OccupancyMap(cfg.resolution)
        cycle = 0
        for f in _frames(sset.scenes[pair.target], sensor, cfg, cfg.frames, pair.target):
            live.insert_depth_image(f.depth, f.intrinsics, f.believed_pose,
                                    max_range=cfg.max_range, fast=True)
            if (f.index + 1) % cfg.cycle_frames and f.index != cfg.frames - 1:
                continue
            cycle += 1
            if cycle in at:
                _save_leaves(files[at.index(cycle)], live.to_leaves())
    lives = [(f"cycle {c}/{ncyc}", OccupancyMap.from_leaves(_load_leaves(f)))
             for c, f in zip(at, files, strict=True)]
    return model, lives, boxes, groups


def synthetic_case() -> tuple[LeafSet, list[tuple[str, LeafSet]], dict[str, Box],
                              dict[str, str]]:
    """8 racks in 2 rows of ``tests/test_object_shift.py``'s cuboids, a 2 cm calibration
    offset on all, one nudged 4 cm; the live map full and with only its lower half seen."""
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))
    from test_object_shift import X0, Y0, cells_of, floor_cells, leafset, rack_box, rack_cuboids

    model_k, live_k, boxes, groups = [], [], {}, {}
    for i in range(8):
        x, y = X0 + 1.4 * (i % 4), Y0 + 3.0 * (i // 4)
        parts = rack_cuboids(x, y, seed=20 + i)
        move = (0.02 - (0.04 if i == 2 else 0.0), -0.01, 0.0)
        model_k.append(cells_of(parts))
        live_k.append(cells_of(parts, move))
        oid = f"rack-{i + 1}"
        boxes[oid] = parse_fixed({oid: rack_box(x, y)})[0][oid]
        groups[oid] = f"row:{i // 4}"
    floor = floor_cells((-0.5, -0.5), (6.0, 4.5))
    model = leafset(np.unique(np.concatenate([*model_k, floor]), axis=0))
    full = np.unique(np.concatenate([*live_k, floor]), axis=0)
    from octodiff.common.octree_keys import KEY_OFFSET
    lower = full[full[:, 2] < KEY_OFFSET + 25]
    return model, [("lower half", leafset(lower)), ("full", leafset(full))], boxes, groups


# ------------------------------------------------------------------------------ timing


def _median_ms(fn: Callable[[], object], repeats: int) -> tuple[float, float]:
    fn()  # warm-up (JIT, caches of the maps)
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        ts.append(1e3 * (time.perf_counter() - t0))
    return statistics.median(ts), min(ts)


def _key(s: list[ObjectShift]) -> list[tuple[Any, ...]]:
    return [(x.object_id, x.delta, x.points, x.quality, x.reference) for x in s]


def run(model: MapLike, lives: list[tuple[str, MapLike]], boxes: Mapping[str, Box],
        groups: Mapping[str, str], repeats: int) -> list[dict[str, Any]]:
    ShiftCache().prepare(model, boxes)  # warm-up (JIT)
    cache = ShiftCache()
    t0 = time.perf_counter()
    cache.prepare(model, boxes)
    build_ms = 1e3 * (time.perf_counter() - t0)
    rows = []
    for name, live in lives:
        targets: list[tuple[str, MapLike]] = [("leaves", live)]
        if isinstance(live, OccupancyMap):
            targets = [("map", live), ("leaves", live.to_leaves())]
        for kind, tgt in targets:
            a = estimate_shifts(model, tgt, boxes, groups=groups)
            b = estimate_shifts(model, tgt, boxes, groups=groups, cache=cache)
            if _key(a) != _key(b):
                raise SystemExit(f"{name} ({kind}): cached shifts differ:\n{a}\n{b}")
            unc, unc_min = _median_ms(lambda t=tgt: estimate_shifts(
                model, t, boxes, groups=groups), repeats)
            cac, cac_min = _median_ms(lambda t=tgt: estimate_shifts(
                model, t, boxes, groups=groups, cache=cache), repeats)
            rows.append({"point": name, "target": kind, "estimated": len(a),
                         "uncached_ms": round(unc, 2), "uncached_min_ms": round(unc_min, 2),
                         "cached_ms": round(cac, 2), "cached_min_ms": round(cac_min, 2),
                         "ratio": round(unc / cac, 2), "build_ms": round(build_ms, 1)})
    if cache.builds != 1:
        raise SystemExit(f"the cache was made {cache.builds} times, not once")
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=(__doc__ or "").split("\n\n")[0])
    ap.add_argument("--cache", type=Path, default=None,
                    help="folder for the scenario set, model map and live snapshots "
                         "(default: a temp dir, removed at the end)")
    ap.add_argument("--points", type=int, default=3, help="cycles of the drive timed")
    ap.add_argument("--repeats", type=int, default=9, help="timed runs per point")
    ap.add_argument("--synthetic", action="store_true", help="the small hand-made case")
    ap.add_argument("--json", action="store_true", help="one JSON line per row")
    a = ap.parse_args(argv)
    if a.points < 1 or a.repeats < 1:
        ap.error("--points and --repeats must be at least 1")

    def say(s: str) -> None:
        print(f"[shifts] {s}", file=sys.stderr, flush=True)

    if a.synthetic:
        model, lives, boxes, groups = synthetic_case()
        rows = run(model, list(lives), boxes, groups, a.repeats)
    elif a.cache is not None:
        a.cache.mkdir(parents=True, exist_ok=True)
        model2, lives2, boxes, groups = scene_case(a.cache, a.points, say)
        rows = run(model2, list(lives2), boxes, groups, a.repeats)
    else:
        with tempfile.TemporaryDirectory(prefix="octodiff-shifts-") as d:
            model2, lives2, boxes, groups = scene_case(Path(d), a.points, say)
            rows = run(model2, list(lives2), boxes, groups, a.repeats)
    load = os.getloadavg()[0]
    if a.json:
        for r in rows:
            print(json.dumps({**r, "racks": len(boxes), "load": round(load, 2)}))
        return 0
    print(f"{len(boxes)} racks, {a.repeats} repeats, load {load:.2f} on {os.cpu_count()} cores; "
          f"model side made once in {rows[0]['build_ms']:.1f} ms")
    print(f"{'point':<16} {'target':<7} {'est':>3}  {'uncached ms':>15}  {'cached ms':>15}  "
          f"{'ratio':>5}")
    for r in rows:
        print(f"{r['point']:<16} {r['target']:<7} {r['estimated']:>3}  "
              f"{r['uncached_ms']:>7.2f} ({r['uncached_min_ms']:>5.2f})  "
              f"{r['cached_ms']:>7.2f} ({r['cached_min_ms']:>5.2f})  {r['ratio']:>5.2f}")
    print("ms: median (min) per estimate_shifts call")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
