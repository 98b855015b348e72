"""Ray casting for scan insertion, matching OctoMap's ``computeRayKeys`` bit for bit.

OctoMap works in float32 points and double-precision DDA state; every cast and comparison
below mirrors ``OcTreeBaseImpl::computeRayKeys`` and ``OccupancyOcTreeBase::computeUpdate``
so that the set of cells a scan touches is the same as OctoMap's. Marks go into a per-scan
scratch grid of 8^3 blocks over the scan's bounding box (0 none, 1 free, 2 occupied): the
grid deduplicates cells within a scan and lets an occupied mark win over a free one.
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np
from numba import types
from numba.extending import intrinsic

from octodiff.common.octree_keys import KEY_OFFSET

# OpenMP first: the TBB layer pip ships is often too old and warns on every start.
nb.config.THREADING_LAYER_PRIORITY = ["omp", "tbb", "workqueue"]

MAX_STEPS = 3 * 65536  # a ray can never cross more cells than this in a 2^16 key space
_BIG = 1.7976931348623157e308  # DBL_MAX, the "never" of the DDA


@intrinsic
def _fetch_add(typingctx, counter, delta):  # type: ignore[no-untyped-def]
    """counter[0] += delta atomically; returns the old value (a work queue for prange)."""
    if not (isinstance(counter, types.Array) and counter.dtype == types.int64
            and delta == types.int64):
        return None
    sig = types.int64(counter, delta)

    def codegen(context, builder, signature, args):  # type: ignore[no-untyped-def]
        ary = context.make_array(signature.args[0])(context, builder, args[0])
        return builder.atomic_rmw("add", ary.data, args[1], "monotonic")

    return sig, codegen


@nb.njit(cache=True, inline="always")
def _key(c: np.float32, res_factor: float) -> int:
    return np.int64(math.floor(res_factor * np.float64(c))) + KEY_OFFSET


@nb.njit(cache=True, inline="always")
def _index(k0, dims, kx, ky, kz):  # type: ignore[no-untyped-def]
    """Scratch index of a cell key (x fastest), or -1 outside the scratch box."""
    x = kx - k0[0]
    y = ky - k0[1]
    z = kz - k0[2]
    if x < 0 or y < 0 or z < 0 or x >= dims[0] or y >= dims[1] or z >= dims[2]:
        return -1
    return (z * dims[1] + y) * dims[0] + x


@nb.njit(cache=True, inline="always")
def _flat(k0, dims, kx, ky, kz):  # type: ignore[no-untyped-def]
    """Scratch index of a cell key whose x and y lie in the scratch box; z may not (a scan's
    box is traced in z slabs when it is large), the index is then outside [0, size)."""
    return ((kz - k0[2]) * dims[1] + (ky - k0[1])) * dims[0] + (kx - k0[0])


@nb.njit(cache=True, inline="always")
def _axis_init(k0, o, d, resolution):  # type: ignore[no-untyped-def]
    """(step, tMax, tDelta) along one axis, with OctoMap's float/double mix."""
    if d > 0.0:
        step = 1
    elif d < 0.0:
        step = -1
    else:
        return 0, _BIG, _BIG
    border = (np.float64(k0 - KEY_OFFSET) + 0.5) * resolution
    border += np.float64(np.float32(step * resolution * 0.5))
    return step, (border - np.float64(o)) / np.float64(d), resolution / abs(np.float64(d))


@nb.njit(cache=True, inline="always")
def _first(a, b, wins_tie):  # type: ignore[no-untyped-def]
    """Is the crossing at a stepped before the one at b (on a tie: if a's axis wins)?"""
    return a <= b if wins_tie else a < b


@nb.njit(cache=True, inline="always")
def _d_first(tD, tA, tB, DA, DB):  # type: ignore[no-untyped-def]
    """Is D's crossing the next one? One comparison in the common case: when D wins or loses
    both ties, or when it is strictly first."""
    if DA == DB:
        return _first(tD, min(tA, tB), DA)
    return tD < min(tA, tB) or (_first(tD, tA, DA) and _first(tD, tB, DB))


@nb.njit(cache=True, inline="always")
def _step(tD, dD, uD, tA, dA, uA, tB, dB, uB, u, DA, DB, AB):  # type: ignore[no-untyped-def]
    """One DDA step: the axis whose crossing is next advances its tMax and the index."""
    if _d_first(tD, tA, tB, DA, DB):
        return tD + dD, tA, tB, u + uD
    if _first(tA, tB, AB):
        return tD, tA + dA, tB, u + uA
    return tD, tA, tB + dB, u + uB


@nb.njit(cache=True, inline="always")
def _walk(scratch, idx, idx_end, n_end, n_free, flen, tD, dD, sD, tA, dA, sA, tB, dB, sB,  # type: ignore[no-untyped-def]
          DA, DB, AB):
    """The incremental phase of OctoMap's DDA with axes given as (D)ominant, A, B.

    OctoMap steps along the axis of smallest tMax; on ties z beats y beats x (the order its
    nested comparisons imply): the literal flags say which axis wins a tie (DA: D over A, DB:
    D over B, AB: A over B), so each call site compiles to plain comparisons. Testing the
    dominant axis first keeps the branch predictable, which is most of the speed. ``idx`` is
    the scratch index (x fastest), stepped by the signed strides sD/sA/sB.

    OctoMap ends a ray at the end cell (reachable only after exactly ``n_end`` steps, since
    every axis moves monotonically towards it) or once all of tMax pass the ray's length.
    Neither can happen before step ``n_free`` (the caller's lower bound on the crossings
    within the length), so those steps skip both tests. The scan's box (origin and end cells
    padded by one) holds the walk until the tests end it; cells outside the scratch (another
    z slab of the box) are skipped. The index is unsigned so that indexing needs no
    wraparound and an index below the slab is out of range too."""
    size = np.uint64(scratch.shape[0])
    u = np.uint64(idx)
    n = 1
    uD, uA, uB = np.uint64(sD), np.uint64(sA), np.uint64(sB)
    while n < n_free:
        tD, tA, tB, u = _step(tD, dD, uD, tA, dA, uA, tB, dB, uB, u, DA, DB, AB)
        if u < size and scratch[u] == 0:  # read first: rays share cells near the origin
            scratch[u] = 1
        n += 1
    u_end = np.uint64(idx_end)
    while n < MAX_STEPS:
        tD, tA, tB, u = _step(tD, dD, uD, tA, dA, uA, tB, dB, uB, u, DA, DB, AB)
        if n == n_end and u == u_end:
            return
        if min(min(tD, tA), tB) > flen:
            return
        if u < size and scratch[u] == 0:
            scratch[u] = 1
        n += 1


@nb.njit(cache=True, inline="always")
def _walk_ray(scratch, idx, idx_end, n_end, n_free, flen, tx, ddx, stx, ty, ddy, sty, tz, ddz,  # type: ignore[no-untyped-def]
              stz):
    """`_walk` with the axis of the smallest tDelta (largest direction component) first;
    which axis goes first changes only the speed, not the cells."""
    if ddx <= ddy and ddx <= ddz:
        _walk(scratch, idx, idx_end, n_end, n_free, flen, tx, ddx, stx, ty, ddy, sty,
              tz, ddz, stz, False, False, False)
    elif ddy <= ddz:
        _walk(scratch, idx, idx_end, n_end, n_free, flen, ty, ddy, sty, tx, ddx, stx,
              tz, ddz, stz, True, False, False)
    else:
        _walk(scratch, idx, idx_end, n_end, n_free, flen, tz, ddz, stz, tx, ddx, stx,
              ty, ddy, sty, True, True, False)


@nb.njit(cache=True)
def _trace_free_from(ox, oy, oz, ex, ey, ez, t0, resolution, res_factor, scratch, k0, dims):  # type: ignore[no-untyped-def]
    """Mark as free (1) the cells of OctoMap's ``computeRayKeys`` from origin o to end e
    (end cell excluded), starting at distance ``t0`` along the ray: the DDA state is that of
    the cell there, measured from the true origin, so ``t0 = 0`` is the whole ray."""
    lim = 2 * KEY_OFFSET
    dx = np.float32(ex - ox)
    dy = np.float32(ey - oy)
    dz = np.float32(ez - oz)
    n2 = np.float32(np.float32(np.float32(dx * dx) + np.float32(dy * dy)) + np.float32(dz * dz))
    length = np.float32(math.sqrt(np.float64(n2)))
    if length <= 0:
        return
    dx = np.float32(dx / length)
    dy = np.float32(dy / length)
    dz = np.float32(dz / length)
    sx = np.float32(ox + np.float32(dx * np.float32(t0)))
    sy = np.float32(oy + np.float32(dy * np.float32(t0)))
    sz = np.float32(oz + np.float32(dz * np.float32(t0)))
    k0x, k0y, k0z = _key(sx, res_factor), _key(sy, res_factor), _key(sz, res_factor)
    kex, key_, kez = _key(ex, res_factor), _key(ey, res_factor), _key(ez, res_factor)
    inside = (
        0 <= k0x < lim and 0 <= k0y < lim and 0 <= k0z < lim
        and 0 <= kex < lim and 0 <= key_ < lim and 0 <= kez < lim
    )  # fmt: skip
    if not inside or (k0x == kex and k0y == key_ and k0z == kez):
        return
    idx = _flat(k0, dims, k0x, k0y, k0z)
    idx_end = _flat(k0, dims, kex, key_, kez)
    if 0 <= idx < scratch.shape[0] and scratch[idx] == 0:
        scratch[idx] = 1
    ax_, tx, ddx = _axis_init(k0x, ox, dx, resolution)
    ay_, ty, ddy = _axis_init(k0y, oy, dy, resolution)
    az_, tz, ddz = _axis_init(k0z, oz, dz, resolution)
    # monotone axes: if the start cell is already past the end along an axis (rounding at
    # the start point), the end cell is unreachable; the length test ends the walk then.
    n_end = abs(kex - k0x) + abs(key_ - k0y) + abs(kez - k0z)
    stx, sty, stz = ax_, ay_ * dims[0], az_ * dims[0] * dims[1]
    _walk_ray(scratch, idx, idx_end, n_end, 1, np.float64(length), tx, ddx, stx, ty, ddy, sty,
              tz, ddz, stz)


@nb.njit(cache=True, inline="always")
def _clip_to_range(ox, oy, oz, px, py, pz, max_range):  # type: ignore[no-untyped-def]
    """OctoMap's max-range rule: returns (end x, y, z, is_hit)."""
    d0 = np.float32(px - ox)
    d1 = np.float32(py - oy)
    d2 = np.float32(pz - oz)
    n2 = np.float32(np.float32(np.float32(d0 * d0) + np.float32(d1 * d1)) + np.float32(d2 * d2))
    norm = math.sqrt(np.float64(n2))
    if max_range < 0.0 or norm <= max_range:
        return px, py, pz, True
    inv = np.float32(norm)
    r = np.float32(max_range)
    return (
        np.float32(ox + np.float32(np.float32(d0 / inv) * r)),
        np.float32(oy + np.float32(np.float32(d1 / inv) * r)),
        np.float32(oz + np.float32(np.float32(d2 / inv) * r)),
        False,
    )


@nb.njit(cache=True, parallel=True)
def _mark_hits(points, hit, res_factor, scratch, k0, dims):  # type: ignore[no-untyped-def]
    """The end cells of the rays that hit (``hit[i]``) become occupied (2). Runs after the
    free pass, so occupied wins; every write is 2, so the races are benign."""
    for i in nb.prange(points.shape[0]):
        if hit[i]:
            j = _index(
                k0, dims, _key(points[i, 0], res_factor), _key(points[i, 1], res_factor),
                _key(points[i, 2], res_factor),
            )  # fmt: skip
            if j >= 0:
                scratch[j] = 2


# --------------------------------------------------------------------------------------------
# Exact mode: every ray of a scan from one origin.
#
# The rays are set up CHUNK at a time in one branch-free pass over arrays (so the compiler
# vectorises the divisions and square roots), with everything that depends only on the origin
# hoisted out: its cell, its scratch index and its distances to the borders of its cell.

CHUNK = 256
WORKERS = 256  # prange iterations; more than any machine's threads
# Per-ray state in the chunk arrays, row r of a chunk at r * CHUNK: `fstate` (float64) and
# `istate` (int64).
F_T, F_D, F_LEN = 0, 3, 6  # tMax x/y/z, tDelta x/y/z, ray length
I_STEP, I_END, I_NEND, I_NFREE, I_OK = 0, 3, 4, 5, 6  # strides x/y/z, end index, steps, valid
F_ROWS, I_ROWS = 7, 7


@nb.njit(cache=True, inline="always")
def _crossings_within(t0, d, length, res_factor):  # type: ignore[no-untyped-def]
    """A lower bound on #{j >= 0 : tMax after j steps <= length} along an axis with
    direction component d != 0 (tMax starts at t0 and grows by tDelta = res / |d|).

    The j-th repeated sum t0 + tDelta + ... is within j roundings of |tMax| <= |t0| + j
    tDelta of t0 + j tDelta, i.e. within j (|t0| / tDelta + j) 2^-53 steps; the quotient
    below is off by a few roundings more. The slack allows 2^9 times all that."""
    a = abs(d) * res_factor  # ~ 1 / tDelta
    q = (length - t0) * a
    s = abs(q) + abs(t0) * a + 16.0
    c = np.floor(q - s * s * 2.0**-44) + 1.0
    return np.int64(min(c, 1e9)) if c > 0.0 else 0


@nb.njit(cache=True, inline="always")
def _setup_rays(points, origin, max_range, resolution, k_origin, border, k0, dims, xyz,  # type: ignore[no-untyped-def]
                fstate, istate, hit_idx):
    """DDA start state of the rays ``points`` (at most CHUNK; as `_trace_free_from` with
    t0 = 0 would compute it) into column j of the chunk arrays, and each ray's occupied cell
    (or -1) into hit_idx[j].

    Branch-free over contiguous arrays (``xyz`` holds the points by coordinate), so that the
    compiler vectorises the divisions and square roots. OctoMap's max-range clip and the
    direction set-up share one square root: an unclipped ray's direction is the point's
    offset itself. ``border[a, s]`` is the distance from the origin to its cell's border
    along axis a in step direction s (0: +, 1: -). I_NFREE is a lower bound on the crossings
    within the ray's length (see `_walk`)."""
    res_factor = 1.0 / resolution
    lim = 2 * KEY_OFFSET
    ox, oy, oz = origin[0], origin[1], origin[2]
    r = np.float32(max_range)
    clip_on = max_range >= 0.0
    kox, koy, koz = k_origin[0], k_origin[1], k_origin[2]
    nx, ny, nz = dims[0], dims[1], dims[2]
    bxp, bxm, byp, bym, bzp, bzm = (border[0, 0], border[0, 1], border[1, 0], border[1, 1],
                                    border[2, 0], border[2, 1])
    m = points.shape[0]
    for j in range(m):
        xyz[j], xyz[CHUNK + j], xyz[2 * CHUNK + j] = points[j, 0], points[j, 1], points[j, 2]
    for j in range(m):
        px, py, pz = xyz[j], xyz[CHUNK + j], xyz[2 * CHUNK + j]
        d0 = np.float32(px - ox)
        d1 = np.float32(py - oy)
        d2 = np.float32(pz - oz)
        n2 = np.float32(np.float32(np.float32(d0 * d0) + np.float32(d1 * d1)) + np.float32(d2 * d2))
        norm = math.sqrt(np.float64(n2))
        clip = clip_on & (norm > max_range)
        inv = np.float32(norm) if clip else np.float32(1.0)
        ex = np.float32(ox + np.float32(np.float32(d0 / inv) * r)) if clip else px
        ey = np.float32(oy + np.float32(np.float32(d1 / inv) * r)) if clip else py
        ez = np.float32(oz + np.float32(np.float32(d2 / inv) * r)) if clip else pz
        dx = np.float32(ex - ox)  # = d0 when not clipped
        dy = np.float32(ey - oy)
        dz = np.float32(ez - oz)
        m2 = np.float32(np.float32(np.float32(dx * dx) + np.float32(dy * dy)) + np.float32(dz * dz))
        length = np.float32(math.sqrt(np.float64(m2))) if clip else np.float32(norm)
        ok = length > 0
        ln = length if ok else np.float32(1.0)
        dx = np.float32(dx / ln)
        dy = np.float32(dy / ln)
        dz = np.float32(dz / ln)
        kx, ky, kz = _key(ex, res_factor), _key(ey, res_factor), _key(ez, res_factor)
        ok = ok & (kx >= 0) & (kx < lim) & (ky >= 0) & (ky < lim) & (kz >= 0) & (kz < lim)
        ok = ok & ~((kx == kox) & (ky == koy) & (kz == koz))
        z = kz - k0[2]
        end = (z * ny + (ky - k0[1])) * nx + (kx - k0[0])
        hit_idx[j] = end if (z >= 0) & (z < nz) & ~clip else -1
        # the cells of a ray lie within one cell of its origin's and end's keys: skip rays
        # that miss this z slab
        ok = ok & (max(kz, koz) + 1 >= k0[2]) & (min(kz, koz) - 1 < k0[2] + nz)
        fl = np.float64(length)
        fx, fy, fz = np.float64(dx), np.float64(dy), np.float64(dz)
        zx, zy, zz = dx == 0, dy == 0, dz == 0
        tx = _BIG if zx else (bxp if dx > 0 else bxm) / fx
        ty = _BIG if zy else (byp if dy > 0 else bym) / fy
        tz = _BIG if zz else (bzp if dz > 0 else bzm) / fz
        fstate[F_T * CHUNK + j] = tx
        fstate[(F_T + 1) * CHUNK + j] = ty
        fstate[(F_T + 2) * CHUNK + j] = tz
        fstate[F_D * CHUNK + j] = _BIG if zx else resolution / abs(fx)
        fstate[(F_D + 1) * CHUNK + j] = _BIG if zy else resolution / abs(fy)
        fstate[(F_D + 2) * CHUNK + j] = _BIG if zz else resolution / abs(fz)
        fstate[F_LEN * CHUNK + j] = fl
        istate[I_STEP * CHUNK + j] = 0 if zx else (1 if dx > 0 else -1)
        istate[(I_STEP + 1) * CHUNK + j] = 0 if zy else (nx if dy > 0 else -nx)
        istate[(I_STEP + 2) * CHUNK + j] = 0 if zz else (nx * ny if dz > 0 else -nx * ny)
        istate[I_END * CHUNK + j] = end
        n_end = abs(kx - kox) + abs(ky - koy) + abs(kz - koz)
        istate[I_NEND * CHUNK + j] = n_end
        n_free = ((0 if zx else _crossings_within(tx, fx, fl, res_factor))
                  + (0 if zy else _crossings_within(ty, fy, fl, res_factor))
                  + (0 if zz else _crossings_within(tz, fz, fl, res_factor)))
        istate[I_NFREE * CHUNK + j] = min(n_free, n_end)
        istate[I_OK * CHUNK + j] = 1 if ok else 0


@nb.njit(cache=True, parallel=True, error_model="numpy")
def mark_scan(points, origin, max_range, resolution, scratch, k0, dims):  # type: ignore[no-untyped-def]
    """Mark one scan into ``scratch`` (a box of cells starting at key ``k0``, x fastest):
    free cells of all rays in parallel, then the occupied end cells, which win. The same
    cells as `_trace_free_from` with t0 = 0 per ray, then `_mark_hits`."""
    res_factor = 1.0 / resolution
    n = points.shape[0]
    hit_idx = np.empty(n, dtype=np.int64)
    lim = 2 * KEY_OFFSET
    k_origin = np.empty(3, dtype=np.int64)
    border = np.empty((3, 2), dtype=np.float64)
    for a in range(3):
        k_origin[a] = _key(origin[a], res_factor)
        centre = (np.float64(k_origin[a] - KEY_OFFSET) + 0.5) * resolution
        border[a, 0] = (centre + np.float64(np.float32(resolution * 0.5))) - np.float64(origin[a])
        border[a, 1] = (centre + np.float64(np.float32(-resolution * 0.5))) - np.float64(origin[a])
    start = _flat(k0, dims, k_origin[0], k_origin[1], k_origin[2])
    in_slab = 0 <= start < scratch.shape[0]
    # the origin's x and y lie in the box (slabs split z only)
    traced = 0 <= k_origin[0] - k0[0] < dims[0] and 0 <= k_origin[1] - k0[1] < dims[1]
    for a in range(3):
        traced = traced and 0 <= k_origin[a] < lim
    n_chunks = (n + CHUNK - 1) // CHUNK
    any_ray = np.zeros(WORKERS, dtype=np.bool_)
    # the workers take chunks from a shared counter until none is left, so a thread that
    # gets less of the CPU (or cheaper rays) just takes fewer; whichever workers the threads
    # run first drain it
    next_chunk = np.zeros(1, dtype=np.int64)
    for t in nb.prange(WORKERS):
        c = _fetch_add(next_chunk, 1)
        if c >= n_chunks:
            continue  # the queue is already empty: no buffers needed
        fstate = np.empty(F_ROWS * CHUNK, dtype=np.float64)
        istate = np.empty(I_ROWS * CHUNK, dtype=np.int64)
        xyz = np.empty(3 * CHUNK, dtype=np.float32)
        while c < n_chunks:
            lo = c * CHUNK
            hi = min(n, lo + CHUNK)
            _setup_rays(points[lo:hi], origin, max_range, resolution, k_origin, border, k0,
                        dims, xyz, fstate, istate, hit_idx[lo:hi])
            for j in range(hi - lo if traced else 0):
                if istate[I_OK * CHUNK + j] == 0:
                    continue
                if not any_ray[t]:
                    any_ray[t] = True
                    if in_slab and scratch[start] == 0:
                        scratch[start] = 1
                _walk_ray(scratch, start, istate[I_END * CHUNK + j], istate[I_NEND * CHUNK + j],
                          istate[I_NFREE * CHUNK + j], fstate[F_LEN * CHUNK + j],
                          fstate[F_T * CHUNK + j], fstate[F_D * CHUNK + j],
                          istate[I_STEP * CHUNK + j],
                          fstate[(F_T + 1) * CHUNK + j], fstate[(F_D + 1) * CHUNK + j],
                          istate[(I_STEP + 1) * CHUNK + j],
                          fstate[(F_T + 2) * CHUNK + j], fstate[(F_D + 2) * CHUNK + j],
                          istate[(I_STEP + 2) * CHUNK + j])
            c = _fetch_add(next_chunk, 1)
    for i in nb.prange(n):
        if hit_idx[i] >= 0:
            scratch[hit_idx[i]] = 2


@nb.njit(cache=True, parallel=True)
def block_flags(scratch, dims, flags):  # type: ignore[no-untyped-def]
    """flags[block] = 1 where the 8^3 block of the scratch box holds any mark."""
    nbx, nby, nbz = dims[0] // 8, dims[1] // 8, dims[2] // 8
    words = scratch.view(np.uint64)
    wx = dims[0] // 8  # one uint64 word = 8 cells of a row
    for bz in nb.prange(nbz):
        for by in range(nby):
            for bx in range(nbx):
                any_ = np.uint64(0)
                for lz in range(8):
                    for ly in range(8):
                        any_ |= words[((bz * 8 + lz) * dims[1] + by * 8 + ly) * wx + bx]
                flags[(bz * nby + by) * nbx + bx] = 1 if any_ != 0 else 0


@nb.njit(cache=True)
def discretize_endpoints(points, resolution):  # type: ignore[no-untyped-def]
    """OctoMap's ``computeDiscreteUpdate``: one ray per distinct end cell, aimed at the cell
    centre, in first-seen order."""
    res_factor = 1.0 / resolution
    n = points.shape[0]
    keys = np.empty(n, dtype=np.uint64)
    for i in range(n):
        kx = np.uint64(_key(points[i, 0], res_factor))
        ky = np.uint64(_key(points[i, 1], res_factor))
        kz = np.uint64(_key(points[i, 2], res_factor))
        keys[i] = kx | (ky << np.uint64(16)) | (kz << np.uint64(32))
    order = np.argsort(keys, kind="mergesort")
    first = np.zeros(n, dtype=np.bool_)
    for j in range(n):
        if j == 0 or keys[order[j]] != keys[order[j - 1]]:
            first[order[j]] = True
    m = 0
    for i in range(n):
        if first[i]:
            m += 1
    out = np.empty((m, 3), dtype=np.float32)
    k = 0
    for i in range(n):
        if first[i]:
            for a in range(3):
                kk = np.int64((keys[i] >> np.uint64(16 * a)) & np.uint64(0xFFFF))
                out[k, a] = np.float32((np.float64(kk - KEY_OFFSET) + 0.5) * resolution)
            k += 1
    return out


@nb.njit(cache=True, parallel=True, error_model="numpy")
def prepare_scan(points, origin, max_range, resolution):  # type: ignore[no-untyped-def]
    """One pass over a scan: drop non-finite points and points outside the key space, and
    find the key box of everything the rays will touch (origin, range-clipped ends).
    Returns (kept points, n non-finite, n outside, kmin, kmax); the kept points are
    ``points`` itself when none is dropped."""
    res_factor = 1.0 / resolution
    n = points.shape[0]
    lim = 2 * KEY_OFFSET
    n_chunks = (n + CHUNK - 1) // CHUNK
    keep = np.empty(n, dtype=np.bool_)
    # per chunk: min x/y/z, max x/y/z, non-finite, outside
    acc = np.empty((n_chunks, 8), dtype=np.int64)
    ox, oy, oz = origin[0], origin[1], origin[2]
    for c in nb.prange(n_chunks):
        lo = c * CHUNK
        hi = min(n, lo + CHUNK)
        mn = np.full(3, lim, dtype=np.int64)
        mx = np.full(3, -1, dtype=np.int64)
        n_nan = 0
        n_oob = 0
        for i in range(lo, hi):
            px, py, pz = points[i, 0], points[i, 1], points[i, 2]
            if not (np.isfinite(px) and np.isfinite(py) and np.isfinite(pz)):
                n_nan += 1
                keep[i] = False
                continue
            kx, ky, kz = _key(px, res_factor), _key(py, res_factor), _key(pz, res_factor)
            if not (0 <= kx < lim and 0 <= ky < lim and 0 <= kz < lim):
                n_oob += 1
                keep[i] = False
                continue
            keep[i] = True
            ex, ey, ez, _ = _clip_to_range(ox, oy, oz, px, py, pz, max_range)
            kx, ky, kz = _key(ex, res_factor), _key(ey, res_factor), _key(ez, res_factor)
            mn[0], mn[1], mn[2] = min(mn[0], kx), min(mn[1], ky), min(mn[2], kz)
            mx[0], mx[1], mx[2] = max(mx[0], kx), max(mx[1], ky), max(mx[2], kz)
        acc[c, 0:3] = mn
        acc[c, 3:6] = mx
        acc[c, 6] = n_nan
        acc[c, 7] = n_oob
    kmin = np.empty(3, dtype=np.int64)
    kmax = np.empty(3, dtype=np.int64)
    for a in range(3):
        kmin[a] = kmax[a] = _key(origin[a], res_factor)
    n_nan = 0
    n_oob = 0
    for c in range(n_chunks):
        for a in range(3):
            kmin[a] = min(kmin[a], acc[c, a])
            kmax[a] = max(kmax[a], acc[c, 3 + a])
        n_nan += acc[c, 6]
        n_oob += acc[c, 7]
    for a in range(3):
        kmin[a] = max(kmin[a] - 1, 0)
        kmax[a] = min(kmax[a] + 1, lim - 1)
    if n_nan + n_oob == 0:
        return points, n_nan, n_oob, kmin, kmax
    out = np.empty((n - n_nan - n_oob, 3), dtype=np.float32)
    j = 0
    for i in range(n):
        if keep[i]:
            out[j, 0], out[j, 1], out[j, 2] = points[i, 0], points[i, 1], points[i, 2]
            j += 1
    return out, n_nan, n_oob, kmin, kmax


@nb.njit(cache=True)
def discretize_in_box(points, resolution, scratch, k0, dims):  # type: ignore[no-untyped-def]
    """`discretize_endpoints` using the (all-zero) scratch box to find distinct end cells;
    leaves the scratch all-zero again. End cells outside the box (beyond max range) are
    deduplicated by sorting instead."""
    res_factor = 1.0 / resolution
    n = points.shape[0]
    idx = np.empty(n, dtype=np.int64)
    keys = np.empty((n, 3), dtype=np.int64)
    far = np.empty(n, dtype=np.uint64)
    m = 0
    nf = 0
    for i in range(n):
        kx = _key(points[i, 0], res_factor)
        ky = _key(points[i, 1], res_factor)
        kz = _key(points[i, 2], res_factor)
        j = _index(k0, dims, kx, ky, kz)
        if j < 0:
            far[nf] = (
                np.uint64(kx) | (np.uint64(ky) << np.uint64(16)) | (np.uint64(kz) << np.uint64(32))
            )
            nf += 1
        elif scratch[j] == 0:
            scratch[j] = 3
            idx[m] = j
            keys[m, 0], keys[m, 1], keys[m, 2] = kx, ky, kz
            m += 1
    for i in range(m):
        scratch[idx[i]] = 0
    fk = np.unique(far[:nf])
    out = np.empty((m + fk.shape[0], 3), dtype=np.float32)
    for i in range(m):
        for a in range(3):
            out[i, a] = np.float32((np.float64(keys[i, a] - KEY_OFFSET) + 0.5) * resolution)
    for i in range(fk.shape[0]):
        for a in range(3):
            kk = np.int64((fk[i] >> np.uint64(16 * a)) & np.uint64(0xFFFF))
            out[m + i, a] = np.float32((np.float64(kk - KEY_OFFSET) + 0.5) * resolution)
    return out


# --------------------------------------------------------------------------------------------
# Fast mode for organised depth images: skip the redundant near part of rays.
#
# Near the camera the rays of neighbouring pixels are far closer together than a cell, so
# they all cross the same cells. A pixel on the 2^L-pixel subgrid stands in for its
# neighbours as long as that subgrid's rays are less than ``alpha`` cells apart, i.e. up to
# the distance R_L = alpha * res * f / 2^L. So each pixel's ray is traced only from where the
# next coarser subgrid stops being dense enough (or from where a coarser neighbour's ray ends:
# a depth edge), to its end. A cube of side s always shows a disc of radius s/2 to a ray, so
# a grid of rays with spacing <= s/sqrt(2) crosses every cell inside the bundle: the free
# cells differ from the exact mode only at the frustum's and depth edges' borders. End cells
# (occupied) are all marked, as in the exact mode.

FAST_LEVELS = 6


@nb.njit(cache=True, inline="always")
def _level(u: int, v: int) -> int:
    lvl = 0
    while lvl < FAST_LEVELS and (u >> lvl) & 1 == 0 and (v >> lvl) & 1 == 0:
        lvl += 1
    return lvl


@nb.njit(cache=True, parallel=True)
def mark_depth_fast(points, height, width, origin, max_range, resolution, focal, alpha,  # type: ignore[no-untyped-def]
                    scratch, k0, dims):
    """Fast-mode marking of an organised cloud (height * width rows, NaN = no return) from
    one origin. See the comment above."""
    res_factor = 1.0 / resolution
    n = height * width
    ox, oy, oz = origin[0], origin[1], origin[2]
    length = np.empty(n, dtype=np.float64)
    hit = np.zeros(n, dtype=np.bool_)
    for i in nb.prange(n):
        px, py, pz = points[i, 0], points[i, 1], points[i, 2]
        if not (np.isfinite(px) and np.isfinite(py) and np.isfinite(pz)):
            length[i] = 0.0
            continue
        ex, ey, ez, is_hit = _clip_to_range(ox, oy, oz, px, py, pz, max_range)
        hit[i] = is_hit
        length[i] = math.sqrt((ex - ox) ** 2 + (ey - oy) ** 2 + (ez - oz) ** 2)
    r0 = alpha * resolution * focal
    for i in nb.prange(n):
        if length[i] <= 0.0:
            continue
        v = i // width
        u = i - v * width
        lvl = _level(u, v)
        t0 = 0.0
        if lvl < FAST_LEVELS and 0 < u < width - 1 and 0 < v < height - 1:
            step = 1 << (lvl + 1)
            t0 = r0 / step
            u0 = (u // step) * step
            v0 = (v // step) * step
            u1 = u0 + step
            v1 = v0 + step
            if u1 >= width or v1 >= height:
                t0 = 0.0
            else:
                t0 = min(t0, length[v0 * width + u0], length[v0 * width + u1],
                         length[v1 * width + u0], length[v1 * width + u1])
            t0 = max(0.0, t0 - resolution)  # overlap one cell with the coarser rays
        if t0 >= length[i]:
            continue
        px, py, pz = points[i, 0], points[i, 1], points[i, 2]
        ex, ey, ez, _ = _clip_to_range(ox, oy, oz, px, py, pz, max_range)
        _trace_free_from(ox, oy, oz, ex, ey, ez, t0, resolution, res_factor, scratch, k0, dims)
    _mark_hits(points, hit, res_factor, scratch, k0, dims)
