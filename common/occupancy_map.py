"""`OccupancyMap`: a probabilistic 3D occupancy map with OctoMap's semantics.

Same key space as OctoMap (16 levels, key = floor(coord / res) + 32768), float32 log-odds per
leaf, OctoMap's sensor model and clamping (`SensorModel`), ray casting that reproduces
``OcTree::insertPointCloud`` cell for cell, and eager pruning of uniform nodes. Storage is a
sparse set of dense 8^3 blocks plus pruned leaves (see `voxel_store`), so a scan is traced
into a scratch grid by compiled parallel code and applied block by block.

    >>> m = OccupancyMap(0.05)
    >>> m.insert_point_cloud([[1.0, 0.0, 0.0]], origin=[0.0, 0.0, 0.0])
    ScanStats(points=1, rays=1, dropped_nonfinite=0, dropped_out_of_bounds=0, blocks=...)
    >>> m.query([[1.0, 0.0, 0.0], [0.5, 0.0, 0.0], [0.0, 1.0, 0.0]]).state.tolist()
    [2, 1, 0]
"""

from __future__ import annotations

import enum
import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TypeAlias

import numpy as np
import numpy.typing as npt

from octodiff.common import voxel_store as vs
from octodiff.common.camera import Intrinsics, depth_to_points, transform_points
from octodiff.common.leaves import LeafSet, max_likelihood, prune_leaves
from octodiff.common.octree_keys import KEY_OFFSET, MAX_KEY, TREE_DEPTH, check_resolution
from octodiff.common.raycast import (
    block_flags,
    discretize_endpoints,
    discretize_in_box,
    mark_depth_fast,
    mark_scan,
    prepare_scan,
)
from octodiff.common.sensor_model import SensorModel, logodds

# Largest scratch grid one pass may use; larger scans are traced in slabs.
SCRATCH_LIMIT_BYTES = 256 << 20


class CellState(enum.IntEnum):
    UNKNOWN = 0
    FREE = 1
    OCCUPIED = 2


@dataclass(frozen=True)
class ScanStats:
    """What one scan insertion did."""

    points: int
    rays: int
    dropped_nonfinite: int
    dropped_out_of_bounds: int
    blocks: int  # 8^3 blocks whose cells changed


@dataclass(frozen=True)
class QueryResult:
    state: npt.NDArray[np.int8]  # CellState per point
    log_odds: npt.NDArray[np.float32]  # NaN where unknown
    depth: npt.NDArray[np.int8]  # depth of the leaf holding the point, -1 where unknown


def _as_points(points: npt.ArrayLike, name: str = "points") -> npt.NDArray[np.float32]:
    arr = np.asarray(points)
    if arr.ndim == 1 and arr.shape[0] == 3:
        arr = arr[None, :]
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise ValueError(f"{name} must have shape (N, 3), got {arr.shape}")
    if not np.issubdtype(arr.dtype, np.number):
        raise ValueError(f"{name} must be numeric, got dtype {arr.dtype}")
    return np.ascontiguousarray(arr, dtype=np.float32)


def _as_origin(origin: npt.ArrayLike) -> npt.NDArray[np.float32]:
    o = np.asarray(origin, dtype=np.float64).reshape(-1)
    if o.shape != (3,) or not np.all(np.isfinite(o)):
        raise ValueError(f"origin must be 3 finite numbers, got {origin!r}")
    return o.astype(np.float32)


def _as_max_range(max_range: float) -> float:
    # NaN would clip every ray end to NaN and size the scan's key box from garbage (a hang)
    r = float(max_range)
    if math.isnan(r):
        raise ValueError("max_range must be a number (negative: unlimited), got NaN")
    return r


def _estimate_focal(grid: np.ndarray, origin: np.ndarray) -> float:
    """Focal length in pixels of an organised cloud: 1 / median angle between the rays of
    horizontally adjacent pixels."""
    d = grid.astype(np.float64) - origin
    n = np.linalg.norm(d, axis=2, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        u = d / n
        cosang = (u[:, 1:] * u[:, :-1]).sum(axis=2)
    cosang = cosang[np.isfinite(cosang)]
    if cosang.size == 0:
        raise ValueError("cannot estimate the focal length: no adjacent valid pixels")
    ang = float(np.median(np.arccos(np.clip(cosang, -1.0, 1.0))))
    return 1.0 / ang if ang > 0 else float("inf")


class OccupancyMap:
    """Occupancy map at one resolution. Not thread-safe: one writer at a time."""

    def __init__(self, resolution: float, sensor_model: SensorModel | None = None) -> None:
        self.resolution = check_resolution(resolution)
        self.sensor_model = sensor_model or SensorModel()
        self._params = self.sensor_model.kernel_params()
        self._blocks = vs.HashTable(1024)
        self._coarse = vs.HashTable(1024)
        self._pool = np.empty((0, vs.BLOCK_CELLS), dtype=np.float32)
        self._free_slots = np.empty(0, dtype=np.int64)
        self._nfree = np.zeros(1, dtype=np.int64)
        self._depth_count = np.zeros(TREE_DEPTH + 1, dtype=np.int64)
        self._scratch = np.zeros(0, dtype=np.uint8)
        self._changed: set[int] = set()

    # ------------------------------------------------------------------ capacity
    def _reserve_blocks(self, extra: int) -> None:
        self._blocks.reserve(extra)
        if self._nfree[0] >= extra:
            return
        old = self._pool.shape[0]
        grow = max(extra - int(self._nfree[0]), old // 2, 64)
        pool = np.empty((old + grow, vs.BLOCK_CELLS), dtype=np.float32)
        pool[:old] = self._pool
        self._pool = pool
        free = np.empty(self._free_slots.shape[0] + grow, dtype=np.int64)
        n = int(self._nfree[0])
        free[:n] = self._free_slots[:n]
        free[n : n + grow] = np.arange(old + grow - 1, old - 1, -1)
        self._free_slots = free
        self._nfree[0] = n + grow

    # ------------------------------------------------------------------ insertion
    def insert_point_cloud(
        self,
        points: npt.ArrayLike,
        origin: npt.ArrayLike,
        max_range: float = -1.0,
        *,
        discretize: bool = False,
    ) -> ScanStats:
        """Integrate one scan, as OctoMap's ``insertPointCloud(scan, origin, max_range)``.

        Cells along each ray become free, the end cell occupied; a ray longer than
        ``max_range`` (if >= 0) only clears up to ``max_range``. Within the scan each cell is
        updated once, occupied winning over free. NaN/Inf points are dropped and counted.
        ``discretize=True`` is OctoMap's fast variant: one ray per distinct end cell.
        """
        pts = _as_points(points)
        o = _as_origin(origin)
        max_range = _as_max_range(max_range)
        okey = np.floor(o.astype(np.float64) / self.resolution) + KEY_OFFSET
        if not ((okey >= 0) & (okey <= MAX_KEY)).all():
            raise ValueError(f"origin {o.tolist()} is outside the map's key space")
        n_in = pts.shape[0]
        pts, dropped_nonfinite, dropped_oob, kmin, kmax = prepare_scan(
            pts, o, float(max_range), self.resolution
        )
        n_blocks = 0
        if len(pts):
            n_blocks = self._trace_and_apply(pts, o, float(max_range), kmin, kmax, discretize)
        return ScanStats(n_in, int(pts.shape[0]), dropped_nonfinite, dropped_oob, n_blocks)

    def insert_depth_image(
        self,
        depth: npt.NDArray[np.generic],
        intrinsics: Intrinsics,
        camera_pose: npt.ArrayLike,
        depth_scale: float = 1000.0,
        max_range: float = -1.0,
        *,
        fast: bool = False,
    ) -> ScanStats:
        """Integrate a depth image: ``camera_pose`` is the 4x4 world-from-camera transform of
        the optical frame (x right, y down, z forward); pixels without depth are skipped.

        ``fast=True`` traces each pixel's ray only where no coarser pixel grid already
        covers it densely (see `insert_organized_cloud`)."""
        pose = np.asarray(camera_pose, dtype=np.float64)
        if pose.shape != (4, 4) or not np.all(np.isfinite(pose)):
            raise ValueError(f"camera_pose must be a finite 4x4 matrix, got shape {pose.shape}")
        cam = depth_to_points(depth, intrinsics, depth_scale)
        world = transform_points(cam, pose)
        if fast:
            grid = world.reshape(intrinsics.height, intrinsics.width, 3)
            focal = min(intrinsics.fx, intrinsics.fy)
            return self.insert_organized_cloud(grid, pose[:3, 3], max_range, focal=focal)
        world = world[np.isfinite(cam[:, 2])]
        return self.insert_point_cloud(world, pose[:3, 3], max_range)

    def insert_organized_cloud(
        self,
        points: npt.ArrayLike,
        origin: npt.ArrayLike,
        max_range: float = -1.0,
        *,
        focal: float | None = None,
        alpha: float = 1.0,
    ) -> ScanStats:
        """Fast mode for an organised cloud (H x W x 3, NaN where no return) seen from one
        origin, e.g. a depth camera frame: the occupied cells are exactly those of
        `insert_point_cloud`; free space is traced only where it is not already covered by
        the rays of a coarser pixel grid less than ``alpha`` cells apart, so most of each
        ray's near part is skipped. What it trades: free cells at the borders of the frustum
        and of depth edges, where the skipped rays would have clipped a cell that no coarser
        ray crosses. ``alpha`` <= 0.7 guarantees every cell inside a bundle is still crossed
        (a cube shows a disc of radius s/2 to any ray); the default 1.0 is measured to agree
        on >= 99.99 % of the known volume with the exact mode on noisy rack frames and is
        ~15 % faster (bench/mapping.py). ``focal``: the camera's focal length in pixels
        (estimated from the cloud if not given)."""
        grid = np.asarray(points)
        if grid.ndim != 3 or grid.shape[2] != 3:
            raise ValueError(f"an organised cloud must have shape (H, W, 3), got {grid.shape}")
        h, w = grid.shape[:2]
        pts = _as_points(grid.reshape(-1, 3))
        o = _as_origin(origin)
        max_range = _as_max_range(max_range)
        if focal is None:
            focal = _estimate_focal(pts.reshape(h, w, 3), o)
        if not (focal > 0 and np.isfinite(focal)):
            raise ValueError(f"focal must be a positive number of pixels, got {focal}")
        if not 0 < alpha <= 2.0:
            raise ValueError(f"alpha must be in (0, 2], got {alpha}")
        okey = np.floor(o.astype(np.float64) / self.resolution) + KEY_OFFSET
        if not ((okey >= 0) & (okey <= MAX_KEY)).all():
            raise ValueError(f"origin {o.tolist()} is outside the map's key space")
        kept, n_nan, n_oob, kmin, kmax = prepare_scan(pts, o, float(max_range), self.resolution)
        if n_oob:  # out-of-key-space points: drop them as the exact path does
            bad = ~np.isfinite(pts).all(axis=1)
            keys = np.floor(pts.astype(np.float64) / self.resolution) + KEY_OFFSET
            with np.errstate(invalid="ignore"):
                bad |= ~((keys >= 0) & (keys <= MAX_KEY)).all(axis=1)
            pts = pts.copy()
            pts[bad] = np.nan
        n_blocks = 0
        if len(kept):
            n_blocks = self._mark_and_apply(
                lambda scratch, k0, dims: mark_depth_fast(
                    pts, h, w, o, float(max_range), self.resolution, float(focal), alpha,
                    scratch, k0, dims,
                ),
                kmin, kmax,
            )
        return ScanStats(h * w, int(len(kept)), int(n_nan), int(n_oob), n_blocks)

    def _trace_and_apply(
        self, pts: np.ndarray, o: np.ndarray, max_range: float, kmin: np.ndarray,
        kmax: np.ndarray, discretize: bool,
    ) -> int:
        res = self.resolution
        if discretize:
            k0, dims, slab = self._scratch_box(kmin, kmax)
            if slab >= dims[2]:
                self._ensure_scratch(int(dims.prod()))
                pts = discretize_in_box(pts, res, self._scratch, k0, dims)
            else:
                pts = discretize_endpoints(pts, res)
        return self._mark_and_apply(
            lambda scratch, k0, dims: mark_scan(pts, o, max_range, res, scratch, k0, dims),
            kmin, kmax,
        )

    def _scratch_box(
        self, kmin: np.ndarray, kmax: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, int]:
        """The cell box [kmin, kmax] rounded out to whole 8^3 blocks, and the z extent of
        the slabs it is traced in so that one scratch grid stays under the limit."""
        k0 = (kmin >> 3) << 3
        dims = ((kmax >> 3) << 3) + 8 - k0
        slab = max(8, (SCRATCH_LIMIT_BYTES // int(dims[0] * dims[1])) // 8 * 8)
        return k0, dims, slab

    def _mark_and_apply(
        self,
        mark: Callable[[np.ndarray, np.ndarray, np.ndarray], None],
        kmin: np.ndarray,
        kmax: np.ndarray,
    ) -> int:
        """Run a marking kernel over the scan's scratch box (slab by slab when it is too
        large; each slab keeps only its own cells, so the result is the same) and apply."""
        k0, dims, slab = self._scratch_box(kmin, kmax)
        touched_total = 0
        for z0 in range(int(k0[2]), int(k0[2] + dims[2]), slab):
            sk0 = np.array([k0[0], k0[1], z0], dtype=np.int64)
            sdims = np.array([dims[0], dims[1], min(slab, int(k0[2] + dims[2]) - z0)])
            ncell = int(sdims.prod())
            self._ensure_scratch(ncell)
            scratch = self._scratch[:ncell]
            try:
                mark(scratch, sk0, sdims)
                flags = np.empty(ncell // vs.BLOCK_CELLS, dtype=np.uint8)
                block_flags(scratch, sdims, flags)
                touched_total += self._apply(scratch, flags, sk0, sdims)
            except BaseException:
                self._scratch[:] = 0  # never let a half-applied scan leak into the next
                raise
        return touched_total

    def _ensure_scratch(self, ncell: int) -> None:
        # kept between scans and left all-zero by apply_scan, so no clearing per scan
        if self._scratch.shape[0] < ncell:
            self._scratch = np.zeros(ncell, dtype=np.uint8)

    def _apply(
        self, scratch: np.ndarray, flags: np.ndarray, k0: np.ndarray, dims: np.ndarray
    ) -> int:
        n_flagged = int(np.count_nonzero(flags))
        if n_flagged == 0:
            return 0
        self._reserve_blocks(n_flagged)
        touched = np.empty(n_flagged, dtype=np.uint64)
        ntouched = np.zeros(1, dtype=np.int64)
        start = 0
        while True:
            limit = self._coarse.capacity // 2
            if int(self._coarse.meta[1]) + vs.COARSE_BUDGET_PER_BLOCK > limit:
                self._coarse.reserve(self._coarse.capacity)
                limit = self._coarse.capacity // 2
            c = self._coarse
            b = self._blocks
            stop = vs.apply_scan(
                scratch, flags, k0, dims, start,
                b.keys, b.ival, b.meta, self._pool, self._free_slots, self._nfree,
                c.keys, c.fval, c.meta, self._depth_count, self._params, limit,
                touched, ntouched,
            )  # fmt: skip
            if stop < 0:
                break
            start = stop
            self._coarse.reserve(self._coarse.capacity)
        k = int(ntouched[0])
        self._changed.update(touched[:k].tolist())
        return k

    # ------------------------------------------------------------------ queries
    def query(self, points: npt.ArrayLike) -> QueryResult:
        """State, log-odds and leaf depth at many points at once. Points outside the key
        space or non-finite are UNKNOWN."""
        pts = np.asarray(points, dtype=np.float64)
        if pts.ndim == 1 and pts.shape[0] == 3:
            pts = pts[None, :]
        if pts.ndim != 2 or pts.shape[1] != 3:
            raise ValueError(f"points must have shape (N, 3), got {pts.shape}")
        with np.errstate(invalid="ignore"):
            k = np.floor(pts.astype(np.float32).astype(np.float64) / self.resolution) + KEY_OFFSET
            ok = np.isfinite(k).all(axis=1) & ((k >= 0) & (k <= MAX_KEY)).all(axis=1)
        keys = np.zeros((pts.shape[0], 3), dtype=np.uint16)
        keys[ok] = k[ok].astype(np.uint16)
        return self.query_keys(keys, valid=ok)

    def query_keys(
        self, keys: npt.ArrayLike, valid: npt.NDArray[np.bool_] | None = None
    ) -> QueryResult:
        """As `query`, for cell keys (N, 3) uint16."""
        k = np.ascontiguousarray(keys, dtype=np.uint16).reshape(-1, 3)
        val = np.empty(k.shape[0], dtype=np.float32)
        dep = np.empty(k.shape[0], dtype=np.int64)
        b, c = self._blocks, self._coarse
        vs.query_cells(k, b.keys, b.ival, self._pool, c.keys, c.fval, self._depth_count, val, dep)
        if valid is not None:
            val[~valid] = np.nan
            dep[~valid] = -1
        known = dep >= 0
        state = np.zeros(k.shape[0], dtype=np.int8)
        state[known] = np.where(val[known] >= self._params[4], CellState.OCCUPIED, CellState.FREE)
        return QueryResult(state, val, dep.astype(np.int8))

    def leaves(
        self,
        box_min: npt.ArrayLike | None = None,
        box_max: npt.ArrayLike | None = None,
        *,
        ordered: bool = True,
    ) -> LeafSet:
        """Known leaves (pruned as OctoMap would hold them), optionally only those that
        intersect the axis-aligned box [box_min, box_max] (metres); in Morton order
        (OctoMap's depth-first order) unless ``ordered=False``, which skips the sort."""
        kmin = np.zeros(3, dtype=np.int64)
        kmax = np.full(3, MAX_KEY, dtype=np.int64)
        if box_min is not None or box_max is not None:
            lo = np.asarray(box_min if box_min is not None else [-np.inf] * 3, dtype=np.float64)
            hi = np.asarray(box_max if box_max is not None else [np.inf] * 3, dtype=np.float64)
            if lo.shape != (3,) or hi.shape != (3,) or np.any(np.isnan(lo)) or np.any(np.isnan(hi)):
                raise ValueError("box_min and box_max must be 3 numbers each")
            if np.any(lo > hi):
                raise ValueError(f"empty box: min {lo.tolist()} > max {hi.tolist()}")
            with np.errstate(over="ignore", invalid="ignore"):
                kmin = np.clip(np.floor(lo / self.resolution) + KEY_OFFSET, 0, MAX_KEY)
                kmax = np.clip(np.floor(hi / self.resolution) + KEY_OFFSET, 0, MAX_KEY)
            kmin, kmax = kmin.astype(np.int64), kmax.astype(np.int64)
        b, c = self._blocks, self._coarse
        keys, depth, vals = vs.export_leaves(b.keys, b.ival, self._pool, c.keys, c.fval, kmin, kmax)
        out = LeafSet(self.resolution, keys, depth, vals)
        return out.sorted() if ordered else out

    def leaves_in_box(self, box_min: npt.ArrayLike, box_max: npt.ArrayLike) -> LeafSet:
        """All known leaves that intersect a box, each with its whole size (a pruned leaf
        counts with its whole volume, as OctoMap's ``leaf_bbx_iterator`` returns it)."""
        return self.leaves(box_min, box_max)

    def is_occupied(self, log_odds: npt.ArrayLike) -> npt.NDArray[np.bool_]:
        return np.asarray(np.asarray(log_odds) >= self._params[4], dtype=np.bool_)

    # ------------------------------------------------------------------ summary
    def num_blocks(self) -> int:
        return len(self._blocks)

    def num_coarse_leaves(self) -> int:
        return len(self._coarse)

    def memory_bytes(self) -> int:
        """Bytes held by the map's arrays (pool rows in use, hash tables)."""
        used_rows = self._pool.shape[0] - int(self._nfree[0])
        return int(
            used_rows * vs.BLOCK_CELLS * 4 + self._blocks.nbytes() + self._coarse.nbytes()
        )

    def scratch_bytes(self) -> int:
        """Bytes of the per-scan scratch grid kept between scans (peak = map + scratch)."""
        return int(self._scratch.nbytes)

    def bounds(self) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]] | None:
        """(min corner, max corner) of all known leaves in metres, or None if empty."""
        leaves = self.leaves()
        if len(leaves) == 0:
            return None
        lo = (leaves.keys.astype(np.float64) - KEY_OFFSET) * self.resolution
        hi = lo + leaves.sizes()[:, None]
        return lo.min(axis=0), hi.max(axis=0)

    def take_changed_blocks(self) -> npt.NDArray[np.uint64]:
        """Block ids changed since the last call (for map deltas)."""
        out = np.fromiter(self._changed, dtype=np.uint64, count=len(self._changed))
        self._changed.clear()
        return out

    # ------------------------------------------------------------------ conversion
    @classmethod
    def from_leaves(cls, leaves: LeafSet, sensor_model: SensorModel | None = None) -> OccupancyMap:
        m = cls(leaves.resolution, sensor_model)
        if len(leaves) == 0:
            return m
        depth = leaves.depth.astype(np.int64)
        if depth.min() < 0 or depth.max() > TREE_DEPTH:
            raise ValueError("leaf depth outside 0..16")
        fine = depth > vs.BLOCK_DEPTH
        blocks = np.unique(leaves.keys[fine].astype(np.uint64) >> np.uint64(3), axis=0)
        m._reserve_blocks(int(blocks.shape[0]))
        m._coarse.reserve(int((~fine).sum()))
        b, c = m._blocks, m._coarse
        vs.load_leaves(
            np.ascontiguousarray(leaves.keys), np.ascontiguousarray(leaves.depth),
            np.ascontiguousarray(leaves.log_odds, dtype=np.float32),
            b.keys, b.ival, b.meta, m._pool, m._free_slots, m._nfree,
            c.keys, c.fval, c.meta, m._depth_count,
        )  # fmt: skip
        return m

    def to_leaves(self) -> LeafSet:
        return self.leaves()

    def save(self, path: str | Path) -> None:
        """Write an OctoMap file: ``.bt`` (occupied / free only: like OctoMap's
        ``writeBinary``, the leaves are first set to their maximum-likelihood value and
        pruned again) or ``.ot`` (full log-odds)."""
        from octodiff.common.octomap_io import save_octomap

        leaves = self.to_leaves()
        if Path(path).suffix == ".bt":
            sm = self.sensor_model
            leaves = prune_leaves(
                max_likelihood(leaves, float(sm.lo_threshold), float(sm.lo_min), float(sm.lo_max))
            )
        save_octomap(leaves, path, occupancy_threshold=float(self.sensor_model.lo_threshold))

    @classmethod
    def load(cls, path: str | Path, sensor_model: SensorModel | None = None) -> OccupancyMap:
        from octodiff.common.octomap_io import load_octomap

        f = load_octomap(path)
        return cls.from_leaves(f.leaves, sensor_model)


# What comparison, object views, shifts and the mount fit read: a live map or its leaves.
MapLike: TypeAlias = OccupancyMap | LeafSet


def occupied_threshold(m: MapLike, probability: float) -> float:
    """Log-odds at and above which a leaf of ``m`` is occupied: a live map's own sensor-model
    threshold, else (leaves read from a file carry no sensor model) ``probability``'s."""
    if isinstance(m, OccupancyMap):
        return float(m.sensor_model.lo_threshold)
    return float(logodds(probability))
