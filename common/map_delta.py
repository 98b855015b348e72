"""Map deltas: what changed in an occupancy map, and a replica that follows them.

The unit of change is the map's 8^3-cell block (:meth:`OccupancyMap.take_changed_blocks`).
A delta lists the changed blocks and *every* leaf now inside them, so applying it is a plain
replacement per block, exact whatever the map pruned in between:

* leaves of depth 13..16 lie inside one block and travel as they are;
* a coarser pruned leaf (depth < 13) that covers a changed block travels as that block's
  depth-13 leaf with the same value (the replica re-prunes when it exports);
* a listed block without leaves is unknown again (cleared).

A block whose cell values did not change keeps its content in the replica even if the map
merged it into a coarser leaf with changed neighbours (the merge changes no value), so
``MapReplica.to_leaves()`` equals ``OccupancyMap.leaves()`` after every delta.
"""

from __future__ import annotations

import math
from collections.abc import Iterable

import numpy as np
import numpy.typing as npt

from octodiff.common.leaves import LeafSet, prune_leaves
from octodiff.common.map_messages import MapDelta
from octodiff.common.occupancy_map import OccupancyMap
from octodiff.common.octree_keys import KEY_OFFSET, keys_to_morton

__all__ = ["MapReplica", "block_ids", "block_min_keys", "check_delta", "delta_leaves",
           "make_delta"]

BLOCK_DEPTH = 13
_M13 = np.uint64(0x1FFF)
U64 = npt.NDArray[np.uint64]


def block_ids(keys: npt.NDArray[np.uint16]) -> U64:
    """Block id of each cell key ``(N, 3)``."""
    b = keys.astype(np.uint64) >> np.uint64(3)
    out: U64 = b[:, 0] | (b[:, 1] << np.uint64(13)) | (b[:, 2] << np.uint64(26))
    return out


def block_min_keys(ids: U64) -> npt.NDArray[np.uint16]:
    """The minimum-corner cell key ``(N, 3)`` of each block id."""
    ids = np.asarray(ids, dtype=np.uint64)
    b = np.stack([ids & _M13, (ids >> np.uint64(13)) & _M13, (ids >> np.uint64(26)) & _M13],
                 axis=1)
    return (b << np.uint64(3)).astype(np.uint16)


def delta_leaves(m: OccupancyMap, blocks: U64) -> LeafSet:
    """Every leaf of ``m`` inside ``blocks`` (coarser leaves clipped to depth 13)."""
    res = m.resolution
    blocks = np.unique(np.asarray(blocks, dtype=np.uint64))
    if blocks.size == 0:
        return LeafSet.empty(res)
    mins = block_min_keys(blocks).astype(np.int64)
    lo = (mins.min(axis=0) - KEY_OFFSET + 0.5) * res
    hi = (mins.max(axis=0) + 8 - KEY_OFFSET - 0.5) * res
    cand = m.leaves(lo, hi, ordered=False)
    fine = cand.depth >= BLOCK_DEPTH
    ids = block_ids(cand.keys[fine])
    sel = np.isin(ids, blocks)
    keys = cand.keys[fine][sel]
    depth = cand.depth[fine][sel]
    vals = cand.log_odds[fine][sel]
    missing = blocks[~np.isin(blocks, ids[sel])]
    if missing.size:
        q = m.query_keys(block_min_keys(missing))
        coarse = (q.depth >= 0) & (q.depth < BLOCK_DEPTH)
        keys = np.concatenate([keys, block_min_keys(missing[coarse])])
        depth = np.concatenate([depth, np.full(int(coarse.sum()), BLOCK_DEPTH, np.uint8)])
        vals = np.concatenate([vals, q.log_odds[coarse].astype(np.float32)])
    return LeafSet(res, keys.astype(np.uint16), depth.astype(np.uint8),
                   vals.astype(np.float32))


def make_delta(m: OccupancyMap, blocks: U64, *, seq: int, stamp: float, scans: int
               ) -> MapDelta:
    """The :class:`MapDelta` of ``blocks`` (usually ``m.take_changed_blocks()``)."""
    blocks = np.unique(np.asarray(blocks, dtype=np.uint64))
    lv = delta_leaves(m, blocks)
    return MapDelta(seq=seq, stamp=stamp, resolution=m.resolution, scans=scans, blocks=blocks,
                    keys=lv.keys, depth=lv.depth, log_odds=lv.log_odds)


def check_delta(delta: MapDelta) -> LeafSet:
    """The leaves of ``delta`` after checking what a replica relies on (``ValueError``
    naming the first problem): a usable resolution, block ids of 39 bits, leaf depths
    13..16 with no key bits below the depth, every leaf inside a listed block, and no two
    leaves overlapping. A delta that passes replaces exactly the blocks it lists."""
    res = delta.resolution
    if not (math.isfinite(res * (1 << 16)) and math.isfinite(1.0 / res)):
        raise ValueError(f"delta resolution {res} is out of range")
    blocks = delta.blocks
    high = np.flatnonzero(blocks >> np.uint64(39))
    if high.size:
        raise ValueError(f"block id {int(blocks[high[0]])} (blocks[{int(high[0])}]) has bits "
                         "above the 39 of a block id")
    keys, depth = delta.keys, delta.depth
    if depth.size == 0:
        return LeafSet(res, keys, depth, delta.log_odds)
    if int(depth.min()) < BLOCK_DEPTH or int(depth.max()) > 16:
        raise ValueError("delta leaves must have depth 13..16 (inside one block)")
    low = np.left_shift(1, 16 - depth.astype(np.int64)) - 1
    stray = np.flatnonzero(np.any(keys.astype(np.int64) & low[:, None], axis=1))
    if stray.size:
        i = int(stray[0])
        raise ValueError(f"leaf {i}: key {keys[i].tolist()} has bits set below its depth "
                         f"{int(depth[i])}")
    ids = block_ids(keys)
    outside = np.flatnonzero(~np.isin(ids, blocks))
    if outside.size:
        i = int(outside[0])
        raise ValueError(f"leaf {i} lies in block {int(ids[i])}, which the delta does not list "
                         f"({outside.size} such leaves)")
    codes = keys_to_morton(keys)
    order = np.argsort(codes, kind="stable")
    codes = codes[order]
    # a leaf of depth d spans 8^(16 - d) Morton codes from its own; sorted, none may reach
    # the next one (equal codes are duplicates)
    ends = codes + np.left_shift(np.uint64(1),
                                 (3 * (16 - depth[order].astype(np.int64))).astype(np.uint64))
    clash = np.flatnonzero(ends[:-1] > codes[1:])
    if clash.size:
        a, b = int(order[clash[0]]), int(order[clash[0] + 1])
        raise ValueError(f"leaves {a} and {b} overlap ({clash.size} overlapping pairs)")
    return LeafSet(res, keys, depth, delta.log_odds)


class MapReplica:
    """A copy of a remote map built from its deltas (and optionally a snapshot first).

    ``apply`` returns False (and applies nothing) on a resolution mismatch; ``gaps`` counts
    deltas whose ``seq`` did not follow the previous one (the caller may re-sync with
    ``map/full``)."""

    def __init__(self, resolution: float | None = None) -> None:
        self.resolution = resolution
        self._blocks: dict[int, tuple[npt.NDArray[np.uint16], npt.NDArray[np.uint8],
                                      npt.NDArray[np.float32]]] = {}
        self.seq = 0
        self.scans = 0
        self.stamp = 0.0
        self.gaps = 0
        self.applied = 0
        self._cache: LeafSet | None = None

    def __len__(self) -> int:
        return len(self._blocks)

    def _put(self, leaves: LeafSet, blocks: Iterable[int]) -> None:
        for b in blocks:
            self._blocks.pop(int(b), None)
        if len(leaves) == 0:
            return
        ids = block_ids(leaves.keys)
        order = np.argsort(ids, kind="stable")
        ids = ids[order]
        keys, depth, vals = leaves.keys[order], leaves.depth[order], leaves.log_odds[order]
        uniq, start = np.unique(ids, return_index=True)
        end = np.append(start[1:], ids.size)
        for b, s, e in zip(uniq.tolist(), start.tolist(), end.tolist(), strict=True):
            self._blocks[int(b)] = (keys[s:e], depth[s:e], vals[s:e])

    def apply(self, delta: MapDelta) -> bool:
        """Replace the listed blocks with the delta's leaves. A delta that is not
        self-consistent (see :func:`check_delta`) raises ``ValueError`` and changes nothing."""
        if self.resolution is not None and abs(self.resolution - delta.resolution) > 1e-9:
            return False
        leaves = check_delta(delta)
        if self.resolution is None:
            self.resolution = delta.resolution
        if self.seq and delta.seq != self.seq + 1:
            self.gaps += 1
        self._put(leaves, delta.blocks.tolist())
        self.seq, self.scans, self.stamp = delta.seq, delta.scans, delta.stamp
        self.applied += 1
        self._cache = None
        return True

    def load_leaves(self, leaves: LeafSet, max_pieces: int = 4_000_000) -> None:
        """Replace the content with ``leaves`` (a snapshot); coarse leaves are split into
        blocks (``ValueError`` beyond ``max_pieces`` blocks)."""
        fine = leaves.depth >= BLOCK_DEPTH
        # counted before anything is built or cleared: a refused snapshot changes nothing
        per_leaf = np.left_shift(1, BLOCK_DEPTH - leaves.depth[~fine].astype(np.int64))
        total = float(np.sum(per_leaf.astype(np.float64) ** 3))
        if total > max_pieces:
            raise ValueError(f"snapshot too coarse to split into blocks ({total:.0f} blocks, "
                             f"at most {max_pieces})")
        parts_k = [leaves.keys[fine]]
        parts_d = [leaves.depth[fine]]
        parts_v = [leaves.log_odds[fine]]
        for k, d, v in zip(leaves.keys[~fine], leaves.depth[~fine], leaves.log_odds[~fine],
                           strict=True):
            n = 1 << (BLOCK_DEPTH - int(d))
            g = np.arange(n, dtype=np.int64) * 8
            gx, gy, gz = np.meshgrid(g, g, g, indexing="ij")
            off = np.stack([gx.ravel(), gy.ravel(), gz.ravel()], axis=1)
            parts_k.append((k.astype(np.int64) + off).astype(np.uint16))
            parts_d.append(np.full(n**3, BLOCK_DEPTH, np.uint8))
            parts_v.append(np.full(n**3, v, np.float32))
        ls = LeafSet(leaves.resolution, np.concatenate(parts_k), np.concatenate(parts_d),
                     np.concatenate(parts_v))
        self.resolution = leaves.resolution
        self._blocks.clear()
        self._put(ls, [])
        self._cache = None

    def to_leaves(self) -> LeafSet:
        """The replica's leaves, pruned and in Morton order (as ``OccupancyMap.leaves()``)."""
        if self._cache is None:
            res = self.resolution if self.resolution is not None else 1.0
            if not self._blocks:
                self._cache = LeafSet.empty(res)
            else:
                vals = list(self._blocks.values())
                ls = LeafSet(res, np.concatenate([v[0] for v in vals]),
                             np.concatenate([v[1] for v in vals]),
                             np.concatenate([v[2] for v in vals]))
                self._cache = prune_leaves(ls)
        return self._cache

    def to_map(self) -> OccupancyMap:
        return OccupancyMap.from_leaves(self.to_leaves())


