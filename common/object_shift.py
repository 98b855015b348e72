"""How far a known object (a rack) sits shifted in the live map against the model map.

A rack nudged by 3-5 cm moves each of its surfaces by about one 4 cm cell: the voxel
comparison (:mod:`.change_detection`) excuses that as misregistration, by design. Here each
object's occupied cells are *registered* instead: the model map's cells inside the object's
box (its place when the model map was recorded) against the live map's cells around it.

Per object (:func:`estimate_shift`):

* the model's occupied finest cells whose centres lie in the box, above ``floor_clearance``
  (the floor under it does not move with it, and matches at every horizontal shift: it
  would add points and quality that say nothing), and of those only the cells the live map
  has seen: an occupied live cell within ``seen_radius`` (a part not seen yet cannot tell
  where the object is);
* a dense grid of the live map's occupied cells around the box, smoothed by a [1, 2, 1]
  kernel per axis, so the score below varies smoothly with the shift;
* the score of every whole-cell shift within ``search`` (horizontal) and ``search_z``
  (vertical: a calibration pitch error lifts a whole map by a few cm; estimating it keeps an
  inclined shelf lifted from looking pushed back) is the sum of the smoothed grid at the
  shifted model cells; the best one is the whole-cell shift. It is then searched again
  (+-1 cell, a few rounds) on the cells with a live cell next to where they go, so cells
  just beyond the edge of what the live map has seen so far weigh less;
* the rest, a fraction of a cell: a surface moved by a fraction f of a cell either stays in
  its cell or lands in the next one, depending on where it was in its cell; over many
  surfaces the live cells are a blend of the model moved by the neighbouring whole shifts,
  weighted 1 - f and f, which :func:`_blend` fits (x and y; z: a parabola through the
  score);
* ``quality``: the share of the seen model cells found occupied in the live map at the
  whole-cell shift (0.95 for an unmoved rack between two exact maps, ~0.85 for one moved by
  1.1 cells, below ~0.6 for a rack seen only partly or from far away).

A peak on the border of the search window (the shift is larger, or there is no peak), fewer
than ``min_points`` seen cells, or a quality below ``min_quality`` give no estimate. Between
two exact maps (no pose error) of the supermarket at 0.04 m a rack nudged 4.6 cm is
estimated within 0.2 cm, unmoved racks within 0.2 cm. Where the part seen so far ends across
the direction of the shift the estimate can still be off by about a cell.

Calibration. Each recording has its own hand-eye calibration error (a few tenths of a
degree): everything the robot sees from one stretch of its drive is displaced alike, by up to
a few cm. On the supermarket situations unmoved racks appear shifted by up to 4.8 cm against
the model map, and racks of one row (seen from the same aisle) are displaced alike.
:func:`estimate_shifts` therefore also gives each object the **reference** of its group
(the median shift of the estimated objects of its ``group``: a row of racks, see
:func:`~.worldmodel_regions.fixed_from_worldmodel`) when the group has at least
``min_group`` estimates: ``delta - reference`` is the shift relative to its row, what a
nudge is (the end racks of a row, seen partly around a corner, still differ by up to 3.4 cm;
:func:`~.association.shift_events` asks for both).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import numba as nb
import numpy as np
import numpy.typing as npt
from pydantic import BaseModel, ConfigDict, Field

from octodiff.common.change_report import Vec3
from octodiff.common.leaves import LeafSet
from octodiff.common.occupancy_map import OccupancyMap
from octodiff.common.octree_keys import KEY_OFFSET, MAX_KEY, TREE_DEPTH
from octodiff.common.sensor_model import logodds

__all__ = ["Box", "ObjectShift", "ShiftParams", "estimate_shift", "estimate_shifts",
           "parse_fixed"]

F64 = npt.NDArray[np.float64]
I64 = npt.NDArray[np.int64]
MapLike = OccupancyMap | LeafSet
#: an object's world box (lo, hi), metres
Box = tuple[F64, F64]
#: cells the whole-cell search looks at (a thinned set; the refinement uses all)
COARSE_POINTS = 1500


class ShiftParams(BaseModel):
    """Thresholds of :func:`estimate_shifts` (defaults chosen at 0.04 m cells on the
    supermarket situations)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    search: float = Field(0.12, gt=0.0, le=1.0, description="largest shift searched along x "
                          "and y, m (a nudge of up to 5 cm plus a calibration offset of a few)")
    search_z: float = Field(0.08, ge=0.0, le=1.0, description="largest vertical shift searched, "
                            "m (racks do not move up, but a calibration error lifts a map)")
    floor_clearance: float = Field(0.1, ge=0.0, description="model cells this close above "
                                   "the box's bottom are ignored (the floor), m")
    seen_radius: float = Field(0.08, ge=0.0, description="a model cell is used when the live "
                               "map has an occupied cell this close, m")
    min_points: int = Field(500, ge=1, description="seen model cells needed for an estimate")
    min_quality: float = Field(0.65, ge=0.0, le=1.0, description="share of seen model cells "
                               "found at the shifted place needed for an estimate")
    min_group: int = Field(3, ge=1, description="estimates a group needs (the object's own "
                           "included) for a reference")
    occupancy_threshold: float = Field(0.5, gt=0.0, lt=1.0, description="occupied when P >= "
                                       "this, for LeafSet inputs (an OccupancyMap uses its "
                                       "sensor model's)")


class ObjectShift(BaseModel):
    """One object's estimated shift (live map against model map). ``reference`` is the
    median ``delta`` of its group (``None``: the group had too few estimates), so
    :attr:`relative` is its shift against its neighbours."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    object_id: str = Field(min_length=1, max_length=256)
    delta: Vec3 = Field(description="shift against the model map, m")
    center: Vec3 = Field(description="centre of the box the object was estimated in (its "
                         "place in the model map), m")
    points: int = Field(ge=0, description="model cells used (those the live map has seen)")
    quality: float = Field(ge=0.0, le=1.0, description="share of them found at the shifted "
                           "place in the live map")
    group: str = Field("", max_length=256)
    reference: Vec3 | None = Field(None, description="median delta of the group's estimates")

    @property
    def relative(self) -> tuple[float, float, float] | None:
        if self.reference is None:
            return None
        d, r = self.delta, self.reference
        return (d[0] - r[0], d[1] - r[1], d[2] - r[2])


# ------------------------------------------------------------------------------ inputs


def _as_box(object_id: str, box: object) -> Box:
    try:
        a = np.asarray(box, np.float64).reshape(-1)
    except (TypeError, ValueError):
        a = np.zeros(0)
    if a.shape != (6,) or not np.all(np.isfinite(a)):
        raise ValueError(f"box of {object_id!r}: need 6 finite numbers (xmin, ymin, zmin, "
                         f"xmax, ymax, zmax), got {box!r}")
    lo, hi = a[:3], a[3:]
    if np.any(hi <= lo):
        raise ValueError(f"box of {object_id!r}: max {hi.tolist()} not above min {lo.tolist()}")
    return lo, hi


def parse_fixed(doc: object) -> tuple[dict[str, Box], dict[str, str]]:
    """Boxes and groups from a fixed-objects document: ``{id: [xmin, ymin, zmin, xmax, ymax,
    zmax]}`` or ``{id: {"box": [...6], "group": "row-1"}}`` (what
    :func:`~.worldmodel_regions.fixed_from_worldmodel` writes)."""
    if not isinstance(doc, Mapping):
        raise ValueError(f"fixed objects: need a mapping of id -> box, got {type(doc).__name__}")
    boxes: dict[str, Box] = {}
    groups: dict[str, str] = {}
    for oid, v in doc.items():
        if not isinstance(oid, str) or not oid:
            raise ValueError(f"fixed objects: id {oid!r} is not a non-empty string")
        if isinstance(v, Mapping):
            extra = set(v) - {"box", "group"}
            if extra or "box" not in v:
                raise ValueError(f"fixed object {oid!r}: need keys box (and group), got "
                                 f"{sorted(map(str, v))}")
            g = v.get("group", "")
            if not isinstance(g, str):
                raise ValueError(f"fixed object {oid!r}: group must be a string, got {g!r}")
            if g:
                groups[oid] = g
            v = v["box"]
        boxes[oid] = _as_box(oid, v)
    return boxes, groups


def _threshold(m: MapLike, p: ShiftParams) -> float:
    if isinstance(m, OccupancyMap):
        return float(m.sensor_model.lo_threshold)
    return float(logodds(p.occupancy_threshold))


def _occupied_keys(m: MapLike, kmin: I64, kmax: I64, threshold: float) -> I64:
    """Finest-cell keys (N, 3) of the occupied cells of ``m`` in the key box [kmin, kmax]
    (a pruned leaf gives each of its cells inside the box)."""
    kmin = np.clip(kmin, 0, MAX_KEY)
    kmax = np.clip(kmax, 0, MAX_KEY)
    res = float(m.resolution)
    if isinstance(m, OccupancyMap):
        lv = m.leaves((kmin - KEY_OFFSET + 0.5) * res, (kmax - KEY_OFFSET + 0.5) * res,
                      ordered=False)
    else:
        lv = m
    occ = lv.log_odds >= threshold
    fine = occ & (lv.depth == TREE_DEPTH)
    k16 = lv.keys
    lo, hi = kmin.astype(np.uint16), kmax.astype(np.uint16)  # compared as stored: no copy
    fine &= (k16[:, 0] >= lo[0]) & (k16[:, 0] <= hi[0])
    fine &= (k16[:, 1] >= lo[1]) & (k16[:, 1] <= hi[1])
    fine &= (k16[:, 2] >= lo[2]) & (k16[:, 2] <= hi[2])
    parts = [k16[fine].astype(np.int32)]
    coarse = occ & (lv.depth < TREE_DEPTH)
    if coarse.any():  # pruned leaves: few, and few sizes; each gives its cells in the box
        lo, hi = kmin.astype(np.int32), kmax.astype(np.int32)
        kc = k16[coarse].astype(np.int32)
        n = np.left_shift(1, TREE_DEPTH - lv.depth[coarse].astype(np.int32))
        for size in np.unique(n).tolist():
            g = np.arange(size, dtype=np.int32)
            cube = np.stack(np.meshgrid(g, g, g, indexing="ij"), axis=-1).reshape(-1, 3)
            c = (kc[n == size][:, None, :] + cube[None]).reshape(-1, 3)
            parts.append(c[np.all((c >= lo) & (c <= hi), axis=1)])
    return np.asarray(np.concatenate(parts), np.int64)


def _by_x(keys: I64) -> I64:
    return keys[np.argsort(keys[:, 0].astype(np.int32), kind="stable")]


def _box_keys(lo: F64, hi: F64, res: float) -> tuple[I64, I64]:
    """Key range of the cells whose centres lie in [lo, hi]."""
    kmin = np.ceil(lo / res - 0.5).astype(np.int64) + KEY_OFFSET
    kmax = np.floor(hi / res - 0.5).astype(np.int64) + KEY_OFFSET
    return kmin, kmax


# ------------------------------------------------------------------------------ kernels


@nb.njit(cache=True)
def _near(pts: np.ndarray, grid: np.ndarray, r: int, rz: int) -> np.ndarray:
    """For each grid index in ``pts``: is any cell of ``grid`` within (r, r, rz) set?"""
    out = np.zeros(pts.shape[0], np.bool_)
    for i in range(pts.shape[0]):
        x, y, z = pts[i, 0], pts[i, 1], pts[i, 2]
        found = False
        for a in range(x - r, x + r + 1):
            for b in range(y - r, y + r + 1):
                for c in range(z - rz, z + rz + 1):
                    if grid[a, b, c]:
                        found = True
                        break
                if found:
                    break
            if found:
                break
        out[i] = found
    return out


@nb.njit(cache=True)
def _scores(pts: np.ndarray, field: np.ndarray, s: int, sz: int, at: np.ndarray
            ) -> np.ndarray:
    """Sum of ``field`` at ``pts`` + ``at`` + every shift in [-s, s]^2 x [-sz, sz] (cells)."""
    out = np.zeros((2 * s + 1, 2 * s + 1, 2 * sz + 1))
    for i in range(pts.shape[0]):
        x, y, z = pts[i, 0] + at[0], pts[i, 1] + at[1], pts[i, 2] + at[2]
        for a in range(2 * s + 1):
            for b in range(2 * s + 1):
                for c in range(2 * sz + 1):
                    out[a, b, c] += field[x + a - s, y + b - s, z + c - sz]
    return out


@nb.njit(cache=True)
def _hits(pts: np.ndarray, grid: np.ndarray, at: np.ndarray, r: int) -> np.ndarray:
    """How many of ``pts`` + ``at`` + (a, b, 0) are set in ``grid``, for a, b in [-r, r]."""
    out = np.zeros((2 * r + 1, 2 * r + 1))
    for i in range(pts.shape[0]):
        x, y, z = pts[i, 0] + at[0], pts[i, 1] + at[1], pts[i, 2] + at[2]
        for a in range(2 * r + 1):
            for b in range(2 * r + 1):
                if grid[x + a - r, y + b - r, z]:
                    out[a, b] += 1.0
    return out


def _blend(auto: F64, cross: F64) -> tuple[float, float]:
    """The sub-cell rest (x, y) of a shift, in cells. A surface moved by a fraction f of a
    cell lands in the next cell or stays, depending on where it was in its cell; over many
    surfaces the live cells are a blend of the model's cells moved by the two neighbouring
    whole shifts, weighted 1 - f and f. So the live-vs-model hit counts around the whole
    shift (``cross``, 5 x 5) are fitted (non-negative least squares) as a blend of the
    model's hits against itself (``auto``, 7 x 7) moved by the nine whole shifts
    around it; the rest is the weighted mean of those moves. (A parabola through the peak
    would be pulled to the whole cell by the surfaces lying along the axis, which match at
    every shift.)"""
    moves = [(u, v) for u in (-1, 0, 1) for v in (-1, 0, 1)]
    rows = [(a, b) for a in range(-2, 3) for b in range(-2, 3)]
    x = np.array([[auto[a - u + 3, b - v + 3] for u, v in moves] for a, b in rows])
    y = np.array([cross[a + 2, b + 2] for a, b in rows])
    active = list(range(len(moves)))
    w = np.zeros(len(moves))
    for _ in range(len(moves)):  # drop the negative weights until none is left
        sol = np.linalg.lstsq(x[:, active], y, rcond=None)[0]
        if np.all(sol >= 0):
            w[active] = sol
            break
        active = [k for k, v in zip(active, sol, strict=True) if v > 0]
        if not active:
            break
    if w.sum() <= 0:
        return 0.0, 0.0
    m = np.asarray(moves, np.float64)
    fx, fy = (w @ m) / w.sum()
    return float(fx), float(fy)


@nb.njit(cache=True)
def _smooth(grid: np.ndarray) -> np.ndarray:
    """[1, 2, 1] / 4 along each axis: a cell's occupancy spread over its neighbours, so the
    score of a whole-cell shift rewards a cell landing next to a live one too (a surface
    moved by a fraction of a cell is in one of two cells)."""
    nx, ny, nz = grid.shape
    a = np.zeros((nx, ny, nz), np.float32)
    for x in range(nx):
        for y in range(ny):
            for z in range(nz):
                if grid[x, y, z]:
                    a[x, y, z] = 1.0
    b = np.zeros_like(a)
    for x in range(nx):  # along x
        for y in range(ny):
            for z in range(nz):
                v = 0.5 * a[x, y, z]
                if x > 0:
                    v += 0.25 * a[x - 1, y, z]
                if x < nx - 1:
                    v += 0.25 * a[x + 1, y, z]
                b[x, y, z] = v
    for x in range(nx):  # along y
        for y in range(ny):
            for z in range(nz):
                v = 0.5 * b[x, y, z]
                if y > 0:
                    v += 0.25 * b[x, y - 1, z]
                if y < ny - 1:
                    v += 0.25 * b[x, y + 1, z]
                a[x, y, z] = v
    for x in range(nx):  # along z
        for y in range(ny):
            for z in range(nz):
                v = 0.5 * a[x, y, z]
                if z > 0:
                    v += 0.25 * a[x, y, z - 1]
                if z < nz - 1:
                    v += 0.25 * a[x, y, z + 1]
                b[x, y, z] = v
    return b


def _vertex(a: float, b: float, c: float) -> float:
    """Offset of the peak of the parabola through (-1, a), (0, b), (1, c)."""
    den = a - 2.0 * b + c
    return 0.0 if den >= 0 else float(np.clip(0.5 * (a - c) / den, -0.5, 0.5))


# ------------------------------------------------------------------------------ estimate


def _in_box(keys: I64, xs: I64, kmin: I64, kmax: I64) -> I64:
    """The rows of ``keys`` (sorted by x, ``xs`` its x column) inside [kmin, kmax]."""
    a, b = np.searchsorted(xs, [kmin[0], kmax[0] + 1])
    k = keys[a:b]
    return np.asarray(k[(k[:, 1] >= kmin[1]) & (k[:, 1] <= kmax[1]) & (k[:, 2] >= kmin[2])
                        & (k[:, 2] <= kmax[2])], np.int64)


def _windows(res: float, p: ShiftParams) -> tuple[int, int, int, I64]:
    """Search half-widths (x-y, z) and seen radius in cells, and how far around a box the
    grids reach (every lookup of :func:`_estimate` stays inside)."""
    s = max(int(math.ceil(p.search / res - 1e-9)), 1)
    sz = int(math.ceil(p.search_z / res - 1e-9))
    r = int(math.floor(p.seen_radius / res + 1e-9))
    return s, sz, r, np.array([max(s, r) + 4, max(s, r) + 4, max(sz, r) + 2], np.int64)


def _estimate(m: I64, m_all: I64, t: I64, kmin: I64, kmax: I64, res: float, p: ShiftParams
              ) -> tuple[F64, int, float] | None:
    """(delta, points, quality) of the model cells ``m`` of one object (inside [kmin, kmax],
    above its floor) against the live cells ``t`` around it; ``m_all``: the model's cells
    around it (all finest keys, ``t`` and ``m_all`` within the box grown by the
    :func:`_windows` pad). None when there is no estimate."""
    if m.shape[0] < p.min_points or t.shape[0] == 0:
        return None
    s, sz, r, pad = _windows(res, p)
    g0 = kmin - pad
    dims = kmax - kmin + 1 + 2 * pad

    def raster(k: I64) -> npt.NDArray[np.bool_]:
        g = np.zeros(tuple(int(v) for v in dims), np.bool_)
        k = k - g0  # inside by construction (fetched from the box grown by the pad)
        g[k[:, 0], k[:, 1], k[:, 2]] = True
        return g

    grid = raster(t)
    mi = np.ascontiguousarray(m - g0)
    seen = mi[_near(mi, grid, r, r)]
    n = int(seen.shape[0])
    if n < p.min_points:
        return None
    field = _smooth(grid)
    # whole-cell search on a thinned set of cells (every k-th: the peak of a rack's few
    # thousand cells does not need all of them), then the full set around that peak
    step = max(n // COARSE_POINTS, 1)
    sc = _scores(seen[::step], field, s, sz, np.zeros(3, np.int64))
    i, j, k = (int(v) for v in np.unravel_index(int(np.argmax(sc)), sc.shape))
    if i in (0, 2 * s) or j in (0, 2 * s) or (sz > 0 and k in (0, 2 * sz)):
        return None  # on the border: a larger shift, or no peak at all
    whole = np.array([i - s, j - s, k - sz], np.int64)
    # then on the cells with a live cell next to where they go: at the edge of what the live
    # map has seen so far, cells up to seen_radius beyond it would pull the estimate towards
    # that edge (their counterparts are not in the live map yet); a few rounds, as the cells
    # kept depend on the shift
    used = seen
    for _ in range(3):
        fine = _scores(used, field, 1, 1 if sz > 0 else 0, whole)
        a, b, c = (int(v) for v in np.unravel_index(int(np.argmax(fine)), fine.shape))
        step3 = np.array([a - 1, b - 1, c - 1 if sz > 0 else 0])
        whole = whole + step3
        if np.any(np.abs(whole[:2]) >= s) or (sz > 0 and abs(int(whole[2])) >= sz):
            return None
        used = seen[_near(np.ascontiguousarray(seen + whole), grid, 1, 1)]
        if used.shape[0] < p.min_points:
            return None
        if not step3.any():
            break
    q = seen + whole
    quality = float(np.count_nonzero(grid[q[:, 0], q[:, 1], q[:, 2]])) / n
    if quality < p.min_quality:
        return None
    fx, fy = _blend(_hits(used, raster(m_all), np.zeros(3, np.int64), 3),
                    _hits(used, grid, whole, 2))
    fz = 0.0
    if sz > 0:
        fine = _scores(used, field, 0, 1, whole)
        fz = _vertex(fine[0, 0, 0], fine[0, 0, 1], fine[0, 0, 2])
    return (whole + np.array([fx, fy, fz])) * res, int(used.shape[0]), quality


def _check_resolution(model: MapLike, target: MapLike) -> float:
    a, b = float(model.resolution), float(target.resolution)
    if not math.isclose(a, b, rel_tol=1e-6):
        raise ValueError(f"model resolution {a} differs from the target's {b}")
    return a


def estimate_shift(model: MapLike, target: MapLike, object_id: str, box: object,
                   params: ShiftParams | None = None) -> ObjectShift | None:
    """The shift of one object (no reference), or None (see the module docstring)."""
    out = estimate_shifts(model, target, {object_id: box}, params)
    return out[0] if out else None


def estimate_shifts(model: MapLike, target: MapLike, boxes: Mapping[str, object],
                    params: ShiftParams | None = None,
                    groups: Mapping[str, str] | None = None) -> list[ObjectShift]:
    """Shifts of the objects in ``boxes`` (id -> box: 6 numbers or (lo, hi)) that can be
    estimated, in ``boxes`` order, each with its group's reference (``groups``: id -> group
    name; objects without one have no reference)."""
    p = params or ShiftParams()
    res = _check_resolution(model, target)
    parsed = [(oid, _as_box(oid, b)) for oid, b in boxes.items()]
    if not parsed:
        return []
    # cells of both maps around all boxes, fetched once (per box it would repeat the work)
    keyboxes = []
    for _oid, (lo, hi) in parsed:
        kmin, kmax = _box_keys(lo, hi, res)
        kmin[2] = max(kmin[2], int(_box_keys(lo + p.floor_clearance, hi, res)[0][2]))
        keyboxes.append((kmin, kmax))
    grow = _windows(res, p)[3]
    lo_all = np.min([k[0] for k in keyboxes], axis=0)
    hi_all = np.max([k[1] for k in keyboxes], axis=0)
    mkeys = _by_x(_occupied_keys(model, lo_all - grow, hi_all + grow, _threshold(model, p)))
    tkeys = _by_x(_occupied_keys(target, lo_all - grow, hi_all + grow, _threshold(target, p)))
    mx, tx = mkeys[:, 0].copy(), tkeys[:, 0].copy()
    est: list[tuple[str, F64, F64, int, float]] = []
    for (oid, (lo, hi)), (kmin, kmax) in zip(parsed, keyboxes, strict=True):
        if np.any(kmin > kmax):
            continue
        around = _in_box(mkeys, mx, kmin - grow, kmax + grow)  # still sorted by x
        got = _estimate(_in_box(around, around[:, 0], kmin, kmax), around,
                        _in_box(tkeys, tx, kmin - grow, kmax + grow), kmin, kmax, res, p)
        if got is not None:
            est.append((oid, got[0], (lo + hi) / 2, got[1], got[2]))
    g = groups or {}
    members: dict[str, list[F64]] = {}
    for oid, d, _c, _n, _q in est:
        if g.get(oid):
            members.setdefault(g[oid], []).append(d)
    out = []
    for oid, d, c, n, q in est:
        grp = g.get(oid, "")
        ds = members.get(grp, []) if grp else []
        ref = np.median(np.asarray(ds), axis=0) if len(ds) >= p.min_group else None
        out.append(ObjectShift(
            object_id=oid, delta=_vec(d), center=_vec(c), points=n, quality=round(q, 4),
            group=grp, reference=None if ref is None else _vec(ref)))
    return out


def _vec(a: Sequence[float] | F64) -> tuple[float, float, float]:
    return (float(a[0]), float(a[1]), float(a[2]))
