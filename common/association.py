"""From voxel clusters to object answers: associate one comparison cycle's change reports with
World Model objects by geometry.

Vocabulary: *solid* objects are things that can go missing or move as a whole (``box``,
``pallet``, ``obstacle``); *structure* is what a rack is made of (``upright``, ``shelf``,
``slope``, ``back_panel``, ``stop``; its events go to the ``rack``); ``aisle`` nodes mark
floor that must stay free. A report's *fit* with an object is the share of the report's box
inside the object's box grown by ``margin``.

Rules, in order, for one cycle of one robot (:func:`associate`):

1. **Another robot**: an exceeding report fitting a robot's known boxes (its recent poses)
   is that robot (``ROBOT``: not a change).
2. **Back**: an exceeding report fitting a *removed* solid, covering a good part of it
   (``back_coverage``), is that object ``RETURNED``.
3. **Content**: a report fitting a box whose footprint it stays inside (``content_margin``
   from the box's sides) is the box's content: missing -> ``EMPTIED`` (explained if the box
   is known empty; left to rule 5 when the box's view shows its walls gone too: that is
   the box taken away), exceeding into an empty box -> ``FILLED``. A box that holds something
   and that no report of the cycle is about is ``EMPTIED`` too when the look inside it
   alone says so: most of its interior seen through (``emptied_seen_through``), nothing
   occupied there, its walls known to stand (``walls_kept``). The model map may have seen
   only a few cells of a low box's content (a grazing view over its front), too few for the
   clusterer to keep a report; the interior the robot now sees through is the evidence.
4. **Moved**: a missing report fitting solid O, and an exceeding report of similar volume
   (ratio within ``volume_ratio``) that no other object explains, displaced by at most
   ``move_radius``, make one ``MOVED`` (when O's view, if any, sees through at least
   ``move_seen_through`` of it: the strip it uncovered). The displacement: along an axis
   where the exceeding report reaches past O's box on one side only, how far it reaches
   past it (a move shorter than O uncovers a strip at one end and takes one beyond the
   other: their centres are about O's length apart, whatever the move); along a
   horizontal axis where it stays within O's extent, 0 (the reports show different parts
   of O: a strip against a face); where it stays within on both, the difference of the
   reports' box centres. Floor and shelf objects slide on their support: a pair more than
   ``slide_dz_max`` apart in height is no move, and a move's z is kept 0. A box whose level
   gives ``lanes`` moves in its lane: its move is the part along the lane (the sides of a
   new place blur a cell or two sideways). Several objects of
   one rack moving by the same small delta, or structure evidence on both sides, are the
   **rack nudged**. Other exceeding reports inside the moved box are more of its new place
   (one move, no extra box), and all of them together say where it went.
5. **Missing**: a missing report fitting solid O with no partner is O ``MISSING``, unless O
   moved in this cycle (then it is more of O's old place), or O is a box whose view shows
   its walls still standing (``walls_kept``: what went is its content, seen a cell wider
   than the box's inside; it is ``EMPTIED`` when rule 3's view agrees, and explained when
   the model already knows it empty: the robot's model map still holds the content), or
   the target map, looking inside O (an :class:`~octodiff.common.object_views.ObjectView`),
   does not see through it (``seen_through``, and ``seen_through_low`` of its lower half) or
   still finds it occupied (``empty_ratio``): a sheet of free cells on a face seen at a
   grazing angle, or the top layers of a box seen through above its content, is no missing
   object. The same view must show a box's content seen through before it is ``EMPTIED``
   (rule 3; not low down: the box's walls still hide the lower part of its inside).
6. **New**: an exceeding report no object explains is, first, a box **moved** when it is a
   slab no thicker than ``face_thickness`` spanning a present box's width (``face_width``)
   and height, parallel to one of its faces, ``face_min_shift`` to ``move_radius`` off, in
   its rack (a box slid along its lane may show only a strip of its new place: its new
   front, or the top of its new back end beyond the old one; the old place is hidden or
   too thin to report. A new box of exactly that width put right next to it would read the
   same). The slab must face along the box's lane (if its level gives one), and the way
   there must be clear: no other present box in between. Likewise a **pallet pushed**
   along the floor by less than its length may show only the part that now sticks out: a
   standing report that starts at one of a present pallet's faces, spans its width and
   most of its height, and reaches ``face_min_shift`` to ``move_radius`` past it is that
   pallet moved by that much, when the pallet's own view sees through the strip it
   uncovered (``push_seen_share`` of it) and the way is clear.
   Otherwise (nor a rack part: a slab no thicker than ``structure_margin`` that close to one
   of a part's faces across its thin axis is that part's surface seen off, and so is a report
   ``structure_fit`` inside one) it is, inside a rack's box, an ``EXTRA`` box in that rack
   (written once a report of it is confident enough: the confirmer's
   ``extra_min_confidence``); elsewhere, reaching down to within ``floor_gap`` of the
   floor or resting on another exceeding report, an ``OBSTACLE`` candidate (the confirmer
   turns a candidate that moves into a ``PERSON``); one that hangs in the air is a
   candidate not ``grounded``, which the confirmer follows but does not write until it is
   seen standing (a surface seen between two racks never is; the top of a trolley whose
   lower part was hidden is, once the robot sees it whole); outside racks, within
   ``same_thing_gap`` of a known obstacle, it is more of that obstacle (one trolley seen as
   two clusters). A cycle's extra boxes in one rack within ``same_thing_gap`` of each other
   are one box, and its obstacles within ``same_thing_gap`` one obstacle while together no
   wider than ``obstacle_max_size`` (one thing seen in parts; a walker's trail is longer).
   A new thing's event is centred on its report's box, not on its cells' centroid (which
   leans to the faces seen): the World Model writes a node of that box there, and the
   confirmer's still window compares those boxes.

Missing reports that fit nothing or the old place of an object whose move was accepted, and
exceeding reports inside a present solid without a missing partner, are explained already
(counted, not reported).

**Registered shifts** (:func:`rack_registrations`, then :func:`shift_events`, after the
rules): a rack whose own cells sit shifted in the target map
(:mod:`~octodiff.common.object_shift`) by at least ``shift_min``, both against the model
map and against its row's median (a calibration error shifts a whole row; a nudge one
rack), is ``MOVED`` by its shift relative to its row: a nudge of 3-5 cm is
about one cell, which the voxel comparison takes for misregistration.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from itertools import combinations

import numpy as np
import numpy.typing as npt
from pydantic import BaseModel, ConfigDict, Field

from octodiff.common.change_report import ChangeKind, ChangeReport
from octodiff.common.object_shift import ObjectShift
from octodiff.common.object_views import ObjectView
from octodiff.common.scene_graph import SceneGraph, SceneNode
from octodiff.common.worldmodel_messages import EventKind, ObjectEvent

__all__ = ["AssociationParams", "CycleResult", "WorldIndex", "associate",
           "rack_registrations", "shift_events",
           "SOLID_NAMES", "STRUCTURE_NAMES"]

FloatArray = npt.NDArray[np.float64]
SOLID_NAMES = ("box", "pallet", "obstacle")
STRUCTURE_NAMES = ("upright", "shelf", "slope", "back_panel", "stop")
#: objects that slide on their support: a move keeps dz = 0
SLIDING_NAMES = ("box", "pallet", "obstacle", "rack")
#: a slab faces along a lane when its normal is within ~25 degrees of it (cos)
LANE_ALIGNED = 0.9


class AssociationParams(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")

    margin: float = Field(0.05, ge=0.0, description="growth of object boxes when fitting, m")
    fit: float = Field(0.5, gt=0.0, le=1.0, description="share of a report inside an object")
    content_margin: float = Field(0.03, ge=0.0, description="how far content stays inside "
                                  "a box's sides, m")
    back_coverage: float = Field(0.25, ge=0.0, le=1.0)
    move_radius: dict[str, float] = Field(
        default_factory=lambda: {"box": 0.45, "pallet": 1.2, "obstacle": 1.0, "rack": 0.15})
    volume_ratio: float = Field(4.0, ge=1.0)
    slide_dz_max: float = Field(0.15, ge=0.0, description="height change of a sliding "
                                "object's move at most (a 30 cm slide down an inclined "
                                "shelf: ~4 cm), m")
    rack_nudge_max: float = Field(0.12, gt=0.0, description="largest move read as a nudge")
    rack_nudge_spread: float = Field(0.03, gt=0.0, description="deltas agreeing within, m")
    shift_min: float = Field(0.021, gt=0.0, description="a rack's registered shift (against "
                             "the model map and against its row, the smaller) that is a move, "
                             "m: on 19 draws of the supermarket situations, mount calibrated, "
                             "no unmoved rack held more than 1.53 cm over 4 s, and the 3.0-5.0 "
                             "cm nudges held 2.63 cm and more")
    same_thing_gap: float = Field(0.15, ge=0.0, description="an unexplained cluster outside "
                                  "racks this close to a known obstacle is more of it, m")
    structure_fit: float = Field(0.75, gt=0.0, le=1.0, description="share of a report "
                                 "(not a thin slab) inside a rack part's box that makes it "
                                 "the part's surface: an inclined board's box is tall, and "
                                 "a box put on it is half inside it")
    obstacle_max_size: float = Field(1.0, gt=0.0, description="a cycle's obstacle clusters "
                                     "within same_thing_gap of each other are one obstacle "
                                     "while together they span at most this horizontally "
                                     "(a trolley's two sides; not a walker's trail), m")
    floor_gap: float = Field(0.3, ge=0.0, description="an obstacle stands on the floor (z 0 "
                             "of the site frame): an unexplained cluster outside the racks "
                             "whose bottom is higher than this, resting on nothing that "
                             "stands, hangs: followed, not written until seen standing (a "
                             "surface seen in the gap between two racks never is), m")
    structure_margin: float = Field(0.1, ge=0.0, description="an exceeding slab no thicker "
                                    "than this (across x or y) within this of a rack part is "
                                    "the part's own surface (seen a few cm off, or nudged "
                                    "with its rack), m")
    face_min_shift: float = Field(0.08, gt=0.0, description="a box seen moved by its face "
                                  "alone (rule 6) moved at least this far: a face a few cm "
                                  "off is calibration error, m")
    face_width: float = Field(0.08, gt=0.0, description="how far each end of a face slab may "
                              "lie from the box's sides: a cell of blur beyond an edge that "
                              "sits anywhere in its cell, up to two 4 cm cells, m")
    push_seen_share: float = Field(0.25, ge=0.0, le=1.0, description="a pallet seen pushed "
                                   "by the part that sticks out (rule 6) must have at least "
                                   "this share of the strip the push uncovered (push / "
                                   "length) seen through inside it: seed 21's 54 cm push of a "
                                   "1.2 m pallet saw 0.09-0.34 of its inside through, the "
                                   "pallet before the push 0.004")
    face_thickness: float = Field(0.16, gt=0.0, description="thickest slab read as a box's "
                                  "face (the surface and the cells just behind it), m")
    seen_through: float = Field(0.22, ge=0.0, le=1.0, description="share of an object's "
                                "interior the target must see through (free where the model "
                                "never saw free) before it is missing or emptied")
    seen_through_low: float = Field(0.02, ge=0.0, le=1.0, description="share of the lower "
                                    "half of the interior a missing object must be seen "
                                    "through too: on the situations gone boxes and pallets "
                                    "0.08-0.95, unchanged boxes seen through above their "
                                    "content 0.00")
    move_seen_through: float = Field(0.03, ge=0.0, le=1.0, description="share of an "
                                     "object's interior a move must see through (the strip "
                                     "it uncovered): on the situations moved objects "
                                     "0.05-0.36, a face seen off by a cell 0.00")
    empty_ratio: float = Field(0.15, ge=0.0, le=1.0, description="largest occupied share of "
                               "the known interior of an object reported missing")
    content_seen_through: float = Field(0.30, ge=0.0, le=1.0, description="share of a "
                                        "box's interior the target must see through before "
                                        "a report on its content makes it emptied: on 28 "
                                        "draws of the situations no unchanged box reached "
                                        "0.30 (at most 0.29, one cycle), the emptied boxes "
                                        "confirmed on a report 0.35-0.98")
    emptied_seen_through: float = Field(0.45, ge=0.0, le=1.0, description="share of a "
                                        "box's interior seen through that makes it emptied "
                                        "from the look inside alone, no report on it: on "
                                        "28 draws unchanged boxes at most 0.29, emptied "
                                        "ones 0.55-0.98 on 23 of them")
    walls_kept: float = Field(0.5, ge=0.0, le=1.0, description="share of a box's sides "
                              "(occupied in the model, known in the target) still occupied "
                              "that says the box stands and only its content went: on 16 "
                              "draws emptied boxes 0.68-1.00 once 0.45 seen through, boxes "
                              "gone at most 0.26 (seed 20's small emptied box: 0.29)")


@dataclass
class CycleResult:
    """Observations of one cycle and what was explained away."""

    events: list[ObjectEvent] = field(default_factory=list)
    explained: int = 0
    unexplained_missing: int = 0
    #: missing / emptied reports dropped because the view inside the object disagreed
    not_seen_through: int = 0


@dataclass
class WorldIndex:
    """World boxes of the graph's objects, rebuilt when the model's revision changes."""

    ids: list[str]
    names: list[str]
    present: npt.NDArray[np.bool_]
    lo: FloatArray
    hi: FloatArray
    rack: list[str | None]  # the rack each object belongs to
    fill: FloatArray  # box fill (1 when not a box / unknown)
    #: world direction (unit, horizontal) of the lane a box slides in: its level's
    #: ``lanes`` axis; zero where the model says none
    lane: FloatArray
    # select() answers, kept: every cycle asks the same few (read-only arrays)
    _selected: dict[tuple[tuple[str, ...], bool | None], npt.NDArray[np.intp]] = field(
        default_factory=dict, init=False, repr=False, compare=False)
    _positions: dict[str, int] | None = field(default=None, init=False, repr=False,
                                              compare=False)

    @classmethod
    def of(cls, graph: SceneGraph) -> WorldIndex:
        names_of_interest = (*SOLID_NAMES, *STRUCTURE_NAMES, "rack", "aisle")
        sel = [n.id for n in graph if n.name in names_of_interest]
        ids, lo, hi = graph.world_boxes(sel)
        names = [graph[i].name for i in ids]
        present = np.array([graph[i].state == "present" for i in ids], bool)
        racks: list[str | None] = []
        fill = np.ones(len(ids))
        lane = np.zeros((len(ids), 3))
        lanes: dict[str, FloatArray] = {}
        for k, i in enumerate(ids):
            chain = [i, *graph.ancestors(i)]
            racks.append(next((a for a in chain if graph[a].name == "rack"), None))
            f = graph[i].properties.get("fill")
            if isinstance(f, int | float) and not isinstance(f, bool):
                fill[k] = float(f)
            parent = graph[i].parent
            if names[k] == "box" and parent is not None and parent in graph:
                if parent not in lanes:  # once per level, not once per box
                    lanes[parent] = _lane_of(graph, parent)
                lane[k] = lanes[parent]
        return cls(ids, names, present, lo, hi, racks, fill, lane)

    def patched(self, old: SceneGraph, new: SceneGraph, changed: Iterable[SceneNode]
                ) -> WorldIndex | None:
        """The index of ``new`` made from this one (the index of ``old``) when every node in
        ``changed`` (what differs between them) kept its type, parent, origin and bounding
        volume, so only its state and fill can differ: most updates (a box missing, back,
        emptied). Building the index takes ~10 ms, this ~0.1 ms. ``None`` when that does
        not hold (a move, a new node): build it with :meth:`of`."""
        present, fill = self.present.copy(), self.fill.copy()
        for n in changed:
            o = old.get(n.id)
            if o is None or (o.name, o.parent, o.origin, o.bounding_volume,
                             o.properties.get("lanes")) != (
                    n.name, n.parent, n.origin, n.bounding_volume, n.properties.get("lanes")):
                return None
            k = self.position(n.id)
            if k is None:  # not indexed before, and nothing that decides that changed
                continue
            present[k] = n.state == "present"
            f = n.properties.get("fill")
            fill[k] = float(f) if isinstance(f, int | float) and not isinstance(f, bool) else 1.0
        return WorldIndex(list(self.ids), list(self.names), present, self.lo, self.hi,
                          list(self.rack), fill, self.lane)

    def position(self, object_id: str) -> int | None:
        """Row of ``object_id`` in the index (None if not indexed); the lookup is built once
        per index, not once per cycle."""
        if self._positions is None:
            self._positions = {i: k for k, i in enumerate(self.ids)}
        return self._positions.get(object_id)

    def solid_boxes(self) -> dict[str, tuple[FloatArray, FloatArray]]:
        """World boxes of the present solids (what can go missing), by id."""
        return {self.ids[k]: (self.lo[k], self.hi[k]) for k in self.select(SOLID_NAMES)}

    def select(self, names: Sequence[str], present: bool | None = True) -> npt.NDArray[np.intp]:
        key = (tuple(names), present)
        got = self._selected.get(key)
        if got is None:
            m = np.isin(np.asarray(self.names, dtype=object), list(names))
            if present is not None:
                m &= self.present == present
            got = np.flatnonzero(m)
            got.setflags(write=False)
            self._selected[key] = got
        return got


def _fit(lo: FloatArray, hi: FloatArray, olo: FloatArray, ohi: FloatArray) -> FloatArray:
    """Share of box [lo, hi] inside each box [olo, ohi] (vectorised over the objects)."""
    inter = np.clip(np.minimum(hi, ohi) - np.maximum(lo, olo), 0.0, None).prod(axis=-1)
    return np.asarray(inter / max(float(np.prod(np.maximum(hi - lo, 1e-9))), 1e-12), np.float64)


def _coverage(lo: FloatArray, hi: FloatArray, olo: FloatArray, ohi: FloatArray) -> FloatArray:
    """Share of each object's box inside box [lo, hi]."""
    inter = np.clip(np.minimum(hi, ohi) - np.maximum(lo, olo), 0.0, None).prod(axis=-1)
    return np.asarray(inter / np.maximum(np.prod(np.maximum(ohi - olo, 1e-9), axis=-1), 1e-12),
                      np.float64)


@dataclass
class _Report:
    r: ChangeReport
    lo: FloatArray
    hi: FloatArray
    c: FloatArray
    used: bool = False


def _shift(x: _Report, y: _Report, olo: FloatArray, ohi: FloatArray, tol: float
           ) -> FloatArray:
    """Displacement of object box [olo, ohi] whose old place reports missing ``x`` and new
    place exceeding ``y``. An object moved by less than its own length leaves a strip
    uncovered at one end and takes a strip beyond the other, so the two centres are about one
    object length apart whatever the move: along an axis where ``y`` reaches past the object
    on one side only (by more than ``tol``), the move is how far it reaches past it. Along a
    horizontal axis where ``y`` stays within the old extent it moved by less than ``tol``:
    0 (the two reports show different parts, the whole uncovered strip against one face; a
    pallet moved 46 cm along x read 54 cm along y from the centres). Where ``y`` stays within
    on both horizontal axes, or reaches past both sides, nothing says where it went but the
    difference of the two boxes' centres (not of the cells' centres: the reports may show
    different faces)."""
    d = (y.lo + y.hi) / 2 - (x.lo + x.hi) / 2
    past_hi = y.hi > ohi + tol
    past_lo = y.lo < olo - tol
    one_side = np.where(past_hi & ~past_lo, y.hi - ohi, np.where(past_lo & ~past_hi,
                                                                   y.lo - olo, d))
    within = ~past_hi & ~past_lo
    within[2] = False
    if bool(within[:2].all()):
        return np.asarray(d, np.float64)
    return np.asarray(np.where(within, 0.0, one_side), np.float64)


def _along_lane(d: FloatArray, lane: FloatArray) -> FloatArray:
    """A box's move ``d`` in its lane: the horizontal part along ``lane`` (a box slides in
    its lane; what seems sideways is the blur of the new place's sides), z kept. Unchanged
    where the model gives no lane."""
    if not lane.any():
        return d
    out = lane * float(d[0] * lane[0] + d[1] * lane[1])
    out[2] = d[2]
    return out


def _face_move(x: _Report, index: WorldIndex, p: AssociationParams, racks: set[str],
               skip: set[int]) -> tuple[int, FloatArray] | None:
    """A box seen moved by one strip of its new place (rule 6): exceeding slab ``x`` (at
    most ``face_thickness`` thick) that spans a present box's width (both ends within
    ``face_width``) and height range, parallel to one of the box's faces at
    ``face_min_shift`` to ``move_radius`` beside it, in the box's rack (one of ``racks``,
    those holding the slab's centre); boxes in ``skip`` are not considered. A box slid
    along its lane may show only its new front, or the top of its new back end: its old
    place is hidden or too thin to report. The way there must be clear: a box that would
    have passed through another present box (by more than ``margin``) did not slide there
    (a surface seen off at the rack's end is not the far box of the row). Returns (box,
    delta)."""
    ext = x.hi - x.lo
    a = int(np.argmin(ext[:2]))  # the slab's normal
    b = 1 - a
    if float(ext[a]) > p.face_thickness:
        return None
    boxes = index.select(("box",))
    if boxes.size == 0:
        return None
    lo, hi = index.lo[boxes], index.hi[boxes]
    w = p.face_width
    width = (np.abs(x.lo[b] - lo[:, b]) <= w) & (np.abs(x.hi[b] - hi[:, b]) <= w)
    zin = np.clip(np.minimum(x.hi[2], hi[:, 2]) - np.maximum(x.lo[2], lo[:, 2]), 0, None)
    height = zin >= 0.5 * max(float(ext[2]), 1e-9)
    c = float(x.c[a])
    d = np.where(c < lo[:, a], c - lo[:, a], np.where(c > hi[:, a], c - hi[:, a], 0.0))
    reach = p.move_radius.get("box", 0.3)
    ok = width & height & (np.abs(d) >= p.face_min_shift) & (np.abs(d) <= reach)
    best: tuple[int, float] | None = None  # (box, signed shift)
    for i in np.flatnonzero(ok).tolist():
        k = int(boxes[i])
        if k in skip or index.rack[k] not in racks:
            continue
        if index.lane[k].any() and abs(float(index.lane[k][a])) < LANE_ALIGNED:
            continue  # the slab faces across the box's lane: it cannot have slid that way
        # the way it slid must be clear: a box does not pass through another one
        slo, shi = lo[i].copy(), hi[i].copy()
        if d[i] > 0:
            slo[a], shi[a] = hi[i, a], hi[i, a] + d[i]
        else:
            slo[a], shi[a] = lo[i, a] + d[i], lo[i, a]
        depth = np.minimum(shi, hi) - np.maximum(slo, lo)  # against every present box
        if bool(np.any(np.all(depth > p.margin, axis=1))):
            continue
        if best is None or abs(float(d[i])) < abs(best[1]):
            best = (k, float(d[i]))
    if best is None:
        return None
    delta = np.zeros(3)
    delta[a] = best[1]
    return best[0], delta


def _pushed_out(x: _Report, index: WorldIndex, p: AssociationParams, skip: set[int],
                seen: Mapping[str, ObjectView]) -> tuple[int, FloatArray] | None:
    """A pallet pushed along the floor seen by the part that now sticks out (rule 6):
    exceeding report ``x`` that starts at one of a present pallet's faces (within
    ``face_width``), spans the pallet's width along that face (both ends within
    ``face_width``) and most of its height, and reaches ``face_min_shift`` to the smaller of
    ``move_radius`` and the pallet's length past it. A push shorter than the pallet leaves it
    over most of its old place; the strip it uncovered can be too thin, or hidden, to
    report. The pallet's own view must see through a share of the strip it uncovered
    (``push_seen_share``), and no other present solid may lie in the way. Returns (pallet,
    delta: how far the report reaches past the face)."""
    pallets = index.select(("pallet",))
    if pallets.size == 0:
        return None
    w = p.face_width
    ext = x.hi - x.lo
    best: tuple[int, FloatArray, float] | None = None  # pallet, delta, |shift|
    solids = index.select(SOLID_NAMES)
    for k in pallets.tolist():
        v = seen.get(index.ids[k])
        if k in skip or v is None or v.seen_through_share < p.move_seen_through:
            continue
        lo, hi = index.lo[k], index.hi[k]
        zin = min(float(x.hi[2]), float(hi[2])) - max(float(x.lo[2]), float(lo[2]))
        if zin < 0.5 * float(hi[2] - lo[2]) or zin < 0.5 * float(ext[2]):
            continue
        for a in (0, 1):
            b = 1 - a
            if abs(float(x.lo[b] - lo[b])) > w or abs(float(x.hi[b] - hi[b])) > w:
                continue
            if abs(float(x.lo[a] - hi[a])) <= w:  # starts at its far face, reaches on
                d = float(x.hi[a] - hi[a])
            elif abs(float(x.hi[a] - lo[a])) <= w:
                d = float(x.lo[a] - lo[a])
            else:
                continue
            reach = min(p.move_radius.get("pallet", 1.2), float(hi[a] - lo[a]))
            if not p.face_min_shift <= abs(d) <= reach:
                continue
            # the strip it uncovered must show: a new pallet set down against an unchanged
            # one's end reads the same, but its neighbour's inside is not seen through
            if v.seen_through_share < p.push_seen_share * abs(d) / float(hi[a] - lo[a]):
                continue
            # the way must be clear: no other present solid where it went
            slo, shi = lo.copy(), hi.copy()
            slo[a], shi[a] = lo[a] + min(d, 0.0), hi[a] + max(d, 0.0)
            others = solids[solids != k]
            depth = np.minimum(shi, index.hi[others]) - np.maximum(slo, index.lo[others])
            if bool(np.any(np.all(depth > p.margin, axis=1))):
                continue
            delta = np.zeros(3)
            delta[a] = d
            if best is None or abs(d) < best[2]:
                best = (k, delta, abs(d))
    return None if best is None else (best[0], best[1])


def _lane_of(graph: SceneGraph, level: str) -> FloatArray:
    """World direction (unit, horizontal) of the ``lanes`` axis of ``level``; zero when it
    gives none (or a vertical one)."""
    axis = graph[level].properties.get("lanes")
    out = np.zeros(3)
    if axis in ("x", "y"):
        d = graph.world_matrix(level)[:3, "xy".index(str(axis))].copy()
        d[2] = 0.0
        n = float(np.linalg.norm(d))
        if n > 1e-6:
            out = d / n
    return out


def _event(kind: EventKind, rep: _Report | None, *, source: str, stamp: float,
           object_id: str | None = None, name: str = "object", parent: str | None = None,
           delta: FloatArray | None = None, center: FloatArray | None = None,
           size: FloatArray | None = None, volume: float | None = None,
           confidence: float | None = None, grounded: bool = True) -> ObjectEvent:
    c = center if center is not None else (rep.c if rep is not None else np.zeros(3))
    s = size if size is not None else (rep.hi - rep.lo if rep is not None else np.zeros(3))
    return ObjectEvent(
        kind=kind, object_id=object_id, name=name, parent=parent,
        center=(float(c[0]), float(c[1]), float(c[2])),
        size=(float(s[0]), float(s[1]), float(s[2])),
        delta=None if delta is None else (float(delta[0]), float(delta[1]), float(delta[2])),
        volume=float(volume if volume is not None else (rep.r.volume if rep else 0.0)),
        confidence=float(confidence if confidence is not None else (
            rep.r.confidence if rep is not None else 1.0)),
        sources=(source,) if source else (), observations=1, first_seen=stamp,
        last_seen=stamp, grounded=grounded)


def associate(reports: Sequence[ChangeReport], index: WorldIndex, *, source: str,
              stamp: float, robots: Mapping[str, tuple[FloatArray, FloatArray]] | None = None,
              params: AssociationParams | None = None,
              views: Mapping[str, ObjectView] | None = None,
              vacated: Mapping[str, tuple[FloatArray, FloatArray]] | None = None
              ) -> CycleResult:
    """Object-level observations of one robot's comparison cycle (see the module rules).
    ``views``: what the target map shows inside objects, by id (rules 3 and 5; objects
    without a view are judged from the reports alone). ``vacated``: the old places of
    objects whose move the World Model accepted (the model maps still show them there): a
    missing report there is explained."""
    p = params or AssociationParams()
    out = CycleResult()
    seen = views or {}

    def gone(k: int, whole: bool = True) -> bool:
        """Does the view inside object k (if any) agree that it (``whole``) or its content
        is gone? Only a whole object gone is seen through low down too: an emptied box's
        walls still hide the lower part of its inside from the aisle."""
        v = seen.get(index.ids[k])
        if v is None:
            return True
        low = v.seen_through_low_share
        need = p.seen_through if whole else p.content_seen_through
        ok = v.seen_through_share >= need and v.occupied_share <= p.empty_ratio \
            and (not whole or low is None or low >= p.seen_through_low)
        if not ok:
            out.not_seen_through += 1
        return ok

    def walls(k: int) -> bool | None:
        """Does the view of box k show its walls still there (an emptied box, not a box
        gone)? None without a view or with no wall cell known (an older sender, or sides
        the model map never saw)."""
        v = seen.get(index.ids[k])
        kept = None if v is None else v.walls_kept_share
        return None if kept is None else kept >= p.walls_kept

    def seen_emptied(k: int) -> bool:
        """Does the view alone show box k emptied: clearly seen through (more than an
        unchanged box seen over its content ever is), nothing inside, and its walls known
        to stand (without them a box taken away looks the same)?"""
        v = seen.get(index.ids[k])
        return v is not None and walls(k) is True \
            and v.seen_through_share >= p.emptied_seen_through \
            and v.occupied_share <= p.empty_ratio

    reps = [_Report(r, np.asarray(r.bbox_min, float), np.asarray(r.bbox_max, float),
                    np.asarray(r.center, float)) for r in reports]
    missing = [x for x in reps if x.r.kind is ChangeKind.MISSING]
    exceeding = [x for x in reps if x.r.kind is ChangeKind.EXCEEDING]
    solids = index.select(SOLID_NAMES)
    removed = index.select(SOLID_NAMES, present=False)
    structure = index.select(STRUCTURE_NAMES)
    racks = index.select(("rack",))
    g = p.margin

    def best(x: _Report, cand: npt.NDArray[np.intp], grow: float | None = None,
             fit: float | None = None) -> int | None:
        if cand.size == 0:
            return None
        m = g if grow is None else grow
        f = _fit(x.lo, x.hi, index.lo[cand] - m, index.hi[cand] + m)
        ok = f >= (p.fit if fit is None else fit)
        if not ok.any():
            return None
        vol = np.prod(index.hi[cand] - index.lo[cand], axis=1)
        # the best fit; among near-equal fits the smallest object (a box, not its pallet)
        score = np.where(ok, f - 1e-3 * vol / max(float(vol.max()), 1e-9), -1.0)
        return int(cand[int(np.argmax(score))])

    def inside_sides(x: _Report, k: int) -> bool:
        m = p.content_margin
        return bool(np.all(x.lo[:2] >= index.lo[k, :2] + m)
                    and np.all(x.hi[:2] <= index.hi[k, :2] - m))

    # 1. other robots
    for x in exceeding:
        for name, (rlo, rhi) in (robots or {}).items():
            # a robot may be given as several boxes (its recent poses: the trail it leaves
            # in a map); their summed overlap is the share of the report they explain
            cover = float(np.sum(_fit(x.lo, x.hi, np.atleast_2d(rlo) - g,
                                      np.atleast_2d(rhi) + g)))
            if min(cover, 1.0) >= p.fit:
                out.events.append(_event(EventKind.ROBOT, x, source=source, stamp=stamp,
                                         object_id=name, name="robot"))
                x.used = True
                break
    # 2. back at their place
    for x in exceeding:
        if x.used:
            continue
        k = best(x, removed)
        if k is not None and float(_coverage(x.lo, x.hi, index.lo[k:k + 1],
                                             index.hi[k:k + 1])[0]) >= p.back_coverage:
            out.events.append(_event(EventKind.RETURNED, x, source=source, stamp=stamp,
                                     object_id=index.ids[k], name=index.names[k]))
            x.used = True
    # 3. content of boxes; remember which solid each remaining missing report fits
    miss_obj: list[tuple[_Report, int]] = []
    told: set[int] = set()  # solids a report of this cycle is about
    old_places = list((vacated or {}).values())
    vlo = np.asarray([b[0] for b in old_places], np.float64).reshape(-1, 3)
    vhi = np.asarray([b[1] for b in old_places], np.float64).reshape(-1, 3)
    for x in missing:
        k = best(x, solids)
        if len(old_places):
            fv = float(np.max(_fit(x.lo, x.hi, vlo - g, vhi + g)))
            fk = 0.0 if k is None else float(
                _fit(x.lo, x.hi, index.lo[k:k + 1] - g, index.hi[k:k + 1] + g)[0])
            if fv >= p.fit and fv >= fk:  # a moved object's old place, already known
                out.explained += 1
                x.used = True
                continue
        if k is None:
            continue
        if index.names[k] == "box" and inside_sides(x, k) and walls(k) is not False:
            # (a box whose walls went too is gone, not emptied: rule 5 says so)
            told.add(k)
            if index.fill[k] <= 0:  # the content of a box known to be empty: in the model
                out.explained += 1
            elif gone(k, whole=False):
                out.events.append(_event(EventKind.EMPTIED, x, source=source, stamp=stamp,
                                         object_id=index.ids[k], name="box"))
            x.used = True
        else:
            miss_obj.append((x, k))
    exc_in: dict[int, int] = {}  # exceeding report -> present solid it lies in
    for j, x in enumerate(exceeding):
        if x.used:
            continue
        k = best(x, solids)
        if k is None:
            continue
        if index.names[k] == "box" and index.fill[k] <= 0 and inside_sides(x, k):
            out.events.append(_event(EventKind.FILLED, x, source=source, stamp=stamp,
                                     object_id=index.ids[k], name="box"))
            x.used = True
        else:
            exc_in[j] = k
    # 4. moves: pair each missing object with the nearest similar exceeding report
    moves: list[tuple[int, _Report, _Report, FloatArray]] = []
    for x, k in sorted(miss_obj, key=lambda t: -t[0].r.volume):
        if any(m[0] == k for m in moves):
            continue  # one move per object: its largest old-place report made it (rule 5)
        v = seen.get(index.ids[k])
        if v is not None and v.seen_through_share < p.move_seen_through:
            continue  # nothing of its old place is seen through: it has not left it
        name = index.names[k]
        radius = p.move_radius.get(name, 0.3)
        best_j, best_d, best_delta = -1, np.inf, np.zeros(3)
        for j, y in enumerate(exceeding):
            if y.used or (j in exc_in and exc_in[j] != k):
                continue
            ratio = max(y.r.volume, 1e-12) / max(x.r.volume, 1e-12)
            shift = _shift(x, y, index.lo[k], index.hi[k], g)
            dist = float(np.linalg.norm(shift))
            if name in SLIDING_NAMES and abs(float(shift[2])) > p.slide_dz_max:
                continue  # a box on another shelf (or a face seen above it) is no slide
            if dist <= radius and 1 / p.volume_ratio <= ratio <= p.volume_ratio \
                    and dist < best_d:
                best_j, best_d, best_delta = j, dist, shift
        if best_j >= 0:
            y = exceeding[best_j]
            # the new place may be seen as several clusters (a face, a top): the others
            # inside the moved box are part of it, and all of them say where it went
            olo, ohi = index.lo[k] + best_delta - g, index.hi[k] + best_delta + g
            parts = [z for jj, z in enumerate(exceeding) if jj != best_j and not z.used
                     and (jj not in exc_in or exc_in[jj] == k)
                     and float(_fit(z.lo, z.hi, olo, ohi)) >= p.fit]
            if parts:
                for z in parts:
                    z.used = True
                ulo = np.minimum.reduce([y.lo, *[z.lo for z in parts]])
                uhi = np.maximum.reduce([y.hi, *[z.hi for z in parts]])
                y = _Report(y.r, ulo, uhi, (ulo + uhi) / 2)  # all of the new place
                best_delta = _shift(x, y, index.lo[k], index.hi[k], g)
            delta = best_delta
            if name in SLIDING_NAMES:
                delta = np.array([delta[0], delta[1], 0.0])
            x.used = exceeding[best_j].used = True
            moves.append((k, x, y, delta))
    # rack nudged: several objects of one rack by the same small delta, or structure evidence
    by_rack: dict[str, list[FloatArray]] = {}
    for k, _x, _y, d in moves:
        rk = index.rack[k]
        if rk is not None and float(np.linalg.norm(d)) <= p.rack_nudge_max:
            by_rack.setdefault(rk, []).append(d)
    struct_m = [(x, best(x, structure)) for x in missing if not x.used]
    struct_e = [(x, best(x, structure)) for x in exceeding if not x.used]
    for x, ks in struct_m:
        if ks is None or index.rack[ks] is None:
            continue
        rk = index.rack[ks]
        partners = [y for y, ke in struct_e if ke is not None and index.rack[ke] == rk
                    and not y.used
                    and float(np.linalg.norm((y.c - x.c)[:2])) <= p.move_radius.get("rack", 0.15)]
        if partners:
            y = min(partners, key=lambda y: float(np.linalg.norm(y.c - x.c)))
            x.used = y.used = True
            d = y.c - x.c
            by_rack.setdefault(str(rk), []).append(np.array([d[0], d[1], 0.0]))
    nudged: set[str] = set()
    rack_ids = {index.ids[k]: k for k in racks}
    for rk, ds in by_rack.items():
        arr = np.asarray(ds)
        if len(ds) >= 2 and float(np.max(np.linalg.norm(arr - np.median(arr, axis=0), axis=1))
                                  ) <= p.rack_nudge_spread:
            nudged.add(rk)
            k = rack_ids.get(rk)
            c = (index.lo[k] + index.hi[k]) / 2 if k is not None else np.zeros(3)
            s = index.hi[k] - index.lo[k] if k is not None else np.zeros(3)
            out.events.append(_event(EventKind.MOVED, None, source=source, stamp=stamp,
                                     object_id=rk, name="rack", delta=np.median(arr, axis=0),
                                     center=c, size=s, volume=0.0))
    for k, x, y, d in moves:
        if index.rack[k] in nudged and float(np.linalg.norm(d)) <= p.rack_nudge_max:
            continue  # carried by the rack
        out.events.append(_event(EventKind.MOVED, y, source=source, stamp=stamp,
                                 object_id=index.ids[k], name=index.names[k],
                                 delta=_along_lane(d, index.lane[k]),
                                 volume=x.r.volume + y.r.volume))
    # 5. missing (what is left of an object that moved is its old place: part of the move)
    moved = {k for k, _x, _y, _d in moves}
    for x, k in miss_obj:
        if x.used:
            continue
        if k in moved:
            out.explained += 1
        elif index.names[k] == "box" and walls(k):
            # its walls stand: not gone; emptied if clearly seen so (a report over the rim:
            # the content's top seen a cell wide), else a box seen over its content; one
            # the model knows to be empty is its own emptied inside, seen again (the
            # robot's model map still has the content)
            if index.fill[k] <= 0:
                out.explained += 1
            elif seen_emptied(k):
                out.events.append(_event(EventKind.EMPTIED, x, source=source, stamp=stamp,
                                         object_id=index.ids[k], name="box"))
            else:
                out.not_seen_through += 1
        elif gone(k):
            out.events.append(_event(EventKind.MISSING, x, source=source, stamp=stamp,
                                     object_id=index.ids[k], name=index.names[k]))
        x.used = True
    out.unexplained_missing = sum(1 for x in missing if not x.used)
    # 6. new things
    obstacles = index.select(("obstacle",))
    all_racks = index.select(("rack",), present=None)
    stands = _standing(exceeding, p.floor_gap, g)
    reported = moved | {k for _x, k in miss_obj}  # boxes this cycle already told about
    for j, x in enumerate(exceeding):
        if x.used:
            continue
        if j in exc_in:
            out.explained += 1
            continue
        thin = float(np.min((x.hi - x.lo)[:2])) <= p.structure_margin
        holds = all_racks[np.all((x.c >= index.lo[all_racks]) & (x.c <= index.hi[all_racks]),
                                 axis=1)]  # the racks whose box holds its centre
        face = _face_move(x, index, p, racks={index.ids[k] for k in holds.tolist()},
                          skip=reported)
        if face is not None:
            k, d = face
            told.add(k)
            out.events.append(_event(EventKind.MOVED, x, source=source, stamp=stamp,
                                     object_id=index.ids[k], name="box", delta=d))
            continue
        pushed = _pushed_out(x, index, p, reported, seen) if stands[j] else None
        if pushed is not None:
            k, d = pushed
            told.add(k)
            out.events.append(_event(EventKind.MOVED, x, source=source, stamp=stamp,
                                     object_id=index.ids[k], name="pallet", delta=d))
            continue
        ks = best(x, _along_a_face(x, index, structure, p.structure_margin),
                  p.structure_margin) if thin else best(x, structure, fit=p.structure_fit)
        if ks is not None:
            out.explained += 1  # a rack part's own surface (seen a little off, or nudged)
            continue
        inside = [k for k in holds.tolist() if index.present[k]]
        if inside:
            out.events.append(_event(EventKind.EXTRA, x, source=source, stamp=stamp,
                                     name="box", parent=index.ids[inside[0]],
                                     center=(x.lo + x.hi) / 2))
        elif obstacles.size and bool(np.any(
                np.all(x.lo - p.same_thing_gap <= index.hi[obstacles], axis=1)
                & np.all(index.lo[obstacles] - p.same_thing_gap <= x.hi, axis=1))):
            out.explained += 1  # more of an obstacle already known (one trolley, two parts)
        else:
            # what hangs in the air outside every rack stands on nothing (yet): a surface
            # seen between two racks, or the top of a thing whose lower part is still hidden
            out.events.append(_event(EventKind.OBSTACLE, x, source=source, stamp=stamp,
                                     name="obstacle", center=(x.lo + x.hi) / 2,
                                     grounded=bool(stands[j])))
    out.events = _join(out.events, EventKind.EXTRA, p.same_thing_gap)
    out.events = _join(out.events, EventKind.OBSTACLE, p.same_thing_gap, p.obstacle_max_size)
    # 3 (continued). emptied from the look inside alone: a box no report is about
    told |= reported | set(exc_in.values())
    for oid, v in seen.items():
        k = index.position(oid)
        if k is None or k in told or index.names[k] != "box" or not index.present[k] \
                or index.fill[k] <= 0:
            continue
        if seen_emptied(k):
            c = (index.lo[k] + index.hi[k]) / 2
            size = index.hi[k] - index.lo[k]
            out.events.append(_event(EventKind.EMPTIED, None, source=source, stamp=stamp,
                                     object_id=oid, name="box", center=c, size=size,
                                     volume=float(np.prod(size)) * v.seen_through_share,
                                     confidence=v.seen_through_share))
    return out


def _standing(reports: Sequence[_Report], floor_gap: float, gap: float
              ) -> npt.NDArray[np.bool_]:
    """Which reports stand: on the floor (bottom within ``floor_gap``), or resting on one
    that stands (its bottom within ``gap`` above that one's top, overlapping it in x and y),
    down to the floor: two clusters stacked in the air both hang."""
    if not reports:
        return np.zeros(0, bool)
    lo = np.array([x.lo for x in reports])
    hi = np.array([x.hi for x in reports])
    over = np.all(np.minimum(hi[:, None, :2], hi[None, :, :2])
                  > np.maximum(lo[:, None, :2], lo[None, :, :2]), axis=2)
    # on[i, j]: report i rests on report j
    on = over & (lo[None, :, 2] < lo[:, None, 2]) & (lo[:, None, 2] <= hi[None, :, 2] + gap)
    np.fill_diagonal(on, False)
    out = lo[:, 2] <= floor_gap
    while True:  # at most n rounds: each adds a report or stops
        more = out | np.any(on & out[None, :], axis=1)
        if bool(np.all(more == out)):
            return out
        out = more


def _join(events: list[ObjectEvent], kind: EventKind, gap: float,
          max_size: float | None = None) -> list[ObjectEvent]:
    """One event per new thing: a cycle's ``kind`` events (in one rack, for extra boxes)
    within ``gap`` of each other are one thing seen in parts (a new box's two ends, a
    trolley's two sides with its open middle seen through), as long as the joined box
    stays within ``max_size`` horizontally (a walker's trail of blobs does not). Apart, a
    track would jump between them and never hold still."""
    idx = [i for i, e in enumerate(events) if e.kind is kind]
    if len(idx) < 2:
        return events
    lo = np.array([np.subtract(events[i].center, np.divide(events[i].size, 2)) for i in idx])
    hi = np.array([np.add(events[i].center, np.divide(events[i].size, 2)) for i in idx])
    # the pairs that may join: within gap, and of one parent (a group keeps one parent)
    near = np.all((lo[:, None] - gap <= hi[None]) & (lo[None] - gap <= hi[:, None]), axis=2)
    parents = [events[i].parent for i in idx]
    near &= np.array([[u == v for v in parents] for u in parents])
    groups = [[a] for a in range(len(idx))]
    merged = True
    while merged:  # join pairs of groups until none is left to join
        merged = False
        for a, b in combinations(range(len(groups)), 2):
            ga, gb = groups[a], groups[b]
            span = hi[ga + gb].max(axis=0) - lo[ga + gb].min(axis=0)
            if bool(near[np.ix_(ga, gb)].any()) and (
                    max_size is None or float(span[:2].max()) <= max_size):
                groups[a] = ga + gb
                del groups[b]
                merged = True
                break
    if len(groups) == len(idx):
        return events
    # each group in the place of its first member; a thing seen whole is passed on as it
    # came (the confirmer compares a cycle's evidence with the last one exactly)
    at = {idx[min(g)]: g for g in groups}
    out = []
    for i, e in enumerate(events):
        g = at.get(i)
        if e.kind is not kind or (g is not None and len(g) == 1):
            out.append(e)
        elif g is not None:
            jlo, jhi = lo[g].min(axis=0), hi[g].max(axis=0)
            c, sz = (jlo + jhi) / 2, jhi - jlo
            out.append(e.model_copy(update={
                "center": (float(c[0]), float(c[1]), float(c[2])),
                "size": (float(sz[0]), float(sz[1]), float(sz[2])),
                "volume": float(sum(events[idx[m]].volume for m in g)),
                "confidence": max(events[idx[m]].confidence for m in g),
                "grounded": any(events[idx[m]].grounded for m in g)}))
    return out


def _along_a_face(x: _Report, index: WorldIndex, parts: npt.NDArray[np.intp], margin: float
                  ) -> npt.NDArray[np.intp]:
    """The ``parts`` one of whose faces across the slab ``x``'s thin horizontal axis lies
    within ``margin`` of it: only there can ``x`` be that part's own surface seen a little
    off (a box's face standing on a shelf, in the middle of the shelf's depth, is not the
    shelf)."""
    a = int(np.argmin((x.hi - x.lo)[:2]))
    lo, hi = index.lo[parts, a], index.hi[parts, a]
    near = (np.abs(lo - x.c[a]) <= margin) | (np.abs(hi - x.c[a]) <= margin)
    out: npt.NDArray[np.intp] = parts[near]
    return out


def rack_registrations(shifts: Sequence[ObjectShift], index: WorldIndex,
                       params: AssociationParams | None = None
                       ) -> dict[str, FloatArray | None]:
    """What this cycle's registered shifts say of each rack: ``None`` where the rack stands
    where the World Model has it, the move still to write (z 0: racks slide on the floor)
    where it was nudged by ``shift_min`` to ``rack_nudge_max``. A shift is measured against
    the model map, so what the World Model already moved the rack by since then (its box
    centre now minus the ``center`` it was measured at) is taken off: a nudge once applied
    is not reported again. Shifts without a row reference (a calibration offset cannot be
    told from a nudge), of unknown or absent racks or beyond ``rack_nudge_max`` say
    nothing."""
    p = params or AssociationParams()
    out: dict[str, FloatArray | None] = {}
    for s in shifts:
        k = index.position(s.object_id)
        rel = s.relative
        if k is None or index.names[k] != "rack" or not index.present[k] or rel is None:
            continue
        done = (index.lo[k] + index.hi[k]) / 2 - np.asarray(s.center, np.float64)
        d = np.array([rel[0] - done[0], rel[1] - done[1], 0.0])
        raw = np.array([s.delta[0] - done[0], s.delta[1] - done[1], 0.0])
        size = float(np.linalg.norm(d))
        if size > p.rack_nudge_max:
            continue
        out[s.object_id] = None if min(size, float(np.linalg.norm(raw))) < p.shift_min else d
    return out


def shift_events(registrations: Mapping[str, FloatArray | None], index: WorldIndex, *,
                 source: str, stamp: float) -> list[ObjectEvent]:
    """``MOVED`` events of the racks :func:`rack_registrations` found nudged (see the
    module docstring)."""
    out: list[ObjectEvent] = []
    for rack, d in registrations.items():
        k = index.position(rack)
        if d is None or k is None:
            continue
        out.append(_event(EventKind.MOVED, None, source=source, stamp=stamp,
                          object_id=rack, name="rack", delta=d,
                          center=(index.lo[k] + index.hi[k]) / 2,
                          size=index.hi[k] - index.lo[k], volume=0.0))
    return out
