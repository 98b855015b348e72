"""What the target map shows *inside* known objects: the evidence a "missing" claim needs.

Map-vs-map comparison finds model surfaces the target map sees free. A live map holds only
the part of the drive made so far, so a face it has seen only at a grazing angle, or through a
narrow gap, or a rim one cell off after a small calibration error, comes out free although the
object is there: a thin sheet of "missing" cells on an unchanged object (docs/quality.md). An
object that is really gone looks different from inside: the target sees *through* it, free
space where the model, which the object hid, never saw free; and nothing occupied is left in
its place.

:func:`view_objects` counts, for each object box shrunk by ``shrink`` cells on every side (its
interior: a face shifted by a cell stays out of it), the interior cells the target knows, the
ones it has occupied, and the ones it has free while the model does not (unknown or occupied
there): ``seen_through``, overall and in the lower half of the interior's layers (a top
surface read a cell or two low frees only the upper layers of a box that is there). In the
interior's bottom layer a target cell counts as occupied only where the model's is too: the
shelf board under a box that is gone, seen a cell high, would otherwise fill a fifth of a
box's interior.
It also counts the box's *sides* (the cells around the interior, at its heights) that the
model has occupied and the target knows, and of them the ones the target still has occupied
(``walls_kept``): an emptied box keeps its walls, a box that is gone takes them along, and
both are seen through inside.
Association (`association`) asks for a good share seen through, some of it low down, and
an almost empty interior before it reports an object missing, and a box whose walls stand is
emptied, not missing; without a view (no interior cell, or no view given) it decides from the
change report alone, as before.

Both maps are rasterised only over the boxes asked about: a cycle asks about the objects its
missing cells touch (:func:`view_touched`).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numba as nb
import numpy as np
import numpy.typing as npt
from pydantic import BaseModel, ConfigDict, Field, model_validator

from octodiff.common.change_detection import (
    InconsistentCells,
    MapLike,
    box_keys,
    leaves_in,
    rasterize_states,
    state_threshold,
)
from octodiff.common.change_report import ChangeKind, ComparisonParams
from octodiff.common.leaves import LeafSet
from octodiff.common.octree_keys import TREE_DEPTH

__all__ = ["ObjectView", "touched", "view_objects", "view_touched"]

F64 = npt.NDArray[np.float64]
Box = tuple[npt.ArrayLike, npt.ArrayLike]
FREE, OCCUPIED = 1, 2


class ObjectView(BaseModel):
    """The target map inside one object's interior (counts of finest cells)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    id: str = Field(min_length=1, max_length=256)
    cells: int = Field(ge=1, description="interior cells (the box shrunk by `shrink` cells)")
    known: int = Field(ge=0, description="of them known in the target")
    occupied: int = Field(ge=0, description="of them occupied in the target (in the bottom "
                          "layer: where the model's cell is occupied too)")
    seen_through: int = Field(ge=0, description="of them free in the target and not known "
                              "free in the model")
    low_cells: int | None = Field(None, ge=1, description="interior cells in the lower half "
                                  "of its layers (None: not counted, an older sender)")
    seen_through_low: int | None = Field(None, ge=0, description="of them seen through")
    wall_cells: int | None = Field(None, ge=0, description="cells of the box's sides (the "
                                   "layer around the interior, at its heights) occupied in "
                                   "the model and known in the target (None: not counted)")
    walls_kept: int | None = Field(None, ge=0, description="of them occupied in the target")

    @model_validator(mode="after")
    def _counts(self) -> ObjectView:
        if not self.occupied <= self.known <= self.cells:
            raise ValueError(f"object view {self.id!r}: need occupied <= known <= cells, got "
                             f"{self.occupied}, {self.known}, {self.cells}")
        if self.seen_through > self.known - self.occupied:
            raise ValueError(f"object view {self.id!r}: seen_through {self.seen_through} "
                             f"exceeds the free cells {self.known - self.occupied}")
        if (self.low_cells is None) != (self.seen_through_low is None):
            raise ValueError(f"object view {self.id!r}: low_cells and seen_through_low come "
                             "together")
        if self.low_cells is not None and self.seen_through_low is not None and not (
                self.seen_through_low <= min(self.low_cells, self.seen_through)
                and self.low_cells <= self.cells):
            raise ValueError(f"object view {self.id!r}: need seen_through_low <= low_cells "
                             f"<= cells and seen_through_low <= seen_through, got "
                             f"{self.seen_through_low}, {self.low_cells}, {self.cells}, "
                             f"{self.seen_through}")
        if (self.wall_cells is None) != (self.walls_kept is None):
            raise ValueError(f"object view {self.id!r}: wall_cells and walls_kept come "
                             "together")
        if self.wall_cells is not None and self.walls_kept is not None \
                and self.walls_kept > self.wall_cells:
            raise ValueError(f"object view {self.id!r}: walls_kept {self.walls_kept} exceeds "
                             f"wall_cells {self.wall_cells}")
        return self

    @property
    def walls_kept_share(self) -> float | None:
        """Share of the box's sides the model had occupied that the target still finds
        occupied, of those it knows (None when not counted or none known). An emptied box
        keeps its walls; a box gone takes them along."""
        if not self.wall_cells or self.walls_kept is None:
            return None
        return self.walls_kept / self.wall_cells

    @property
    def seen_through_share(self) -> float:
        """Share of the interior the target sees through (0..1)."""
        return self.seen_through / self.cells

    @property
    def seen_through_low_share(self) -> float | None:
        """Share of the lower half of the interior the target sees through (None when not
        counted). An object really gone is seen through at every height the rays cross
        it; a top surface read a cell or two low after a calibration error frees only the
        upper layers."""
        if self.low_cells is None or self.seen_through_low is None:
            return None
        return self.seen_through_low / self.low_cells

    @property
    def occupied_share(self) -> float:
        """Occupied share of the interior the target knows (0 when it knows none)."""
        return self.occupied / self.known if self.known else 0.0


def _interior(lo: F64, hi: F64, res: float, shrink: int) -> tuple[npt.NDArray[np.int64],
                                                                  npt.NDArray[np.int64]]:
    return box_keys(lo + shrink * res, hi - shrink * res, res)


class _Picker:
    """The leaves of a map in a small key box, fast: an :class:`OccupancyMap` answers from
    its blocks; for a :class:`LeafSet` (no spatial index) each leaf's key range is computed
    once and each box is one column-wise comparison over it."""

    def __init__(self, m: MapLike) -> None:
        self.map = m
        if isinstance(m, LeafSet) and len(m):
            size = np.left_shift(1, TREE_DEPTH - m.depth.astype(np.int32))
            self.lo = [np.ascontiguousarray(m.keys[:, a], dtype=np.int32) for a in range(3)]
            self.hi = [self.lo[a] + (size - 1) for a in range(3)]

    def __call__(self, kmin: npt.NDArray[np.int64], kmax: npt.NDArray[np.int64]) -> LeafSet:
        m = self.map
        if not isinstance(m, LeafSet) or len(m) == 0:
            return leaves_in(m, kmin, kmax)
        near = _overlapping(self.lo[0], self.lo[1], self.lo[2], self.hi[0], self.hi[1],
                            self.hi[2], kmin.astype(np.int32), kmax.astype(np.int32))
        return LeafSet(m.resolution, m.keys[near], m.depth[near], m.log_odds[near])


@nb.njit(cache=True)
def _overlapping(x0: np.ndarray, y0: np.ndarray, z0: np.ndarray, x1: np.ndarray,
                 y1: np.ndarray, z1: np.ndarray, kmin: np.ndarray, kmax: np.ndarray
                 ) -> np.ndarray:
    """Indices of the leaves whose key range [lo, hi] meets the key box [kmin, kmax]: one
    pass, most leaves rejected on x."""
    out = np.empty(x0.shape[0], np.int64)
    n = 0
    for i in range(x0.shape[0]):
        if x0[i] > kmax[0] or x1[i] < kmin[0] or y0[i] > kmax[1] or y1[i] < kmin[1] \
                or z0[i] > kmax[2] or z1[i] < kmin[2]:
            continue
        out[n] = i
        n += 1
    return out[:n]


def view_objects(model: MapLike, target: MapLike, boxes: Mapping[str, Box], *,
                 shrink: int = 1, params: ComparisonParams | None = None
                 ) -> list[ObjectView]:
    """One :class:`ObjectView` per box (``id -> (lo, hi)``, world metres) whose interior
    holds a cell centre, in the order given. Raises ValueError if the resolutions differ or
    a box is not finite or inverted."""
    p = params or ComparisonParams()
    res = float(target.resolution)
    if not np.isclose(float(model.resolution), res, rtol=1e-9, atol=0.0):
        raise ValueError(f"resolutions differ: model {float(model.resolution):g} m, "
                         f"target {res:g} m")
    if shrink < 0:
        raise ValueError(f"shrink must be >= 0 cells, got {shrink}")
    # (id, interior key range, key range of the interior with the sides around it)
    K = npt.NDArray[np.int64]
    ranges: list[tuple[str, K, K, K, K]] = []
    for oid, (blo, bhi) in boxes.items():
        lo, hi = np.asarray(blo, np.float64).reshape(3), np.asarray(bhi, np.float64).reshape(3)
        if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi)) and np.all(lo <= hi)):
            raise ValueError(f"box of {oid!r} must be finite with lo <= hi, got {lo}, {hi}")
        kmin, kmax = _interior(lo, hi, res, shrink)
        if np.all(kmin <= kmax):
            b0, b1 = box_keys(lo, hi, res)
            # the sides: the whole box's columns around the interior, at its heights
            k0, k1 = np.minimum(b0, kmin), np.maximum(b1, kmax)
            k0[2], k1[2] = kmin[2], kmax[2]
            ranges.append((oid, kmin, kmax, k0, k1))
    if not ranges:
        return []
    pick_m, pick_t = _Picker(model), _Picker(target)
    mthr, tthr = state_threshold(model, p), state_threshold(target, p)
    out = []
    for oid, kmin, kmax, k0, k1 in ranges:
        dims, full, o = kmax - kmin + 1, k1 - k0 + 1, kmin - k0
        msf = rasterize_states(pick_m(k0, k1), mthr, k0, full)
        tsf = rasterize_states(pick_t(k0, k1), tthr, k0, full)
        inner = (slice(int(o[0]), int(o[0] + dims[0])), slice(int(o[1]), int(o[1] + dims[1])))
        sides = np.ones(tuple(int(d) for d in full), bool)
        sides[inner] = False
        walls = sides & (msf == OCCUPIED) & (tsf != 0)
        ms, ts = msf[inner], tsf[inner]
        known = int(np.count_nonzero(ts))
        occ_t = ts == OCCUPIED
        # the bottom layer counts only where the model had it occupied too: a support
        # seen a cell high (under a gone box, the shelf board) is not the object
        if dims[2] > 1:  # (an interior one layer tall is all bottom: left as it is)
            occ_t[:, :, 0] &= ms[:, :, 0] == OCCUPIED
        occ = int(np.count_nonzero(occ_t))
        seen = (ts == FREE) & (ms != FREE)
        low = seen[:, :, :max(int(dims[2]) // 2, 1)]  # the lower half of its layers
        out.append(ObjectView(id=oid, cells=int(np.prod(dims)), known=known, occupied=occ,
                              seen_through=int(np.count_nonzero(seen)),
                              low_cells=int(low.size),
                              seen_through_low=int(np.count_nonzero(low)),
                              wall_cells=int(np.count_nonzero(walls)),
                              walls_kept=int(np.count_nonzero(walls & (tsf == OCCUPIED)))))
    return out


def view_touched(model: MapLike, target: MapLike, cells: InconsistentCells,
                 boxes: Mapping[str, Box], *, params: ComparisonParams | None = None
                 ) -> list[ObjectView]:
    """One comparison cycle's looks inside objects: :func:`view_objects` of the ``boxes``
    that the cycle's missing ``cells`` touch (what the comparator sends with its cells)."""
    return view_objects(model, target, {i: boxes[i] for i in touched(boxes, cells)},
                        params=params)


def touched(boxes: Mapping[str, Box], cells: InconsistentCells, margin: float = 0.05
            ) -> list[str]:
    """Ids of the boxes (grown by ``margin``) holding the centre of a missing cell: the
    objects a cycle's "missing" reports can be about."""
    mi = cells.kind == ChangeKind.MISSING.code
    if not np.any(mi) or not boxes:
        return []
    c = cells.centers()[mi]
    ids = list(boxes)
    lo = np.asarray([np.asarray(boxes[i][0], np.float64).reshape(3) for i in ids]) - margin
    hi = np.asarray([np.asarray(boxes[i][1], np.float64).reshape(3) for i in ids]) + margin
    # boxes x cells would be large for a big map: test the cells' bounding box first
    cmin, cmax = c.min(axis=0), c.max(axis=0)
    near = np.flatnonzero(np.all((hi >= cmin) & (lo <= cmax), axis=1))
    hit: Sequence[int] = [int(k) for k in near
                          if np.any(np.all((c >= lo[k]) & (c <= hi[k]), axis=1))]
    return [ids[k] for k in hit]
