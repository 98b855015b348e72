"""Group inconsistent cells (axis-aligned boxes of any size) into clusters by adjacency.

Two boxes are neighbours when they touch or overlap through a face, an edge or a corner: the
seed's criterion ``|c1 - c2| <= (s1 + s2) / 2`` on every axis (``c`` centres, ``s`` edge
lengths), with a small tolerance ``eps``. Clusters are the connected components of that
relation (the seed's flood fill), found by union-find over a hierarchical spatial hash:

- every box gets a *level* ``l``, the smallest with ``base * 2**l >= `` its longest edge
  (``base`` = the shortest longest-edge of all boxes, e.g. the map resolution), and is hashed
  once, into the level-``l`` grid cell (edge ``base * 2**l``) holding its centre;
- each box looks up its neighbours in the grids of its own and every coarser level present:
  a neighbour's centre is within ``half + s_l / 2 + eps`` per axis, at most 4 grid cells per
  axis. Pairs with a finer box are found by the finer box's look-up.

So the work is O(N * levels) with compiled code, not O(N^2). Boxes carry a ``group``: only
boxes of the same group join (change detection uses it to keep exceeding and missing cells, and
different regions, apart).

Per cluster: volume = sum of the boxes' volumes, centre = volume-weighted mean of the box
centres, bounding box, box count, summed ``cells`` and the volume-weighted mean confidence.
Clusters with less than ``min_volume`` are dropped.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba as nb
import numpy as np
import numpy.typing as npt

__all__ = ["Clusters", "cluster_cells", "cluster_labels", "cluster_thickness", "split_necks"]

F64 = npt.NDArray[np.float64]
I64 = npt.NDArray[np.int64]

_EMPTY = np.uint64(0xFFFFFFFFFFFFFFFF)
_COORD_OFFSET = 1 << 40
# Grid cells of the dense neighbour grids (int32 each); beyond this a level uses a hash table.
DENSE_LIMIT = 1 << 23


@dataclass(frozen=True)
class Clusters:
    """Clusters of boxes; arrays over clusters except ``labels`` (over the input boxes)."""

    labels: I64  # (N,) cluster index of each input box, -1 if its cluster was dropped
    volume: F64  # (K,) m^3
    center: F64  # (K, 3)
    bbox_min: F64  # (K, 3)
    bbox_max: F64  # (K, 3)
    count: I64  # (K,) boxes in the cluster
    cells: I64  # (K,) sum of the boxes' ``cells``
    confidence: F64  # (K,) volume-weighted mean confidence
    group: I64  # (K,)

    def __len__(self) -> int:
        return int(self.volume.shape[0])


@nb.njit(cache=True, inline="always")
def _mix(x: np.uint64) -> np.uint64:  # splitmix64 finaliser
    x = (x ^ (x >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
    x = (x ^ (x >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    return x ^ (x >> np.uint64(31))


@nb.njit(cache=True, inline="always")
def _spread21(v: np.uint64) -> np.uint64:
    v = v & np.uint64(0x1FFFFF)
    v = (v | (v << np.uint64(32))) & np.uint64(0x1F00000000FFFF)
    v = (v | (v << np.uint64(16))) & np.uint64(0x1F0000FF0000FF)
    v = (v | (v << np.uint64(8))) & np.uint64(0x100F00F00F00F00F)
    v = (v | (v << np.uint64(4))) & np.uint64(0x10C30C30C30C30C3)
    v = (v | (v << np.uint64(2))) & np.uint64(0x1249249249249249)
    return v


@nb.njit(cache=True, inline="always")
def _salt(group: int, level: int) -> np.uint64:
    return _mix(np.uint64(group + _COORD_OFFSET) * np.uint64(64) + np.uint64(level))


@nb.njit(cache=True, inline="always")
def _cell_hash(salt: np.uint64, ix: int, iy: int, iz: int) -> np.uint64:
    # Mixed Morton code of the cell (21 bits per axis) and a per-(group, level) salt. Cells
    # 2**21 apart share a code, which only adds candidates that the exact test rejects.
    h = (
        _spread21(np.uint64(ix + _COORD_OFFSET))
        | (_spread21(np.uint64(iy + _COORD_OFFSET)) << np.uint64(1))
        | (_spread21(np.uint64(iz + _COORD_OFFSET)) << np.uint64(2))
    )
    h = _mix(h ^ salt)
    if h == _EMPTY:
        h = np.uint64(0)
    return h


@nb.njit(cache=True, inline="always")
def _find(parent: np.ndarray, i: int) -> int:
    while parent[i] != i:
        parent[i] = parent[parent[i]]  # path halving
        i = parent[i]
    return i


@nb.njit(cache=True)
def _union_find(
    center: np.ndarray, half: np.ndarray, level: np.ndarray, group: np.ndarray,
    levels: np.ndarray, base: float, eps: float, dense_limit: int,
) -> np.ndarray:  # fmt: skip
    n = center.shape[0]
    nl = levels.shape[0]
    lidx = np.empty(n, dtype=np.int64)  # index of each box's level in `levels`
    for i in range(n):
        for li in range(nl):
            if levels[li] == level[i]:
                lidx[i] = li
    # --- per level: the grid cell holding each member's centre, and the members' extent
    cell = np.empty((n, 3), dtype=np.int64)
    qmin = np.full((nl, 3), np.iinfo(np.int64).max, dtype=np.int64)
    qmax = np.full((nl, 3), np.iinfo(np.int64).min, dtype=np.int64)
    for i in range(n):
        li = lidx[i]
        s = base * (1 << levels[li])
        for a in range(3):
            q = int(np.floor(center[i, a] / s))
            cell[i, a] = q
            qmin[li, a] = min(qmin[li, a], q)
            qmax[li, a] = max(qmax[li, a], q)
    # --- storage per level: a dense grid of list heads when the extent is small enough
    # (neighbour look-ups are then array reads next to each other), else a hash table
    dims = np.zeros((nl, 3), dtype=np.int64)
    off = np.full(nl, -1, dtype=np.int64)
    total = 0
    for li in range(nl):
        cells = 1
        for a in range(3):
            dims[li, a] = qmax[li, a] - qmin[li, a] + 1
            cells *= dims[li, a]
        if total + cells <= dense_limit:
            off[li] = total
            total += cells
    head = np.full(total, -1, dtype=np.int32)
    nxt = np.full(n, -1, dtype=np.int32)
    nhash = 0
    for i in range(n):
        li = lidx[i]
        if off[li] >= 0:
            idx = off[li] + (
                ((cell[i, 0] - qmin[li, 0]) * dims[li, 1] + (cell[i, 1] - qmin[li, 1]))
                * dims[li, 2] + (cell[i, 2] - qmin[li, 2])
            )  # fmt: skip
            nxt[i] = head[idx]
            head[idx] = i
        else:
            nhash += 1
    cap = 1
    while cap < 2 * nhash + 2:
        cap <<= 1
    mask = np.uint64(cap - 1)
    tkeys = np.full(cap, _EMPTY, dtype=np.uint64)
    thead = np.full(cap, -1, dtype=np.int32)
    for i in range(n):
        li = lidx[i]
        if off[li] < 0:
            h = _cell_hash(_salt(0, levels[li]), cell[i, 0], cell[i, 1], cell[i, 2])
            slot = h & mask
            while tkeys[slot] != _EMPTY and tkeys[slot] != h:
                slot = (slot + np.uint64(1)) & mask
            tkeys[slot] = h
            nxt[i] = thead[slot]
            thead[slot] = i
    # --- visit boxes in x-major order of their finest-level cell: successive boxes look up
    # mostly the same cells
    order_key = np.empty(n, dtype=np.uint64)
    for i in range(n):
        order_key[i] = (
            (np.uint64(int(np.floor(center[i, 0] / base)) + _COORD_OFFSET) & np.uint64(0x1FFFFF))
            << np.uint64(42)
            | (np.uint64(int(np.floor(center[i, 1] / base)) + _COORD_OFFSET)
               & np.uint64(0x1FFFFF)) << np.uint64(21)
            | (np.uint64(int(np.floor(center[i, 2] / base)) + _COORD_OFFSET)
               & np.uint64(0x1FFFFF))
        )  # fmt: skip
    visit = np.argsort(order_key)
    parent = np.arange(n)
    size = np.ones(n, dtype=np.int64)
    lo = np.empty(3, dtype=np.int64)
    hi = np.empty(3, dtype=np.int64)
    for oi in range(n):
        i = visit[oi]
        for li in range(lidx[i], nl):
            s = base * (1 << levels[li])
            for a in range(3):
                r = half[i, a] + 0.5 * s + eps
                lo[a] = int(np.floor((center[i, a] - r) / s))
                hi[a] = int(np.floor((center[i, a] + r) / s))
            dense = off[li] >= 0
            if dense:
                for a in range(3):
                    lo[a] = max(lo[a], qmin[li, a])
                    hi[a] = min(hi[a], qmax[li, a])
            salt = _salt(0, levels[li])
            for ix in range(lo[0], hi[0] + 1):
                for iy in range(lo[1], hi[1] + 1):
                    for iz in range(lo[2], hi[2] + 1):
                        if dense:
                            idx = off[li] + (
                                ((ix - qmin[li, 0]) * dims[li, 1] + (iy - qmin[li, 1]))
                                * dims[li, 2] + (iz - qmin[li, 2])
                            )  # fmt: skip
                            j = int(head[idx])
                        else:
                            h = _cell_hash(salt, ix, iy, iz)
                            slot = h & mask
                            while tkeys[slot] != _EMPTY and tkeys[slot] != h:
                                slot = (slot + np.uint64(1)) & mask
                            j = int(thead[slot]) if tkeys[slot] == h else -1
                        while j >= 0:
                            if j != i and group[j] == group[i]:
                                ok = True
                                for a in range(3):
                                    d = abs(center[i, a] - center[j, a])
                                    if d > half[i, a] + half[j, a] + eps:
                                        ok = False
                                        break
                                if ok:
                                    ri = _find(parent, i)
                                    rj = _find(parent, j)
                                    if ri != rj:
                                        if size[ri] < size[rj]:
                                            ri, rj = rj, ri
                                        parent[rj] = ri
                                        size[ri] += size[rj]
                            j = int(nxt[j])
    labels = np.empty(n, dtype=np.int64)
    remap = np.full(n, -1, dtype=np.int64)
    k = 0
    for i in range(n):  # labels in order of each cluster's first box
        root = _find(parent, i)
        if remap[root] < 0:
            remap[root] = k
            k += 1
        labels[i] = remap[root]
    return labels


@nb.njit(cache=True)
def _stats(
    labels: np.ndarray, k: int, lo: np.ndarray, hi: np.ndarray, volume: np.ndarray,
    conf: np.ndarray, cells: np.ndarray, group: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray,
           np.ndarray]:  # fmt: skip
    vol = np.zeros(k)
    csum = np.zeros((k, 3))
    bmin = np.full((k, 3), np.inf)
    bmax = np.full((k, 3), -np.inf)
    count = np.zeros(k, dtype=np.int64)
    ncell = np.zeros(k, dtype=np.int64)
    cfs = np.zeros(k)
    grp = np.zeros(k, dtype=np.int64)
    for i in range(labels.shape[0]):
        c = labels[i]
        v = volume[i]
        vol[c] += v
        cfs[c] += v * conf[i]
        count[c] += 1
        ncell[c] += cells[i]
        grp[c] = group[i]
        for a in range(3):
            csum[c, a] += v * 0.5 * (lo[i, a] + hi[i, a])
            bmin[c, a] = min(bmin[c, a], lo[i, a])
            bmax[c, a] = max(bmax[c, a], hi[i, a])
    center = np.empty((k, 3))
    for c in range(k):
        for a in range(3):
            center[c, a] = csum[c, a] / vol[c] if vol[c] > 0 else 0.5 * (bmin[c, a] + bmax[c, a])
        cfs[c] = cfs[c] / vol[c] if vol[c] > 0 else 0.0
    return vol, center, bmin, bmax, count, ncell, cfs, grp


def _boxes(box_min: npt.ArrayLike, box_max: npt.ArrayLike) -> tuple[F64, F64]:
    lo = np.ascontiguousarray(box_min, dtype=np.float64).reshape(-1, 3)
    hi = np.ascontiguousarray(box_max, dtype=np.float64).reshape(-1, 3)
    if lo.shape != hi.shape:
        raise ValueError(f"box_min and box_max disagree: {lo.shape} vs {hi.shape}")
    if not (np.isfinite(lo).all() and np.isfinite(hi).all()):
        raise ValueError("box corners must be finite")
    if np.any(hi < lo):
        raise ValueError("box_max must be >= box_min on every axis")
    return lo, hi


def _per_box(values: npt.ArrayLike | None, n: int, default: float | int, dtype: type,
             name: str) -> npt.NDArray[np.generic]:  # fmt: skip
    if values is None:
        return np.full(n, default, dtype=dtype)
    a: npt.NDArray[np.generic] = np.ascontiguousarray(values, dtype=dtype).reshape(-1)
    if a.shape[0] != n:
        raise ValueError(f"{name} has {a.shape[0]} values for {n} boxes")
    return a


def cluster_labels(
    box_min: npt.ArrayLike,
    box_max: npt.ArrayLike,
    *,
    group: npt.ArrayLike | None = None,
    eps: float | None = None,
) -> I64:
    """Connected-component label (0..K-1, in order of first box) of each box.

    ``eps`` is the absolute tolerance in metres (default: 1e-3 of the finest box size)."""
    lo, hi = _boxes(box_min, box_max)
    n = lo.shape[0]
    if n == 0:
        return np.zeros(0, dtype=np.int64)
    grp = _per_box(group, n, 0, np.int64, "group").astype(np.int64)
    half = 0.5 * (hi - lo)
    center = 0.5 * (lo + hi)
    ext = (hi - lo).max(axis=1)
    positive = ext[ext > 0]
    base = float(positive.min()) if positive.size else 1.0
    tol = 1e-3 * base if eps is None else float(eps)
    if not tol >= 0:
        raise ValueError(f"eps must be >= 0, got {eps!r}")
    with np.errstate(divide="ignore"):
        lev = np.ceil(np.log2(np.maximum(ext, base) / base) - 1e-9)
    level = np.clip(lev, 0, 62).astype(np.int64)
    levels = np.unique(level)
    return np.asarray(
        _union_find(center, half, level, grp, levels, base, tol, DENSE_LIMIT), dtype=np.int64
    )


def split_necks(
    center: F64, labels: I64, cell: float, *, neck_ratio: float, min_cells: int,
    max_splits: int = 8,
) -> I64:  # fmt: skip
    """Split clusters joined by a thin neck: along each axis, the number of cells per slice
    (one cell thick) of a cluster; a slice holding at most ``neck_ratio`` times the fuller of
    the two sides' fullest slices (the smaller of those two maxima), with at least
    ``min_cells`` cells on each side, is a neck, and the cluster is cut there (the neck slice
    goes to the side it touches more). Two boxes in adjacent lanes touching through a few
    noisy cells become two clusters; a box's L-shaped skin (front + top) has no dip on either
    side and stays whole. Repeated on the parts up to ``max_splits`` times per input
    cluster. Returns new labels (-1 stays -1)."""
    labels = labels.copy()
    if labels.size == 0 or neck_ratio <= 0:
        return labels
    nxt = int(labels.max()) + 1
    counts = np.bincount(labels[labels >= 0])
    work = [int(c) for c in np.flatnonzero(counts >= 2 * min_cells)]
    budget = {c: max_splits for c in work}
    while work:
        c = work.pop()
        idx = np.flatnonzero(labels == c)
        k = np.floor(center[idx] / cell).astype(np.int64)
        best: tuple[float, int, int] | None = None  # (ratio, axis, slice)
        for a in range(3):
            q = k[:, a] - k[:, a].min()
            prof = np.bincount(q)
            if prof.size < 3:
                continue
            left_max = np.maximum.accumulate(prof)
            right_max = np.maximum.accumulate(prof[::-1])[::-1]
            left_n = np.cumsum(prof)
            right_n = left_n[-1] - left_n + prof
            i = np.arange(1, prof.size - 1)
            ref = np.minimum(left_max[i - 1], right_max[i + 1]).astype(np.float64)
            ok = (left_n[i - 1] >= min_cells) & (right_n[i + 1] >= min_cells) & (ref > 0)
            r = np.where(ok, prof[i] / np.maximum(ref, 1), np.inf)
            j = int(np.argmin(r))
            if r[j] <= neck_ratio and (best is None or r[j] < best[0]):
                best = (float(r[j]), a, int(i[j] + k[:, a].min()))
        if best is None:
            continue
        _, a, sl = best
        side = k[:, a] > sl  # the neck slice stays with the lower side
        labels[idx[side]] = nxt
        budget[nxt] = budget[c] - 1
        budget[c] -= 1
        for part in (c, nxt):
            if budget[part] > 0 and int((labels == part).sum()) >= 2 * min_cells:
                work.append(part)
        nxt += 1
    return labels


def cluster_thickness(center: F64, labels: I64, k: int) -> F64:
    """Per cluster (``k`` of them): its thickness, sqrt(12 * the smallest eigenvalue of the
    covariance of its box centres) (the thickness of a uniform slab with that spread; 0 for
    one box or a flat layer)."""
    ok = labels >= 0
    lab, c = labels[ok], center[ok]
    n = np.bincount(lab, minlength=k).astype(np.float64)
    if k == 0:
        return np.zeros(0)
    s1 = np.stack([np.bincount(lab, c[:, a], minlength=k) for a in range(3)], axis=1)
    mean = s1 / np.maximum(n, 1)[:, None]
    d = c - mean[lab]
    cov = np.empty((k, 3, 3))
    for a in range(3):
        for b in range(a, 3):
            v = np.bincount(lab, d[:, a] * d[:, b], minlength=k) / np.maximum(n, 1)
            cov[:, a, b] = v
            cov[:, b, a] = v
    ev = np.linalg.eigvalsh(cov)[:, 0]
    return np.asarray(np.sqrt(12.0 * np.maximum(ev, 0.0)), dtype=np.float64)


def cluster_cells(
    box_min: npt.ArrayLike,
    box_max: npt.ArrayLike,
    *,
    volume: npt.ArrayLike | None = None,
    confidence: npt.ArrayLike | None = None,
    cells: npt.ArrayLike | None = None,
    group: npt.ArrayLike | None = None,
    min_volume: float = 0.0,
    eps: float | None = None,
    neck_ratio: float = 0.0,
    min_thickness: float = 0.0,
    cell: float | None = None,
) -> Clusters:
    """Cluster boxes (N x 3 min and max corners, metres) by touching / overlapping.

    ``volume`` overrides a box's volume (default: the product of its edges; e.g. a yawed
    region reported through its axis-aligned bounds), ``confidence`` (default 1) is averaged
    weighted by volume, ``cells`` (default 1) is summed. Clusters with volume < ``min_volume``
    are dropped (their boxes get label -1); the rest are renumbered in order.

    ``neck_ratio`` > 0 splits clusters at thin necks (`split_necks`, slices of ``cell`` m,
    default the smallest box edge; each part must hold ``min_volume``); ``min_thickness``
    > 0 (m) drops clusters thinner than that (`cluster_thickness`): one-layer sheets."""
    lo, hi = _boxes(box_min, box_max)
    n = lo.shape[0]
    vol = _per_box(volume, n, np.nan, np.float64, "volume").astype(np.float64)
    if volume is None:
        vol = (hi - lo).prod(axis=1)
    conf = _per_box(confidence, n, 1.0, np.float64, "confidence").astype(np.float64)
    ncell = _per_box(cells, n, 1, np.int64, "cells").astype(np.int64)
    grp = _per_box(group, n, 0, np.int64, "group").astype(np.int64)
    labels = cluster_labels(lo, hi, group=grp, eps=eps)
    centre = 0.5 * (lo + hi)
    if n and (neck_ratio > 0 or min_thickness > 0):
        ext = (hi - lo).max(axis=1)
        step = float(cell) if cell else float(ext[ext > 0].min()) if (ext > 0).any() else 1.0
    if n and neck_ratio > 0:
        mc = max(int(math.ceil(min_volume / step**3 * (1 - 1e-9))), 1)
        labels = split_necks(centre, labels, step, neck_ratio=neck_ratio, min_cells=mc)
        _, labels = np.unique(labels, return_inverse=True)
        labels = labels.astype(np.int64)
    k = int(labels.max()) + 1 if n else 0
    v, c, bmin, bmax, count, cl, cf, g = _stats(labels, k, lo, hi, vol, conf, ncell, grp)
    keep = v >= min_volume * (1.0 - 1e-9)  # box volumes carry float rounding
    if n and min_thickness > 0:
        keep &= cluster_thickness(centre, labels, k) >= min_thickness
    if not keep.all():
        new = np.cumsum(keep) - 1
        labels = np.where(keep[labels], new[labels], -1) if n else labels
        v, c, bmin, bmax = v[keep], c[keep], bmin[keep], bmax[keep]
        count, cl, cf, g = count[keep], cl[keep], cf[keep], g[keep]
    return Clusters(labels.astype(np.int64), v, c, bmin, bmax, count, cl, cf, g)
