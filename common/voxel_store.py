"""Compiled storage behind `OccupancyMap`: dense 8x8x8 blocks of leaf cells plus pruned leaves.

Layout (all plain numpy arrays, so numba kernels can work on them in place):

- *Blocks*: the cells of one depth-13 node (8 x 8 x 8 cells at the map resolution) as 512
  float32 log-odds, NaN = never observed. A hash table maps the block key (cell key >> 3 per
  axis, packed into 39 bits) to a row of ``pool``.
- *Coarse leaves*: pruned leaves of depth 0..13 (a depth-13 leaf is a whole uniform block),
  in a second hash table keyed by ``depth << 48 | node key``, value in ``fval``.

A cell is covered by at most one of the two. Blocks that become uniform are pruned into coarse
leaves right after the update that made them so, and eight equal coarse siblings merge into
their parent, as OctoMap's ``updateNode`` prunes on the way back up. Pruned 2^3 and 4^3 leaves
inside a block are kept expanded; `export_leaves` collapses them, giving OctoMap's tree.

Memory: 2 KiB per block (4 B per cell) plus ~24 B per hash slot; a pruned leaf costs one slot.
"""

from __future__ import annotations

import numba as nb
import numpy as np

EMPTY = np.uint64(0xFFFFFFFFFFFFFFFF)
TOMB = np.uint64(0xFFFFFFFFFFFFFFFE)
BLOCK_CELLS = 512
BLOCK_DEPTH = 13
# Coarse-table slots one block may need while being updated: an expansion from the root
# (7 siblings per level) + the pruned block + merges back up.
COARSE_BUDGET_PER_BLOCK = 128


class HashTable:
    """Open addressing with linear probing; uint64 keys, an int64 and a float32 payload."""

    def __init__(self, capacity: int = 1024) -> None:
        cap = 1 << max(4, int(capacity - 1).bit_length())
        self.keys = np.full(cap, EMPTY, dtype=np.uint64)
        self.ival = np.zeros(cap, dtype=np.int64)
        self.fval = np.zeros(cap, dtype=np.float32)
        self.meta = np.zeros(2, dtype=np.int64)  # [live entries, used slots incl. tombstones]

    @property
    def capacity(self) -> int:
        return int(self.keys.shape[0])

    def __len__(self) -> int:
        return int(self.meta[0])

    def reserve(self, extra: int) -> None:
        """Make room for ``extra`` more inserts at load <= 1/2 (rehashing drops tombstones)."""
        need = int(self.meta[0]) + int(extra)
        if int(self.meta[1]) + int(extra) <= self.capacity // 2:
            return
        cap = self.capacity
        while need > cap // 2:
            cap *= 2
        keys = np.full(cap, EMPTY, dtype=np.uint64)
        ival = np.zeros(cap, dtype=np.int64)
        fval = np.zeros(cap, dtype=np.float32)
        _rehash(self.keys, self.ival, self.fval, keys, ival, fval)
        self.keys, self.ival, self.fval = keys, ival, fval
        self.meta[1] = self.meta[0]

    def nbytes(self) -> int:
        return int(self.keys.nbytes + self.ival.nbytes + self.fval.nbytes)


@nb.njit(cache=True, inline="always")
def _mix(key: np.uint64) -> np.uint64:
    # splitmix64 finaliser: spreads neighbouring keys over the table.
    z = key + np.uint64(0x9E3779B97F4A7C15)
    z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
    z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    return z ^ (z >> np.uint64(31))


@nb.njit(cache=True)
def h_find(keys: np.ndarray, key: np.uint64) -> int:
    mask = np.uint64(keys.shape[0] - 1)
    i = _mix(key) & mask
    while True:
        k = keys[i]
        if k == key:
            return np.int64(i)
        if k == EMPTY:
            return -1
        i = (i + np.uint64(1)) & mask


@nb.njit(cache=True)
def h_insert(keys: np.ndarray, meta: np.ndarray, key: np.uint64) -> int:
    """Insert a key known to be absent; returns its slot. Caller guarantees capacity."""
    mask = np.uint64(keys.shape[0] - 1)
    i = _mix(key) & mask
    while True:
        k = keys[i]
        if k == EMPTY or k == TOMB:
            if k == EMPTY:
                meta[1] += 1
            keys[i] = key
            meta[0] += 1
            return np.int64(i)
        i = (i + np.uint64(1)) & mask


@nb.njit(cache=True)
def h_delete(keys: np.ndarray, meta: np.ndarray, slot: int) -> None:
    keys[slot] = TOMB
    meta[0] -= 1


@nb.njit(cache=True)
def _rehash(
    okeys: np.ndarray,
    oival: np.ndarray,
    ofval: np.ndarray,
    keys: np.ndarray,
    ival: np.ndarray,
    fval: np.ndarray,
) -> None:
    meta = np.zeros(2, dtype=np.int64)
    for j in range(okeys.shape[0]):
        k = okeys[j]
        if k != EMPTY and k != TOMB:
            s = h_insert(keys, meta, k)
            ival[s] = oival[j]
            fval[s] = ofval[j]


@nb.njit(cache=True, inline="always")
def block_id(bx: int, by: int, bz: int) -> np.uint64:
    return np.uint64(bx) | (np.uint64(by) << np.uint64(13)) | (np.uint64(bz) << np.uint64(26))


@nb.njit(cache=True, inline="always")
def block_coords(bid: np.uint64) -> tuple[int, int, int]:
    m = np.uint64(0x1FFF)
    return (
        np.int64(bid & m),
        np.int64((bid >> np.uint64(13)) & m),
        np.int64((bid >> np.uint64(26)) & m),
    )


@nb.njit(cache=True, inline="always")
def coarse_id(depth: int, nx: int, ny: int, nz: int) -> np.uint64:
    return (
        (np.uint64(depth) << np.uint64(48))
        | np.uint64(nx)
        | (np.uint64(ny) << np.uint64(16))
        | (np.uint64(nz) << np.uint64(32))
    )


@nb.njit(cache=True, inline="always")
def coarse_fields(cid: np.uint64) -> tuple[int, int, int, int]:
    m = np.uint64(0xFFFF)
    return (
        np.int64(cid >> np.uint64(48)),
        np.int64(cid & m),
        np.int64((cid >> np.uint64(16)) & m),
        np.int64((cid >> np.uint64(32)) & m),
    )


@nb.njit(cache=True)
def find_coarse(
    ckeys: np.ndarray, depth_count: np.ndarray, kx: int, ky: int, kz: int, max_depth: int
) -> int:
    """Slot of the coarse leaf (depth <= max_depth) covering cell key (kx, ky, kz), or -1."""
    for d in range(max_depth, -1, -1):
        if depth_count[d] == 0:
            continue
        sh = 16 - d
        s = h_find(ckeys, coarse_id(d, kx >> sh, ky >> sh, kz >> sh))
        if s >= 0:
            return s
    return -1


@nb.njit(cache=True)
def _cell_leaf_depth(vals: np.ndarray, lx: int, ly: int, lz: int) -> int:
    """Depth of the pruned leaf holding a known cell of a block: 16, or 15 / 14 / 13 when the
    whole 2^3 / 4^3 / 8^3 node around it has one value (as `export_leaves` collapses it)."""
    v = vals[lx | (ly << 3) | (lz << 6)]
    depth = 16
    for lvl in range(1, 4):
        w = 1 << lvl
        x0, y0, z0 = lx & ~(w - 1), ly & ~(w - 1), lz & ~(w - 1)
        for z in range(z0, z0 + w):
            for y in range(y0, y0 + w):
                for x in range(x0, x0 + w):
                    if vals[x | (y << 3) | (z << 6)] != v:
                        return depth
        depth -= 1
    return depth


@nb.njit(cache=True)
def query_cells(
    keys: np.ndarray,
    bkeys: np.ndarray,
    bival: np.ndarray,
    pool: np.ndarray,
    ckeys: np.ndarray,
    cfval: np.ndarray,
    depth_count: np.ndarray,
    out_value: np.ndarray,
    out_depth: np.ndarray,
) -> None:
    """Log-odds (NaN = unknown) and leaf depth (-1 unknown) of each cell key (N, 3)."""
    for i in nb.prange(keys.shape[0]):
        kx = np.int64(keys[i, 0])
        ky = np.int64(keys[i, 1])
        kz = np.int64(keys[i, 2])
        s = h_find(bkeys, block_id(kx >> 3, ky >> 3, kz >> 3))
        if s >= 0:
            slot = bival[s]
            v = pool[slot, (kx & 7) | ((ky & 7) << 3) | ((kz & 7) << 6)]
            out_value[i] = v
            out_depth[i] = _cell_leaf_depth(pool[slot], kx & 7, ky & 7, kz & 7) if v == v else -1
            continue
        c = find_coarse(ckeys, depth_count, kx, ky, kz, BLOCK_DEPTH)
        if c >= 0:
            out_value[i] = cfval[c]
            out_depth[i] = np.int64(ckeys[c] >> np.uint64(48))
        else:
            out_value[i] = np.nan
            out_depth[i] = -1


@nb.njit(cache=True)
def _new_block(bkeys, bival, bmeta, pool, free_slots, nfree, bid, fill):  # type: ignore[no-untyped-def]
    slot = free_slots[nfree[0] - 1]
    nfree[0] -= 1
    s = h_insert(bkeys, bmeta, bid)
    bival[s] = slot
    for j in range(BLOCK_CELLS):
        pool[slot, j] = fill
    return slot


@nb.njit(cache=True)
def _expand_to_block(ckeys, cfval, cmeta, depth_count, cslot, bx, by, bz):  # type: ignore[no-untyped-def]
    """Replace the coarse leaf in ``cslot`` by its children down to depth 13, except the
    depth-13 node (bx, by, bz), which the caller creates as a block. Returns the value."""
    d0, nx, ny, nz = coarse_fields(ckeys[cslot])
    value = cfval[cslot]
    h_delete(ckeys, cmeta, cslot)
    depth_count[d0] -= 1
    for d in range(d0, BLOCK_DEPTH):
        # children of the node at depth d on the path are at depth d + 1
        sh = BLOCK_DEPTH - (d + 1)
        px, py, pz = bx >> sh, by >> sh, bz >> sh  # path child at depth d + 1
        for c in range(8):
            cx = (nx << 1) | (c & 1)
            cy = (ny << 1) | ((c >> 1) & 1)
            cz = (nz << 1) | ((c >> 2) & 1)
            if cx == px and cy == py and cz == pz:
                continue
            s = h_insert(ckeys, cmeta, coarse_id(d + 1, cx, cy, cz))
            cfval[s] = value
            depth_count[d + 1] += 1
        nx, ny, nz = px, py, pz
    return value


@nb.njit(cache=True)
def _prune_block(bkeys, bival, bmeta, pool, free_slots, nfree, ckeys, cfval, cmeta,
                 depth_count, bslot, bx, by, bz):  # type: ignore[no-untyped-def]
    """If the block is uniform and known, turn it into a depth-13 leaf and merge equal
    siblings upwards. Returns True if it was pruned."""
    slot = bival[bslot]
    v = pool[slot, 0]
    if v != v:
        return False
    for j in range(1, BLOCK_CELLS):
        if pool[slot, j] != v:
            return False
    h_delete(bkeys, bmeta, bslot)
    free_slots[nfree[0]] = slot
    nfree[0] += 1
    d = BLOCK_DEPTH
    nx, ny, nz = bx, by, bz
    while d > 0:
        # are all 8 siblings (children of the parent) coarse leaves of value v?
        px, py, pz = nx >> 1, ny >> 1, nz >> 1
        slots = np.empty(8, dtype=np.int64)
        ok = True
        for c in range(8):
            cx = (px << 1) | (c & 1)
            cy = (py << 1) | ((c >> 1) & 1)
            cz = (pz << 1) | ((c >> 2) & 1)
            if cx == nx and cy == ny and cz == nz:
                slots[c] = -1
                continue
            s = h_find(ckeys, coarse_id(d, cx, cy, cz))
            if s < 0 or cfval[s] != v:
                ok = False
                break
            slots[c] = s
        if not ok:
            break
        for c in range(8):
            if slots[c] >= 0:
                h_delete(ckeys, cmeta, slots[c])
                depth_count[d] -= 1
        d -= 1
        nx, ny, nz = px, py, pz
    s = h_insert(ckeys, cmeta, coarse_id(d, nx, ny, nz))
    cfval[s] = v
    depth_count[d] += 1
    return True


@nb.njit(cache=True)
def apply_scan(
    scratch: np.ndarray,
    flags: np.ndarray,
    k0: np.ndarray,
    dims: np.ndarray,
    start: int,
    bkeys: np.ndarray,
    bival: np.ndarray,
    bmeta: np.ndarray,
    pool: np.ndarray,
    free_slots: np.ndarray,
    nfree: np.ndarray,
    ckeys: np.ndarray,
    cfval: np.ndarray,
    cmeta: np.ndarray,
    depth_count: np.ndarray,
    params: np.ndarray,
    coarse_limit: int,
    touched: np.ndarray,
    ntouched: np.ndarray,
) -> int:
    """Apply the marks of one scan (scratch: 0 none, 1 free, 2 occupied) to the map, from
    scratch block ``start``; clears what it applies. Returns the index where it stopped for
    lack of capacity (the caller grows the tables and resumes), or -1 when done.

    Per cell this is OctoMap's updateNode: a cell already clamped in the update's direction is
    left alone (so a pruned leaf is only expanded when something changes), new cells start at
    log-odds 0, then value += hit/miss and clamp."""
    hit, miss, lo_min, lo_max = params[0], params[1], params[2], params[3]
    nbx, nby = dims[0] // 8, dims[1] // 8
    n = flags.shape[0]
    # scratch index of each local cell of a block, relative to the block's first cell
    offs = np.empty(BLOCK_CELLS, dtype=np.int64)
    for j in range(BLOCK_CELLS):
        offs[j] = ((j >> 6) * dims[1] + ((j >> 3) & 7)) * dims[0] + (j & 7)
    for i in range(start, n):
        if flags[i] == 0:
            continue
        if cmeta[1] + COARSE_BUDGET_PER_BLOCK > coarse_limit or nfree[0] == 0:
            return i
        flags[i] = 0
        bxl, byl, bzl = i % nbx, (i // nbx) % nby, i // (nbx * nby)
        bx, by, bz = (k0[0] >> 3) + bxl, (k0[1] >> 3) + byl, (k0[2] >> 3) + bzl
        base = ((bzl * 8) * dims[1] + byl * 8) * dims[0] + bxl * 8
        bid = block_id(bx, by, bz)
        bslot = h_find(bkeys, bid)
        if bslot < 0:
            c = find_coarse(ckeys, depth_count, bx << 3, by << 3, bz << 3, BLOCK_DEPTH)
            if c >= 0:
                cv = cfval[c]
                change = False
                for j in range(BLOCK_CELLS):
                    m = scratch[base + offs[j]]
                    if (m == 2 and cv < lo_max) or (m == 1 and cv > lo_min):
                        change = True
                        break
                if not change:
                    for j in range(BLOCK_CELLS):
                        scratch[base + offs[j]] = 0
                    continue
                fill = _expand_to_block(ckeys, cfval, cmeta, depth_count, c, bx, by, bz)
            else:
                fill = np.float32(np.nan)
            _new_block(bkeys, bival, bmeta, pool, free_slots, nfree, bid, fill)
            bslot = h_find(bkeys, bid)
        slot = bival[bslot]
        changed = False
        for j in range(BLOCK_CELLS):
            m = scratch[base + offs[j]]
            if m == 0:
                continue
            scratch[base + offs[j]] = 0
            v = pool[slot, j]
            u = hit if m == 2 else miss
            if v != v:
                v = np.float32(0.0)
            elif (u >= 0 and v >= lo_max) or (u <= 0 and v <= lo_min):
                continue
            v = np.float32(v + u)
            if v < lo_min:
                v = lo_min
            elif v > lo_max:
                v = lo_max
            pool[slot, j] = v
            changed = True
        if changed:
            touched[ntouched[0]] = bid
            ntouched[0] += 1
            _prune_block(bkeys, bival, bmeta, pool, free_slots, nfree, ckeys, cfval, cmeta,
                         depth_count, bslot, bx, by, bz)
    return -1


@nb.njit(cache=True)
def _collapse_block(vals: np.ndarray, out_local: np.ndarray, out_depth: np.ndarray,
                    out_val: np.ndarray) -> int:
    """Canonical leaves of one block (cells equal in a whole 2^3 / 4^3 / 8^3 node merge).
    Writes local min-corner indices (x | y<<3 | z<<6), depths and values; returns count."""
    # uniform value per node at each level, NaN if mixed or unknown
    lvl1 = np.empty(64, dtype=np.float32)  # 2^3 nodes (depth 15)
    for n in range(64):
        nx, ny, nz = n & 3, (n >> 2) & 3, n >> 4
        v0 = vals[(nx * 2) | ((ny * 2) << 3) | ((nz * 2) << 6)]
        u = v0
        for c in range(8):
            x = nx * 2 + (c & 1)
            y = ny * 2 + ((c >> 1) & 1)
            z = nz * 2 + (c >> 2)
            if vals[x | (y << 3) | (z << 6)] != v0:
                u = np.float32(np.nan)
        lvl1[n] = u
    lvl2 = np.empty(8, dtype=np.float32)  # 4^3 nodes (depth 14)
    for n in range(8):
        nx, ny, nz = n & 1, (n >> 1) & 1, n >> 2
        v0 = lvl1[(nx * 2) | ((ny * 2) << 2) | ((nz * 2) << 4)]
        u = v0
        for c in range(8):
            x = nx * 2 + (c & 1)
            y = ny * 2 + ((c >> 1) & 1)
            z = nz * 2 + (c >> 2)
            if lvl1[x | (y << 2) | (z << 4)] != v0:
                u = np.float32(np.nan)
        lvl2[n] = u
    v0 = lvl2[0]
    whole = v0 == v0
    for n in range(8):
        if lvl2[n] != v0:
            whole = False
    k = 0
    if whole:
        out_local[0], out_depth[0], out_val[0] = 0, 13, v0
        return 1
    # emit in Morton order: walk depth-14 nodes, then depth-15, then cells
    for n2 in range(8):
        x2, y2, z2 = (n2 & 1) * 4, ((n2 >> 1) & 1) * 4, (n2 >> 2) * 4
        if lvl2[n2] == lvl2[n2]:
            out_local[k], out_depth[k], out_val[k] = x2 | (y2 << 3) | (z2 << 6), 14, lvl2[n2]
            k += 1
            continue
        for n1 in range(8):
            x1, y1, z1 = x2 + (n1 & 1) * 2, y2 + ((n1 >> 1) & 1) * 2, z2 + (n1 >> 2) * 2
            u = lvl1[(x1 >> 1) | ((y1 >> 1) << 2) | ((z1 >> 1) << 4)]
            if u == u:
                out_local[k], out_depth[k], out_val[k] = x1 | (y1 << 3) | (z1 << 6), 15, u
                k += 1
                continue
            for c in range(8):
                x, y, z = x1 + (c & 1), y1 + ((c >> 1) & 1), z1 + (c >> 2)
                v = vals[x | (y << 3) | (z << 6)]
                if v == v:
                    out_local[k], out_depth[k], out_val[k] = x | (y << 3) | (z << 6), 16, v
                    k += 1
    return k


@nb.njit(cache=True)
def export_leaves(
    bkeys: np.ndarray,
    bival: np.ndarray,
    pool: np.ndarray,
    ckeys: np.ndarray,
    cfval: np.ndarray,
    kmin: np.ndarray,
    kmax: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """All known leaves (canonical, pruned) that intersect the cell-key box [kmin, kmax]."""
    n_blocks = 0
    for s in range(bkeys.shape[0]):
        if bkeys[s] != EMPTY and bkeys[s] != TOMB:
            n_blocks += 1
    n_coarse = 0
    for s in range(ckeys.shape[0]):
        if ckeys[s] != EMPTY and ckeys[s] != TOMB:
            n_coarse += 1
    cap = n_coarse + n_blocks * BLOCK_CELLS
    keys = np.empty((cap, 3), dtype=np.uint16)
    depth = np.empty(cap, dtype=np.uint8)
    vals = np.empty(cap, dtype=np.float32)
    k = 0
    for s in range(ckeys.shape[0]):
        cid = ckeys[s]
        if cid == EMPTY or cid == TOMB:
            continue
        d, nx, ny, nz = coarse_fields(cid)
        sh = 16 - d
        x0, y0, z0 = nx << sh, ny << sh, nz << sh
        w = (1 << sh) - 1
        if (x0 > kmax[0] or y0 > kmax[1] or z0 > kmax[2] or x0 + w < kmin[0]
                or y0 + w < kmin[1] or z0 + w < kmin[2]):
            continue
        keys[k, 0], keys[k, 1], keys[k, 2] = x0, y0, z0
        depth[k] = d
        vals[k] = cfval[s]
        k += 1
    loc = np.empty(BLOCK_CELLS, dtype=np.int64)
    dep = np.empty(BLOCK_CELLS, dtype=np.int64)
    val = np.empty(BLOCK_CELLS, dtype=np.float32)
    for s in range(bkeys.shape[0]):
        bid = bkeys[s]
        if bid == EMPTY or bid == TOMB:
            continue
        bx, by, bz = block_coords(bid)
        x0, y0, z0 = bx << 3, by << 3, bz << 3
        if (x0 > kmax[0] or y0 > kmax[1] or z0 > kmax[2] or x0 + 7 < kmin[0]
                or y0 + 7 < kmin[1] or z0 + 7 < kmin[2]):
            continue
        m = _collapse_block(pool[bival[s]], loc, dep, val)
        for j in range(m):
            lx, ly, lz = loc[j] & 7, (loc[j] >> 3) & 7, loc[j] >> 6
            w = (1 << (16 - dep[j])) - 1
            x, y, z = x0 + lx, y0 + ly, z0 + lz
            if (x > kmax[0] or y > kmax[1] or z > kmax[2] or x + w < kmin[0]
                    or y + w < kmin[1] or z + w < kmin[2]):
                continue
            keys[k, 0], keys[k, 1], keys[k, 2] = x, y, z
            depth[k] = dep[j]
            vals[k] = val[j]
            k += 1
    return keys[:k].copy(), depth[:k].copy(), vals[:k].copy()


@nb.njit(cache=True)
def load_leaves(
    keys: np.ndarray,
    depth: np.ndarray,
    vals: np.ndarray,
    bkeys: np.ndarray,
    bival: np.ndarray,
    bmeta: np.ndarray,
    pool: np.ndarray,
    free_slots: np.ndarray,
    nfree: np.ndarray,
    ckeys: np.ndarray,
    cfval: np.ndarray,
    cmeta: np.ndarray,
    depth_count: np.ndarray,
) -> None:
    """Insert non-overlapping leaves into an empty store (capacity reserved by the caller)."""
    for i in range(keys.shape[0]):
        d = np.int64(depth[i])
        kx, ky, kz = np.int64(keys[i, 0]), np.int64(keys[i, 1]), np.int64(keys[i, 2])
        if d <= BLOCK_DEPTH:
            sh = 16 - d
            s = h_insert(ckeys, cmeta, coarse_id(d, kx >> sh, ky >> sh, kz >> sh))
            cfval[s] = vals[i]
            depth_count[d] += 1
            continue
        bid = block_id(kx >> 3, ky >> 3, kz >> 3)
        bs = h_find(bkeys, bid)
        if bs < 0:
            slot = _new_block(bkeys, bival, bmeta, pool, free_slots, nfree, bid,
                              np.float32(np.nan))
        else:
            slot = bival[bs]
        w = 1 << (16 - d)
        for z in range(kz, kz + w):
            for y in range(ky, ky + w):
                for x in range(kx, kx + w):
                    pool[slot, (x & 7) | ((y & 7) << 3) | ((z & 7) << 6)] = vals[i]
