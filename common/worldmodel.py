"""The World Model: a scene graph with revisions, as the planner holds it and robots copy it.

:class:`WorldModel` plays both roles:

* **Authority** (planner): :meth:`accept` turns a confirmed :class:`ObjectEvent` into node
  changes, gives them the next revision and returns the :class:`WorldModelUpdate` (the caller
  persists it, then announces it). Updates are partial: only the nodes that changed.
* **Replica** (robot): :meth:`load_state` once, then :meth:`apply_delta` for every delta; a
  delta that does not continue the replica's revision is a gap (nothing applied, the caller
  asks for :meth:`since` its revision).

Merge rule (deterministic; the same events in the same order give the same model on every
machine, and the service orders each batch by ``(last_seen, sources, kind, object_id)``):

1. An event is about one object (``object_id``) or about a new one (``None``).
2. **Stale evidence loses**: an event whose newest evidence (``last_seen``) is older than the
   object's last change (``node.stamp``) is rejected, so a late report never undoes a newer
   update, whatever order the network delivered them in.
3. **Idempotent**: an event that would not change the node (missing when already removed,
   returned when present, a move below ``move_tolerance``) is rejected as a duplicate, so a
   report delivered twice, or seen by two robots, makes one update.
4. Otherwise the event wins and the node's ``stamp`` becomes its ``last_seen``.

Revisions increase by one per accepted update; :meth:`since` answers from a bounded history
of recent updates (older gaps get the full state).
"""

from __future__ import annotations

from collections import deque
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

from octodiff.common.frames import matrix_to_rpy
from octodiff.common.scene_graph import BoundingVolume, SceneGraph, SceneNode, box_polyline
from octodiff.common.worldmodel_messages import (
    EventKind,
    ObjectEvent,
    WorldModelDelta,
    WorldModelState,
    WorldModelUpdate,
)

__all__ = ["Rejection", "WorldModel"]


@dataclass(frozen=True)
class Rejection:
    """Why :meth:`WorldModel.accept` did not take an event."""

    reason: str  # stale | duplicate | unknown_object | not_writing | invalid
    detail: str


class WorldModel:
    """A scene graph at a revision, with a bounded history of updates."""

    def __init__(self, graph: SceneGraph | None = None, *, revision: int = 0,
                 fleet: str = "", history: int = 100_000, move_tolerance: float = 0.02
                 ) -> None:
        self.graph = graph if graph is not None else SceneGraph()
        self.revision = revision
        self.fleet = fleet
        self.move_tolerance = move_tolerance
        self._history: deque[WorldModelUpdate] = deque(maxlen=max(1, history))
        self._new_ids = 0

    # ---- views ----------------------------------------------------------------------------

    def state(self, stamp: float = 0.0) -> WorldModelState:
        return WorldModelState(fleet=self.fleet, frame=self.graph.frame,
                               revision=self.revision, nodes=tuple(self.graph), stamp=stamp)

    def since(self, revision: int, stamp: float = 0.0) -> WorldModelDelta | None:
        """The updates after ``revision`` (None when the history no longer reaches back that
        far, or ``revision`` is in the future: ask for the state instead)."""
        if revision > self.revision or revision < 0:
            return None
        if revision == self.revision:
            return WorldModelDelta(fleet=self.fleet, from_revision=revision,
                                   to_revision=revision, stamp=stamp)
        if not self._history or self._history[0].revision > revision + 1:
            return None
        ups = tuple(u for u in self._history if u.revision > revision)
        return WorldModelDelta(fleet=self.fleet, from_revision=revision,
                               to_revision=self.revision, updates=ups, stamp=stamp)

    def recent(self) -> list[WorldModelUpdate]:
        """The updates in the history (applied by this instance, oldest first)."""
        return list(self._history)

    def present(self, *names: str) -> list[SceneNode]:
        return [n for n in self.graph if n.state == "present" and (not names or n.name in names)]

    # ---- authority ------------------------------------------------------------------------

    def check(self, event: ObjectEvent) -> Rejection | None:
        """Why ``event`` would be rejected now (None: it would be accepted)."""
        return self._plan(event)[0]

    def accept(self, event: ObjectEvent, *, stamp: float = 0.0
               ) -> WorldModelUpdate | Rejection:
        """Apply ``event`` (see the merge rule); the update made, or why not."""
        rej, nodes = self._plan(event)
        if rej is not None:
            return rej
        upd = WorldModelUpdate(revision=self.revision + 1, event=event, stamp=stamp,
                               nodes=tuple(n.model_copy(update={"revision": self.revision + 1})
                                           for n in nodes))
        self.apply_update(upd)
        return upd

    def edit(self, nodes: Iterable[SceneNode], *, stamp: float = 0.0) -> WorldModelUpdate:
        """An operator's edit: ``nodes`` written as given (validated against the tree)."""
        trial = self.graph.copy()
        ns = tuple(n.model_copy(update={"revision": self.revision + 1}) for n in nodes)
        for n in ns:
            trial.put(n)
        upd = WorldModelUpdate(revision=self.revision + 1, nodes=ns, stamp=stamp)
        self.apply_update(upd)
        return upd

    def _plan(self, e: ObjectEvent) -> tuple[Rejection | None, list[SceneNode]]:
        if e.kind in (EventKind.PERSON, EventKind.ROBOT):
            return Rejection("not_writing", f"{e.kind.value} events are not written"), []
        src = ",".join(e.sources) or None
        meta = {"stamp": e.last_seen, "source": src}
        if e.kind in (EventKind.EXTRA, EventKind.OBSTACLE):
            return None, [self._new_node(e)]
        if e.object_id is None or e.object_id not in self.graph:
            return Rejection("unknown_object", f"no node {e.object_id!r}"), []
        n = self.graph[e.object_id]
        if e.last_seen < n.stamp:
            return Rejection("stale", f"evidence at {e.last_seen:.3f} is older than the last "
                             f"change of {n.id} at {n.stamp:.3f}"), []
        if e.kind is EventKind.MISSING:
            if n.state == "removed":
                return Rejection("duplicate", f"{n.id} is already removed"), []
            # the object and everything it carries are gone
            return None, [self.graph[i].model_copy(update={"state": "removed", **meta})
                          for i in self.graph.subtree(n.id)
                          if self.graph[i].state == "present"]
        if e.kind is EventKind.RETURNED:
            if n.state == "present":
                return Rejection("duplicate", f"{n.id} is already present"), []
            return None, [n.model_copy(update={"state": "present", **meta})]
        if e.kind in (EventKind.EMPTIED, EventKind.FILLED):
            fill = 0.0 if e.kind is EventKind.EMPTIED else 1.0
            old = n.properties.get("fill", 1.0)
            if isinstance(old, int | float) and abs(float(old) - fill) < 1e-6:
                return Rejection("duplicate", f"{n.id} fill is already {fill:g}"), []
            return None, [n.model_copy(update={"properties": {**n.properties, "fill": fill},
                                               **meta})]
        if e.kind is EventKind.MOVED:
            if e.delta is None:
                return Rejection("invalid", "a move needs a delta"), []
            d = np.asarray(e.delta, np.float64)
            if float(np.linalg.norm(d)) < self.move_tolerance:
                return Rejection("duplicate", f"{n.id} move below tolerance"), []
            # the world displacement in the parent's frame moves the node's origin
            r = (self.graph.world_matrix(n.parent)[:3, :3] if n.parent is not None
                 else np.eye(3))
            local = np.asarray(n.origin.xyz) + r.T @ d
            origin = n.origin.model_copy(update={"xyz": tuple(float(v) for v in local)})
            return None, [n.model_copy(update={"origin": origin, "state": "present", **meta})]
        return Rejection("invalid", f"unhandled event kind {e.kind.value}"), []

    def _new_node(self, e: ObjectEvent) -> SceneNode:
        """A world-axis-aligned node of the event's size at its centre, under its parent."""
        parent = e.parent if e.parent is not None and e.parent in self.graph else None
        self._new_ids += 1
        base = f"{parent}/" if parent else ""
        nid = f"{base}{e.name}-r{self.revision + 1}"
        while nid in self.graph:
            self._new_ids += 1
            nid = f"{base}{e.name}-r{self.revision + 1}-{self._new_ids}"
        c = np.asarray(e.center, np.float64)
        if parent is not None:
            m = self.graph.world_matrix(parent)
            xyz = m[:3, :3].T @ (c - m[:3, 3])
            rpy = matrix_to_rpy(m[:3, :3].T)
        else:
            xyz, rpy = c, np.zeros(3)
        sx, sy, sz = (max(float(v), 1e-3) for v in e.size)
        return SceneNode(
            id=nid, name=e.name, parent=parent,
            origin={"xyz": tuple(float(v) for v in xyz), "rpy": tuple(float(v) for v in rpy)},
            bounding_volume=BoundingVolume(polyline=box_polyline(sx, sy), height=sz),
            stamp=e.last_seen, source=",".join(e.sources) or None)

    # ---- both roles -----------------------------------------------------------------------

    def apply_update(self, u: WorldModelUpdate) -> None:
        """Write ``u``'s nodes (parents first) and take its revision. The nodes are checked
        against a copy first: an update that does not fit the tree changes nothing."""
        if u.revision != self.revision + 1:
            raise ValueError(f"update {u.revision} does not follow revision {self.revision}")
        trial = self.graph.copy()
        pending = list(u.nodes)
        while pending:  # parents before children, whatever order the update lists them in
            ready: list[SceneNode] = []
            rest: list[SceneNode] = []
            for n in pending:
                (rest if n.parent is not None and n.parent not in trial else ready).append(n)
            if not ready:
                missing = sorted({str(n.parent) for n in rest})
                raise ValueError(f"update {u.revision}: unknown parents {missing[:3]}")
            for n in ready:
                trial.put(n)
            pending = rest
        self.graph = trial
        self.revision = u.revision
        self._history.append(u)
        if u.event is not None and u.event.object_id is None:
            self._new_ids += 1

    def load_state(self, s: WorldModelState) -> None:
        self.graph = SceneGraph(s.nodes, frame=s.frame)
        self.revision = s.revision
        self._history.clear()

    def apply_delta(self, d: WorldModelDelta) -> bool:
        """Apply ``d`` if it reaches this revision (True; an old one is ignored, True);
        a delta starting after this revision is a gap (False, nothing applied)."""
        if d.to_revision <= self.revision:
            return True
        if d.from_revision > self.revision:
            return False
        for u in d.updates:
            if u.revision <= self.revision:
                continue
            self.apply_update(u)
        return True

