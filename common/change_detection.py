"""Spatial change detection: map vs map (mode 1) and regions vs map (mode 2).

Both modes produce `InconsistentCells` (boxes with a kind, a confidence and, in mode 2, a
region), which `cluster_changes` groups into `ChangeReport` clusters; `detect_changes` does both
steps. Thresholds are in `ComparisonParams`.

**Occupation ratio, weighted by volume.** The seed counted *leaves*: occupied leaves / known
leaves. An octree prunes uniform space, so the same scene gives one big free leaf or 8**k small
ones depending on its surroundings, and a leaf count makes the ratio depend on how the tree
happened to prune (one pruned free leaf next to 7 occupied cells counts 7/8 occupied although
it is mostly free space). Here every ratio is occupied known *volume* / known *volume*, which is
the same for a pruned leaf and its cells.

**Mode 1, at the finest common level.** Two octrees at one resolution nest: wherever two leaves
overlap, one contains the other, and the finest level both share is the single cell. The
decision is therefore made per finest cell, never per leaf, so a pruned leaf gives exactly the
answer of its 8**k cells, in both maps and both directions:

- *exceeding*: a target-occupied cell whose model counterpart is known, with the model's
  occupation ratio over the cell's neighbourhood (``ratio_window`` cells each way, 0: the cell
  itself) ``< exceeding_ratio``. The counterpart itself must be free: a window can excuse a
  cell (an occupied model cell next to it: a one-cell shift), never accuse one that agrees;
- *missing*: the same with the roles swapped (model-occupied cell, target ratio
  ``< missing_ratio``): missing objects are found as well as new ones, unlike PCL's change
  detector the seed first used;
- unknown on either side (the counterpart cell never observed) is inconclusive and ignored.

With ``ratio_window = 0`` the ratio of one cell is 0 or 1, which is the seed's test at the
finest level (any threshold in (0, 1] gives the same answer, 0 finds nothing); a window gives
the threshold something to weigh. The work is vectorised over the *search region* only: the
leaves of both maps that intersect it are rasterised into dense tiles (compiled code, at most
``TILE_CELLS`` cells each) and compared in one pass; a window is evaluated only at the cells
that disagree.

**Mode 2.** For every region, the target's known volume whose cell centres lie in the box
(optionally yawed about z) gives the ratio. A ``free`` region with ratio ``> exceeding_ratio``
reports its occupied cells (exceeding, with the region id); an ``occupied`` region with ratio
``< missing_ratio`` reports the region box itself (missing).

**Confidence** (0..1). The certainty of a cell with log-odds ``L`` is
``q(L) = |2 P - 1| = tanh(|L| / 2)`` (0 at P = 0.5, 1 when certain). Per inconsistent cell:

- mode 1: ``q(cell) * mean q(other map's known cells in the window) * (1 - ratio)``, i.e. how
  sure both maps are, times how strongly the other map disagrees;
- mode 2 exceeding: ``q(occupied cell)`` (the region's expectation is given, not measured);
- mode 2 missing: ``mean q(known free cells) * (1 - ratio) * coverage``, coverage = known
  volume / region volume (a region seen only in part is less surely empty).

A cluster's confidence is the volume-weighted mean of its cells'. A `.bt` file keeps only the
clamping values (q = 0.94 occupied, 0.76 free); `.ot` files and live maps keep the evidence.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numba as nb
import numpy as np
import numpy.typing as npt

from octodiff.common.change_report import (
    ChangeKind,
    ChangeReport,
    ComparisonParams,
    ComparisonResult,
    Mode,
)
from octodiff.common.clustering import cluster_cells
from octodiff.common.leaves import LeafSet
from octodiff.common.occupancy_map import MapLike, OccupancyMap, occupied_threshold
from octodiff.common.octree_keys import KEY_OFFSET, MAX_KEY, TREE_DEPTH
from octodiff.common.regions import RegionId, RegionModel, SearchRegion
from octodiff.common.registration import Alignment, align_maps, occupied_centres

__all__ = [
    "TILE_CELLS",
    "InconsistentCells",
    "MapLike",
    "cluster_changes",
    "compare_maps",
    "compare_regions",
    "detect_changes",
    "box_keys",
    "estimate_alignment",
    "leaves_in",
    "rasterize_states",
    "state_threshold",
]

F64 = npt.NDArray[np.float64]
F32 = npt.NDArray[np.float32]
I64 = npt.NDArray[np.int64]

# Largest dense tile (cells) compared at once; a larger search region is split into tiles.
TILE_CELLS = 1 << 22

EXCEEDING = 0
MISSING = 1


@dataclass(frozen=True)
class InconsistentCells:
    """Inconsistent cells, as flat arrays (N entries). In mode 1 and for mode-2 exceeding
    every entry is one finest map cell; a mode-2 missing entry is a whole region box."""

    resolution: float
    box_min: F64  # (N, 3) metres
    box_max: F64  # (N, 3)
    kind: npt.NDArray[np.int8]  # 0 exceeding, 1 missing
    confidence: F32  # (N,) 0..1
    ratio: F32  # (N,) the occupation ratio the verdict used
    region: npt.NDArray[np.int32]  # (N,) index into region_ids, -1: none (mode 1)
    volume: F64  # (N,) m^3 (a yawed region's own volume, not its bounds')
    cells: I64  # (N,) finest cells each entry stands for (mode-2 missing: known cells)
    region_ids: tuple[RegionId, ...] = ()

    def __len__(self) -> int:
        return int(self.kind.shape[0])

    def centers(self) -> F64:
        return np.asarray(0.5 * (self.box_min + self.box_max))

    def select(self, mask: npt.NDArray[np.bool_]) -> InconsistentCells:
        return InconsistentCells(
            self.resolution, self.box_min[mask], self.box_max[mask], self.kind[mask],
            self.confidence[mask], self.ratio[mask], self.region[mask], self.volume[mask],
            self.cells[mask], self.region_ids,
        )  # fmt: skip

    def of_kind(self, kind: ChangeKind) -> InconsistentCells:
        return self.select(self.kind == kind.code)

    @staticmethod
    def empty(resolution: float, region_ids: tuple[RegionId, ...] = ()) -> InconsistentCells:
        z3 = np.zeros((0, 3))
        return InconsistentCells(
            resolution, z3, z3.copy(), np.zeros(0, np.int8), np.zeros(0, np.float32),
            np.zeros(0, np.float32), np.zeros(0, np.int32), np.zeros(0), np.zeros(0, np.int64),
            region_ids,
        )  # fmt: skip

    @staticmethod
    def concat(parts: list[InconsistentCells]) -> InconsistentCells:
        if len(parts) == 1:
            return parts[0]
        p0 = parts[0]
        return InconsistentCells(
            p0.resolution,
            np.concatenate([p.box_min for p in parts]),
            np.concatenate([p.box_max for p in parts]),
            np.concatenate([p.kind for p in parts]),
            np.concatenate([p.confidence for p in parts]),
            np.concatenate([p.ratio for p in parts]),
            np.concatenate([p.region for p in parts]),
            np.concatenate([p.volume for p in parts]),
            np.concatenate([p.cells for p in parts]),
            p0.region_ids,
        )


# ---------------------------------------------------------------------- compiled kernels
@nb.njit(cache=True)
def _rasterize(
    keys: np.ndarray, depth: np.ndarray, state: np.ndarray, q: np.ndarray, k0: np.ndarray,
    grid_s: np.ndarray, grid_q: np.ndarray,
) -> None:  # fmt: skip
    """Paint each leaf's state (1 free, 2 occupied) and certainty into the grids whose cell
    [0, 0, 0] is key ``k0``."""
    nx, ny, nz = grid_s.shape
    for i in range(keys.shape[0]):
        size = 1 << (16 - int(depth[i]))
        x0 = max(int(keys[i, 0]) - k0[0], 0)
        x1 = min(int(keys[i, 0]) + size - k0[0], nx)
        y0 = max(int(keys[i, 1]) - k0[1], 0)
        y1 = min(int(keys[i, 1]) + size - k0[1], ny)
        z0 = max(int(keys[i, 2]) - k0[2], 0)
        z1 = min(int(keys[i, 2]) + size - k0[2], nz)
        if x0 >= x1 or y0 >= y1 or z0 >= z1:
            continue
        st = state[i]
        qq = q[i]
        for x in range(x0, x1):
            for y in range(y0, y1):
                for z in range(z0, z1):
                    grid_s[x, y, z] = st
                    grid_q[x, y, z] = qq


@nb.njit(cache=True)
def _diff_pass(
    src_s: np.ndarray, src_q: np.ndarray, oth_s: np.ndarray, oth_q: np.ndarray, w: int,
    lo: np.ndarray, hi: np.ndarray, thr: float, fill: bool, idx: np.ndarray,
    conf: np.ndarray, ratio: np.ndarray,
) -> int:  # fmt: skip
    nx, ny, nz = oth_s.shape
    n = 0
    for x in range(lo[0], hi[0]):
        for y in range(lo[1], hi[1]):
            for z in range(lo[2], hi[2]):
                # occupied here, known free there; the window can only excuse, never accuse
                if src_s[x, y, z] != 2 or oth_s[x, y, z] != 1:
                    continue
                r = 0.0
                qo = oth_q[x, y, z]
                if w > 0:  # the other map's known cells in the (2w+1)^3 neighbourhood
                    known = 0
                    occ = 0
                    qsum = 0.0
                    for u in range(max(x - w, 0), min(x + w + 1, nx)):
                        for v in range(max(y - w, 0), min(y + w + 1, ny)):
                            for t in range(max(z - w, 0), min(z + w + 1, nz)):
                                st = oth_s[u, v, t]
                                if st != 0:
                                    known += 1
                                    qsum += oth_q[u, v, t]
                                    if st == 2:
                                        occ += 1
                    r = occ / known
                    qo = qsum / known
                if r < thr:
                    if fill:
                        idx[n, 0] = x
                        idx[n, 1] = y
                        idx[n, 2] = z
                        conf[n] = src_q[x, y, z] * qo * (1.0 - r)
                        ratio[n] = r
                    n += 1
    return n


def _diff(
    src_s: np.ndarray, src_q: np.ndarray, oth_s: np.ndarray, oth_q: np.ndarray, w: int,
    lo: I64, hi: I64, thr: float,
) -> tuple[I64, F32, F32]:  # fmt: skip
    """Cells in [lo, hi) (grid indices) occupied in ``src`` whose counterpart in ``oth`` is
    known free and whose occupation ratio in ``oth`` (over the window) is < thr: (indices
    (n, 3), confidence, ratio)."""
    args = (src_s, src_q, oth_s, oth_q, w, lo, hi, thr)
    idx = np.empty((0, 3), dtype=np.int64)
    conf = np.empty(0, dtype=np.float32)
    ratio = np.empty(0, dtype=np.float32)
    n = _diff_pass(*args, False, idx, conf, ratio)
    idx = np.empty((n, 3), dtype=np.int64)
    conf = np.empty(n, dtype=np.float32)
    ratio = np.empty(n, dtype=np.float32)
    if n:
        _diff_pass(*args, True, idx, conf, ratio)
    return idx, conf, ratio


@nb.njit(cache=True)
def _region_scan(
    keys: np.ndarray, depth: np.ndarray, occ: np.ndarray, q: np.ndarray,
    rkmin: np.ndarray, rkmax: np.ndarray, center: np.ndarray, half: np.ndarray,
    cos_y: np.ndarray, sin_y: np.ndarray, aligned: np.ndarray, emit: np.ndarray,
    res: float, stats: np.ndarray, counting: bool, out_keys: np.ndarray, out_q: np.ndarray,
    out_region: np.ndarray,
) -> int:  # fmt: skip
    """For every region r: the target's known cells whose centres lie in the region (and in
    its key range ``rkmin..rkmax``, which already holds the search region). ``counting``:
    fill stats[r] = (known, occupied, sum q of free, sum q of occupied) and return the number
    of occupied cells of the regions with ``emit``; else write those cells to ``out_*``."""
    n_out = 0
    for r in range(rkmin.shape[0]):
        if not counting and not emit[r]:
            continue
        for i in range(keys.shape[0]):
            if not counting and not occ[i]:
                continue
            size = 1 << (16 - int(depth[i]))
            x0 = max(int(keys[i, 0]), rkmin[r, 0])
            x1 = min(int(keys[i, 0]) + size - 1, rkmax[r, 0])
            y0 = max(int(keys[i, 1]), rkmin[r, 1])
            y1 = min(int(keys[i, 1]) + size - 1, rkmax[r, 1])
            z0 = max(int(keys[i, 2]), rkmin[r, 2])
            z1 = min(int(keys[i, 2]) + size - 1, rkmax[r, 2])
            if x0 > x1 or y0 > y1 or z0 > z1:
                continue
            if aligned[r] and counting:
                m = (x1 - x0 + 1) * (y1 - y0 + 1) * (z1 - z0 + 1)
                stats[r, 0] += m
                if occ[i]:
                    stats[r, 1] += m
                    stats[r, 3] += m * q[i]
                    if emit[r]:
                        n_out += m
                else:
                    stats[r, 2] += m * q[i]
                continue
            for x in range(x0, x1 + 1):
                for y in range(y0, y1 + 1):
                    if not aligned[r]:
                        dx = (x - KEY_OFFSET + 0.5) * res - center[r, 0]
                        dy = (y - KEY_OFFSET + 0.5) * res - center[r, 1]
                        lx = cos_y[r] * dx + sin_y[r] * dy
                        ly = -sin_y[r] * dx + cos_y[r] * dy
                        if abs(lx) > half[r, 0] or abs(ly) > half[r, 1]:
                            continue
                    for z in range(z0, z1 + 1):
                        if counting:
                            stats[r, 0] += 1
                            if occ[i]:
                                stats[r, 1] += 1
                                stats[r, 3] += q[i]
                                if emit[r]:
                                    n_out += 1
                            else:
                                stats[r, 2] += q[i]
                        else:
                            out_keys[n_out, 0] = x
                            out_keys[n_out, 1] = y
                            out_keys[n_out, 2] = z
                            out_q[n_out] = q[i]
                            out_region[n_out] = r
                            n_out += 1
    return n_out


@nb.njit(cache=True)
def _resample(
    raw_s: np.ndarray, raw_q: np.ndarray, k0t: np.ndarray, rot: np.ndarray, off: np.ndarray,
    g0: np.ndarray, res: float, out_s: np.ndarray, out_q: np.ndarray,
) -> None:  # fmt: skip
    """out[x, y, z] = the target cell holding the point ``rot @ c + off`` (target frame) of
    the model cell centre ``c`` of grid index (x, y, z) (cell [0, 0, 0] is key ``g0``); the
    raw target grid's cell [0, 0, 0] is key ``k0t``. Outside it: unknown."""
    nx, ny, nz = out_s.shape
    mx, my, mz = raw_s.shape
    for x in range(nx):
        cx = (g0[0] + x - KEY_OFFSET + 0.5) * res
        for y in range(ny):
            cy = (g0[1] + y - KEY_OFFSET + 0.5) * res
            for z in range(nz):
                cz = (g0[2] + z - KEY_OFFSET + 0.5) * res
                px = rot[0, 0] * cx + rot[0, 1] * cy + rot[0, 2] * cz + off[0]
                py = rot[1, 0] * cx + rot[1, 1] * cy + rot[1, 2] * cz + off[1]
                pz = rot[2, 0] * cx + rot[2, 1] * cy + rot[2, 2] * cz + off[2]
                i = int(math.floor(px / res)) + KEY_OFFSET - k0t[0]
                j = int(math.floor(py / res)) + KEY_OFFSET - k0t[1]
                k = int(math.floor(pz / res)) + KEY_OFFSET - k0t[2]
                if 0 <= i < mx and 0 <= j < my and 0 <= k < mz:
                    out_s[x, y, z] = raw_s[i, j, k]
                    out_q[x, y, z] = raw_q[i, j, k]


# ---------------------------------------------------------------------- helpers
def _certainty(log_odds: npt.NDArray[np.float32]) -> F32:
    """q(L) = |2 P(L) - 1| = tanh(|L| / 2)."""
    return np.tanh(0.5 * np.abs(log_odds.astype(np.float64))).astype(np.float32)


def _resolution(m: MapLike) -> float:
    return float(m.resolution)


def _common_resolution(model: MapLike, target: MapLike) -> float:
    rm, rt = _resolution(model), _resolution(target)
    if not math.isclose(rm, rt, rel_tol=1e-9, abs_tol=0.0):
        raise ValueError(f"resolutions differ: model {rm:g} m, target {rt:g} m")
    return rt


def state_threshold(m: MapLike, params: ComparisonParams) -> float:
    """Log-odds at and above which a leaf of ``m`` is occupied."""
    return occupied_threshold(m, params.occupancy_threshold)


def box_keys(lo: F64, hi: F64, res: float) -> tuple[I64, I64]:
    """Key range of the cells whose centres lie in the box [lo, hi] (metres); may be empty
    (kmin > kmax on some axis)."""
    with np.errstate(over="ignore", invalid="ignore"):
        kmin = np.ceil(lo / res - 0.5) + KEY_OFFSET
        kmax = np.floor(hi / res - 0.5) + KEY_OFFSET
    kmin = np.clip(kmin, 0, MAX_KEY + 1).astype(np.int64)
    kmax = np.clip(kmax, -1, MAX_KEY).astype(np.int64)
    return kmin, kmax


def _check_region(region: SearchRegion, res: float) -> tuple[I64, I64]:
    lo, hi = region.arrays()
    kmin, kmax = box_keys(lo, hi, res)
    if np.any(kmin > kmax):
        raise ValueError(
            f"empty search region: {region.as_list()} holds no cell centre at resolution "
            f"{res:g} m"
        )
    return kmin, kmax


def _leaf_key_bounds(leaves: LeafSet) -> tuple[I64, I64] | None:
    if len(leaves) == 0:
        return None
    k = leaves.keys.astype(np.int64)
    size = np.left_shift(1, TREE_DEPTH - leaves.depth.astype(np.int64))
    return k.min(axis=0), (k + size[:, None] - 1).max(axis=0)


def leaves_in(m: MapLike, kmin: I64 | None = None, kmax: I64 | None = None) -> LeafSet:
    """The known leaves of ``m`` intersecting the key box [kmin, kmax] (all if None)."""
    if kmin is None or kmax is None:
        return m.leaves(ordered=False) if isinstance(m, OccupancyMap) else m
    kmin = np.clip(kmin, 0, MAX_KEY)
    kmax = np.clip(kmax, 0, MAX_KEY)
    res = _resolution(m)
    if isinstance(m, OccupancyMap):
        return m.leaves((kmin - KEY_OFFSET + 0.5) * res, (kmax - KEY_OFFSET + 0.5) * res,
                        ordered=False)
    if len(m) == 0:
        return m
    k = m.keys.astype(np.int64)
    size = np.left_shift(1, TREE_DEPTH - m.depth.astype(np.int64))[:, None]
    keep = ((k <= kmax) & (k + size - 1 >= kmin)).all(axis=1)
    return LeafSet(m.resolution, m.keys[keep], m.depth[keep], m.log_odds[keep])


def _tiles(kmin: I64, kmax: I64, max_cells: int) -> list[tuple[I64, I64]]:
    dims = kmax - kmin + 1
    parts = np.ones(3, dtype=np.int64)
    while int(np.prod(-(-dims // parts))) > max_cells:
        parts[int(np.argmax(-(-dims // parts)))] *= 2
    step = -(-dims // parts)
    out = []
    for ix in range(int(parts[0])):
        for iy in range(int(parts[1])):
            for iz in range(int(parts[2])):
                lo = kmin + step * np.array([ix, iy, iz])
                hi = np.minimum(lo + step - 1, kmax)
                if np.all(lo <= hi):
                    out.append((lo, hi))
    return out


def rasterize_states(leaves: LeafSet, thr: float, k0: I64, dims: I64) -> npt.NDArray[np.int8]:
    """Dense grid of ``dims`` cells from key ``k0``: 0 unknown, 1 free, 2 occupied (log-odds
    ``>= thr``)."""
    states: npt.NDArray[np.int8] = _grid(leaves, thr, k0, dims)[0]
    return states


def _grid(leaves: LeafSet, thr: float, k0: I64, dims: I64) -> tuple[np.ndarray, np.ndarray]:
    gs = np.zeros(tuple(int(d) for d in dims), dtype=np.int8)
    gq = np.zeros(tuple(int(d) for d in dims), dtype=np.float32)
    if len(leaves):
        state = np.where(leaves.log_odds >= thr, 2, 1).astype(np.int8)
        _rasterize(
            np.ascontiguousarray(leaves.keys), np.ascontiguousarray(leaves.depth), state,
            _certainty(leaves.log_odds), k0.astype(np.int64), gs, gq,
        )  # fmt: skip
    return gs, gq


# ---------------------------------------------------------------------- alignment
def _mapped_key_box(t: F64, g0: I64, g1: I64, res: float) -> tuple[I64, I64]:
    """Key box (grown by one cell) holding the image under ``t`` of the key box [g0, g1]."""
    lo = (g0 - KEY_OFFSET).astype(np.float64) * res
    hi = (g1 + 1 - KEY_OFFSET).astype(np.float64) * res
    corners = np.array([[a[0], b[1], c[2]] for a in (lo, hi) for b in (lo, hi)
                        for c in (lo, hi)])  # fmt: skip
    mapped = corners @ t[:3, :3].T + t[:3, 3]
    kmin = np.floor(mapped.min(axis=0) / res).astype(np.int64) + KEY_OFFSET - 1
    kmax = np.floor(mapped.max(axis=0) / res).astype(np.int64) + KEY_OFFSET + 1
    return np.clip(kmin, 0, MAX_KEY), np.clip(kmax, 0, MAX_KEY)


def estimate_alignment(
    model: MapLike, target: MapLike, params: ComparisonParams, kmin: I64, kmax: I64,
    mleaves: LeafSet | None = None, tleaves: LeafSet | None = None,
) -> Alignment:  # fmt: skip
    """The rigid model_from_target transform (ICP, see `registration`) from the occupied
    cells of both maps in the key box [kmin, kmax] grown by ``params.align_margin``."""
    res = _common_resolution(model, target)
    lo = (kmin - KEY_OFFSET).astype(np.float64) * res - params.align_margin
    hi = (kmax + 1 - KEY_OFFSET).astype(np.float64) * res + params.align_margin
    src_m: MapLike = mleaves if mleaves is not None else model
    src_t: MapLike = tleaves if tleaves is not None else target
    pm = occupied_centres(src_m, lo, hi, state_threshold(model, params))
    pt = occupied_centres(src_t, lo, hi, state_threshold(target, params))
    return align_maps(pm, pt, res, max_distance_cells=params.align_max_distance)


# ---------------------------------------------------------------------- mode 1
def compare_maps(
    model: MapLike, target: MapLike, params: ComparisonParams | None = None
) -> InconsistentCells:
    """Mode 1: the inconsistent finest cells between a model map and a target map, both
    directions (exceeding: occupied in the target, free in the model; missing: the reverse).

    Raises ValueError if the resolutions differ or the search region holds no cell."""
    p = params or ComparisonParams()
    res = _common_resolution(model, target)
    w = p.ratio_window
    am = int(math.ceil(p.align_margin / res)) if p.align else 0
    if p.search_region is not None:
        kmin, kmax = _check_region(p.search_region, res)
        mleaves = leaves_in(model, kmin - w - am, kmax + w + am)
        tleaves = leaves_in(target, kmin - w - am, kmax + w + am)
    else:  # the overlap of what both maps know
        mleaves, tleaves = leaves_in(model), leaves_in(target)
        mb, tb = _leaf_key_bounds(mleaves), _leaf_key_bounds(tleaves)
        if mb is None or tb is None:
            return InconsistentCells.empty(res)
        kmin, kmax = np.maximum(mb[0], tb[0]), np.minimum(mb[1], tb[1])
        if np.any(kmin > kmax):
            return InconsistentCells.empty(res)
    if len(mleaves) == 0 or len(tleaves) == 0:
        return InconsistentCells.empty(res)
    mthr, tthr = state_threshold(model, p), state_threshold(target, p)
    ex_thr, mi_thr = p.exceeding_ratio_for("map"), p.missing_ratio_for("map")
    target_from_model: F64 | None = None
    if p.align:
        al = estimate_alignment(model, target, p, kmin, kmax, mleaves, tleaves)
        if al.applied:
            target_from_model = np.asarray(np.linalg.inv(al.transform), dtype=np.float64)
    tiles = _tiles(kmin, kmax, TILE_CELLS)
    parts: list[InconsistentCells] = []
    for lo, hi in tiles:
        g0, g1 = lo - w, hi + w
        dims = g1 - g0 + 1
        if target_from_model is not None:  # the target's cells at the model's cell centres
            t0, t1 = _mapped_key_box(target_from_model, g0, g1, res)
            ml, tl = leaves_in(mleaves, g0, g1), leaves_in(tleaves, t0, t1)
        elif len(tiles) > 1:
            ml, tl = leaves_in(mleaves, g0, g1), leaves_in(tleaves, g0, g1)
        else:
            ml, tl = mleaves, tleaves
        if len(ml) == 0 or len(tl) == 0:
            continue
        ms, mq = _grid(ml, mthr, g0, dims)
        if target_from_model is not None:
            raw_s, raw_q = _grid(tl, tthr, t0, t1 - t0 + 1)
            ts = np.zeros_like(ms)
            tq = np.zeros_like(mq)
            _resample(raw_s, raw_q, t0, np.ascontiguousarray(target_from_model[:3, :3]),
                      np.ascontiguousarray(target_from_model[:3, 3]), g0, res, ts, tq)
        else:
            ts, tq = _grid(tl, tthr, g0, dims)
        ilo = np.full(3, w, dtype=np.int64)
        ihi = ilo + (hi - lo + 1)
        for kind, (src_s, src_q, oth_s, oth_q), thr in (
            (EXCEEDING, (ts, tq, ms, mq), ex_thr),
            (MISSING, (ms, mq, ts, tq), mi_thr),
        ):
            idx, conf, ratio = _diff(src_s, src_q, oth_s, oth_q, w, ilo, ihi, float(thr))
            if idx.shape[0] == 0:
                continue
            bmin = (idx + (g0 - KEY_OFFSET)).astype(np.float64) * res
            n = idx.shape[0]
            parts.append(InconsistentCells(
                res, bmin, bmin + res, np.full(n, kind, np.int8),
                np.clip(conf, 0.0, 1.0).astype(np.float32), ratio,
                np.full(n, -1, np.int32), np.full(n, res**3), np.ones(n, np.int64),
            ))  # fmt: skip
    if not parts:
        return InconsistentCells.empty(res)
    return InconsistentCells.concat(parts)


# ---------------------------------------------------------------------- mode 2
def compare_regions(
    regions: RegionModel, target: MapLike, params: ComparisonParams | None = None
) -> InconsistentCells:
    """Mode 2: regions expected free or occupied vs a target map.

    A free region whose target occupation ratio is > exceeding_ratio gives its occupied cells
    (exceeding); an occupied region with ratio < missing_ratio gives its box (missing). Only
    cells whose centres lie in the region (and the search region: ``params.search_region``,
    else the model's) count. A region with no known cell is inconclusive."""
    p = params or ComparisonParams()
    res = _resolution(target)
    snapshot = list(regions.regions)  # the model may be edited while we run
    arr = regions.arrays(snapshot)
    nreg = len(snapshot)
    if nreg == 0:
        return InconsistentCells.empty(res, arr.ids)
    search = p.search_region if p.search_region is not None else regions.search_region
    skmin = np.zeros(3, dtype=np.int64)
    skmax = np.full(3, MAX_KEY, dtype=np.int64)
    if search is not None:
        skmin, skmax = _check_region(search, res)
    rkmin = np.empty((nreg, 3), dtype=np.int64)
    rkmax = np.empty((nreg, 3), dtype=np.int64)
    for r in range(nreg):  # per region, not per leaf
        a, b = box_keys(arr.aabb_min[r], arr.aabb_max[r], res)
        rkmin[r], rkmax[r] = np.maximum(a, skmin), np.minimum(b, skmax)
    live = (rkmin <= rkmax).all(axis=1)
    if not live.any():
        return InconsistentCells.empty(res, arr.ids)
    leaves = leaves_in(target, rkmin[live].min(axis=0), rkmax[live].max(axis=0))
    thr = state_threshold(target, p)
    occ = leaves.log_odds >= thr
    q = _certainty(leaves.log_odds)
    keys = np.ascontiguousarray(leaves.keys)
    depth = np.ascontiguousarray(leaves.depth)
    aligned = np.isclose(np.mod(arr.yaw, 2 * np.pi), 0.0) | np.isclose(
        np.mod(arr.yaw, 2 * np.pi), 2 * np.pi
    )
    emit = ~arr.occupied & live
    stats = np.zeros((nreg, 4))
    no_k = np.zeros((0, 3), dtype=np.int64)
    no_f = np.zeros(0, dtype=np.float32)
    no_i = np.zeros(0, dtype=np.int64)
    cos_y, sin_y = np.cos(arr.yaw), np.sin(arr.yaw)
    _region_scan(keys, depth, occ, q, rkmin, rkmax, arr.center, arr.half, cos_y, sin_y,
                 aligned, emit, res, stats, True, no_k, no_f, no_i)  # fmt: skip
    known, nocc = stats[:, 0], stats[:, 1]
    with np.errstate(invalid="ignore", divide="ignore"):
        ratio = np.where(known > 0, nocc / np.maximum(known, 1), np.nan)
        coverage = np.minimum(known * res**3 / arr.volume, 1.0)
        qfree = np.where(known > nocc, stats[:, 2] / np.maximum(known - nocc, 1), 0.0)
    conclusive = live & (known > 0) & (coverage >= p.min_known_fraction)
    exceed = conclusive & ~arr.occupied & (ratio > p.exceeding_ratio_for("regions"))
    missing = conclusive & arr.occupied & (ratio < p.missing_ratio_for("regions"))
    parts: list[InconsistentCells] = []
    if exceed.any():
        n_out = int(nocc[exceed].sum())
        out_k = np.empty((n_out, 3), dtype=np.int64)
        out_q = np.empty(n_out, dtype=np.float32)
        out_r = np.empty(n_out, dtype=np.int64)
        _region_scan(keys, depth, occ, q, rkmin, rkmax, arr.center, arr.half, cos_y,
                     sin_y, aligned, exceed, res, stats, False, out_k, out_q, out_r)  # fmt: skip
        bmin = (out_k - KEY_OFFSET).astype(np.float64) * res
        parts.append(InconsistentCells(
            res, bmin, bmin + res, np.zeros(n_out, np.int8), out_q,
            ratio[out_r].astype(np.float32), out_r.astype(np.int32), np.full(n_out, res**3),
            np.ones(n_out, np.int64), arr.ids,
        ))  # fmt: skip
    if missing.any():
        mi = np.flatnonzero(missing)
        conf = np.clip(qfree[mi] * (1.0 - ratio[mi]) * coverage[mi], 0.0, 1.0)
        parts.append(InconsistentCells(
            res, arr.aabb_min[mi], arr.aabb_max[mi], np.ones(mi.size, np.int8),
            conf.astype(np.float32), ratio[mi].astype(np.float32), mi.astype(np.int32),
            arr.volume[mi], known[mi].astype(np.int64), arr.ids,
        ))  # fmt: skip
    if not parts:
        return InconsistentCells.empty(res, arr.ids)
    return InconsistentCells.concat(parts)


# ---------------------------------------------------------------------- clustering + reports
def _v3(a: F64) -> tuple[float, float, float]:
    return (float(a[0]), float(a[1]), float(a[2]))


def cluster_changes(
    cells: InconsistentCells,
    params: ComparisonParams | None = None,
    *,
    source: str | None = None,
    stamp: float | None = None,
) -> list[ChangeReport]:
    """Cluster inconsistent cells (exceeding and missing apart, each region apart), drop
    clusters smaller than ``min_volume`` and turn the rest into reports, largest first
    within each kind (exceeding first)."""
    p = params or ComparisonParams()
    if len(cells) == 0:
        return []
    mode: Mode = "regions" if len(cells.region_ids) else "map"
    nr = len(cells.region_ids) + 1
    group = cells.kind.astype(np.int64) * nr + (cells.region.astype(np.int64) + 1)
    cl = cluster_cells(
        cells.box_min, cells.box_max, volume=cells.volume, confidence=cells.confidence,
        cells=cells.cells, group=group, min_volume=p.min_volume_for(mode),
        eps=p.cluster_epsilon * cells.resolution, neck_ratio=p.neck_ratio_for(mode),
        min_thickness=p.min_thickness_for(mode) * cells.resolution, cell=cells.resolution,
    )  # fmt: skip
    order = np.lexsort((-cl.volume, cl.group // nr))
    out = []
    for c in order.tolist():
        g = int(cl.group[c])
        ri = g % nr - 1
        out.append(ChangeReport(
            kind=ChangeKind.from_code(g // nr),
            center=_v3(cl.center[c]),
            volume=float(cl.volume[c]),
            bbox_min=_v3(cl.bbox_min[c]),
            bbox_max=_v3(cl.bbox_max[c]),
            cells=int(cl.cells[c]),
            confidence=float(min(max(cl.confidence[c], 0.0), 1.0)),
            region=cells.region_ids[ri] if ri >= 0 else None,
            source=source,
            stamp=stamp,
        ))  # fmt: skip
    return out


def detect_changes(
    model: MapLike | RegionModel,
    target: MapLike,
    params: ComparisonParams | None = None,
    *,
    source: str | None = None,
    stamp: float | None = None,
) -> ComparisonResult:
    """Compare (mode 1 for a map model, mode 2 for a `RegionModel`) and cluster; the result
    carries the wall time of both steps."""
    p = params or ComparisonParams()
    t0 = time.perf_counter()
    if isinstance(model, RegionModel):
        cells = compare_regions(model, target, p)
    else:
        cells = compare_maps(model, target, p)
    changes = cluster_changes(cells, p, source=source, stamp=stamp)
    return ComparisonResult(changes=changes, elapsed_ms=(time.perf_counter() - t0) * 1e3)
