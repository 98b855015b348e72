"""A minimal World Model: objects as axis-aligned boxes plus a revision counter.

A stand-in for the scene-graph World Model of MISSION row 8 (a later issue): enough to turn
change reports into object-level updates and to keep replicas in step by revision.

* :class:`MinimalWorldModel` -- the authoritative copy (planner side): ``apply_reports``
  matches each :class:`ChangeReport` against the objects and makes :class:`WorldModelUpdate`s:

  - *missing* overlapping a present object (``overlap`` of the report's box inside the
    object's box, grown by ``margin``) -> that object ``removed``;
  - *exceeding* inside a present object -> nothing (already known); inside a removed one ->
    it is back (``added``, same id); inside an object this model added from an earlier
    report -> ``moved`` if its box changed by more than ``tolerance``; else a new object
    ``<source>-obj-<n>`` (kind ``unknown``) with the report's box -> ``added``.

  Each update bumps the revision by one.
* The same class is the replica (robot side): ``load_state`` then ``apply_delta``, which
  refuses a delta that does not start at its revision (a gap: query the state again).
"""

from __future__ import annotations

import json
from collections.abc import Iterable
from pathlib import Path

import numpy as np
import yaml

from octodiff.common.change_messages import WireChangeReport
from octodiff.common.change_report import ChangeKind, ChangeReport
from octodiff.common.worldmodel_messages import (
    WorldModelDelta,
    WorldModelState,
    WorldModelUpdate,
    WorldObject,
)

__all__ = ["MinimalWorldModel", "load_objects"]


def load_objects(path: str | Path) -> list[WorldObject]:
    """Objects from a YAML / JSON file: a list of :class:`WorldObject` mappings, or
    ``{"objects": [...]}``."""
    text = Path(path).read_text(encoding="utf-8")
    data = json.loads(text) if str(path).endswith(".json") else yaml.safe_load(text)
    if isinstance(data, dict):
        data = data.get("objects", [])
    if not isinstance(data, list):
        raise ValueError(f"{path}: expected a list of objects")
    return [WorldObject.model_validate(d) for d in data]


def _overlap_fraction(lo: np.ndarray, hi: np.ndarray, olo: np.ndarray, ohi: np.ndarray
                      ) -> float:
    """Share of box [lo, hi]'s volume inside box [olo, ohi]."""
    inter = np.clip(np.minimum(hi, ohi) - np.maximum(lo, olo), 0.0, None)
    vol = float(np.prod(np.maximum(hi - lo, 1e-9)))
    return float(np.prod(inter)) / vol


class MinimalWorldModel:
    """Objects by id and a revision. ``margin`` (m) grows object boxes when matching,
    ``overlap`` is the share of a report's box that must fall inside an object to match,
    ``tolerance`` (m) is how far an added object's box may change before a ``moved``."""

    def __init__(self, objects: Iterable[WorldObject] = (), *, revision: int = 0,
                 margin: float = 0.05, overlap: float = 0.3, tolerance: float = 0.05,
                 fleet: str = "") -> None:
        self.objects: dict[str, WorldObject] = {o.id: o for o in objects}
        self.revision = revision
        self.margin = margin
        self.overlap = overlap
        self.tolerance = tolerance
        self.fleet = fleet
        self._added: set[str] = set()  # ids this model created from reports
        self._counter = 0

    # ---- planner side ---------------------------------------------------------------------

    def _match(self, r: ChangeReport, states: tuple[str, ...], only: set[str] | None = None
               ) -> WorldObject | None:
        lo, hi = np.asarray(r.bbox_min), np.asarray(r.bbox_max)
        best, best_f = None, 0.0
        for o in self.objects.values():
            if o.state not in states or (only is not None and o.id not in only):
                continue
            olo, ohi = (np.asarray(v) for v in o.box())
            f = _overlap_fraction(lo, hi, olo - self.margin, ohi + self.margin)
            if f >= self.overlap and f > best_f:
                best, best_f = o, f
        return best

    def _commit(self, op: str, obj: WorldObject, r: ChangeReport, stamp: float
                ) -> WorldModelUpdate:
        self.revision += 1
        self.objects[obj.id] = obj
        return WorldModelUpdate.model_validate({
            "revision": self.revision, "op": op, "object": obj,
            "change": WireChangeReport.of(r), "stamp": stamp})

    def apply_reports(self, reports: Iterable[ChangeReport], *, source: str = "",
                      stamp: float = 0.0, min_confidence: float = 0.0
                      ) -> list[WorldModelUpdate]:
        """Updates for ``reports`` (applied to this model, revision bumped per update)."""
        out: list[WorldModelUpdate] = []
        for r in reports:
            if r.confidence < min_confidence:
                continue
            lo, hi = np.asarray(r.bbox_min), np.asarray(r.bbox_max)
            centre = tuple(float(v) for v in (lo + hi) / 2)
            size = tuple(float(v) for v in (hi - lo))
            src = source or r.source or ""
            if r.kind is ChangeKind.MISSING:
                o = self._match(r, ("present",))
                if o is not None:
                    out.append(self._commit("removed", o.model_copy(update={
                        "state": "removed", "source": src or None, "stamp": stamp,
                        "confidence": r.confidence}), r, stamp))
                continue
            if self._match(r, ("present",), None) is not None:
                own = self._match(r, ("present",), self._added)
                if own is not None:
                    moved = max(max(abs(a - b) for a, b in zip(own.center, centre, strict=True)),
                                max(abs(a - b) for a, b in zip(own.size, size, strict=True)))
                    if moved > self.tolerance:
                        out.append(self._commit("moved", own.model_copy(update={
                            "center": centre, "size": size, "stamp": stamp,
                            "confidence": r.confidence}), r, stamp))
                continue
            back = self._match(r, ("removed",))
            if back is not None:
                out.append(self._commit("added", back.model_copy(update={
                    "state": "present", "source": src or None, "stamp": stamp,
                    "confidence": r.confidence}), r, stamp))
                continue
            self._counter += 1
            oid = f"{src or 'change'}-obj-{self._counter}"
            while oid in self.objects:
                self._counter += 1
                oid = f"{src or 'change'}-obj-{self._counter}"
            self._added.add(oid)
            out.append(self._commit("added", WorldObject(
                id=oid, kind="unknown", center=centre, size=size, source=src or None,
                stamp=stamp, confidence=r.confidence), r, stamp))
        return out

    def delta(self, updates: list[WorldModelUpdate], stamp: float = 0.0) -> WorldModelDelta:
        """The delta message of ``updates`` just made by :meth:`apply_reports`."""
        return WorldModelDelta(fleet=self.fleet, from_revision=self.revision - len(updates),
                               to_revision=self.revision, updates=tuple(updates), stamp=stamp)

    def state(self, stamp: float = 0.0) -> WorldModelState:
        return WorldModelState(fleet=self.fleet, revision=self.revision,
                               objects=tuple(self.objects.values()), stamp=stamp)

    # ---- replica side ---------------------------------------------------------------------

    def load_state(self, s: WorldModelState) -> None:
        self.objects = {o.id: o for o in s.objects}
        self.revision = s.revision

    def apply_delta(self, d: WorldModelDelta) -> bool:
        """Apply ``d`` if it starts at this revision (True); an old delta is ignored (True),
        a delta from the future is a gap (False, nothing applied)."""
        if d.to_revision <= self.revision:
            return True
        if d.from_revision != self.revision:
            return False
        for u in d.updates:
            self.objects[u.object.id] = u.object
            self.revision = u.revision
        self.revision = d.to_revision
        return True

    def present(self) -> list[WorldObject]:
        return [o for o in self.objects.values() if o.state == "present"]
