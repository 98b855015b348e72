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
:func:`~.association.rack_registrations` asks for both).

Per cycle. The model map does not change during a run: its cells in and around each box
(and their hits against themselves, the model's side of the sub-cell fit) are made once and
kept in a :class:`ShiftCache` the caller passes to every :func:`estimate_shifts` call; a
cycle then reads only the live map (one pass over its leaves for all boxes) and registers.
Same shifts with or without it (``bench/shifts.py``: 8 racks at 0.04 m, see
docs/performance.md).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numba as nb
import numpy as np
import numpy.typing as npt
from pydantic import BaseModel, ConfigDict, Field

from octodiff.common.change_report import Vec3
from octodiff.common.occupancy_map import MapLike, OccupancyMap, occupied_threshold
from octodiff.common.octree_keys import KEY_OFFSET, MAX_KEY, TREE_DEPTH

__all__ = ["Box", "ObjectShift", "ShiftCache", "ShiftParams", "estimate_shift",
           "estimate_shifts", "occupied_keys", "parse_fixed"]

F64 = npt.NDArray[np.float64]
I64 = npt.NDArray[np.int64]
#: an object's world box (lo, hi), metres
Box = tuple[F64, F64]
#: cells the whole-cell search looks at (a thinned set; the refinement uses all)
COARSE_POINTS = 1500
#: largest grid around one box, cells (a 1.3 x 1.2 x 1.8 m rack's at 0.04 m: ~1e5; the
#: kernels index grids with 32-bit offsets)
MAX_GRID_CELLS = 1 << 27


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


def occupied_keys(m: MapLike, kmin: I64, kmax: I64, threshold: float) -> I64:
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
def _raster(keys: np.ndarray, depth: np.ndarray, log_odds: np.ndarray,
            threshold: np.floating[Any], g0: np.ndarray, dims: np.ndarray, offs: np.ndarray,
            out: np.ndarray, counts: np.ndarray) -> None:
    """Mark the occupied finest cells (``log_odds >= threshold``; a pruned leaf: each of its
    cells) of a leaf set in the racks' grids, all in ``out`` one after another (rack r's
    from ``offs[r]``, shape ``dims[r]``, origin key ``g0[r]``); ``counts[r]``: cells marked
    in rack r's (repeats included). One pass over the leaves for all racks: a finest leaf
    looks only at the racks whose grids cover its x (most leaves are finest ones)."""
    nr = g0.shape[0]
    ux0, ux1 = g0[0, 0], g0[0, 0] + dims[0, 0] - 1
    for q in range(1, nr):
        ux0 = min(ux0, g0[q, 0])
        ux1 = max(ux1, g0[q, 0] + dims[q, 0] - 1)
    w = ux1 - ux0 + 1
    start = np.zeros(w + 1, np.int64)  # racks covering each x, as compressed rows
    for q in range(nr):
        for x in range(g0[q, 0] - ux0, g0[q, 0] - ux0 + dims[q, 0]):
            start[x + 1] += 1
    for x in range(w):
        start[x + 1] += start[x]
    ids = np.empty(start[w], np.int64)
    fill = start[:w].copy()
    for q in range(nr):
        for x in range(g0[q, 0] - ux0, g0[q, 0] - ux0 + dims[q, 0]):
            ids[fill[x]] = q
            fill[x] += 1
    # the occupied leaves first (about a fifth of a map's), gathered without a branch
    occ = np.empty(keys.shape[0], np.int64)
    n = 0
    for i in range(keys.shape[0]):
        occ[n] = i
        n += log_odds[i] >= threshold
    for li in occ[:n]:
        kx, ky, kz = np.int64(keys[li, 0]), np.int64(keys[li, 1]), np.int64(keys[li, 2])
        d = np.int64(depth[li])
        if d >= TREE_DEPTH:
            if kx < ux0 or kx > ux1:
                continue
            for j in range(start[kx - ux0], start[kx - ux0 + 1]):
                q = ids[j]
                gy, gz = ky - g0[q, 1], kz - g0[q, 2]
                if 0 <= gy < dims[q, 1] and 0 <= gz < dims[q, 2]:
                    out[offs[q] + ((kx - g0[q, 0]) * dims[q, 1] + gy) * dims[q, 2] + gz] = True
                    counts[q] += 1
            continue
        size = np.int64(1) << (TREE_DEPTH - d)  # a pruned leaf: few, so every rack is tried
        for q in range(nr):
            ax, bx = max(kx - g0[q, 0], 0), min(kx + size - g0[q, 0], dims[q, 0])
            ay, by = max(ky - g0[q, 1], 0), min(ky + size - g0[q, 1], dims[q, 1])
            az, bz = max(kz - g0[q, 2], 0), min(kz + size - g0[q, 2], dims[q, 2])
            for gx in range(ax, bx):
                for gy in range(ay, by):
                    for gz in range(az, bz):
                        out[offs[q] + (gx * dims[q, 1] + gy) * dims[q, 2] + gz] = True
                        counts[q] += 1


@nb.njit(cache=True)
def _self_hits(pts: np.ndarray, grid: np.ndarray, r: int) -> np.ndarray:
    """Per point of ``pts``: is ``grid`` set at it + (a, b, 0), for a, b in [-r, r] (row i,
    column a * (2r + 1) + b). Summed over any subset of the points it is that subset's
    hit counts against the model itself: the model's side of :func:`_blend`, tabled once."""
    side = 2 * r + 1
    out = np.zeros((pts.shape[0], side * side), np.uint8)
    for i in range(pts.shape[0]):
        x, y, z = pts[i, 0], pts[i, 1], pts[i, 2]
        for a in range(side):
            for b in range(side):
                if grid[x + a - r, y + b - r, z]:
                    out[i, a * side + b] = 1
    return out


@nb.njit(cache=True)
def _field(grid: np.ndarray) -> np.ndarray:
    """[1, 2, 1] along each axis (64 x the normalised [1, 2, 1] / 4, so small integers): a
    cell's occupancy spread over its neighbours, so the score of a whole-cell shift rewards
    a cell landing next to a live one too (a surface moved by a fraction of a cell is in one
    of two cells)."""
    nx, ny, nz = grid.shape
    a = np.zeros((nx, ny, nz), np.uint8)
    b = np.zeros((nx, ny, nz), np.uint8)
    for x in range(nx):  # along x (up to 4)
        for y in range(ny):
            for z in range(nz):
                v = 2 * np.int64(grid[x, y, z])
                if x > 0:
                    v += np.int64(grid[x - 1, y, z])
                if x < nx - 1:
                    v += np.int64(grid[x + 1, y, z])
                b[x, y, z] = v
    for x in range(nx):  # along y (up to 16)
        for y in range(ny):
            for z in range(nz):
                v = 2 * np.int64(b[x, y, z])
                if y > 0:
                    v += np.int64(b[x, y - 1, z])
                if y < ny - 1:
                    v += np.int64(b[x, y + 1, z])
                a[x, y, z] = v
    for x in range(nx):  # along z (up to 64)
        for y in range(ny):
            v0 = np.int64(0)
            v1 = np.int64(a[x, y, 0])
            for z in range(nz):
                v2 = np.int64(a[x, y, z + 1]) if z < nz - 1 else np.int64(0)
                b[x, y, z] = 2 * v1 + v0 + v2
                v0, v1 = v1, v2
    return b


@nb.njit(cache=True)
def _points(base: np.ndarray, rows: np.ndarray, step: int, at: int) -> np.ndarray:
    """Flat grid indices ``base[rows[::step]] + at``, unsigned: every index below is inside
    the grid, and unsigned ones spare numba's negative-index wraparound, so the loops over
    points vectorise (3-4 x faster)."""
    n = (rows.shape[0] + step - 1) // step
    out = np.empty(n, np.uint32)
    for k in range(n):
        out[k] = base[rows[k * step]] + at
    return out


@nb.njit(cache=True)
def _near(pts: np.ndarray, grid: np.ndarray, r: int, rz: int, sx: int, sy: int
          ) -> np.ndarray:
    """Is any cell of ``grid`` (flat; ``sx``, ``sy``: its x and y strides) within (r, r, rz)
    of each point set? ``pts``: the points' flat indices less (r, r, rz)."""
    out = np.zeros(pts.shape[0], np.bool_)
    for k in range(pts.shape[0]):
        found = False
        for a in range(2 * r + 1):
            for b in range(2 * r + 1):
                q = pts[k] + np.uint32(a * sx + b * sy)
                for c in range(2 * rz + 1):
                    if grid[q + np.uint32(c)]:
                        found = True
                        break
                if found:
                    break
            if found:
                break
        out[k] = found
    return out


@nb.njit(cache=True)
def _scores(pts: np.ndarray, field: np.ndarray, s: int, sz: int, sx: int, sy: int
            ) -> np.ndarray:
    """Sum of ``field`` (flat) at the points + every shift in [-s, s]^2 x [-sz, sz] (cells),
    flat in (x, y, z) order; ``pts``: the points' flat indices less (s, s, sz). Integers
    (the field is 64 x the smoothed occupancy): exact in any order."""
    nb_, nc = 2 * s + 1, 2 * sz + 1
    out = np.zeros(nb_ * nb_ * nc, np.int64)
    for a in range(nb_):
        for b in range(nb_):
            for c in range(nc):
                off = np.uint32(a * sx + b * sy + c)
                acc = np.uint64(0)
                for k in range(pts.shape[0]):
                    acc += field[pts[k] + off]
                out[(a * nb_ + b) * nc + c] = acc
    return out


@nb.njit(cache=True)
def _argmax3(acc: np.ndarray, nb_: int, nc: int) -> tuple[int, int, int]:
    """(a, b, c) of the first largest entry of ``acc`` (flat, shape (nb_, nb_, nc)), as
    ``np.unravel_index(np.argmax(...))``."""
    best = 0
    for k in range(1, acc.shape[0]):
        if acc[k] > acc[best]:
            best = k
    return best // (nb_ * nc), (best // nc) % nb_, best % nc


@nb.njit(cache=True)
def _register(m: np.ndarray, grid: np.ndarray, auto: np.ndarray, s: int, sz: int, r: int,
              min_points: int, coarse_points: int
              ) -> tuple[int, np.ndarray, int, int, int, np.ndarray, np.ndarray, np.ndarray]:
    """One object's registration up to the sub-cell fit (see the module docstring): the
    model cells ``m`` (grid indices) against the live ``grid`` (bool, C order). Returns
    (status: 0 ok, 1 too few seen cells, 2 peak on the window's border, 3 refined out of the
    window, 4 too few cells kept; the whole-cell shift; seen cells; of them found occupied
    at the shift; cells used; the model's and the live map's hit counts around the shift
    for :func:`_blend` (7 x 7, 5 x 5); the scores at vertical steps -1, 0, 1 (x 64))."""
    nx, ny, nz = grid.shape
    sy, sx = nz, ny * nz
    g = grid.reshape(grid.size).view(np.uint8)
    f = _field(grid).reshape(grid.size)
    whole = np.zeros(3, np.int64)
    hm, hl, fz = np.zeros((7, 7)), np.zeros((5, 5)), np.zeros(3)
    base = m[:, 0] * sx + m[:, 1] * sy + m[:, 2]
    allm = np.arange(m.shape[0])
    seen = np.nonzero(_near(_points(base, allm, 1, -r * (sx + sy + 1)), g, r, r, sx, sy))[0]
    n = seen.shape[0]
    if n < min_points:
        return 1, whole, n, 0, 0, hm, hl, fz
    # whole-cell search on a thinned set of cells (every k-th: the peak of a rack's few
    # thousand cells does not need all of them), then the full set around that peak
    step = max(n // coarse_points, 1)
    sc = _scores(_points(base, seen, step, -s * (sx + sy) - sz), f, s, sz, sx, sy)
    i, j, k = _argmax3(sc, 2 * s + 1, 2 * sz + 1)
    if i == 0 or i == 2 * s or j == 0 or j == 2 * s or (sz > 0 and (k == 0 or k == 2 * sz)):
        return 2, whole, n, 0, 0, hm, hl, fz  # on the border: a larger shift, or no peak
    whole[0], whole[1], whole[2] = i - s, j - s, k - sz
    # then on the cells with a live cell next to where they go: at the edge of what the live
    # map has seen so far, cells up to seen_radius beyond it would pull the estimate towards
    # that edge (their counterparts are not in the live map yet); a few rounds, as the cells
    # kept depend on the shift
    used = seen
    hz = 1 if sz > 0 else 0
    for _ in range(3):
        at = whole[0] * sx + whole[1] * sy + whole[2]
        fine = _scores(_points(base, used, 1, at - sx - sy - hz), f, 1, hz, sx, sy)
        a, b, c = _argmax3(fine, 3, 2 * hz + 1)
        da, db, dc = a - 1, b - 1, (c - 1 if sz > 0 else 0)
        whole[0] += da
        whole[1] += db
        whole[2] += dc
        if abs(whole[0]) >= s or abs(whole[1]) >= s or (sz > 0 and abs(whole[2]) >= sz):
            return 3, whole, n, 0, 0, hm, hl, fz
        at = whole[0] * sx + whole[1] * sy + whole[2]
        used = seen[_near(_points(base, seen, 1, at - sx - sy - 1), g, 1, 1, sx, sy)]
        if used.shape[0] < min_points:
            return 4, whole, n, 0, 0, hm, hl, fz
        if da == 0 and db == 0 and dc == 0:
            break
    at = whole[0] * sx + whole[1] * sy + whole[2]
    found = _scores(_points(base, seen, 1, at), g, 0, 0, sx, sy)[0]
    cross = _scores(_points(base, used, 1, at - 2 * (sx + sy)), g, 2, 0, sx, sy)
    hits = np.zeros(auto.shape[1], np.int64)  # the model's: its table, summed
    for q in used:
        for t in range(auto.shape[1]):
            hits[t] += auto[q, t]
    for t in range(49):
        hm[t // 7, t % 7] = hits[t]
        if t < 25:
            hl[t // 5, t % 5] = cross[t]
    if sz > 0:
        v = _scores(_points(base, used, 1, at - 1), f, 0, 1, sx, sy)
        fz[0], fz[1], fz[2] = v[0], v[1], v[2]
    return 0, whole, n, found, used.shape[0], hm, hl, fz


#: :func:`_blend`'s moves (u, v), the fitted hit counts' shifts (a, b), and where each
#: design-matrix entry auto[a - u, b - v] and each cross[a, b] is (index arrays, made once)
_MOVES = np.array([(u, v) for u in (-1, 0, 1) for v in (-1, 0, 1)], np.float64)
_ROWS = [(a, b) for a in range(-2, 3) for b in range(-2, 3)]
_AUTO_IX = (np.array([[a - int(u) + 3 for u, _v in _MOVES] for a, _b in _ROWS]),
            np.array([[b - int(v) + 3 for _u, v in _MOVES] for _a, b in _ROWS]))
_CROSS_IX = (np.array([a + 2 for a, _b in _ROWS]), np.array([b + 2 for _a, b in _ROWS]))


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
    x = auto[_AUTO_IX]
    y = cross[_CROSS_IX]
    active = list(range(len(_MOVES)))
    w = np.zeros(len(_MOVES))
    for _ in range(len(_MOVES)):  # drop the negative weights until none is left
        sol = np.linalg.lstsq(x[:, active], y, rcond=None)[0]
        if np.all(sol >= 0):
            w[active] = sol
            break
        active = [k for k, v in zip(active, sol, strict=True) if v > 0]
        if not active:
            break
    if w.sum() <= 0:
        return 0.0, 0.0
    fx, fy = (w @ _MOVES) / w.sum()
    return float(fx), float(fy)


def _vertex(a: float, b: float, c: float) -> float:
    """Offset of the peak of the parabola through (-1, a), (0, b), (1, c)."""
    den = a - 2.0 * b + c
    return 0.0 if den >= 0 else float(np.clip(0.5 * (a - c) / den, -0.5, 0.5))


# ------------------------------------------------------------------------------ model side


def _in_box(keys: I64, xs: I64, kmin: I64, kmax: I64) -> I64:
    """The rows of ``keys`` (sorted by x, ``xs`` its x column) inside [kmin, kmax]."""
    a, b = np.searchsorted(xs, [kmin[0], kmax[0] + 1])
    k = keys[a:b]
    return np.asarray(k[(k[:, 1] >= kmin[1]) & (k[:, 1] <= kmax[1]) & (k[:, 2] >= kmin[2])
                        & (k[:, 2] <= kmax[2])], np.int64)


def _windows(res: float, p: ShiftParams) -> tuple[int, int, int, I64]:
    """Search half-widths (x-y, z) and seen radius in cells, and how far around a box the
    grids reach (every lookup of :func:`_register` stays inside)."""
    s = max(int(math.ceil(p.search / res - 1e-9)), 1)
    sz = int(math.ceil(p.search_z / res - 1e-9))
    r = int(math.floor(p.seen_radius / res + 1e-9))
    return s, sz, r, np.array([max(s, r) + 4, max(s, r) + 4, max(sz, r) + 2], np.int64)


@dataclass(frozen=True)
class _Rack:
    """One object's model side: its grid (origin key ``g0``, shape ``dims``: the box above
    its floor grown by the :func:`_windows` pad), the model's cells in the box above the
    floor as grid indices (``m``, in the order the model gave them: the thinned whole-cell
    search takes every k-th), and their :func:`_self_hits` table."""

    object_id: str
    center: F64
    g0: I64
    dims: I64
    m: I64
    auto: npt.NDArray[np.uint8]


@dataclass(frozen=True)
class _ModelCells:
    racks: list[_Rack]
    fetch: tuple[I64, I64]  # key box around all grids (the live leaves fetched per cycle)
    g0: I64  # (R, 3) the racks' grids, for :func:`_raster`
    dims: I64
    offs: I64  # (R + 1,) where each grid starts in the flat buffer


def _model_cells(model: MapLike, parsed: Sequence[tuple[str, Box]], res: float,
                 p: ShiftParams) -> _ModelCells:
    """What :func:`estimate_shifts` needs of the model map for ``parsed`` boxes."""
    s, sz, r, grow = _windows(res, p)
    keyboxes = []
    for oid, (lo, hi) in parsed:
        kmin, kmax = _box_keys(lo, hi, res)
        kmin[2] = max(kmin[2], int(_box_keys(lo + p.floor_clearance, hi, res)[0][2]))
        keyboxes.append((oid, (lo + hi) / 2, kmin, kmax))
    lo_all = np.min([k[2] for k in keyboxes], axis=0) - grow
    hi_all = np.max([k[3] for k in keyboxes], axis=0) + grow
    # cells of the model around all boxes, fetched once (per box it would repeat the work)
    thr = occupied_threshold(model, p.occupancy_threshold)
    mkeys = _by_x(occupied_keys(model, lo_all, hi_all, thr))
    mx = mkeys[:, 0].copy()
    racks = []
    for oid, center, kmin, kmax in keyboxes:
        if np.any(kmin > kmax):
            continue  # no cell centre in the box (above its floor)
        around = _in_box(mkeys, mx, kmin - grow, kmax + grow)  # still sorted by x
        m = _in_box(around, around[:, 0], kmin, kmax)
        g0 = kmin - grow
        dims = kmax - kmin + 1 + 2 * grow
        if int(np.prod(dims)) > MAX_GRID_CELLS:
            raise ValueError(f"box of {oid!r}: {int(np.prod(dims))} cells at {res} m around "
                             f"it, more than {MAX_GRID_CELLS}: too large to register")
        grid = np.zeros(tuple(int(v) for v in dims), np.bool_)
        k = around - g0  # inside by construction (fetched from the box grown by the pad)
        grid[k[:, 0], k[:, 1], k[:, 2]] = True
        mi = np.ascontiguousarray(m - g0)
        racks.append(_Rack(oid, center, g0, dims, mi, _self_hits(mi, grid, 3)))
    g0s = np.array([rk.g0 for rk in racks], np.int64).reshape(-1, 3)
    dims_all = np.array([rk.dims for rk in racks], np.int64).reshape(-1, 3)
    offs = np.concatenate([[0], np.cumsum(np.prod(dims_all, axis=1))]).astype(np.int64)
    return _ModelCells(racks, (np.clip(lo_all, 0, MAX_KEY), np.clip(hi_all, 0, MAX_KEY)),
                       g0s, dims_all, offs)


class ShiftCache:
    """The model map's side of :func:`estimate_shifts` (its cells in and around each box),
    kept between calls: the model map does not change during a run, the live map does, so a
    caller that registers every cycle (the comparator, ``drive``) keeps one and passes it as
    ``cache``. It is made again whenever the model map (another object), the boxes or the
    parameters it depends on differ from the last call's. A model map changed in place is
    not noticed: give a changed map as a new object (or use a new cache)."""

    def __init__(self) -> None:
        self._model: MapLike | None = None
        self._key: tuple[object, ...] | None = None
        self._cells: _ModelCells | None = None
        #: how many times the model's side was made (once per model map, boxes and params)
        self.builds = 0

    def prepare(self, model: MapLike, boxes: Mapping[str, object],
                params: ShiftParams | None = None) -> None:
        """Make the model's side now (else the first :func:`estimate_shifts` call does)."""
        p = params or ShiftParams()
        self._get(model, [(oid, _as_box(oid, b)) for oid, b in boxes.items()],
                  float(model.resolution), p)

    def _get(self, model: MapLike, parsed: Sequence[tuple[str, Box]], res: float,
             p: ShiftParams) -> _ModelCells:
        key = (res, occupied_threshold(model, p.occupancy_threshold), _windows(res, p)[:3],
               p.floor_clearance,
               tuple((oid, tuple(lo.tolist()), tuple(hi.tolist())) for oid, (lo, hi) in parsed))
        if self._cells is None or self._model is not model or self._key != key:
            self._cells = _model_cells(model, parsed, res, p)
            self._model, self._key = model, key
            self.builds += 1
        return self._cells


# ------------------------------------------------------------------------------ estimate


def _estimate(rk: _Rack, grid: npt.NDArray[np.bool_], live_cells: int, res: float,
              p: ShiftParams) -> tuple[F64, int, float] | None:
    """(delta, points, quality) of one object's model cells against the live cells ``grid``
    around it (``live_cells`` of them marked). None when there is no estimate."""
    if rk.m.shape[0] < p.min_points or live_cells == 0:
        return None
    s, sz, r, _pad = _windows(res, p)
    status, whole, n, found, used, hm, hl, fz3 = _register(
        rk.m, grid, rk.auto, s, sz, r, p.min_points, COARSE_POINTS)
    if status:
        return None
    quality = float(found) / n
    if quality < p.min_quality:
        return None
    fx, fy = _blend(hm, hl)
    fz = _vertex(fz3[0] / 64.0, fz3[1] / 64.0, fz3[2] / 64.0) if sz > 0 else 0.0
    return (whole + np.array([fx, fy, fz])) * res, int(used), quality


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
                    groups: Mapping[str, str] | None = None, *,
                    cache: ShiftCache | None = None) -> list[ObjectShift]:
    """Shifts of the objects in ``boxes`` (id -> box: 6 numbers or (lo, hi)) that can be
    estimated, in ``boxes`` order, each with its group's reference (``groups``: id -> group
    name; objects without one have no reference). ``cache``: keeps the model map's side
    between calls (:class:`ShiftCache`; the same shifts, without re-reading the model)."""
    p = params or ShiftParams()
    res = _check_resolution(model, target)
    parsed = [(oid, _as_box(oid, b)) for oid, b in boxes.items()]
    if not parsed:
        return []
    if cache is not None and not isinstance(cache, ShiftCache):
        raise TypeError(f"cache: need a ShiftCache, got {type(cache).__name__}")
    cells = (cache or ShiftCache())._get(model, parsed, res, p)
    est: list[tuple[str, F64, F64, int, float]] = []
    if cells.racks:
        # the live map's occupied cells around all boxes, into every rack's grid in one pass
        if isinstance(target, OccupancyMap):
            lo, hi = cells.fetch
            lv = target.leaves((lo - KEY_OFFSET + 0.5) * res, (hi - KEY_OFFSET + 0.5) * res,
                               ordered=False)
        else:
            lv = target
        buf = np.zeros(int(cells.offs[-1]), np.bool_)
        counts = np.zeros(len(cells.racks), np.int64)
        # the threshold as the leaves store log-odds (numpy compares a float32 array with
        # a Python float in float32: so must the kernel)
        thr = lv.log_odds.dtype.type(occupied_threshold(target, p.occupancy_threshold))
        _raster(lv.keys, lv.depth, lv.log_odds, thr, cells.g0, cells.dims, cells.offs, buf,
                counts)
        for ri, rk in enumerate(cells.racks):
            grid = buf[cells.offs[ri]:cells.offs[ri + 1]].reshape(tuple(int(v) for v in rk.dims))
            got = _estimate(rk, grid, int(counts[ri]), res, p)
            if got is not None:
                est.append((rk.object_id, got[0], rk.center, got[1], got[2]))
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
