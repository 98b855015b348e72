"""`worldmodel`: the planner's authoritative (minimal) World Model, and robots' replicas.

The service (scope ``worldmodel``) holds a :class:`MinimalWorldModel` (initial objects from
``objects_file``: YAML/JSON list of :class:`WorldObject`), listens to every robot's
``changes`` (``octodiff/<fleet>/*/changes``), turns each :class:`ChangeReports` into
:class:`WorldModelUpdate` s (object added / removed / moved, one revision each), publishes
them as one :class:`WorldModelDelta` on ``worldmodel/delta`` and answers
``worldmodel/state`` with the whole :class:`WorldModelState`.

:class:`WorldModelReplica` is the robot side: it subscribes to the deltas first, then queries
the state, and applies every delta that follows its revision; a delta that skips revisions
(a lost one) triggers a new state query (``resyncs`` counts them).
"""

from __future__ import annotations

import threading
from typing import Any

import zenoh
from pydantic import BaseModel, ConfigDict, Field

from octodiff.common import keys as K
from octodiff.common.change_messages import ChangeReports
from octodiff.common.codec import DecodeError, decode
from octodiff.common.keys import WorldModelKeys
from octodiff.common.worldmodel_messages import WorldModelDelta, WorldModelState
from octodiff.common.worldmodel_min import MinimalWorldModel, load_objects
from octodiff.services.base import Service, ServiceSettings

__all__ = ["WorldModelParams", "WorldModelReplica", "WorldModelService",
           "WorldModelSettings"]


class WorldModelParams(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")

    min_confidence: float = Field(0.0, ge=0.0, le=1.0)
    margin: float = Field(0.05, ge=0.0)
    overlap: float = Field(0.3, gt=0.0, le=1.0)
    tolerance: float = Field(0.05, ge=0.0)


class WorldModelSettings(ServiceSettings):
    objects_file: str | None = None
    #: robots whose changes are taken (``*``: all)
    robots: str = "*"


class WorldModelService(Service[WorldModelSettings, WorldModelParams]):
    name = "worldmodel"
    Settings = WorldModelSettings
    Params = WorldModelParams
    scope_kind = "worldmodel"

    def setup(self) -> None:
        wk = self.keys
        assert isinstance(wk, WorldModelKeys)
        s, p = self.settings, self.params
        objs = load_objects(s.objects_file) if s.objects_file else []
        self.wm = MinimalWorldModel(objs, margin=p.margin, overlap=p.overlap,
                                    tolerance=p.tolerance, fleet=s.fleet)
        self.delta_key = wk.delta
        self.declare_publisher(self.delta_key)
        sel = f"{K.PREFIX}/{s.fleet}/{s.robots}/changes"
        self.subscribe(sel, ChangeReports, self.on_changes)
        self.queryable(wk.state, self.on_state)

    def on_params(self, old: WorldModelParams, new: WorldModelParams) -> None:
        self.wm.margin, self.wm.overlap, self.wm.tolerance = new.margin, new.overlap, \
            new.tolerance

    def on_changes(self, msg: ChangeReports, key: str) -> None:
        source = msg.source or K.parse_key(key).scope
        ups = self.wm.apply_reports(msg.changes, source=source, stamp=msg.stamp,
                                    min_confidence=self.params.min_confidence)
        if ups:
            self.publish(self.delta_key, self.wm.delta(ups, stamp=msg.stamp))
            for u in ups:
                self.log.info("rev %d: %s %s", u.revision, u.op, u.object.id)
        self.set_metric("revision", self.wm.revision)

    def on_state(self, query: zenoh.Query) -> WorldModelState:
        return self.wm.state()


class WorldModelReplica:
    """A robot's copy of the World Model over ``session`` (thread-safe to read)::

        rep = WorldModelReplica(session, "site1").start()
        rep.wait_revision(3)
        rep.model.present()
    """

    def __init__(self, session: zenoh.Session, fleet: str, *, timeout: float = 3.0) -> None:
        self.session = session
        self.keys = WorldModelKeys(fleet)
        self.timeout = timeout
        self.model = MinimalWorldModel(fleet=fleet)
        self.resyncs = 0
        self.deltas = 0
        self.errors = 0
        self._cond = threading.Condition()
        self._sub: Any = None
        self._synced = False

    def start(self) -> WorldModelReplica:
        self._sub = self.session.declare_subscriber(self.keys.delta, self._on_delta)
        self.sync()
        return self

    def sync(self) -> bool:
        """Query the full state; True if it came."""
        for r in self.session.get(self.keys.state, timeout=self.timeout):
            if r.ok is None:
                continue
            try:
                st = decode(r.ok.payload.to_bytes(), WorldModelState)
            except DecodeError:
                self.errors += 1
                continue
            with self._cond:
                if st.revision >= self.model.revision or not self._synced:
                    self.model.load_state(st)
                self._synced = True
                self._cond.notify_all()
            return True
        return False

    def _on_delta(self, sample: zenoh.Sample) -> None:
        try:
            d = decode(sample.payload.to_bytes(), WorldModelDelta)
        except DecodeError:
            self.errors += 1
            return
        with self._cond:
            ok = self.model.apply_delta(d)
            self.deltas += 1
            self._cond.notify_all()
        if not ok:
            self.resyncs += 1
            threading.Thread(target=self.sync, daemon=True).start()

    @property
    def revision(self) -> int:
        with self._cond:
            return self.model.revision

    def wait_revision(self, revision: int, timeout: float = 5.0) -> bool:
        with self._cond:
            return self._cond.wait_for(lambda: self.model.revision >= revision, timeout)

    def close(self) -> None:
        if self._sub is not None:
            self._sub.undeclare()
            self._sub = None
