"""`viz`: one robot's pipeline (and the World Model) logged to Rerun, with the project's
blueprint.

Entity tree (all 3D data under ``world``, z up; timeline ``sensor_time``, the stamps of the
data: a duration for simulated / replayed seconds, a timestamp for Unix time):

* ``world`` -- ``ViewCoordinates`` (right-handed, z up), static;
* ``world/background`` -- ``Points3D`` of a merged cloud of the scene (``background``: a PLY /
  PCD file, e.g. from ``octodiff merge``), static, at most ``background_max_points`` points;
* ``world/camera`` -- ``Transform3D`` of each :class:`PosedDepth` (``scan/depth``);
  ``world/camera/image`` -- its ``Pinhole`` (the frustum) and, every ``depth_every`` frames,
  ``world/camera/image/depth``, the ``DepthImage``;
* ``world/map/occupied`` -- ``Points3D`` at the occupied leaves of a replica kept from
  ``map/delta`` (at most every ``map_period`` s);
* ``world/regions/free`` (green) / ``world/regions/occupied`` (red) -- ``Boxes3D`` of the
  regions the comparator uses in mode 2 (read from its ``params/<comparator>`` queryable every
  ``regions_period`` s; logged again only when they change);
* ``world/changes/exceeding`` (hot colours) / ``world/changes/missing`` (cold) --
  ``Boxes3D`` of the latest :class:`ChangeReports` (``changes``);
* ``world/worldmodel/objects`` -- ``Boxes3D`` of the World Model objects (present: green,
  removed: grey), from ``worldmodel/state`` at start and ``worldmodel/delta`` after;
* ``log/changes`` -- ``TextLog``: one line when a change appears (WARN) or is gone (INFO);
* ``counters/frames``, ``counters/occupied_leaves``, ``counters/changes/exceeding``,
  ``counters/changes/missing``, ``counters/worldmodel_revision`` -- ``Scalars``.

:func:`blueprint` lays them out: the 3D world view beside a column with the camera's depth
image, the change log and the counters. It goes with the data as the default blueprint.

Output (one of): ``save`` (an ``.rrd`` file), ``rerun_connect`` (the gRPC url of a viewer or
server running elsewhere, ``rerun+http://127.0.0.1:9876/proxy``) or ``rerun_serve`` (this
process serves the data on gRPC port ``rerun_grpc_port`` and, unless ``rerun_web_port`` is
negative, a web viewer on ``rerun_web_port``; open it at ``http://HOST:WEB/?url=GRPC_URL``).
From the command line: ``octodiff run viz --robot R --set save=run.rrd`` (or
``--set rerun_serve=true``, ``--set rerun_connect=URL``).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import rerun as rr
import rerun.blueprint as rrb
from pydantic import BaseModel, ConfigDict, Field, model_validator

from octodiff.common import keys as K
from octodiff.common.change_messages import ChangeReports, WireChangeReport
from octodiff.common.codec import DecodeError, decode
from octodiff.common.keys import RobotKeys, WorldModelKeys
from octodiff.common.map_delta import MapReplica
from octodiff.common.map_messages import MapDelta, PosedDepth
from octodiff.common.regions import Expect, RegionModel
from octodiff.common.worldmodel import WorldModel
from octodiff.common.worldmodel_messages import WorldModelDelta, WorldModelState
from octodiff.services.base import ParamState, Service, ServiceSettings

__all__ = ["APPLICATION_ID", "ENTITIES", "TIMELINE", "VizParams", "VizService", "VizSettings",
           "blueprint"]

APPLICATION_ID = "octodiff"
TIMELINE = "sensor_time"
EXCEEDING_COLOUR = (255, 80, 20)
MISSING_COLOUR = (40, 140, 255)
FREE_REGION_COLOUR = (40, 200, 60)
OCCUPIED_REGION_COLOUR = (220, 40, 40)
#: Every entity path the service logs (see the module docstring).
ENTITIES = (
    "world", "world/background", "world/camera", "world/camera/image",
    "world/camera/image/depth", "world/map/occupied", "world/regions/free",
    "world/regions/occupied", "world/changes/exceeding", "world/changes/missing",
    "world/worldmodel/objects", "log/changes", "counters/frames", "counters/occupied_leaves",
    "counters/changes/exceeding", "counters/changes/missing", "counters/worldmodel_revision",
)


def blueprint() -> rrb.Blueprint:
    """The project's layout: the world in 3D (background, map, regions, changes, World Model,
    camera frustum) beside the depth image, the change log and the counters."""
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial3DView(name="World", origin="world"),
            rrb.Vertical(
                rrb.Spatial2DView(name="Camera", origin="world/camera/image"),
                rrb.TextLogView(name="Changes", origin="log"),
                rrb.TimeSeriesView(name="Counters", origin="counters"),
            ),
            column_shares=[3, 2],
        ),
        collapse_panels=False,
    )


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
    rerun_grpc_port: int = Field(9876, ge=1, le=65535)
    #: the web viewer's HTTP port with ``rerun_serve`` (-1: no web viewer)
    rerun_web_port: int = Field(9090, ge=-1, le=65535)
    application_id: str = APPLICATION_ID
    queue_size: int = Field(256, ge=1, le=1_000_000)
    #: a merged cloud of the scene (PLY / PCD) logged once as the static background
    background: str | None = None
    background_max_points: int = Field(300_000, ge=1)
    #: the comparator instance whose regions (mode 2) are shown ("": none)
    comparator: str = "comparator"
    regions_period: float = Field(2.0, gt=0)

    @model_validator(mode="after")
    def _one_output(self) -> VizSettings:
        given = [n for n, v in (("save", self.save), ("rerun_connect", self.rerun_connect),
                                ("rerun_serve", self.rerun_serve)) if v]
        if len(given) > 1:
            raise ValueError(f"set one output of save, rerun_connect, rerun_serve; got "
                             f"{', '.join(given)}")
        return self


#: World Model nodes drawn as boxes (racks' parts and the floor would only clutter the view)
WM_OBJECT_NAMES = ("box", "pallet", "obstacle", "rack")


def _set_time(rec: rr.RecordingStream, stamp: float) -> None:
    if stamp > 1e8:  # Unix time
        rec.set_time(TIMELINE, timestamp=stamp)
    else:  # simulated seconds from the start of a recording
        rec.set_time(TIMELINE, duration=stamp)


def _change_tag(c: WireChangeReport) -> tuple[str, tuple[float, ...]]:
    # the same change in consecutive cycles: same kind, centre within a few cm
    return c.kind.value, tuple(round(v, 1) for v in c.center)


def _describe(c: WireChangeReport) -> str:
    where = ", ".join(f"{v:+.2f}" for v in c.center)
    region = f" region {c.region}" if c.region is not None else ""
    return (f"{c.kind.value} {c.volume * 1e3:.1f} L at ({where}) m{region}, "
            f"confidence {c.confidence:.2f}")


def _subsample(points: npt.NDArray[Any], limit: int) -> npt.NDArray[np.intp]:
    """Indices of at most ``limit`` evenly spread points (a stride: deterministic)."""
    n = points.shape[0]
    if n <= limit:
        return np.arange(n)
    return np.linspace(0, n - 1, limit).astype(np.intp)


def load_background(path: str, limit: int) -> rr.Points3D:
    """A PLY / PCD cloud as ``Points3D`` (finite points only, at most ``limit``)."""
    from octodiff.common.cloud_io import read_cloud

    scan = read_cloud(path)
    pts = np.asarray(scan.points)
    ok = np.isfinite(pts).all(axis=1)
    idx = np.flatnonzero(ok)
    idx = idx[_subsample(idx, limit)]
    colors = None if scan.colors is None else np.asarray(scan.colors)[idx]
    return rr.Points3D(pts[idx], colors=colors if colors is not None else (150, 150, 150),
                       radii=0.005)


class VizService(Service[VizSettings, VizParams]):
    name = "viz"
    Settings = VizSettings
    Params = VizParams
    scope_kind = "robot"

    def setup(self) -> None:
        rk = self.keys
        assert isinstance(rk, RobotKeys)
        s = self.settings
        bp = blueprint()
        self.url: str | None = None
        # load the background before opening any sink: a bad file fails the start cleanly
        background = load_background(s.background, s.background_max_points) \
            if s.background else None
        self.rec = rr.RecordingStream(s.application_id)
        if s.save:
            Path(s.save).parent.mkdir(parents=True, exist_ok=True)
            self.rec.save(s.save, default_blueprint=bp)
        elif s.rerun_connect:
            self.rec.connect_grpc(s.rerun_connect, default_blueprint=bp)
        elif s.rerun_serve:
            self.url = self.rec.serve_grpc(grpc_port=s.rerun_grpc_port, default_blueprint=bp)
            self.log.info("rerun data served at %s", self.url)
            if s.rerun_web_port >= 0:
                rr.serve_web_viewer(web_port=s.rerun_web_port, open_browser=False,
                                    connect_to=self.url)
                self.log.info("rerun web viewer on port %d (?url=%s)", s.rerun_web_port,
                              self.url)
        self.rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        if background is not None:
            self.rec.log("world/background", background, static=True)
        self.frames = 0
        self.replica = MapReplica()
        self.map_dirty = False
        self.map_stamp = 0.0
        self.stamp: float | None = None  # newest sensor time seen
        self.shown: dict[tuple[str, tuple[float, ...]], str] = {}
        self.regions_dump: Any = None  # last regions logged (JSON form)
        self.regions_pending: RegionModel | None = None
        self.wm = WorldModel()
        self.wk = WorldModelKeys(s.fleet)
        self.subscribe(rk.scan_depth, PosedDepth, self.on_depth, queue_size=8)
        self.subscribe(rk.map_delta, MapDelta, self.on_delta)
        self.subscribe(rk.changes, ChangeReports, self.on_changes)
        self.subscribe(self.wk.delta, WorldModelDelta, self.on_wm_delta)
        self.every(self.params.map_period, self.log_map)
        if s.comparator:
            self.regions_key = K.key(s.fleet, rk.robot, "params", s.comparator)
            self.every(s.regions_period, self.poll_regions)
            self.poll_regions()
        self._query_state()

    # ---- handlers ---------------------------------------------------------------------------

    def _at(self, stamp: float, sensor: bool = True) -> None:
        """Set the time of what is logged next; regions waiting for a first stamp go out.

        One timeline has one type, so the first sensor stamp decides (Unix time or seconds of
        a simulated run). What has no sensor time (``sensor=False``: the World Model's
        stamps are the planner's wall clock), no stamp (0) or a stamp of the other kind is
        shown at the newest sensor time instead."""
        unix = stamp > 1e8
        if not sensor or stamp <= 0 or (self.stamp is not None and unix != (self.stamp > 1e8)):
            if self.stamp is None:
                return  # nothing to place it at yet: it goes on log_time only
            stamp = self.stamp
        self.stamp = stamp if self.stamp is None else max(self.stamp, stamp)
        _set_time(self.rec, stamp)
        if self.regions_pending is not None:
            pending, self.regions_pending = self.regions_pending, None
            self._log_regions(pending)
            _set_time(self.rec, stamp)

    def on_depth(self, msg: PosedDepth, key: str) -> None:
        rec = self.rec
        self._at(msg.stamp)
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
        rec.log("counters/frames", rr.Scalars(self.frames))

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
        self._at(self.map_stamp)
        self.rec.log("world/map/occupied", rr.Points3D(
            lv.centers()[occ], radii=0.5 * lv.sizes()[occ], colors=(170, 170, 170)))
        n = int(occ.sum())
        self.rec.log("counters/occupied_leaves", rr.Scalars(n))
        self.set_metric("occupied_leaves", n)

    def on_changes(self, msg: ChangeReports, key: str) -> None:
        self._at(msg.stamp)
        for kind, colour in (("exceeding", EXCEEDING_COLOUR), ("missing", MISSING_COLOUR)):
            cs = [c for c in msg.changes if c.kind.value == kind]
            lo = np.array([c.bbox_min for c in cs], dtype=np.float64).reshape(-1, 3)
            hi = np.array([c.bbox_max for c in cs], dtype=np.float64).reshape(-1, 3)
            self.rec.log(f"world/changes/{kind}", rr.Boxes3D(
                mins=lo, sizes=hi - lo, colors=[colour] * len(cs),
                labels=[f"{kind} {c.volume * 1e3:.1f} L" for c in cs]))
            self.rec.log(f"counters/changes/{kind}", rr.Scalars(len(cs)))
        # the clusterer sends every cycle's complete list: log only what appeared or went
        now = {_change_tag(c): _describe(c) for c in msg.changes}
        for tag, text in now.items():
            if tag not in self.shown:
                self.rec.log("log/changes", rr.TextLog(text, level=rr.TextLogLevel.WARN))
        for tag, text in self.shown.items():
            if tag not in now:
                self.rec.log("log/changes", rr.TextLog("gone: " + text,
                                                       level=rr.TextLogLevel.INFO))
        self.shown = now

    def on_wm_delta(self, msg: WorldModelDelta, key: str) -> None:
        try:
            ok = self.wm.apply_delta(msg)
        except ValueError:  # does not fit the model we hold: start over from the state
            ok = False
        if not ok:
            self._query_state()
        self._log_wm(msg.stamp)

    def poll_regions(self) -> None:
        """Read the comparator's regions (its params queryable); log them if they changed."""
        try:
            replies: list[Any] = list(self.session.get(self.regions_key, timeout=1.0))
        except Exception as e:  # zenoh.ZError
            self.log.debug("%s: %s", self.regions_key, e)
            return
        for r in replies:
            if r.ok is None:
                continue
            try:
                st = decode(r.ok.payload.to_bytes(), ParamState,
                            max_bytes=self.settings.max_message_bytes)
            except DecodeError as e:
                self.log.debug("bad ParamState on %s: %s", self.regions_key, e)
                continue
            raw = st.values.get("regions")
            if raw is None or raw == self.regions_dump:
                return  # mode 1, or nothing new
            try:
                model = RegionModel.model_validate(raw)
            except ValueError as e:
                self.log.warning("comparator regions not understood: %s", e)
                return
            self.regions_dump = raw
            if self.stamp is None:
                self.regions_pending = model  # no sensor time yet to put them at
            else:
                self._log_regions(model)
            return

    # ---- helpers ----------------------------------------------------------------------------

    def _log_regions(self, model: RegionModel) -> None:
        assert self.stamp is not None
        _set_time(self.rec, self.stamp)
        for expect, colour in ((Expect.FREE, FREE_REGION_COLOUR),
                               (Expect.OCCUPIED, OCCUPIED_REGION_COLOUR)):
            rs = [r for r in model.regions if r.expect is expect]
            rot = [rr.RotationAxisAngle(axis=(0.0, 0.0, 1.0), radians=r.yaw) for r in rs]
            self.rec.log(f"world/regions/{expect.value}", rr.Boxes3D(
                centers=np.array([r.center for r in rs], dtype=np.float64).reshape(-1, 3),
                sizes=np.array([r.size for r in rs], dtype=np.float64).reshape(-1, 3),
                rotation_axis_angles=rot, colors=[colour] * len(rs),
                labels=[str(r.id) for r in rs]))
        self.set_metric("regions", len(model.regions))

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
        g = self.wm.graph
        ids, lo, hi = g.world_boxes(n.id for n in g if n.name in WM_OBJECT_NAMES)
        # the World Model's stamps are the planner's clock: shown at the newest sensor time
        self._at(stamp, sensor=False)
        self.rec.log("world/worldmodel/objects", rr.Boxes3D(
            centers=(lo + hi) / 2, sizes=hi - lo,
            colors=[(60, 200, 90) if g[i].state == "present" else (120, 120, 120)
                    for i in ids],
            labels=[f"{i} ({g[i].state})" for i in ids]))
        self.rec.log("counters/worldmodel_revision", rr.Scalars(self.wm.revision))
        self.set_metric("worldmodel_revision", self.wm.revision)

    def teardown(self) -> None:
        self.log_map()
        self.rec.flush()
        self.rec.disconnect()  # closes the file / connection, stops a gRPC server
