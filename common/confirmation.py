"""Confirmation: an observed change becomes a World Model update only when it persists and
the robots that see it agree.

:class:`Confirmer` keeps a *track* per candidate change: per object for changes of known
objects (``(kind, object_id)``), and by position for new things (an exceeding cluster no
object explains is followed from cycle to cycle within ``gate``). Every robot's comparison
cycle lists all its current clusters, so a track a robot supported in its previous cycle
and not in this one is *withdrawn* by that robot.

A track is confirmed (emitted once, as one merged :class:`ObjectEvent`) when

* it was observed in at least ``min_observations`` cycles over at least ``min_seconds`` of
  sensor time, without a moment when no robot reported it (a flicker starts over). For a
  *new thing* (extra box, obstacle) a cycle whose report repeats the robot's previous one
  exactly (same volume, confidence and size) below ``certain`` confidence is no new
  observation: every cycle compares the whole map, so a region nobody looked at again is
  reported again unchanged, and the trail of something that moved on must not grow into an
  obstacle by mere repetition. A new box in a rack is the exception once its report is
  confident (``extra_certain``): nothing walks through a rack shelf leaving a trail, and a
  box seen only as the lap ends is reported the same way every cycle while the robot
  stands. For a *known object* (``repeats_count_for_objects``) the repeat counts: an
  object seen going in one glimpse and not looked at again is still gone after
  ``min_seconds``; what keeps weak evidence about known objects out (a face crossed by
  grazing rays) is the look inside the object (`object_views`, association rules 3 and 5),
* the robots currently reporting it outnumber the robots that reported it and stopped, and
  no other live track about the same object has as much support (two robots telling
  different stories wait for more evidence),
* the robots' estimates agree: move deltas within ``agree_tolerance`` of their median (the
  merged event carries the median), and a robot whose delta jumps by more than that from
  one cycle to the next starts its count over (a move must be told the same way).

An obstacle candidate that hangs in the air (``ObjectEvent.grounded`` false: nothing seen
under it yet) is followed like any other, its observations counted apart, and written (or
called a person) only while its latest evidence stands on the floor. The glimpses made
while it hung join its count when what stands holds what hung (within
``same_thing_gap``): a trolley whose lower part was hidden at first is written once the
robot sees it whole, the glimpses of its top counted; a blob that hung beside what now
stands adds nothing; a surface seen between two racks never stands. In a cycle where a
track has evidence that stands, what hangs beside it is ignored (a walker's torso blob
over its legs' must not make the legs' left-over trail grow, nor lift its box), and what
stands is compared with what stood before, what hangs with what hung.

A new-thing track within ``same_thing_gap`` of one already written is part of that thing
(two clusters of one trolley) and not written again. A new-thing track whose position
wanders more than ``person_motion`` is a **person** (or
anything else that moves): it is emitted once as a ``PERSON`` event, for a notification,
and never becomes an obstacle; a new thing is confirmed only while it stays within
``still_radius`` of where its still window started: a thing seen more fully (its box grows
over where it was) moves the window there and keeps its observations (the glimpses were of
it), one that slides off its earlier box waits.
A new box is written only once one of its reports is confident (``extra_min_confidence``):
the edge of a rack surface seen a cell off leaves faint reports that can grow for a while;
a real box's faint first glimpses count as its observations all the same. Where racks are
registered (the comparator has the World Model), a new box is written only while its rack
is registered where the World Model has it (or its nudge is written, which starts its
count over), or after ``rack_wait_seconds``: a rack nudged by a few cm and seen end-on from
afar, before it can be registered, shows its own content as what looks like a new box
(seed 30); a rack that is never registered (a short row) still gets its new boxes.
Tracks without support for ``expire_seconds`` are forgotten: a transient that never met the
rules leaves no trace in the model.

Time is sensor time (the reports' stamps), so a replay confirms exactly as the live run did.
"""

from __future__ import annotations

from collections.abc import Container, Iterable
from dataclasses import dataclass, field

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from octodiff.common.worldmodel_messages import EventKind, ObjectEvent

__all__ = ["ConfirmationParams", "Confirmer", "Track"]

_SPATIAL = (EventKind.EXTRA, EventKind.OBSTACLE)
#: what a cycle said about a track: (volume, confidence, size) of each of its reports
Evidence = tuple[float, float, tuple[float, float, float]]


def _box_of(events: list[ObjectEvent]) -> tuple[np.ndarray, np.ndarray]:
    """The world box holding the events' boxes."""
    c = np.array([e.center for e in events], np.float64)
    h = np.array([e.size for e in events], np.float64) / 2
    return (c - h).min(axis=0), (c + h).max(axis=0)


def _volume(said: frozenset[Evidence] | None) -> float:
    return sum(v for v, _, _ in said) if said else 0.0


class ConfirmationParams(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")

    min_observations: int = Field(3, ge=1, description="cycles a change must be seen in")
    min_seconds: float = Field(4.0, ge=0.0, description="sensor time it must persist, s")
    expire_seconds: float = Field(10.0, gt=0.0, description="forget unsupported tracks after")
    gate: float = Field(0.5, gt=0.0, description="new-thing tracks follow clusters within, m")
    person_motion: float = Field(0.5, gt=0.0, description="a new thing moving this far is a "
                                 "person, m")
    still_radius: float = Field(0.25, gt=0.0, description="a new thing is confirmed only if "
                                "it stayed within this of where it was first seen, m")
    agree_tolerance: float = Field(0.1, gt=0.0, description="robots' deltas agree within, m")
    same_thing_gap: float = Field(0.15, ge=0.0, description="a new thing whose box comes "
                                  "this close to one already written is part of it (one "
                                  "trolley seen as two clusters), m")
    repeats_count_for_objects: bool = Field(
        True, description="a known object's evidence repeated unchanged still counts as an "
        "observation: the model map keeps showing what it showed, and nothing the robot saw "
        "since contradicts it (an object seen in one glimpse and never again is confirmed "
        "after min_seconds); evidence that shrinks never counts, and a new thing's must grow "
        "or be certain")
    extra_min_confidence: float = Field(0.35, ge=0.0, le=1.0, description="a new box is "
                                        "written only once one of its reports is at least "
                                        "this confident (its cells' occupancy); fainter "
                                        "glimpses still count as observations of it. On 28 "
                                        "draws of the situations the new boxes written "
                                        "reached 0.39-0.71, the slivers of rack surfaces "
                                        "seen a cell off written as new boxes 0.24-0.31 "
                                        "(and one 0.50)")
    rack_wait_seconds: float = Field(30.0, ge=0.0, description="where racks are registered, "
                                     "a new box in a rack not registered in place waits at "
                                     "most this long after it was first seen (a rack in a "
                                     "short row, or seen only from afar, may never be): "
                                     "seed 30's nudged rack was registered 22 s after its "
                                     "content was first seen off, s")
    certain: float = Field(0.65, ge=0.0, le=1.0, description="a report this confident counts "
                           "as an observation even when it repeats the last one (cells at "
                           "the sensor model's clamping give ~0.72)")
    extra_certain: float = Field(0.35, ge=0.0, le=1.0, description="a new box's report this "
                                 "confident counts even when it repeats the last one: a box "
                                 "in a rack leaves no trail, and one seen only at the end of "
                                 "a lap is the same map re-compared while the robot stands "
                                 "(seeds 10 and 22: 0.64 and 0.44, repeated)")


@dataclass
class Track:
    key: tuple[str, str]
    kind: EventKind
    object_id: str | None
    name: str
    parent: str | None
    first_seen: float
    last_seen: float
    observations: int = 0
    supporters: set[str] = field(default_factory=set)  # robots reporting it now
    withdrawn: set[str] = field(default_factory=set)  # robots that reported it and stopped
    seen_by: set[str] = field(default_factory=set)
    first_centre: np.ndarray = field(default_factory=lambda: np.zeros(3))
    centre: np.ndarray = field(default_factory=lambda: np.zeros(3))
    wander: float = 0.0  # largest distance of the centre from where it was first seen
    #: where the still window of a new thing started (its box), and how far it went since
    anchor: tuple[np.ndarray, np.ndarray] | None = None
    drift: float = 0.0
    size: np.ndarray = field(default_factory=lambda: np.zeros(3))
    volume: float = 0.0
    confidence: float = 0.0
    deltas: dict[str, np.ndarray] = field(default_factory=dict)  # latest per robot
    evidence: dict[str, frozenset[Evidence]] = field(default_factory=dict)  # last, per robot
    emitted: bool = False
    person: bool = False
    #: while it hangs: the box of what hung and the observations made meanwhile
    hung: tuple[tuple[np.ndarray, np.ndarray], int] | None = None

    @property
    def grounded(self) -> bool:
        """Its last cycle's evidence stands on something (obstacles; others always do)."""
        return self.hung is None

    def support(self) -> int:
        return len(self.supporters)


class Confirmer:
    """Tracks candidate changes over cycles and robots (see the module docstring)."""

    def __init__(self, params: ConfirmationParams | None = None) -> None:
        self.params = params or ConfirmationParams()
        self.tracks: dict[tuple[str, str], Track] = {}
        self._by_robot: dict[str, set[tuple[str, str]]] = {}
        self._next = 0
        self.expired_unconfirmed = 0
        self.same_thing = 0  # new-thing tracks not written: next to one already written

    def _spatial_track(self, e: ObjectEvent) -> tuple[str, str]:
        c = np.asarray(e.center)
        best, best_d = None, self.params.gate
        for k, t in self.tracks.items():
            if t.kind not in (*_SPATIAL, EventKind.PERSON) or t.parent != e.parent:
                continue
            d = float(np.linalg.norm((t.centre - c)[:2]))
            if d <= best_d:
                best, best_d = k, d
        if best is not None:
            return best
        self._next += 1
        return ("new", str(self._next))

    def observe(self, robot: str, stamp: float, events: Iterable[ObjectEvent],
                racks_in_place: Container[str] | None = None) -> list[ObjectEvent]:
        """One comparison cycle of ``robot`` (all its current observations). Returns the
        events confirmed by it: writing events for the World Model and ``PERSON`` events
        for notifications, each once. ``racks_in_place``: the racks registered where the
        World Model has them (None: nobody registers racks); a new box in any other rack
        waits, its observations counted (module docstring)."""
        # which track each event is about (a track made by one event is there for the next)
        by_key: dict[tuple[str, str], list[ObjectEvent]] = {}
        fresh: set[tuple[str, str]] = set()
        for e in events:
            if e.kind is EventKind.ROBOT:
                continue
            key = (self._spatial_track(e) if e.kind in _SPATIAL
                   else (e.kind.value, str(e.object_id)))
            if key not in self.tracks:
                c = np.asarray(e.center, np.float64)
                self.tracks[key] = Track(key, e.kind, e.object_id, e.name, e.parent, stamp,
                                         stamp, first_centre=c.copy(), centre=c.copy())
                fresh.add(key)
            by_key.setdefault(key, []).append(e)
        seen = set(by_key)
        for key, evs in by_key.items():
            t = self.tracks[key]
            # what hangs counts only while nothing of the track stands (a trolley's top
            # seen alone); next to what stands it is ignored: no growth, no place, no size
            # (a walker's torso blob over its legs' trail)
            standing = [e for e in evs if e.grounded]
            stands = bool(standing)
            evs = standing or evs
            if key in fresh:
                t.first_centre = np.asarray(evs[0].center, np.float64).copy()
            elif not t.supporters and not t.emitted:
                # every robot had stopped seeing it: a flicker starts over
                t.observations, t.first_seen, t.hung = 0, stamp, None
            for e in evs:
                self._take(t, e, robot, stamp)
            box = _box_of(evs)
            if stands and t.hung is not None:
                # its glimpses while it hung were of it only if what stands now holds them
                # (a trolley seen whole under its top), not if they hung beside it
                (hlo, hhi), n = t.hung
                g = self.params.same_thing_gap
                if bool(np.all(box[0] - g <= hlo) and np.all(hhi <= box[1] + g)):
                    t.observations += n
                elif t.observations == 0:
                    t.first_seen = stamp
                t.hung = None
            # the same uncertain evidence again is the same map content re-compared (nothing
            # new was seen there: a surface seen once from a grazing angle, a trail left by
            # something that moved on), not another observation; what stands is compared
            # with what stood, what hangs with what hung
            said = frozenset(  # rounded: the same report, not its noise
                (round(e.volume, 9), round(e.confidence, 4),
                 (round(e.size[0], 6), round(e.size[1], 6), round(e.size[2], 6)))
                for e in evs)
            slot = robot if stands else f"{robot} (hanging)"
            before = t.evidence.get(slot)
            repeat_counts = t.object_id is not None and self.params.repeats_count_for_objects
            certain = any(e.confidence >= (self.params.extra_certain
                                           if e.kind is EventKind.EXTRA
                                           else self.params.certain) for e in evs)
            hung = t.hung[1] if t.hung is not None else 0
            first = (t.observations if stands else hung) == 0
            counts = first or certain or (said == before and repeat_counts) or (
                said != before and _volume(said) >= _volume(before))
            if stands:
                t.observations += int(counts)
            else:  # kept apart until it stands
                lo, hi = box if t.hung is None else (np.minimum(t.hung[0][0], box[0]),
                                                      np.maximum(t.hung[0][1], box[1]))
                t.hung = ((lo, hi), hung + int(counts))
            t.evidence[slot] = said
        for key in self._by_robot.get(robot, set()) - seen:
            gone = self.tracks.get(key)
            if gone is not None:
                gone.supporters.discard(robot)
                gone.withdrawn.add(robot)
        self._by_robot[robot] = seen
        out = [ev for t in sorted(self.tracks.values(), key=lambda t: t.key)
               if (ev := self._maybe_emit(t, racks_in_place)) is not None]
        self._expire(stamp)
        return out

    def _take(self, t: Track, e: ObjectEvent, robot: str, stamp: float) -> None:
        """Fold one of this cycle's events into its track."""
        c = np.asarray(e.center, np.float64)
        t.last_seen = max(t.last_seen, stamp)
        t.supporters.add(robot)
        t.withdrawn.discard(robot)
        t.seen_by.add(robot)
        t.centre = c
        t.wander = max(t.wander, float(np.linalg.norm((c - t.first_centre)[:2])))
        if t.kind in _SPATIAL:
            self._follow(t, e, stamp)
        t.size = np.maximum(t.size, np.asarray(e.size, np.float64))
        t.volume = max(t.volume, e.volume)
        t.confidence = max(t.confidence, e.confidence)
        if e.delta is not None:
            d = np.asarray(e.delta, np.float64)
            was = t.deltas.get(robot)
            if was is not None and not t.emitted and float(
                    np.linalg.norm(d - was)) > self.params.agree_tolerance:
                # the robot tells another move than last cycle: its story starts over
                t.observations, t.first_seen = 0, stamp
            t.deltas[robot] = d
        if t.kind is EventKind.OBSTACLE and e.kind is EventKind.EXTRA:
            t.kind, t.name = e.kind, e.name

    def _follow(self, t: Track, e: ObjectEvent, stamp: float) -> None:
        """Keep a new thing's still window: its centre may leave ``still_radius`` of the
        window's start only by growing over it (seen more fully: the first glimpse of a
        trolley is a sliver of one face, 30 cm off its centre; "over" allows
        ``same_thing_gap`` of slack). Then the window moves there, its observations kept; a
        thing whose box slides off its earlier box drifts (and waits, or turns into a person
        beyond ``person_motion``)."""
        c = np.asarray(e.center, np.float64)
        half = np.asarray(e.size, np.float64) / 2
        lo, hi = c - half, c + half
        if t.anchor is None:
            t.anchor, t.drift = (lo, hi), 0.0
            return
        alo, ahi = t.anchor
        d = float(np.linalg.norm((c - (alo + ahi) / 2)[:2]))
        if d <= self.params.still_radius:
            return
        g = self.params.same_thing_gap
        if bool(np.all(lo[:2] - g <= alo[:2]) and np.all(ahi[:2] <= hi[:2] + g)):
            t.anchor, t.drift = (lo, hi), 0.0  # grew over where it was: still, seen more
        else:
            t.drift = max(t.drift, d)

    def _maybe_emit(self, t: Track, racks_in_place: Container[str] | None
                    ) -> ObjectEvent | None:
        p = self.params
        if t.emitted or not t.supporters:
            return None
        if t.kind in _SPATIAL and not t.grounded:
            return None  # hangs in the air: followed (its glimpses count), not yet written
        if t.kind in _SPATIAL and t.wander > p.person_motion:
            t.person = True
            t.emitted = True
            return self._event(t, EventKind.PERSON)
        if t.kind in _SPATIAL and t.drift > p.still_radius:
            return None  # not still, not (yet) clearly moving: wait
        if t.kind is EventKind.EXTRA and t.confidence < p.extra_min_confidence:
            return None  # faint so far: a rack surface's edge seen a cell off, or not yet
        if t.kind is EventKind.EXTRA and racks_in_place is not None and (
                t.parent is None or t.parent not in racks_in_place) and (
                t.last_seen - t.first_seen < p.rack_wait_seconds):
            return None  # its rack not registered in place: maybe its own content, nudged
        if (t.observations < p.min_observations or t.last_seen - t.first_seen < p.min_seconds
                or len(t.supporters) <= len(t.withdrawn)):
            return None
        if t.object_id is not None:
            rivals = [o for o in self.tracks.values() if o is not t
                      and o.object_id == t.object_id and not o.emitted and o.supporters]
            if any(o.support() >= t.support() for o in rivals):
                return None
        delta = None
        if t.deltas:
            arr = np.asarray([t.deltas[r] for r in sorted(t.deltas) if r in t.supporters]
                             or list(t.deltas.values()))
            med = np.median(arr, axis=0)
            if float(np.max(np.linalg.norm(arr - med, axis=1))) > p.agree_tolerance:
                return None
            delta = med
        if t.kind in _SPATIAL and self._next_to_emitted(t):
            t.emitted = True  # another cluster of a new thing already written: not twice
            self.same_thing += 1
            return None
        t.emitted = True
        return self._event(t, t.kind, delta)

    def _next_to_emitted(self, t: Track) -> bool:
        lo, hi = t.centre - t.size / 2, t.centre + t.size / 2
        g = self.params.same_thing_gap
        for o in self.tracks.values():
            if o is t or not o.emitted or o.person or o.kind not in _SPATIAL:
                continue
            olo, ohi = o.centre - o.size / 2, o.centre + o.size / 2
            if bool(np.all(lo - g <= ohi) and np.all(olo - g <= hi)):
                return True
        return False

    def _event(self, t: Track, kind: EventKind, delta: np.ndarray | None = None
               ) -> ObjectEvent:
        c, s = t.centre, t.size
        return ObjectEvent(
            kind=kind, object_id=t.object_id, name="person" if kind is EventKind.PERSON
            else t.name, parent=t.parent,
            center=(float(c[0]), float(c[1]), float(c[2])),
            size=(float(s[0]), float(s[1]), float(s[2])),
            delta=None if delta is None else (float(delta[0]), float(delta[1]),
                                              float(delta[2])),
            volume=t.volume, confidence=t.confidence, sources=tuple(sorted(t.seen_by)),
            observations=t.observations, first_seen=t.first_seen, last_seen=t.last_seen)

    def _expire(self, now: float) -> None:
        horizon = now - self.params.expire_seconds
        for key in [k for k, t in self.tracks.items()
                    if not t.supporters and t.last_seen < horizon]:
            if not self.tracks[key].emitted:
                self.expired_unconfirmed += 1
            del self.tracks[key]
            for s in self._by_robot.values():
                s.discard(key)

    def restart_new_in(self, parent: str, stamp: float) -> None:
        """Count the new boxes in ``parent`` afresh from ``stamp`` (its nudge was written:
        what was seen of them before may have been its own content, seen off)."""
        for t in self.tracks.values():
            if t.kind is EventKind.EXTRA and t.parent == parent and not t.emitted:
                t.observations, t.first_seen, t.hung = 0, stamp, None

    def forget_object(self, object_id: str) -> None:
        """Drop the tracks about ``object_id`` (after the World Model changed it, the old
        evidence no longer applies)."""
        for key in [k for k, t in self.tracks.items() if t.object_id == object_id]:
            del self.tracks[key]
            for s in self._by_robot.values():
                s.discard(key)
