"""Change detection speed: compare + cluster on a rack and on an aisle, model vs target maps.

    .venv/bin/python bench/compare.py [--repeats 9] [--json]

Both scenes are built synthetically from depth-camera-like scans (a small vectorised box ray
caster, pinhole fan of rays, OccupancyMap.insert_point_cloud), model and target differing by
a few objects (removed, added, moved):

- rack: 1.8 x 0.6 x 1.6 m, 0.02 m cells, 5 shelves with boxes, 6 views from 1 m in front
  (an arm sweep); a box taken, one pushed 0.2 m, one added; search region = the rack.
- aisle: 20 x 5 x 2 m, 0.05 m cells, a rack along each side, pallets on the floor, a robot
  driving down the middle looking left, right and ahead every metre; 3 boxes taken, a pallet
  moved 0.3 m, one gone, a trolley left in the aisle; search region = the aisle.

Each scene runs with ``ratio_window`` 0 (the seed's per-cell test, the default) and 1 (the
3^3-neighbourhood ratio that excuses one-cell surface jitter). ``clusters ex/mi`` counts the
reports of at least 10 cells against the true changes (``truth ex/mi``: rack 2 / 2: the
pushed box's new and old place, the new box, the taken box; aisle 2 / 5: the moved pallet's
new and old place, the trolley, the pallet gone, 3 boxes taken, all visible); the rest are
false alarms from depth noise and discretisation.

It times `detect_changes` on the two OccupancyMaps (leaf extraction from the maps inside the
search region, both comparison directions, clustering, reports): median of ``--repeats`` runs
after a JIT warm-up (and the minimum: on a shared machine the median moves with the load), and
prints it against the targets (<= 20 ms rack, <= 300 ms aisle) and
the seed's figure (< 500 ms per rack cycle, dissertation 4.3.2).
"""

from __future__ import annotations

import argparse
import json
import statistics
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from octodiff.common.change_detection import compare_maps, detect_changes
from octodiff.common.change_report import ChangeReport, ComparisonParams
from octodiff.common.occupancy_map import OccupancyMap

Box = tuple[tuple[float, float, float], tuple[float, float, float]]
F64 = npt.NDArray[np.float64]
SEED_MS = 500.0


# ---------------------------------------------------------------------- a tiny ray caster
def raycast(origin: F64, dirs: F64, boxes: list[Box], max_range: float) -> F64:
    """End points of rays (unit ``dirs``) from ``origin`` at their nearest box hit; rays
    without a hit within ``max_range`` end at ``max_range`` (free space, no hit there: the
    mapper then only clears up to the range)."""
    lo = np.array([b[0] for b in boxes])
    hi = np.array([b[1] for b in boxes])
    near = np.linalg.norm(np.clip(origin, lo, hi) - origin, axis=1) <= max_range * 1.5
    lo, hi = lo[near], hi[near]
    t_best = np.full(len(dirs), np.inf)
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / dirs
        for b_lo, b_hi in zip(lo, hi, strict=True):  # slab test, all rays at once per box
            t1 = (b_lo - origin) * inv
            t2 = (b_hi - origin) * inv
            tn = np.fmax(np.fmax(*np.minimum(t1, t2)[:, :2].T), np.minimum(t1, t2)[:, 2])
            tf = np.fmin(np.fmin(*np.maximum(t1, t2)[:, :2].T), np.maximum(t1, t2)[:, 2])
            hit = (tn <= tf) & (tn > 1e-6) & (tn < t_best)
            t_best[hit] = tn[hit]
    t_end = np.minimum(t_best, max_range * 1.5)
    return np.asarray(origin + dirs * t_end[:, None], dtype=np.float64)


def camera_rays(yaw: float, pitch: float, w: int = 160, h: int = 120,
                hfov: float = 58.0, vfov: float = 45.0) -> F64:
    """Unit ray directions of a pinhole camera looking along (yaw, pitch)."""
    u = np.tan(np.radians(hfov / 2)) * np.linspace(-1, 1, w)
    v = np.tan(np.radians(vfov / 2)) * np.linspace(-1, 1, h)
    uu, vv = np.meshgrid(u, v)
    d = np.stack([np.ones_like(uu), -uu, -vv], -1).reshape(-1, 3)  # x ahead, y left, z up
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    cp, sp, cy, sy = np.cos(pitch), np.sin(pitch), np.cos(yaw), np.sin(yaw)
    rp = np.array([[cp, 0, -sp], [0, 1, 0], [sp, 0, cp]])  # pitch up positive
    ry = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    return np.asarray(d @ (ry @ rp).T)


def build_map(res: float, boxes: list[Box], views: list[tuple[F64, float, float]],
              max_range: float, rng: np.random.Generator, noise: float) -> OccupancyMap:
    m = OccupancyMap(res)
    for origin, yaw, pitch in views:
        d = camera_rays(yaw, pitch)
        pts = raycast(origin, d, boxes, max_range)
        pts += rng.normal(0, noise, pts.shape) * (np.linalg.norm(pts - origin, axis=1)
                                                   [:, None] ** 2)  # depth noise ~ z^2
        m.insert_point_cloud(pts, origin, max_range=max_range)
    return m


def box(c: tuple[float, float, float], s: tuple[float, float, float]) -> Box:
    return ((c[0] - s[0] / 2, c[1] - s[1] / 2, c[2] - s[2] / 2),
            (c[0] + s[0] / 2, c[1] + s[1] / 2, c[2] + s[2] / 2))


# ---------------------------------------------------------------------- scenes
@dataclass
class Scene:
    name: str
    res: float
    region: list[float]
    model: list[Box]
    target: list[Box]
    views: list[tuple[F64, float, float]]
    max_range: float
    target_ms: float
    truth: tuple[int, int]  # true exceeding / missing changes


def rack_structure(x0: float, y0: float, length: float, depth: float, height: float,
                   shelves: list[float]) -> list[Box]:
    out: list[Box] = []
    for dx in (0.02, length - 0.02):
        for dy in (0.02, depth - 0.02):
            out.append(box((x0 + dx, y0 + dy, height / 2), (0.04, 0.04, height)))
    for z in shelves:
        out.append(box((x0 + length / 2, y0 + depth / 2, z + 0.01), (length, depth, 0.02)))
    return out


def rack_scene() -> Scene:
    shelves = [0.0, 0.4, 0.8, 1.2, 1.58]
    frame = rack_structure(0.0, 0.0, 1.8, 0.6, 1.6, shelves)
    rng = np.random.default_rng(3)
    boxes: list[Box] = []
    for z in shelves[:-1]:
        x = 0.08
        while x < 1.6:
            s = (float(rng.uniform(0.15, 0.3)), 0.4, float(rng.uniform(0.12, 0.3)))
            boxes.append(box((x + s[0] / 2, 0.25, z + 0.02 + s[2] / 2), s))
            x += s[0] + float(rng.uniform(0.04, 0.12))
    target = list(boxes)
    removed = target.pop(3)  # a box taken
    (lo, hi) = target[7]  # a box pushed 0.2 m along the shelf
    target[7] = ((lo[0] + 0.2, lo[1], lo[2]), (hi[0] + 0.2, hi[1], hi[2]))
    target.append(box((removed[0][0] + 0.6, 0.25, 1.2 + 0.02 + 0.1), (0.2, 0.4, 0.2)))  # new
    floor = [((-1.0, -2.0, -0.05), (3.0, 1.5, 0.0))]
    back = [((-1.0, 1.0, 0.0), (3.0, 1.05, 2.0))]
    views = [(np.array([x, -1.0, z]), np.pi / 2, np.radians(-25.0 if z < 1 else -5.0))
             for x in (0.3, 0.9, 1.5) for z in (0.7, 1.4)]
    static = frame + floor + back
    return Scene("rack", 0.02, [0.0, 0.0, 0.0, 1.8, 0.6, 1.6], static + boxes, static + target,
                 views, 2.5, 20.0, (2, 2))


def aisle_scene() -> Scene:
    static: list[Box] = [((-1.0, -1.0, -0.1), (21.0, 6.0, 0.0))]  # floor
    shelves = [0.0, 0.5, 1.0, 1.5]
    rng = np.random.default_rng(5)
    boxes: list[Box] = []
    for y0 in (0.0, 4.4):
        for x0 in np.arange(0.0, 20.0, 2.0):
            static += rack_structure(float(x0), y0, 1.95, 0.6, 1.9, shelves)
            for z in shelves[:-1]:
                x = float(x0) + 0.1
                while x < x0 + 1.7:
                    s = (float(rng.uniform(0.2, 0.4)), 0.4, float(rng.uniform(0.15, 0.35)))
                    boxes.append(box((x + s[0] / 2, y0 + 0.3, z + 0.02 + s[2] / 2), s))
                    x += s[0] + float(rng.uniform(0.05, 0.15))
    pallets = [box((x, 2.5 + (0.9 if i % 2 else -0.9), 0.5), (1.2, 0.8, 1.0))
               for i, x in enumerate((3.0, 8.0, 13.0, 17.0))]
    target = list(boxes)
    for i in (10, 40, 95):
        target.pop(i)  # boxes taken
    tp = list(pallets)
    (lo, hi) = tp[1]
    tp[1] = ((lo[0] + 0.3, lo[1], lo[2]), (hi[0] + 0.3, hi[1], hi[2]))  # a pallet moved 0.3 m
    tp.pop(3)  # a pallet gone
    trolley = [box((11.0, 2.5, 0.5), (0.6, 0.4, 1.0))]  # someone left a trolley
    views = [(np.array([x, 2.5, 1.2]), yaw, np.radians(-8.0))
             for x in np.arange(0.5, 20.0, 1.0) for yaw in (np.pi / 2, -np.pi / 2, 0.0)]
    return Scene("aisle", 0.05, [0.0, 0.0, 0.0, 20.0, 5.0, 2.0], static + boxes + pallets,
                 static + target + tp + trolley, views, 4.0, 300.0, (2, 5))


# ---------------------------------------------------------------------- timing
def maps(scene: Scene) -> tuple[OccupancyMap, OccupancyMap]:
    rng = np.random.default_rng(0)
    model = build_map(scene.res, scene.model, scene.views, scene.max_range, rng, 0.001)
    target = build_map(scene.res, scene.target, scene.views, scene.max_range, rng, 0.001)
    return model, target


def run(scene: Scene, model: OccupancyMap, target: OccupancyMap, window: int,
        repeats: int) -> dict[str, object]:
    params = ComparisonParams(search_region=scene.region, min_volume=10 * scene.res**3,
                              ratio_window=window)
    detect_changes(model, target, params)  # JIT warm-up
    times = []
    changes: list[ChangeReport] = []
    for _ in range(repeats):
        r = detect_changes(model, target, params)
        times.append(r.elapsed_ms)
        changes = r.changes
    cells = compare_maps(model, target, params)
    lo, hi = np.array(scene.region[:3]), np.array(scene.region[3:])
    region_cells = int(np.prod(np.round((hi - lo) / scene.res)))
    med = statistics.median(times)
    return {
        "scene": scene.name, "resolution": scene.res, "ratio_window": window,
        "region_m": [round(float(v), 2) for v in (hi - lo)], "region_cells": region_cells,
        "model_leaves": len(model.leaves(lo, hi)), "target_leaves": len(target.leaves(lo, hi)),
        "inconsistent_cells": len(cells),
        "exceeding": sum(c.kind.value == "exceeding" for c in changes),
        "missing": sum(c.kind.value == "missing" for c in changes),
        "truth": list(scene.truth),
        "median_ms": round(med, 2), "min_ms": round(min(times), 2),
        "target_ms": scene.target_ms, "seed_ms": SEED_MS if scene.name == "rack" else None,
        "meets_target": med <= scene.target_ms,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--repeats", type=int, default=9)
    ap.add_argument("--json", action="store_true", help="print one JSON line per scene")
    args = ap.parse_args()
    rows = []
    for scene in (rack_scene(), aisle_scene()):
        model, target = maps(scene)
        for window in (0, 1):
            rows.append(run(scene, model, target, window, args.repeats))
    if args.json:
        for r in rows:
            print(json.dumps(r))
        return
    from rich.console import Console
    from rich.table import Table

    t = Table(title="octodiff compare + cluster (detect_changes on two OccupancyMaps)")
    for col in ("scene", "window", "res m", "region", "leaves model/target",
                "inconsistent cells", "clusters ex/mi", "truth ex/mi", "median ms", "min ms",
                "target ms", "seed ms", "ok"):
        t.add_column(col, justify="right")
    for r in rows:
        t.add_row(
            str(r["scene"]), str(r["ratio_window"]), f"{r['resolution']:.2f}",
            " x ".join(str(v) for v in r["region_m"]) + f" m ({r['region_cells']:,} cells)",  # type: ignore[attr-defined]
            f"{r['model_leaves']:,} / {r['target_leaves']:,}", f"{r['inconsistent_cells']:,}",
            f"{r['exceeding']} / {r['missing']}",
            " / ".join(str(v) for v in r["truth"]),  # type: ignore[attr-defined]
            f"{r['median_ms']:.1f}", f"{r['min_ms']:.1f}",
            f"<= {r['target_ms']:.0f}", "< 500" if r["seed_ms"] else "-",
            "[green]yes[/]" if r["meets_target"] else "[red]NO[/]",
        )
    Console(width=200).print(t)


if __name__ == "__main__":
    main()
