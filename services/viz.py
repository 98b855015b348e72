"""`viz`: one robot's pipeline (and the World Model) logged to Rerun.

Entity paths (all under ``world``, z up; timeline ``sensor_time``, the stamps of the data):

* ``world/camera`` -- ``Transform3D`` of each :class:`PosedDepth` (``scan/depth``);
  ``world/camera/image`` -- its ``Pinhole`` (the frustum) and, every ``depth_every`` frames,
  the ``DepthImage``;
* ``world/map/occupied`` -- ``Points3D`` at the occupied leaves of a replica kept from
  ``map/delta`` (at most every ``map_period`` s);
* ``world/changes/exceeding`` (hot colours) / ``world/changes/missing`` (cold) --
  ``Boxes3D`` of the latest :class:`ChangeReports` (``changes``);
* ``world/worldmodel/objects`` -- ``Boxes3D`` of the World Model objects (present: green,
  removed: grey), from ``worldmodel/state`` at start and ``worldmodel/delta`` after.

Output: ``save`` (an ``.rrd`` file), ``rerun_connect`` (a viewer's gRPC url, ``rerun``
running elsewhere) or ``rerun_serve`` (this process serves the data on a gRPC port).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import rerun as rr
from pydantic import BaseModel, ConfigDict, Field

from octodiff.common.change_messages import ChangeReports
from octodiff.common.codec import DecodeError, decode
from octodiff.common.keys import RobotKeys, WorldModelKeys
from octodiff.common.map_delta import MapReplica
from octodiff.common.map_messages import MapDelta, PosedDepth
from octodiff.common.worldmodel_messages import WorldModelDelta, WorldModelState
from octodiff.common.worldmodel_min import MinimalWorldModel
from octodiff.services.base import Service, ServiceSettings

__all__ = ["TIMELINE", "VizParams", "VizService", "VizSettings"]

TIMELINE = "sensor_time"
EXCEEDING_COLOUR = (255, 80, 20)
MISSING_COLOUR = (40, 140, 255)


class VizParams(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")

    depth_every: int = Field(5, ge=0, description="log every n-th depth image (0: none)")
    map_period: float = Field(1.0, gt=0)


class VizSettings(ServiceSettings):
    save: str | None = None  # .rrd file
    #: a Rerun viewer's gRPC url (``rerun+http://127.0.0.1:9876/proxy``); ``connect`` is
    #: taken: it is the Zenoh endpoints of every service
    rerun_connect: str | None = None
    rerun_serve: bool = False  # serve the data on a gRPC port from this process
    application_id: str = "octodiff"
    queue_size: int = Field(256, ge=1, le=1_000_000)


def _set_time(rec: rr.RecordingStream, stamp: float) -> None:
    if stamp > 1e8:  # Unix time
        rec.set_time(TIMELINE, timestamp=stamp)
    else:  # simulated seconds from the start of a recording
        rec.set_time(TIMELINE, duration=stamp)


class VizService(Service[VizSettings, VizParams]):
    name = "viz"
    Settings = VizSettings
    Params = VizParams
    scope_kind = "robot"

    def setup(self) -> None:
        rk = self.keys
        assert isinstance(rk, RobotKeys)
        s = self.settings
        self.rec = rr.RecordingStream(s.application_id)
        if s.save:
            Path(s.save).parent.mkdir(parents=True, exist_ok=True)
            self.rec.save(s.save)
        elif s.rerun_connect:
            self.rec.connect_grpc(s.rerun_connect)
        elif s.rerun_serve:
            self.url = self.rec.serve_grpc()
            self.log.info("rerun data served at %s", self.url)
        self.rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        self.frames = 0
        self.replica = MapReplica()
        self.map_dirty = False
        self.map_stamp = 0.0
        self.wm = MinimalWorldModel()
        self.wk = WorldModelKeys(s.fleet)
        self.subscribe(rk.scan_depth, PosedDepth, self.on_depth, queue_size=8)
        self.subscribe(rk.map_delta, MapDelta, self.on_delta)
        self.subscribe(rk.changes, ChangeReports, self.on_changes)
        self.subscribe(self.wk.delta, WorldModelDelta, self.on_wm_delta)
        self.every(self.params.map_period, self.log_map)
        self._query_state()

    # ---- handlers ---------------------------------------------------------------------------

    def on_depth(self, msg: PosedDepth, key: str) -> None:
        rec = self.rec
        _set_time(rec, msg.stamp)
        k = msg.intrinsics
        rec.log("world/camera", rr.Transform3D(translation=msg.pose[:3, 3],
                                               mat3x3=msg.pose[:3, :3]))
        rec.log("world/camera/image", rr.Pinhole(
            image_from_camera=k.matrix(), resolution=[k.width, k.height],
            camera_xyz=rr.ViewCoordinates.RDF, image_plane_distance=0.3))
        n = self.params.depth_every
        if n and self.frames % n == 0:
            rec.log("world/camera/image/depth", rr.DepthImage(msg.depth, meter=msg.depth_scale))
        self.frames += 1

    def on_delta(self, msg: MapDelta, key: str) -> None:
        self.replica.apply(msg)
        self.map_dirty = True
        self.map_stamp = max(self.map_stamp, msg.stamp)

    def log_map(self) -> None:
        if not self.map_dirty:
            return
        self.map_dirty = False
        lv = self.replica.to_leaves()
        occ = lv.log_odds >= 0.0
        _set_time(self.rec, self.map_stamp)
        self.rec.log("world/map/occupied", rr.Points3D(
            lv.centers()[occ], radii=0.5 * lv.sizes()[occ], colors=(170, 170, 170)))
        self.set_metric("occupied_leaves", int(occ.sum()))

    def on_changes(self, msg: ChangeReports, key: str) -> None:
        _set_time(self.rec, msg.stamp)
        for kind, colour in (("exceeding", EXCEEDING_COLOUR), ("missing", MISSING_COLOUR)):
            cs = [c for c in msg.changes if c.kind.value == kind]
            lo = np.array([c.bbox_min for c in cs], dtype=np.float64).reshape(-1, 3)
            hi = np.array([c.bbox_max for c in cs], dtype=np.float64).reshape(-1, 3)
            self.rec.log(f"world/changes/{kind}", rr.Boxes3D(
                mins=lo, sizes=hi - lo, colors=[colour] * len(cs),
                labels=[f"{kind} {c.volume * 1e3:.1f} L" for c in cs]))

    def on_wm_delta(self, msg: WorldModelDelta, key: str) -> None:
        if not self.wm.apply_delta(msg):
            self._query_state()
        self._log_wm(msg.stamp)

    # ---- helpers ----------------------------------------------------------------------------

    def _query_state(self) -> None:
        try:
            replies: list[Any] = list(self.session.get(self.wk.state, timeout=1.0))
        except Exception as e:
            self.log.debug("worldmodel/state: %s", e)
            return
        for r in replies:
            if r.ok is None:
                continue
            try:
                st = decode(r.ok.payload.to_bytes(), WorldModelState)
            except DecodeError:
                continue
            self.wm.load_state(st)
            self._log_wm(st.stamp)
            return

    def _log_wm(self, stamp: float) -> None:
        objs = list(self.wm.objects.values())
        _set_time(self.rec, stamp)
        self.rec.log("world/worldmodel/objects", rr.Boxes3D(
            centers=[o.center for o in objs], sizes=[o.size for o in objs],
            colors=[(60, 200, 90) if o.state == "present" else (120, 120, 120) for o in objs],
            labels=[f"{o.id} ({o.state})" for o in objs]))
        self.set_metric("worldmodel_revision", self.wm.revision)

    def teardown(self) -> None:
        self.log_map()
        self.rec.flush()
        if self.settings.save or self.settings.rerun_connect:
            self.rec.disconnect()
