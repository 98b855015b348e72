"""The seed's evaluation protocol, end to end (dissertation 4.3.5, MISSION rows 9 and 15).

For a :class:`~.scenarios.ScenarioSet`: build an occupancy map of every scene from a noisy
rendered sweep (cached as ``.bt`` in the output folder), run a change detector on every
ordered (model, target) pair over a grid of thresholds (occupation ratio x cluster volume),
count TP / FP / TN / FN per class (exceeding, missing) against the ground truth, and give
TPR / FPR per grid point, ROC curves and the best operating point, beside the seed's figures.

Detector interface
------------------
``Detector = Callable[[OccupancyMap, OccupancyMap, DetectorParams], list[DetectedChange]]``.
Two implementations:

* ``"real"``: :func:`octodiff.common.change_detection.detect_changes` (the project's detector),
  via :func:`real_detector`;
* ``"baseline"``: :func:`baseline_detector`, a minimal voxel diff written here so the protocol
  runs without it: per finest cell, exceeding = target occupied, the model's cell known free
  and the model's occupation ratio (occupied / known cells in the ``ratio_window``
  neighbourhood) at most the threshold; missing = the same with the roles swapped; unknown on
  either side is ignored; 26-connected clustering; the volume filter is applied afterwards.

``"auto"`` (:data:`DEFAULT_DETECTOR`) takes the real one when it imports, else the baseline.

Counting conventions (seed Tables 7 and 8)
-----------------------------------------
Per pair and per class ``c`` (exceeding or missing):

* *positives*: the pair's truth entries of status ``c`` (a shifted box is a missing entry at
  its old place and an exceeding one at its new place; see ``scenarios``); *negatives*: the
  unmoved and transient entries. Entries the sensor cannot see (``visible_px`` below the set's
  ``min_visible_px``) and ``carried`` ones are excluded from both.
* A reported cluster of kind ``c`` **matches** an entry when its centre lies inside one of the
  entry's boxes grown by ``match_margin`` (5 cm). It is assigned to one entry: a matching
  positive of class ``c`` if there is one (the nearest by distance from the centre to the box,
  then the smallest box), else a matching negative, else an excluded entry.
* **TP** = positives with at least one cluster assigned, **FN** = the other positives.
  More clusters on one positive are counted as ``duplicates``, not as FP (the seed counted
  objects).
* **FP** = ``fp_objects`` + ``fp_stray``: negatives with a cluster assigned (an unmoved object
  flagged as changed, counted once per object), plus clusters that match no entry of the
  right class, no negative and no excluded entry (counted per cluster: noise, rack structure,
  a cluster of the wrong kind on a changed box). Clusters assigned to excluded entries are
  ``ignored``.
* **TN** = negatives with no cluster assigned (the seed: "an unmoved object not flagged").

So ``FP + TN`` = negatives + stray clusters and FPR = FP / (FP + TN) lies in [0, 1]: a flagged
unmoved object moves one count from TN to FP, and every stray cluster adds to both. (The seed's
33.3 % with only 14 unmoved objects over its 20 pairs cannot be FP and TN over the unmoved
objects alone either, so its FP also counted clusters that were not on any object.)
TPR = TP / (TP + FN). Counts are summed over all pairs before the rates are taken, as the seed
did. The best operating point maximises Youden's J = TPR - FPR (ties: lower FPR, then higher
TPR, then grid order), per class and jointly (sum of both J, one parameter set for both, as the
seed reported).

Threshold semantics: a cell is inconsistent when the other map's occupation ratio is **at most**
the grid's occupation threshold (the seed's best point used 0 %, which only detects anything as
"ratio <= 0"); the real detector's strict ``<`` is given ``threshold + 1e-6``. Clusters are kept
when their volume is at least the volume threshold (the real detector's ``min_volume``).
"""

from __future__ import annotations

import hashlib
import json
import time
import zlib
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numba as nb
import numpy as np
import numpy.typing as npt
from pydantic import BaseModel, ConfigDict, Field

from octodiff.common.camera import Intrinsics
from octodiff.common.occupancy_map import OccupancyMap
from octodiff.common.octree_keys import KEY_OFFSET, MAX_KEY
from octodiff.sim_feeds.camera import NoiseConfig, PoseErrorConfig, render_sequence
from octodiff.sim_feeds.scenarios import (
    NEGATIVE,
    ScenarioSet,
    SensorSpec,
    Status,
    TruthEntry,
)
from octodiff.sim_feeds.scene import Scene

F64 = npt.NDArray[np.float64]
Box6 = tuple[float, float, float, float, float, float]
KINDS = ("exceeding", "missing")

DEFAULT_RATIOS = (0.0, 0.1, 0.2)
DEFAULT_VOLUMES = (0.0001, 0.0005, 0.001, 0.002, 0.004)

#: The seed's best operating points (dissertation 4.3.5, Figures 39-40).
SEED_RESULT: dict[str, dict[str, float]] = {
    "exceeding": {"tpr": 0.881, "fpr": 0.333, "occupation_ratio": 0.0, "min_volume": 0.001},
    "missing": {"tpr": 0.878, "fpr": 0.333, "occupation_ratio": 0.0, "min_volume": 0.001},
}

#: Which detector ``"auto"`` means. Switch to "baseline" to force the built-in voxel diff.
DEFAULT_DETECTOR = "auto"

MAP_CACHE_VERSION = 1


# --------------------------------------------------------------------------------------------
# Detector interface
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class DetectedChange:
    kind: str  # "exceeding" | "missing"
    center: tuple[float, float, float]
    bbox_min: tuple[float, float, float]
    bbox_max: tuple[float, float, float]
    volume: float


@dataclass(frozen=True)
class DetectorParams:
    """One grid point. ``occupation_ratio`` applies to both classes (as in the seed's grid);
    ``min_volume`` drops smaller clusters; ``search_region`` is ``[xmin..zmax]`` or None."""

    occupation_ratio: float = 0.0
    min_volume: float = 0.0
    search_region: Box6 | None = None
    ratio_window: int = 1
    neck_ratio: float | None = None  # None: the detector's default
    min_thickness: float | None = None


Detector = Callable[[OccupancyMap, OccupancyMap, DetectorParams], list[DetectedChange]]


def _t3(a: Iterable[float]) -> tuple[float, float, float]:
    x, y, z = (float(v) for v in a)
    return (x, y, z)


def real_detector(
    model: OccupancyMap, target: OccupancyMap, p: DetectorParams
) -> list[DetectedChange]:
    """Adapter to :func:`octodiff.common.change_detection.detect_changes`."""
    from octodiff.common.change_detection import detect_changes
    from octodiff.common.change_report import ComparisonParams
    from octodiff.common.regions import SearchRegion

    thr = min(p.occupation_ratio + 1e-6, 1.0)  # "ratio <= threshold" (see module doc)
    cp = ComparisonParams(
        exceeding_ratio=thr,
        missing_ratio=thr,
        min_volume=p.min_volume,
        search_region=(
            SearchRegion.model_validate(list(p.search_region)) if p.search_region else None
        ),
        ratio_window=p.ratio_window,
        neck_ratio=p.neck_ratio,
        min_thickness=p.min_thickness,
    )
    res = detect_changes(model, target, cp)
    return [
        DetectedChange(str(c.kind.value), _t3(c.center), _t3(c.bbox_min), _t3(c.bbox_max),
                       float(c.volume))  # fmt: skip
        for c in res.changes
    ]


def default_detections(
    model: OccupancyMap, target: OccupancyMap, search_region: Box6 | None = None
) -> list[DetectedChange]:
    """The real detector at its default `ComparisonParams` (only the search region set)."""
    from octodiff.common.change_detection import detect_changes
    from octodiff.common.change_report import ComparisonParams
    from octodiff.common.regions import SearchRegion

    cp = ComparisonParams(search_region=(
        SearchRegion.model_validate(list(search_region)) if search_region else None))
    return [
        DetectedChange(str(c.kind.value), _t3(c.center), _t3(c.bbox_min), _t3(c.bbox_max),
                       float(c.volume))  # fmt: skip
        for c in detect_changes(model, target, cp).changes
    ]


@nb.njit(cache=True)
def _raster(keys, depth, occ, k0, dims, out):  # type: ignore[no-untyped-def]  # pragma: no cover
    """Paint leaves (min-corner keys, depth, occupied flag) into a dense grid of
    ``out[i, j, k]`` = 0 unknown, 1 free, 2 occupied, whose cell (0, 0, 0) is key ``k0``."""
    for n in range(keys.shape[0]):
        size = 1 << (16 - depth[n])
        lo0 = max(int(keys[n, 0]) - k0[0], 0)
        lo1 = max(int(keys[n, 1]) - k0[1], 0)
        lo2 = max(int(keys[n, 2]) - k0[2], 0)
        hi0 = min(int(keys[n, 0]) + size - k0[0], dims[0])
        hi1 = min(int(keys[n, 1]) + size - k0[1], dims[1])
        hi2 = min(int(keys[n, 2]) + size - k0[2], dims[2])
        v = 2 if occ[n] else 1
        for i in range(lo0, hi0):
            for j in range(lo1, hi1):
                for k in range(lo2, hi2):
                    out[i, j, k] = v


@nb.njit(cache=True)
def _label26(mask):  # type: ignore[no-untyped-def]  # pragma: no cover
    """26-connected components of a boolean grid: labels (-1 outside) and, per component,
    cell count, coordinate sums and index bounds."""
    nx, ny, nz = mask.shape
    lab = np.full(mask.shape, -1, dtype=np.int32)
    stack = np.empty((mask.sum() + 1, 3), dtype=np.int64)
    counts = []
    sums = []
    los = []
    his = []
    cur = 0
    for i0 in range(nx):
        for j0 in range(ny):
            for k0 in range(nz):
                if not mask[i0, j0, k0] or lab[i0, j0, k0] >= 0:
                    continue
                top = 0
                stack[0, 0], stack[0, 1], stack[0, 2] = i0, j0, k0
                lab[i0, j0, k0] = cur
                cnt = 0
                s = np.zeros(3)
                lo = np.array([i0, j0, k0])
                hi = np.array([i0, j0, k0])
                top = 1
                while top > 0:
                    top -= 1
                    i, j, k = stack[top, 0], stack[top, 1], stack[top, 2]
                    cnt += 1
                    s[0] += i
                    s[1] += j
                    s[2] += k
                    lo[0] = min(lo[0], i)
                    lo[1] = min(lo[1], j)
                    lo[2] = min(lo[2], k)
                    hi[0] = max(hi[0], i)
                    hi[1] = max(hi[1], j)
                    hi[2] = max(hi[2], k)
                    for di in range(-1, 2):
                        a = i + di
                        if a < 0 or a >= nx:
                            continue
                        for dj in range(-1, 2):
                            b = j + dj
                            if b < 0 or b >= ny:
                                continue
                            for dk in range(-1, 2):
                                c = k + dk
                                if c < 0 or c >= nz:
                                    continue
                                if mask[a, b, c] and lab[a, b, c] < 0:
                                    lab[a, b, c] = cur
                                    stack[top, 0], stack[top, 1], stack[top, 2] = a, b, c
                                    top += 1
                counts.append(cnt)
                sums.append(s)
                los.append(lo)
                his.append(hi)
                cur += 1
    n = len(counts)
    c_out = np.zeros(n, dtype=np.int64)
    s_out = np.zeros((n, 3))
    lo_out = np.zeros((n, 3), dtype=np.int64)
    hi_out = np.zeros((n, 3), dtype=np.int64)
    for q in range(n):
        c_out[q] = counts[q]
        s_out[q] = sums[q]
        lo_out[q] = los[q]
        hi_out[q] = his[q]
    return lab, c_out, s_out, lo_out, hi_out


def _box_sum(a: npt.NDArray[np.int32], w: int) -> npt.NDArray[np.int32]:
    """Sum over the (2w+1)^3 window around each cell (zero outside), via an integral image."""
    if w == 0:
        return a
    p = np.pad(a, w).cumsum(0).cumsum(1).cumsum(2)
    p = np.pad(p, ((1, 0), (1, 0), (1, 0)))
    n = 2 * w + 1
    x, y, z = a.shape
    out: npt.NDArray[np.int32] = (
        p[n:n + x, n:n + y, n:n + z] - p[:x, n:n + y, n:n + z] - p[n:n + x, :y, n:n + z]
        - p[n:n + x, n:n + y, :z] + p[:x, :y, n:n + z] + p[:x, n:n + y, :z]
        + p[n:n + x, :y, :z] - p[:x, :y, :z]
    )  # fmt: skip
    return out


def _grid(m: OccupancyMap, k0: npt.NDArray[np.int64], dims: npt.NDArray[np.int64]
          ) -> npt.NDArray[np.int8]:  # fmt: skip
    res = m.resolution
    lo = (k0 - KEY_OFFSET) * res + 1e-6 * res
    hi = (k0 + dims - KEY_OFFSET) * res - 1e-6 * res
    leaves = m.leaves(lo, hi)
    out = np.zeros(tuple(int(d) for d in dims), dtype=np.int8)
    if len(leaves):
        occ = m.is_occupied(leaves.log_odds)
        _raster(np.ascontiguousarray(leaves.keys), np.ascontiguousarray(leaves.depth), occ,
                k0.astype(np.int64), dims.astype(np.int64), out)  # fmt: skip
    return out


def baseline_detector(
    model: OccupancyMap, target: OccupancyMap, p: DetectorParams
) -> list[DetectedChange]:
    """The built-in voxel diff (see the module doc). Cells are those whose centre lies in the
    search region (default: the overlap of the two maps' bounds)."""
    res = model.resolution
    if abs(target.resolution - res) > 1e-9:
        raise ValueError(f"resolutions differ: {res} vs {target.resolution}")
    if p.search_region is not None:
        lo = np.asarray(p.search_region[:3], dtype=np.float64)
        hi = np.asarray(p.search_region[3:], dtype=np.float64)
    else:
        bm, bt = model.bounds(), target.bounds()
        if bm is None or bt is None:
            return []
        lo, hi = np.maximum(bm[0], bt[0]), np.minimum(bm[1], bt[1])
    kmin = np.clip(np.ceil(lo / res - 0.5) + KEY_OFFSET, 0, MAX_KEY).astype(np.int64)
    kmax = np.clip(np.floor(hi / res - 0.5) + KEY_OFFSET, 0, MAX_KEY).astype(np.int64)
    if np.any(kmin > kmax):
        return []
    w = int(p.ratio_window)
    k0 = kmin - w
    dims = kmax - kmin + 1 + 2 * w
    gm, gt = _grid(model, k0, dims), _grid(target, k0, dims)
    inner = (slice(w, w + int(dims[0]) - 2 * w), slice(w, w + int(dims[1]) - 2 * w),
             slice(w, w + int(dims[2]) - 2 * w))  # fmt: skip
    out: list[DetectedChange] = []
    for kind, this, other in (("exceeding", gt, gm), ("missing", gm, gt)):
        known = _box_sum((other > 0).astype(np.int32), w)[inner]
        occ = _box_sum((other == 2).astype(np.int32), w)[inner]
        # occupied here, known free there; the window ratio can only excuse a cell
        mask = (this[inner] == 2) & (other[inner] == 1)
        mask &= occ <= p.occupation_ratio * known + 1e-9
        if not mask.any():
            continue
        _, cnt, sums, ilo, ihi = _label26(mask)
        base = (kmin - KEY_OFFSET).astype(np.float64) * res
        for q in range(cnt.shape[0]):
            vol = float(cnt[q]) * res**3
            if vol < p.min_volume * (1 - 1e-9):
                continue
            c = base + (sums[q] / cnt[q] + 0.5) * res
            out.append(DetectedChange(kind, _t3(c), _t3(base + ilo[q] * res),
                                      _t3(base + (ihi[q] + 1) * res), vol))  # fmt: skip
    return out


def real_available() -> bool:
    try:
        from octodiff.common.change_detection import detect_changes  # noqa: F401
        from octodiff.common.change_report import ComparisonParams  # noqa: F401
    except Exception:
        return False
    return True


def get_detector(name: str = DEFAULT_DETECTOR) -> tuple[str, Detector]:
    """``(label, detector)`` for ``"auto"``, ``"real"`` or ``"baseline"``."""
    if name == "auto":
        name = "real" if real_available() else "baseline"
    if name == "real":
        if not real_available():
            raise RuntimeError("octodiff.common.change_detection is not importable")
        return "real (octodiff.common.change_detection.detect_changes)", real_detector
    if name == "baseline":
        return "baseline (sim_feeds.evaluation.baseline_detector)", baseline_detector
    raise ValueError(f"unknown detector {name!r}: auto, real or baseline")


# --------------------------------------------------------------------------------------------
# Scoring
# --------------------------------------------------------------------------------------------


@dataclass
class ClassCounts:
    tp: int = 0
    fp: int = 0
    tn: int = 0
    fn: int = 0
    fp_objects: int = 0
    fp_stray: int = 0
    duplicates: int = 0
    ignored: int = 0

    def add(self, o: ClassCounts) -> None:
        for k in self.__dataclass_fields__:
            setattr(self, k, getattr(self, k) + getattr(o, k))

    @property
    def tpr(self) -> float | None:
        return self.tp / (self.tp + self.fn) if self.tp + self.fn else None

    @property
    def fpr(self) -> float | None:
        return self.fp / (self.fp + self.tn) if self.fp + self.tn else None

    def as_dict(self) -> dict[str, Any]:
        d: dict[str, Any] = {k: getattr(self, k) for k in self.__dataclass_fields__}
        d["tpr"] = self.tpr
        d["fpr"] = self.fpr
        return d


@dataclass
class PairScore:
    counts: ClassCounts
    detected: list[str] = field(default_factory=list)  # positive ids found
    flagged: list[str] = field(default_factory=list)  # negative ids flagged


def _dist_to_boxes(c: F64, e: TruthEntry) -> tuple[float, float]:
    lo, hi = e.arrays()
    d = np.linalg.norm(np.maximum(np.maximum(lo - c, c - hi), 0.0), axis=1)
    vol = np.prod(hi - lo, axis=1)
    k = int(np.argmin(d))
    return float(d[k]), float(vol[k])


def score_class(
    truth: Sequence[TruthEntry],
    detections: Sequence[DetectedChange],
    kind: str,
    margin: float = 0.05,
    min_visible_px: int = 0,
) -> PairScore:
    """TP / FP / TN / FN of one class for one pair (rules in the module doc)."""
    status = Status(kind)
    pos = [e for e in truth if e.status == status and e.observable(min_visible_px)]
    neg = [e for e in truth if e.status in NEGATIVE and e.observable(min_visible_px)]
    scored = {id(e) for e in pos} | {id(e) for e in neg}
    excluded = [e for e in truth if id(e) not in scored
                and (e.status == Status.CARRIED or not e.observable(min_visible_px)
                     or e.status == status)]  # fmt: skip
    hit_pos: dict[int, int] = {}
    hit_neg: dict[int, int] = {}
    stray = ignored = 0

    def best(c: F64, group: list[TruthEntry]) -> TruthEntry | None:
        found: list[tuple[float, float, int, TruthEntry]] = []
        for e in group:
            lo, hi = e.arrays(margin)
            if np.any(np.all((c >= lo) & (c <= hi), axis=1)):
                found.append((*_dist_to_boxes(c, e), len(found), e))
        return min(found, key=lambda t: t[:3])[3] if found else None

    for det in detections:
        if det.kind != kind:
            continue
        c = np.asarray(det.center, dtype=np.float64)
        e = best(c, pos)
        if e is not None:
            hit_pos[id(e)] = hit_pos.get(id(e), 0) + 1
            continue
        e = best(c, neg)
        if e is not None:
            hit_neg[id(e)] = hit_neg.get(id(e), 0) + 1
            continue
        if best(c, excluded) is not None:
            ignored += 1
        else:
            stray += 1
    tp = len(hit_pos)
    fpo = len(hit_neg)
    counts = ClassCounts(
        tp=tp, fn=len(pos) - tp, fp_objects=fpo, fp_stray=stray, fp=fpo + stray,
        tn=len(neg) - fpo, duplicates=sum(hit_pos.values()) - tp, ignored=ignored,
    )  # fmt: skip
    return PairScore(
        counts,
        detected=[e.id for e in pos if id(e) in hit_pos],
        flagged=[e.id for e in neg if id(e) in hit_neg],
    )


def filter_volume(dets: Sequence[DetectedChange], min_volume: float) -> list[DetectedChange]:
    """Clusters with volume >= ``min_volume`` (relative tolerance 1e-9 for sums of cells)."""
    return [d for d in dets if d.volume >= min_volume * (1 - 1e-9)]


def _youden(c: ClassCounts) -> float:
    return (c.tpr or 0.0) - (c.fpr or 0.0)


def best_point(grid: Sequence[dict[str, Any]], kinds: Sequence[str] = KINDS) -> int:
    """Index of the grid point with the largest sum over ``kinds`` of TPR - FPR (ties: lower
    summed FPR, then higher summed TPR, then the earlier point)."""

    def key(i: int) -> tuple[float, float, float, int]:
        g = grid[i]
        tpr = sum(g[k]["tpr"] or 0.0 for k in kinds)
        fpr = sum(g[k]["fpr"] or 0.0 for k in kinds)
        return (round(tpr - fpr, 12), round(-fpr, 12), round(tpr, 12), -i)

    if not grid:
        raise ValueError("empty grid")
    return max(range(len(grid)), key=key)


# --------------------------------------------------------------------------------------------
# Map building
# --------------------------------------------------------------------------------------------


class EvalConfig(BaseModel):
    """How maps are built and which grid is evaluated."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    resolution: float = Field(default=0.02, gt=0)
    frames: int = Field(default=75, ge=1, description="frames rendered over the whole trajectory")
    ratios: tuple[float, ...] = DEFAULT_RATIOS
    volumes: tuple[float, ...] = DEFAULT_VOLUMES
    ratio_window: int = Field(default=1, ge=0, le=3)
    max_range: float = Field(default=4.0, gt=0)
    intrinsics: Literal["vga", "qvga"] = Field(default="vga", description="640x480 or 320x240")
    noise: bool = True
    pose_error: bool = True
    calibration: Literal["shared", "per-scene"] = Field(
        default="per-scene",
        description="shared: one hand-eye calibration error for every recording (one robot, "
        "as in the seed); per-scene: a new one per recording (camera remounted)",
    )  # fmt: skip
    seed: int = 0
    detector: str = DEFAULT_DETECTOR
    match_margin: float | None = Field(default=None, ge=0, description="None: the set's")
    min_visible_px: int | None = Field(default=None, ge=0, description="None: the set's")

    def intrinsics_obj(self) -> Intrinsics:
        return Intrinsics.kinect_vga() if self.intrinsics == "vga" else Intrinsics.kinect_qvga()

    def noise_for(self, scene_name: str) -> NoiseConfig:
        s = (zlib.crc32(scene_name.encode()) + 7919 * self.seed) % (2**31)
        return NoiseConfig(seed=s) if self.noise else NoiseConfig.ideal(seed=s)

    def pose_error_cfg(self, scene_name: str = "") -> PoseErrorConfig:
        if not self.pose_error:
            return PoseErrorConfig.none()
        if self.calibration == "shared":  # one robot, one calibration for every recording
            return PoseErrorConfig(seed=self.seed)
        return PoseErrorConfig(seed=(zlib.crc32(scene_name.encode()) + self.seed) % 2**31)


def build_map(scene: Scene, sensor: SensorSpec, cfg: EvalConfig, name: str | None = None
              ) -> OccupancyMap:  # fmt: skip
    """Render ``cfg.frames`` noisy frames evenly over the sensor's trajectory and insert them
    (fast mode) at the poses the robot believes."""
    traj = sensor.make(scene)
    duration = float(traj.duration)
    m = OccupancyMap(cfg.resolution)
    frames = render_sequence(
        scene, traj, cfg.intrinsics_obj(), cfg.noise_for(name or scene.name),
        fps=cfg.frames / duration, duration=duration,
        pose_error=cfg.pose_error_cfg(name or scene.name),
    )  # fmt: skip
    for f in frames:
        m.insert_depth_image(f.depth, f.intrinsics, f.believed_pose, max_range=cfg.max_range,
                             fast=True)  # fmt: skip
    return m


def map_cache_key(scene: Scene, sensor: SensorSpec, cfg: EvalConfig, name: str) -> str:
    d = {
        "v": MAP_CACHE_VERSION,
        "scene": scene.model_dump(mode="json"),
        "name": name,
        "sensor": sensor.model_dump(mode="json"),
        "cfg": cfg.model_dump(
            mode="json", include={"resolution", "frames", "max_range", "intrinsics", "noise",
                                  "pose_error", "calibration", "seed"},
        ),  # fmt: skip
    }
    return hashlib.sha1(json.dumps(d, sort_keys=True).encode()).hexdigest()[:12]


def cached_map(
    scene: Scene, sensor: SensorSpec, cfg: EvalConfig, cache_dir: Path, name: str
) -> tuple[OccupancyMap, dict[str, Any]]:
    """The scene's map from ``cache_dir`` if built before with the same inputs, else built and
    saved there (``.bt``). Always returned as loaded from the file, so a first run and a rerun
    compare the same maps."""
    cache_dir.mkdir(parents=True, exist_ok=True)
    key = map_cache_key(scene, sensor, cfg, name)
    path = cache_dir / f"{name}-{key}.bt"
    t0 = time.perf_counter()
    cached = path.is_file()
    if not cached:
        m = build_map(scene, sensor, cfg, name)
        tmp = path.with_suffix(".tmp.bt")
        m.save(tmp)
        tmp.replace(path)
    m = OccupancyMap.load(path)
    info = {"file": str(path), "cached": cached, "seconds": round(time.perf_counter() - t0, 3),
            "leaves": len(m.leaves())}  # fmt: skip
    return m, info


# --------------------------------------------------------------------------------------------
# The protocol
# --------------------------------------------------------------------------------------------

ProgressFn = Callable[[str], None]


def _round(v: float | None, nd: int = 4) -> float | None:
    return None if v is None else round(v, nd)


def evaluate(
    sset: ScenarioSet,
    out_dir: str | Path,
    cfg: EvalConfig | None = None,
    detector: Detector | None = None,
    detector_label: str | None = None,
    progress: ProgressFn | None = None,
    pairs: Sequence[str] | None = None,
) -> dict[str, Any]:
    """Run the protocol and write ``out_dir/results.json``, ``roc_exceeding.png`` and
    ``roc_missing.png``; returns the results (the JSON's content)."""
    t_start = time.perf_counter()
    cfg = cfg or EvalConfig()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    say = progress or (lambda s: None)
    if detector is None:
        detector_label, detector = get_detector(cfg.detector)
    label = detector_label or getattr(detector, "__name__", "custom")
    margin = sset.match_margin if cfg.match_margin is None else cfg.match_margin
    min_px = sset.min_visible_px if cfg.min_visible_px is None else cfg.min_visible_px
    plist = [p for p in sset.pairs if pairs is None or p.name in pairs]
    if not plist:
        raise ValueError("no pairs to evaluate")

    # 1. maps
    maps: dict[tuple[str, str], OccupancyMap] = {}
    map_info: dict[str, Any] = {}
    t0 = time.perf_counter()
    for p in plist:
        sp = sset.sensor_for(p)
        for name in (p.model, p.target):
            mk = (name, sp.key())
            if mk in maps:
                continue
            say(f"map {name}")
            tag = name
            if sp != sset.sensor:
                tag += "@" + hashlib.sha1(sp.key().encode()).hexdigest()[:6]
            maps[mk], map_info[tag] = cached_map(sset.scenes[name], sp, cfg, out / "maps", tag)
    build_s = time.perf_counter() - t0

    # 2. detections per (pair, ratio), all volumes; volume filter per grid point
    region: Box6 | None = sset.search_region
    dets: dict[tuple[str, float, float], list[DetectedChange]] = {}
    compare_ms: list[float] = []
    t0 = time.perf_counter()
    for p in plist:
        sp = sset.sensor_for(p)
        mm, tm = maps[(p.model, sp.key())], maps[(p.target, sp.key())]
        for r in cfg.ratios:
            say(f"compare {p.name} ratio {r:g}")
            # every volume threshold is its own detector run: a detector may use min_volume
            # for more than the final filter (the real one splits clusters into parts of at
            # least min_volume)
            for v in cfg.volumes:
                dp = DetectorParams(occupation_ratio=r, min_volume=v, search_region=region,
                                    ratio_window=cfg.ratio_window)  # fmt: skip
                t1 = time.perf_counter()
                dets[(p.name, r, v)] = detector(mm, tm, dp)
                compare_ms.append((time.perf_counter() - t1) * 1e3)
    compare_s = time.perf_counter() - t0

    # 3. counts
    grid: list[dict[str, Any]] = []
    per_pair: dict[tuple[str, int], dict[str, PairScore]] = {}
    for r in cfg.ratios:
        for v in cfg.volumes:
            tot = {k: ClassCounts() for k in KINDS}
            gi = len(grid)
            for p in plist:
                d = filter_volume(dets[(p.name, r, v)], v)
                sc = {k: score_class(p.truth, d, k, margin, min_px) for k in KINDS}
                per_pair[(p.name, gi)] = sc
                for k in KINDS:
                    tot[k].add(sc[k].counts)
            grid.append({"occupation_ratio": r, "min_volume": v,
                         **{k: tot[k].as_dict() for k in KINDS}})  # fmt: skip

    # 3b. the real detector at its default ComparisonParams (what `octodiff compare` uses)
    defaults: dict[str, Any] | None = None
    if label.startswith("real"):
        tot_d = {k: ClassCounts() for k in KINDS}
        for p in plist:
            sp = sset.sensor_for(p)
            d = default_detections(maps[(p.model, sp.key())], maps[(p.target, sp.key())],
                                   region)  # fmt: skip
            for k in KINDS:
                tot_d[k].add(score_class(p.truth, d, k, margin, min_px).counts)
        defaults = {k: tot_d[k].as_dict() for k in KINDS}

    best: dict[str, Any] = {}
    for name, kinds in (("exceeding", ("exceeding",)), ("missing", ("missing",)),
                        ("joint", KINDS)):  # fmt: skip
        i = best_point(grid, kinds)
        g = grid[i]
        best[name] = {
            "index": i, "occupation_ratio": g["occupation_ratio"], "min_volume": g["min_volume"],
            **{f"{k}_tpr": _round(g[k]["tpr"]) for k in KINDS},
            **{f"{k}_fpr": _round(g[k]["fpr"]) for k in KINDS},
            "youden": round(sum(_youden(_counts(g[k])) for k in kinds), 4),
        }  # fmt: skip
    jb = best["joint"]["index"]

    truth_tot: dict[str, int] = {}
    pairs_out = []
    for p in plist:
        c = p.counts(min_px)
        for k, n in c.items():
            truth_tot[k] = truth_tot.get(k, 0) + n
        sc = per_pair[(p.name, jb)]
        pairs_out.append({
            "name": p.name, "model": p.model, "target": p.target, "situation": p.situation,
            "truth": {k: c[k] for k in ("exceeding", "missing", "unmoved", "transient",
                                         "unobservable")},
            "at_joint_best": {k: {**sc[k].counts.as_dict(), "detected": sc[k].detected,
                                  "flagged": sc[k].flagged} for k in KINDS},
            "clusters": {f"{r:g}": len(dets[(p.name, r, min(cfg.volumes))])
                         for r in cfg.ratios},
        })  # fmt: skip

    results: dict[str, Any] = {
        "schema": "octodiff.eval/1",
        "scenario_set": {"name": sset.name, "seed": sset.seed, "pairs": len(plist),
                         "scenes": sorted({n for p in plist for n in (p.model, p.target)}),
                         "search_region": list(region) if region else None},
        "detector": label,
        "config": {**cfg.model_dump(mode="json"), "match_margin": margin,
                   "min_visible_px": min_px},
        "conventions": {
            "shift": "a shifted object = missing at its old box + exceeding at its new box",
            "match": f"cluster centre inside the truth box grown by {margin:g} m",
            "tp_fn": "per positive object (more clusters on it: duplicates)",
            "fp": "fp_objects (negatives flagged, once each) + fp_stray (clusters on nothing)",
            "tn": "negatives (unmoved, transient) with no cluster",
            "ratio": "inconsistent when the other map's occupation ratio <= threshold",
            "volume": "clusters kept when volume >= threshold",
            "best": "max TPR - FPR (joint: sum over both classes)",
        },
        "truth_totals": truth_tot,
        "grid": grid,
        "best": best,
        "seed": SEED_RESULT,
        "defaults": defaults,
        "pairs": pairs_out,
        "timing": {
            "build_s": round(build_s, 3),
            "compare_s": round(compare_s, 3),
            "compare_ms_mean": round(float(np.mean(compare_ms)), 2),
            "compare_ms_max": round(float(np.max(compare_ms)), 2),
            "total_s": 0.0,
            "maps": map_info,
        },
    }
    say("plots")
    for k in KINDS:
        plot_roc(results, k, out / f"roc_{k}.png")
    results["timing"]["total_s"] = round(time.perf_counter() - t_start, 3)
    (out / "results.json").write_text(json.dumps(results, indent=2), encoding="utf-8")
    return results


def _counts(d: dict[str, Any]) -> ClassCounts:
    return ClassCounts(**{k: int(d[k]) for k in ClassCounts.__dataclass_fields__})


# --------------------------------------------------------------------------------------------
# ROC plots
# --------------------------------------------------------------------------------------------


def plot_roc(results: dict[str, Any], kind: str, path: str | Path) -> Path:
    """ROC graph of one class: one curve per occupation ratio through the volume thresholds,
    the best point of the class, and the seed's best point."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    grid = results["grid"]
    fig, ax = plt.subplots(figsize=(6.0, 5.4), dpi=110)
    ax.plot([0, 1], [0, 1], color="0.75", ls="--", lw=1, label="chance")
    ratios = sorted({g["occupation_ratio"] for g in grid})
    markers = "osD^v<>"
    labels: dict[tuple[float, float], list[float]] = {}
    for n, r in enumerate(ratios):
        pts = [g for g in grid if g["occupation_ratio"] == r]
        pts.sort(key=lambda g: g["min_volume"])
        xs = [g[kind]["fpr"] if g[kind]["fpr"] is not None else 0.0 for g in pts]
        ys = [g[kind]["tpr"] if g[kind]["tpr"] is not None else 0.0 for g in pts]
        ax.plot(xs, ys, marker=markers[n % len(markers)], lw=1.2, ms=5,
                label=f"occupation <= {r * 100:g} %")  # fmt: skip
        for g, x, y in zip(pts, xs, ys, strict=True):
            labels.setdefault((round(x, 3), round(y, 3)), []).append(g["min_volume"])
    for (x, y), vols in labels.items():  # each point once, with its volume thresholds
        text = "/".join(f"{v:g}" for v in sorted(set(vols)))
        ax.annotate(text, (x, y), textcoords="offset points", xytext=(4, -9), fontsize=6,
                    color="0.35")  # fmt: skip
    b = results["best"][kind]
    bx, by = b[f"{kind}_fpr"] or 0.0, b[f"{kind}_tpr"] or 0.0
    ax.scatter([bx], [by], s=160, facecolors="none", edgecolors="red", lw=1.8, zorder=5,
               label=f"best: {b['occupation_ratio'] * 100:g} %, {b['min_volume']:g} m³ "
                     f"(TPR {by * 100:.1f} %, FPR {bx * 100:.1f} %)")  # fmt: skip
    s = results["seed"][kind]
    ax.scatter([s["fpr"]], [s["tpr"]], marker="*", s=180, color="black", zorder=6,
               label=f"seed best (TPR {s['tpr'] * 100:.1f} %, FPR {s['fpr'] * 100:.1f} %)")
    ax.set_xlim(-0.02, 1.02)
    ax.set_ylim(-0.02, 1.02)
    ax.set_xlabel("False positive rate  FP / (FP + TN)")
    ax.set_ylabel("True positive rate  TP / (TP + FN)")
    ss = results["scenario_set"]
    cf = results["config"]
    ax.set_title(f"ROC, {kind} classifier: {ss['name']} ({ss['pairs']} pairs)\n"
                 f"{results['detector'].split(' ')[0]} detector, {cf['resolution']:g} m, "
                 f"{cf['frames']} frames, window {cf['ratio_window']}, "
                 f"{cf['calibration']} calibration", fontsize=9)  # fmt: skip
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    p = Path(path)
    fig.savefig(p)
    plt.close(fig)
    return p


__all__ = [
    "DEFAULT_DETECTOR",
    "DEFAULT_RATIOS",
    "DEFAULT_VOLUMES",
    "KINDS",
    "SEED_RESULT",
    "ClassCounts",
    "DetectedChange",
    "Detector",
    "DetectorParams",
    "EvalConfig",
    "PairScore",
    "baseline_detector",
    "best_point",
    "build_map",
    "cached_map",
    "default_detections",
    "evaluate",
    "filter_volume",
    "get_detector",
    "plot_roc",
    "real_available",
    "real_detector",
    "score_class",
]

