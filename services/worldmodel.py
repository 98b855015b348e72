"""`worldmodel`: the planner's authoritative World Model, and the robots' replicas.

The service (scope ``worldmodel``):

* loads the model from its store (``store``: SQLite, WAL; recovery after a crash or restart
  with nothing acknowledged lost) or, for a new store, from ``worldmodel_file`` (a scene
  graph JSON document, :mod:`octodiff.common.scene_graph`);
* listens to every robot's ``changes``: per message, the :class:`~octodiff.common.planner.Planner`
  associates the clusters (and the registered rack shifts) with objects, confirms what
  persists and agrees and applies the merge rule; each accepted update is **written to the
  store before it is announced** on ``worldmodel/delta``; one the store cannot take (disk
  full, I/O error) is dropped and the model goes back to the stored revision (metrics
  ``store_errors``, ``updates_dropped``);
* keeps each robot's recent poses (``pose``, :class:`RobotPose`: the last
  ``robot_trail_seconds`` of them) so a cluster another robot's body or trail makes is not
  a change;
* publishes operator :class:`Notification` s on ``worldmodel/notify`` (pallet out of its
  area or missing, rack nudged or missing, obstacle in the aisle, person seen);
* answers ``worldmodel/state`` with the whole state, or, with ``?since=N``, with the
  :class:`WorldModelDelta` of what came after revision N (the state if that is too old).

Duplicates are harmless: a robot's message whose stamp is not newer than the last one taken
from that robot (kept in the store across restarts) is counted and skipped, and events that
would not change the model are rejected by the merge rule.

:class:`WorldModelReplica` is the robot side: subscribe to the deltas, query the state,
apply every delta that continues its revision; on a gap, or every ``poll_period`` (a robot
cut off sees no gap until the next delta), it asks ``since=<its revision>`` -- what it
missed, not the whole model. Until its first sync has come (the planner not up yet, or not
yet discovered by a peer that just joined) it asks every ``retry_period`` instead.
"""

from __future__ import annotations

import threading
import time
from collections import Counter, deque
from typing import Any

import numpy as np
import zenoh
from pydantic import Field

from octodiff.common import keys as K
from octodiff.common.change_messages import ChangeReports
from octodiff.common.codec import DecodeError, decode
from octodiff.common.keys import WorldModelKeys
from octodiff.common.messages import RobotPose
from octodiff.common.planner import Planner, WorldModelParams, notifications_for
from octodiff.common.scene_graph import SceneGraph
from octodiff.common.worldmodel import WorldModel
from octodiff.common.worldmodel_messages import (
    WorldModelDelta,
    WorldModelState,
    WorldModelUpdate,
)
from octodiff.common.worldmodel_store import WorldModelStore
from octodiff.services.base import Service, ServiceSettings

__all__ = ["WorldModelParams", "WorldModelReplica", "WorldModelService",
           "WorldModelSettings", "notifications_for"]  # the first and last from common.planner


class WorldModelSettings(ServiceSettings):
    #: initial model (scene graph JSON) for a new store
    worldmodel_file: str | None = None
    #: SQLite file of the durable model (``None``: memory only, nothing survives a restart)
    store: str | None = None
    #: robots whose changes are taken (``*``: all)
    robots: str = "*"
    #: updates kept in memory for ``since`` queries (and in the store after compaction)
    history: int = Field(100_000, ge=1)
    #: fold old updates into the stored base every this many revisions (0: never)
    compact_every: int = Field(10_000, ge=0)


class WorldModelService(Service[WorldModelSettings, WorldModelParams]):
    name = "worldmodel"
    Settings = WorldModelSettings
    Params = WorldModelParams
    scope_kind = "worldmodel"

    def setup(self) -> None:
        wk = self.keys
        assert isinstance(wk, WorldModelKeys)
        s, p = self.settings, self.params
        self.store = WorldModelStore(s.store) if s.store else None
        if self.store is not None and not self.store.empty():
            wm = self.store.load(history=s.history, move_tolerance=p.move_tolerance)
            self.last_stamp = self.store.robots()
            self.log.info("recovered World Model at revision %d from %s", wm.revision,
                          s.store)
        else:
            graph = SceneGraph.load(s.worldmodel_file)[0] if s.worldmodel_file else SceneGraph()
            wm = WorldModel(graph, fleet=s.fleet, history=s.history,
                            move_tolerance=p.move_tolerance)
            self.last_stamp = {}
            if self.store is not None:
                self.store.initialise(wm)
        wm.fleet = s.fleet
        self.planner = Planner(wm, p)
        self.store_errors = self.updates_dropped = 0
        self._compacted = wm.revision  # revision of the last compaction (or start)
        self.delta_key, self.notify_key = wk.delta, wk.notify
        self.declare_publisher(self.delta_key)
        self.declare_publisher(self.notify_key)
        self.subscribe(f"{K.PREFIX}/{s.fleet}/{s.robots}/changes", ChangeReports,
                       self.on_changes)
        self.poses: dict[str, deque[RobotPose]] = {}
        self.subscribe(f"{K.PREFIX}/{s.fleet}/*/pose", RobotPose, self.on_pose, queue_size=256)
        self.queryable(wk.state, self.on_state)
        self.set_metric("revision", self.wm.revision)

    @property
    def wm(self) -> WorldModel:
        return self.planner.wm

    @property
    def rejected(self) -> Counter[str]:
        return self.planner.rejected

    def on_params(self, old: WorldModelParams, new: WorldModelParams) -> None:
        self.planner.set_params(new)

    def on_pose(self, msg: RobotPose, key: str) -> None:
        trail = self.poses.setdefault(msg.robot, deque(maxlen=1024))
        if trail and msg.stamp <= trail[-1].stamp:
            return
        trail.append(msg)
        while trail and trail[0].stamp < msg.stamp - self.params.robot_trail_seconds:
            trail.popleft()

    def robot_boxes(self, source: str, stamp: float
                    ) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """The other robots' recent boxes around ``stamp`` (sensor time)."""
        out = {}
        horizon = self.params.robot_trail_seconds
        for name, trail in self.poses.items():
            recent = [p.box() for p in trail if name != source
                      and stamp - horizon <= p.stamp <= stamp + 1.0]
            if recent:
                out[name] = (np.array([b[0] for b in recent]), np.array([b[1] for b in recent]))
        return out

    def on_changes(self, msg: ChangeReports, key: str) -> None:
        source = msg.source or K.parse_key(key).scope
        if msg.stamp <= self.last_stamp.get(source, -np.inf):
            self.rejected["duplicate_message"] += 1
            self.set_metric("duplicate_messages", self.rejected["duplicate_message"])
            return
        s = self.settings
        out = self.planner.cycle(source, msg.stamp, msg.changes,
                                 robots=self.robot_boxes(source, msg.stamp), now=time.time(),
                                 persist=self._stored if self.store is not None else None,
                                 shifts=msg.shifts, views=msg.views)
        self.log.debug("%s @%.3f: %d reports -> %s -> %d confirmed", source, msg.stamp,
                       len(msg.changes), [f"{e.kind.value}:{e.object_id}" for e in out.events],
                       len(out.confirmed))
        updates, notes = out.updates, out.notifications
        for u in updates:
            if u.event is not None:
                self.log.info("rev %d: %s", u.revision, u.event.describe())
        self.last_stamp[source] = msg.stamp
        if self.store is not None:
            try:
                self.store.note_robot(source, msg.stamp)
            except Exception as e:  # only the duplicate filter across restarts misses it
                self._count_store_error(e, f"{source}'s stamp not stored", always=False)
        if updates and self.store is not None and s.compact_every > 0 \
                and self.wm.revision - self._compacted >= s.compact_every:
            try:
                self._compacted = self.store.compact(keep=s.history)
            except Exception as e:  # the updates are stored: compaction can wait
                self._count_store_error(e, "compaction failed", always=False)
        if updates:
            self.publish(self.delta_key, WorldModelDelta(
                fleet=self.wm.fleet, from_revision=updates[0].revision - 1,
                to_revision=updates[-1].revision, updates=tuple(updates), stamp=msg.stamp))
        for n in notes:
            self.publish(self.notify_key, n)
        self.set_metric("revision", self.wm.revision)
        self.set_metric("confirmed", len(out.confirmed))
        for reason, n in self.rejected.items():
            self.set_metric(f"rejected_{reason}", n)

    def _stored(self, u: WorldModelUpdate) -> bool:
        """Write ``u`` to the store. If that fails (disk full, I/O error) the planner goes
        back to what a restart would give -- the stored model, fresh confirmation tracks --
        so ``u`` is neither announced nor built on (a later update that did get written
        would leave a hole in the stored revisions, and the next start would fail), and the
        change is confirmed again from the robots' next reports."""
        assert self.store is not None
        try:
            self.store.append(u)
            return True
        except Exception as e:
            self._count_store_error(e, f"update {u.revision} dropped", always=True)
        self.updates_dropped += 1
        self.set_metric("updates_dropped", self.updates_dropped)
        # SQLite rolled the failed commit back (reopening could fail too: it writes)
        wm = self.store.load(history=self.settings.history,
                             move_tolerance=self.params.move_tolerance)
        wm.fleet = self.settings.fleet
        self.planner.reset(wm)
        self.set_metric("revision", self.wm.revision)
        return False

    def _count_store_error(self, e: Exception, what: str, *, always: bool) -> None:
        """Count (metric ``store_errors``) and log; ``always=False``: logged the first time
        only (a robot's stamp fails on every message while the disk is full)."""
        self.store_errors += 1
        self.set_metric("store_errors", self.store_errors)
        if always or self.store_errors == 1:
            self.log.error("World Model store write failed (%s: %s): %s", type(e).__name__,
                           e, what)

    def on_state(self, query: zenoh.Query) -> WorldModelState | WorldModelDelta:
        since = query.parameters.get("since") if query.parameters is not None else None
        if since is not None:
            try:
                rev = int(since)
            except ValueError:
                raise ValueError(f"since={since[:20]!r}: not a revision number") from None
            d = self.wm.since(rev, stamp=time.time())
            if d is not None:
                return d
        return self.wm.state(stamp=time.time())

    def teardown(self) -> None:
        if self.store is not None:
            self.store.close()


class WorldModelReplica:
    """A robot's copy of the World Model over ``session`` (thread-safe to read)::

        rep = WorldModelReplica(session, "site1").start()
        rep.wait_revision(3)
        rep.model.present("box")
    """

    def __init__(self, session: zenoh.Session, fleet: str, *, timeout: float = 3.0,
                 poll_period: float = 5.0, retry_period: float = 0.5,
                 model: WorldModel | None = None) -> None:
        """``model``: a copy kept from before (a robot that was cut off, or restarted with
        its copy on disk): it catches up by ``since`` instead of a full reload.
        ``retry_period``: how often to ask until the first sync came (at most
        ``poll_period``)."""
        self.session = session
        self.keys = WorldModelKeys(fleet)
        self.timeout = timeout
        self.poll_period = poll_period
        self.retry_period = retry_period
        self.model = model if model is not None else WorldModel(fleet=fleet)
        self.resyncs = 0  # gap repairs by since-query
        self.full_syncs = 0
        self.deltas = 0
        self.errors = 0
        self._cond = threading.Condition()
        self._sub: Any = None
        self._synced = model is not None
        self._stop = threading.Event()
        self._poller: threading.Thread | None = None
        self._sync_lock = threading.Lock()

    def start(self) -> WorldModelReplica:
        self._sub = self.session.declare_subscriber(self.keys.delta, self._on_delta)
        self.sync()
        if self.poll_period > 0:
            self._poller = threading.Thread(target=self._poll, daemon=True,
                                            name="worldmodel-replica-poll")
            self._poller.start()
        return self

    def _get(self, selector: str) -> WorldModelState | WorldModelDelta | None:
        for r in self.session.get(selector, timeout=self.timeout):
            if r.ok is None:
                continue
            try:
                msg = decode(r.ok.payload.to_bytes())
            except DecodeError:
                self.errors += 1
                continue
            if isinstance(msg, WorldModelState | WorldModelDelta):
                return msg
            self.errors += 1
        return None

    def sync(self) -> bool:
        """Catch up: what was missed since this replica's revision, or the full state the
        first time (and when the planner no longer has that history). True if it came."""
        with self._sync_lock:
            sel = (f"{self.keys.state}?since={self.model.revision}" if self._synced
                   else self.keys.state)
            msg = self._get(sel)
            if msg is None:
                return False
            with self._cond:
                if isinstance(msg, WorldModelState):
                    if msg.revision >= self.model.revision or not self._synced:
                        self.model.load_state(msg)
                        self.full_syncs += 1
                else:
                    try:
                        self.model.apply_delta(msg)
                    except ValueError:
                        self.errors += 1
                        return False
                self._synced = True
                self._cond.notify_all()
            return True

    @property
    def synced(self) -> bool:
        """Whether the replica has had the planner's state (or started from a kept copy)."""
        with self._cond:
            return self._synced

    def wait_synced(self, timeout: float = 5.0) -> bool:
        with self._cond:
            return self._cond.wait_for(lambda: self._synced, timeout)

    def _poll(self) -> None:
        while not self._stop.wait(self.poll_period if self._synced
                                  else min(self.retry_period, self.poll_period)):
            try:
                self.sync()
            except Exception:  # the session may be closing
                if self._stop.is_set():
                    return

    def _on_delta(self, sample: zenoh.Sample) -> None:
        try:
            d = decode(sample.payload.to_bytes(), WorldModelDelta)
        except DecodeError:
            self.errors += 1
            return
        with self._cond:
            try:
                ok = self.model.apply_delta(d)
            except ValueError:
                ok = False
                self.errors += 1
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
        self._stop.set()
        if self._poller is not None:
            self._poller.join(timeout=self.timeout + 1)
            self._poller = None
        if self._sub is not None:
            self._sub.undeclare()
            self._sub = None
