"""`LeafSet`: a map's leaves as flat arrays, the hand-over format between the occupancy map,
its files (`.bt`/`.ot`) and comparison.

Each leaf is a cube: the key of its minimum-corner cell (uint16 x 3, low ``16 - depth`` bits
clear), its depth (16 = a single cell of the map's resolution, smaller = a pruned leaf covering
``2 ** (16 - depth)`` cells per axis) and its log-odds (float32). Leaves never overlap. Sorted
by Morton code of ``keys`` (x lowest bit) they are in OctoMap's depth-first order.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from octodiff.common.octree_keys import KEY_OFFSET, TREE_DEPTH, keys_to_morton


@dataclass(frozen=True)
class LeafSet:
    resolution: float
    keys: npt.NDArray[np.uint16]  # (N, 3) min-corner keys
    depth: npt.NDArray[np.uint8]  # (N,)
    log_odds: npt.NDArray[np.float32]  # (N,)

    def __post_init__(self) -> None:
        n = self.depth.shape[0]
        if self.keys.shape != (n, 3) or self.log_odds.shape != (n,):
            raise ValueError(
                f"LeafSet arrays disagree: keys {self.keys.shape}, depth {self.depth.shape}, "
                f"log_odds {self.log_odds.shape}"
            )

    def __len__(self) -> int:
        return int(self.depth.shape[0])

    @staticmethod
    def empty(resolution: float) -> LeafSet:
        return LeafSet(
            resolution,
            np.zeros((0, 3), np.uint16),
            np.zeros(0, np.uint8),
            np.zeros(0, np.float32),
        )

    def sizes(self) -> npt.NDArray[np.float64]:
        """Edge length of each leaf in metres."""
        cells = np.left_shift(1, TREE_DEPTH - self.depth.astype(np.int64))
        return np.asarray(cells * self.resolution, dtype=np.float64)

    def centers(self) -> npt.NDArray[np.float64]:
        half = 0.5 * np.left_shift(1, TREE_DEPTH - self.depth.astype(np.int64))
        c = (self.keys.astype(np.float64) - KEY_OFFSET + half[:, None]) * self.resolution
        return np.asarray(c, dtype=np.float64)

    def sorted(self) -> LeafSet:
        """The same leaves in OctoMap's depth-first (Morton) order."""
        order = np.argsort(keys_to_morton(self.keys), kind="stable")
        return LeafSet(self.resolution, self.keys[order], self.depth[order], self.log_odds[order])


def prune_leaves(leaves: LeafSet) -> LeafSet:
    """Collapse every node whose eight children are leaves of one value into a single leaf,
    bottom-up, as ``OcTree::prune`` does. Vectorised per level."""
    keys = leaves.keys.astype(np.uint64)
    depth = leaves.depth.astype(np.int64)
    vals = leaves.log_odds.astype(np.float32)
    for d in range(TREE_DEPTH, 0, -1):
        at = depth == d
        if np.count_nonzero(at) < 8:
            continue
        sh = np.uint64(TREE_DEPTH - d + 1)  # parent's key bits at depth d - 1
        pk = keys[at] >> sh
        packed = pk[:, 0] | (pk[:, 1] << np.uint64(16)) | (pk[:, 2] << np.uint64(32))
        order = np.argsort(packed, kind="stable")
        sp, sv = packed[order], vals[at][order]
        uniq, start, count = np.unique(sp, return_index=True, return_counts=True)
        vmin = np.minimum.reduceat(sv, start)
        vmax = np.maximum.reduceat(sv, start)
        merge = (count == 8) & (vmin == vmax)
        if not merge.any():
            continue
        merged_parent = np.zeros(sp.shape[0], dtype=bool)
        merged_parent[start[merge]] = True
        # every child of a merged parent goes
        drop_sorted = np.repeat(merge, count)
        idx_at = np.flatnonzero(at)[order]
        keep = np.ones(depth.shape[0], dtype=bool)
        keep[idx_at[drop_sorted]] = False
        pkeys = np.stack(
            [(uniq[merge] >> np.uint64(16 * a)) & np.uint64(0xFFFF) for a in range(3)], axis=1
        ) << sh
        keys = np.concatenate([keys[keep], pkeys])
        depth = np.concatenate([depth[keep], np.full(int(merge.sum()), d - 1)])
        vals = np.concatenate([vals[keep], vmin[merge]])
    out = LeafSet(leaves.resolution, keys.astype(np.uint16), depth.astype(np.uint8), vals)
    return out.sorted()


def max_likelihood(leaves: LeafSet, threshold: float, lo_min: float, lo_max: float) -> LeafSet:
    """Every leaf set to the clamping bound on its side of the threshold, as
    ``OcTree::toMaxLikelihood`` (what a ``.bt`` file can hold)."""
    occ = leaves.log_odds >= np.float32(threshold)
    vals = np.where(occ, np.float32(lo_max), np.float32(lo_min)).astype(np.float32)
    return LeafSet(leaves.resolution, leaves.keys, leaves.depth, vals)
