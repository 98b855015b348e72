"""A map's vital statistics, as `octodiff map info` prints them."""

from __future__ import annotations

import numpy as np
from pydantic import BaseModel

from octodiff.common.leaves import LeafSet
from octodiff.common.octree_keys import KEY_OFFSET, TREE_DEPTH


class MapSummary(BaseModel):
    resolution: float
    leaves: int
    occupied_leaves: int
    free_leaves: int
    pruned_leaves: int  # leaves coarser than one cell
    occupied_volume_m3: float
    free_volume_m3: float
    bounds_min: list[float] | None
    bounds_max: list[float] | None
    memory_bytes: int | None = None
    octomap_memory_bytes: int  # what octomap::OcTree would hold for the same tree
    tree_nodes: int


def _inner_nodes(leaves: LeafSet) -> int:
    """Inner nodes of the octree implied by the leaves (distinct ancestors)."""
    total = 0
    if len(leaves) == 0:
        return 0
    keys = leaves.keys.astype(np.uint64)
    depth = leaves.depth.astype(np.int64)
    for d in range(TREE_DEPTH):
        sel = depth > d
        if not sel.any():
            break
        sh = np.uint64(TREE_DEPTH - d)
        k = keys[sel] >> sh
        packed = k[:, 0] | (k[:, 1] << np.uint64(16)) | (k[:, 2] << np.uint64(32))
        total += int(np.unique(packed).shape[0])
    return total


def summarize(
    leaves: LeafSet, occupancy_threshold: float = 0.0, memory_bytes: int | None = None
) -> MapSummary:
    occ = leaves.log_odds >= np.float32(occupancy_threshold)
    vol = leaves.sizes() ** 3
    lo = hi = None
    if len(leaves):
        mins = (leaves.keys.astype(np.float64) - KEY_OFFSET) * leaves.resolution
        maxs = mins + leaves.sizes()[:, None]
        lo, hi = mins.min(axis=0).round(9).tolist(), maxs.max(axis=0).round(9).tolist()
    inner = _inner_nodes(leaves)
    nodes = inner + len(leaves)
    # octomap::OcTreeNode: value (4 B) + children pointer (8 B) = 16 B with padding; each
    # inner node also owns an array of 8 child pointers (64 B).
    return MapSummary(
        resolution=leaves.resolution,
        leaves=len(leaves),
        occupied_leaves=int(occ.sum()),
        free_leaves=int((~occ).sum()),
        pruned_leaves=int((leaves.depth < TREE_DEPTH).sum()),
        occupied_volume_m3=float(vol[occ].sum()),
        free_volume_m3=float(vol[~occ].sum()),
        bounds_min=lo,
        bounds_max=hi,
        memory_bytes=memory_bytes,
        octomap_memory_bytes=16 * nodes + 64 * inner,
        tree_nodes=nodes,
    )
