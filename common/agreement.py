"""How far two maps agree: the share of known space where both give the same state.

Exact volume overlay of two leaf sets whose leaves may have different sizes: each region of
space is compared at the finer of the two leaves covering it, and counted in cells of the
map resolution. Space known to only one map counts as disagreement.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from octodiff.common.leaves import LeafSet
from octodiff.common.occupancy_map import CellState, OccupancyMap
from octodiff.common.octree_keys import TREE_DEPTH


@dataclass(frozen=True)
class Agreement:
    union_cells: float  # cells known to either map
    same_state: float  # cells with equal state in both
    only_a: float  # known in a, unknown in b
    only_b: float
    state_differs: float  # known in both, occupied in one and free in the other

    @property
    def fraction(self) -> float:
        return self.same_state / self.union_cells if self.union_cells else 1.0


def _side(a: LeafSet, map_b: OccupancyMap, map_a: OccupancyMap, strict: bool) -> np.ndarray:
    """Per leaf of a: [cells, same, only_a, differs] where a's leaf is the finer (or equal,
    when not strict) of the two at that place."""
    centers = a.centers()
    qa = map_a.query(centers)
    qb = map_b.query(centers)
    da = a.depth.astype(np.int64)
    db = qb.depth.astype(np.int64)
    mine = (db < da) if strict else (db <= da)  # unknown in b (-1) counts here too
    cells = np.left_shift(1, 3 * (TREE_DEPTH - da)).astype(np.float64)
    sb = qb.state
    sa = qa.state
    known_b = sb != CellState.UNKNOWN
    return np.array(
        [
            cells[mine].sum(),
            cells[mine & known_b & (sa == sb)].sum(),
            cells[mine & ~known_b].sum(),
            cells[mine & known_b & (sa != sb)].sum(),
        ]
    )


def state_agreement(a: LeafSet, b: LeafSet) -> Agreement:
    if a.resolution != b.resolution:
        raise ValueError(f"resolutions differ: {a.resolution} vs {b.resolution}")
    ma, mb = OccupancyMap.from_leaves(a), OccupancyMap.from_leaves(b)
    ra = _side(a, mb, ma, strict=False)
    rb = _side(b, ma, mb, strict=True)
    return Agreement(
        union_cells=float(ra[0] + rb[0]),
        same_state=float(ra[1] + rb[1]),
        only_a=float(ra[2]),
        only_b=float(rb[2]),
        state_differs=float(ra[3] + rb[3]),
    )
