"""The planner's core, without transport or storage: one robot's comparison cycle in, World
Model updates and operator notifications out.

:class:`Planner.cycle` runs the chain the worldmodel service (and the situations evaluation,
:mod:`octodiff.sim_feeds.situations`) apply to every ``changes`` message: :func:`associate`
the reports with the model's current index (another robot's recent boxes explain its
clusters), the :class:`Confirmer` keeps what persists and agrees, confirmed events are
applied in the deterministic order of the merge rule (``(last_seen, sources, kind,
object_id)``, :meth:`WorldModel.accept`), and :func:`notifications_for` says what needs a
person. A ``persist`` callback makes each accepted update durable before the next is
applied; when it refuses one, the cycle stops there (the caller reloads what was stored).
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt
from pydantic import BaseModel, ConfigDict, Field

from octodiff.common.association import (
    AssociationParams,
    WorldIndex,
    associate,
    rack_registrations,
    shift_events,
)
from octodiff.common.change_report import ChangeReport
from octodiff.common.confirmation import ConfirmationParams, Confirmer
from octodiff.common.object_shift import ObjectShift
from octodiff.common.object_views import ObjectView
from octodiff.common.scene_graph import SceneGraph
from octodiff.common.worldmodel import Rejection, WorldModel
from octodiff.common.worldmodel_messages import (
    EventKind,
    Notification,
    ObjectEvent,
    WorldModelUpdate,
)

__all__ = ["CycleOutcome", "Planner", "WorldModelParams", "notifications_for"]

FloatArray = npt.NDArray[np.float64]


_ASSOCIATION = AssociationParams()
_CONFIRMATION = ConfirmationParams()


class WorldModelParams(BaseModel):
    """Live thresholds of association and confirmation."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    min_confidence: float = Field(0.0, ge=0.0, le=1.0)
    margin: float = Field(0.05, ge=0.0)
    fit: float = Field(0.5, gt=0.0, le=1.0)
    min_observations: int = Field(3, ge=1)
    min_seconds: float = Field(4.0, ge=0.0)
    expire_seconds: float = Field(10.0, gt=0.0)
    person_motion: float = Field(0.5, gt=0.0)
    still_radius: float = Field(0.25, gt=0.0)
    agree_tolerance: float = Field(0.1, gt=0.0)
    move_tolerance: float = Field(0.02, ge=0.0)
    #: a pallet moved farther than this is out of its area (a notification)
    pallet_area: float = Field(0.2, ge=0.0)
    #: a robot's poses this recent (sensor time) explain clusters as that robot
    robot_trail_seconds: float = Field(10.0, ge=0.0)

    #: a missing / emptied object must be seen through and empty inside (ObjectView)
    seen_through: float = Field(0.22, ge=0.0, le=1.0)
    seen_through_low: float = Field(0.02, ge=0.0, le=1.0)
    empty_ratio: float = Field(0.15, ge=0.0, le=1.0)
    #: an emptied box: a report on its content / the look inside alone, its walls standing
    #: (defaults and what they were set from: ``AssociationParams``)
    content_seen_through: float = Field(_ASSOCIATION.content_seen_through, ge=0.0, le=1.0)
    emptied_seen_through: float = Field(_ASSOCIATION.emptied_seen_through, ge=0.0, le=1.0)
    walls_kept: float = Field(_ASSOCIATION.walls_kept, ge=0.0, le=1.0)
    #: a new box in a rack is written once a report of it is at least this confident
    extra_min_confidence: float = Field(_CONFIRMATION.extra_min_confidence, ge=0.0, le=1.0)
    #: ... and its report counts as another observation, even repeated, from this confidence
    extra_certain: float = Field(_CONFIRMATION.extra_certain, ge=0.0, le=1.0)
    #: ... and waits for its rack to be registered in place at most this long, s
    rack_wait_seconds: float = Field(_CONFIRMATION.rack_wait_seconds, ge=0.0)

    #: a rack's registered shift that is a move (against the model map and its row), m
    shift_min: float = Field(0.021, gt=0.0)
    #: clusters of one new thing: an unexplained cluster this close to a known obstacle is
    #: more of it (association), a new-thing track this close to one written is part of it
    #: (confirmation), m
    same_thing_gap: float = Field(0.15, ge=0.0)

    def association(self) -> AssociationParams:
        return AssociationParams(margin=self.margin, fit=self.fit,
                                 seen_through=self.seen_through, empty_ratio=self.empty_ratio,
                                 seen_through_low=self.seen_through_low,
                                 shift_min=self.shift_min, same_thing_gap=self.same_thing_gap,
                                 content_seen_through=self.content_seen_through,
                                 emptied_seen_through=self.emptied_seen_through,
                                 walls_kept=self.walls_kept)

    def confirmation(self) -> ConfirmationParams:
        return ConfirmationParams(
            min_observations=self.min_observations, min_seconds=self.min_seconds,
            expire_seconds=self.expire_seconds, person_motion=self.person_motion,
            still_radius=self.still_radius, agree_tolerance=self.agree_tolerance,
            same_thing_gap=self.same_thing_gap, extra_min_confidence=self.extra_min_confidence,
            extra_certain=self.extra_certain, rack_wait_seconds=self.rack_wait_seconds)


def _in_footprint(graph: SceneGraph, node_id: str, xy: tuple[float, float]) -> bool:
    """Is ``xy`` inside the node's world footprint polygon (even-odd rule)?"""
    poly = graph.world_footprint(node_id)
    if poly is None:
        return False
    x, y = xy
    px, py = poly[:, 0], poly[:, 1]
    qx, qy = np.roll(px, -1), np.roll(py, -1)
    crosses = ((py > y) != (qy > y)) & (x < (qx - px) * (y - py) / np.where(
        qy == py, 1e-12, qy - py) + px)
    return bool(np.count_nonzero(crosses) % 2)


def notifications_for(event: ObjectEvent, graph: SceneGraph, revision: int | None,
                      pallet_area: float = 0.2) -> list[Notification]:
    """What an operator should hear about ``event`` (applied at ``revision``)."""
    out: list[Notification] = []

    def say(kind: str, severity: str, text: str) -> None:
        out.append(Notification.model_validate({
            "stamp": event.last_seen, "severity": severity, "kind": kind, "text": text,
            "object_id": event.object_id, "position": event.center,
            "sources": event.sources, "revision": revision}))

    name, k = event.name, event.kind
    if k is EventKind.PERSON:
        say("person_seen", "info", f"person near ({event.center[0]:.1f}, "
            f"{event.center[1]:.1f}): not written into the World Model")
    elif name == "pallet" and k is EventKind.MISSING:
        say("pallet_missing", "warning", event.describe())
    elif name == "pallet" and k is EventKind.MOVED and event.delta is not None \
            and float(np.hypot(event.delta[0], event.delta[1])) > pallet_area:
        say("pallet_out_of_area", "warning", event.describe() + " (outside its area)")
    elif name == "rack" and k is EventKind.MOVED:
        say("rack_nudged", "warning", event.describe())
    elif name == "rack" and k is EventKind.MISSING:
        say("rack_missing", "alert", event.describe())
    elif k is EventKind.OBSTACLE:
        aisles = [n.id for n in graph.of_name("aisle")
                  if _in_footprint(graph, n.id, (event.center[0], event.center[1]))]
        if aisles:
            say("obstacle_in_aisle", "alert", event.describe() + f" in {aisles[0]}")
    return out


@dataclass
class CycleOutcome:
    """What one cycle did."""

    events: list[ObjectEvent] = field(default_factory=list)  # this cycle's observations
    confirmed: list[ObjectEvent] = field(default_factory=list)
    updates: list[WorldModelUpdate] = field(default_factory=list)  # accepted (and persisted)
    notifications: list[Notification] = field(default_factory=list)
    stopped: bool = False  # ``persist`` refused an update: the rest was not applied


class Planner:
    """Association, confirmation and the merge rule over one :class:`WorldModel`."""

    def __init__(self, wm: WorldModel, params: WorldModelParams | None = None) -> None:
        self.params = params or WorldModelParams()
        self.rejected: Counter[str] = Counter()
        self.reset(wm)

    def reset(self, wm: WorldModel) -> None:
        """Start over on ``wm`` (after a restart or a reload): fresh tracks, fresh index."""
        self.wm = wm
        self.wm.move_tolerance = self.params.move_tolerance
        self.confirmer = Confirmer(self.params.confirmation())
        self._index: tuple[int, WorldIndex] | None = None
        #: where moved objects were when the robots' model maps were made (their first box
        #: before an accepted move): those maps keep showing them there
        self.vacated: dict[str, tuple[FloatArray, FloatArray]] = {}
        #: the racks whose latest registration puts them where the World Model has them
        #: (None until some robot's comparator registers racks: then new boxes wait for it)
        self.racks_in_place: set[str] | None = None

    def set_params(self, params: WorldModelParams) -> None:
        self.params = params
        self.confirmer.params = params.confirmation()
        self.wm.move_tolerance = params.move_tolerance

    def index(self) -> WorldIndex:
        if self._index is None or self._index[0] != self.wm.revision:
            self._index = (self.wm.revision, WorldIndex.of(self.wm.graph))
        return self._index[1]

    def _carry_index(self, before: SceneGraph, u: WorldModelUpdate) -> None:
        """Patch the index over update ``u`` when it allows (a state or fill change), so
        the next cycle does not rebuild it (~10 ms, at every revision)."""
        if self._index is not None and self._index[0] == u.revision - 1:
            idx = self._index[1].patched(before, self.wm.graph, u.nodes)
            self._index = None if idx is None else (u.revision, idx)

    def cycle(self, source: str, stamp: float, reports: Sequence[ChangeReport], *,
              robots: Mapping[str, tuple[FloatArray, FloatArray]] | None = None,
              now: float = 0.0,
              persist: Callable[[WorldModelUpdate], bool] | None = None,
              views: Sequence[ObjectView] = (),
              shifts: Sequence[ObjectShift] = ()) -> CycleOutcome:
        """One comparison cycle of ``source`` at sensor time ``stamp``; ``now`` stamps the
        accepted updates (planner time); ``views``: the cycle's looks inside objects;
        ``shifts``: the cycle's registered rack shifts (:func:`shift_events`)."""
        p = self.params
        out = CycleOutcome()
        kept = [r for r in reports if r.confidence >= p.min_confidence]
        out.events = associate(kept, self.index(), source=source, stamp=stamp, robots=robots,
                               params=p.association(),
                               views={v.id: v for v in views}, vacated=self.vacated).events
        regs = rack_registrations(shifts, self.index(), p.association())
        out.events += shift_events(regs, self.index(), source=source, stamp=stamp)
        if shifts:  # this robot registers racks (those without a row reference: not yet)
            racks = self.racks_in_place = self.racks_in_place or set()
            racks |= {r for r, d in regs.items() if d is None}
            racks -= {r for r, d in regs.items() if d is not None}
        out.confirmed = sorted(self.confirmer.observe(source, stamp, out.events,
                                                      self.racks_in_place),
                               key=lambda e: (e.last_seen, e.sources, e.kind.value,
                                              e.object_id or ""))
        for e in out.confirmed:
            if e.kind is EventKind.PERSON:
                out.notifications += notifications_for(e, self.wm.graph, None, p.pallet_area)
                self.rejected["person"] += 1
                continue
            before = self.wm.graph  # accept() writes a new graph, this one stays as it was
            was = before.world_box(e.object_id) if (
                e.kind is EventKind.MOVED and e.object_id is not None
                and e.object_id in before) else None
            u = self.wm.accept(e, stamp=now)
            if (self.racks_in_place is not None and e.kind is EventKind.MOVED
                    and e.name == "rack" and e.object_id is not None):
                # its nudge written (or refused: then nothing more will come of it); the
                # new boxes seen in it so far may be its own content seen off: start over
                self.racks_in_place.add(e.object_id)
                self.confirmer.restart_new_in(e.object_id, stamp)
            if isinstance(u, Rejection):
                self.rejected[u.reason] += 1
                continue
            if was is not None and e.object_id is not None:
                self.vacated.setdefault(e.object_id, was)
            self._carry_index(before, u)
            if persist is not None and not persist(u):  # durable before anything builds on it
                out.stopped = True
                break
            out.updates.append(u)
            out.notifications += notifications_for(e, self.wm.graph, u.revision, p.pallet_area)
        return out
