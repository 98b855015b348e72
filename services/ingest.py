"""`ingest`: camera frames + transforms in, posed scans for the mapper out.

Subscribes ``camera/depth`` (:class:`DepthImage`), ``cloud`` (:class:`PointCloud` in a sensor
frame) and ``tf`` (:class:`TFMessage`), keeps a :class:`FrameTree` (time-stamped, chained,
interpolated; static edges from ``static`` batches) and, for each frame whose sensor pose in
``world_frame`` is known at its stamp:

* a depth image -> :class:`PosedDepth` on ``scan/depth``: the image as it came (optionally
  subsampled by ``stride``, intrinsics scaled to match) plus the world-from-camera pose;
* a point cloud -> a world-frame :class:`PointCloud` on ``scan/cloud`` (NaN/Inf rows removed,
  optionally every ``stride``-th point, ``sensor_origin`` = the sensor position).

A frame whose pose cannot be looked up yet (its transforms have not arrived: the framework
serves the ``tf`` and camera queues round-robin, so a frame may come before its transform) waits
in a small pending queue (``pending_frames``) and is retried on every ``tf`` message, like a
tf2 message filter. One still without a pose after ``pending_timeout`` seconds (or pushed out
of the queue, or older than the buffered transforms) is counted (metric
``skipped_no_pose``) and skipped. A dynamic sample for an edge that is already static is
ignored (counted as ``tf_rejected``).

Every ``pose_period`` seconds of sensor time it also publishes the robot's base pose
(``world_frame -> base_frame`` at the newest ``tf`` stamp) as a :class:`RobotPose` on
``pose``, which the planner uses to tell this robot's body from a change seen by others.

Why :class:`PosedDepth` rather than a world cloud for depth cameras: at 30 fps a VGA frame is
0.6 MB as a depth image but 3.7 MB as a float32 cloud, the back-projection is cheaper done
once in the mapper than encoded, sent and decoded, and the mapper's fast mode
(``insert_depth_image(fast=True)``) needs the organised pixel grid that a cloud of the finite
points loses. Consumers that want points call :meth:`PosedDepth.world_points`.
"""

from __future__ import annotations

import time
from collections import deque
from pathlib import Path

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from octodiff.common.calibration import load_calibration
from octodiff.common.camera import Intrinsics, transform_points
from octodiff.common.frames import FrameTree, FrameTreeError
from octodiff.common.keys import RobotKeys
from octodiff.common.map_messages import PosedDepth
from octodiff.common.messages import DepthImage, PointCloud, RobotPose, TFMessage
from octodiff.services.base import Service, ServiceSettings

__all__ = ["IngestParams", "IngestService", "IngestSettings", "subsample_depth"]


class IngestParams(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")

    #: keep every ``stride``-th pixel (depth) / point (cloud) in each direction; 1 = all
    stride: int = Field(1, ge=1, le=16)
    #: drop depth beyond this many metres before publishing (0: keep all)
    max_depth: float = Field(0.0, ge=0.0)


class IngestSettings(ServiceSettings):
    world_frame: str = "world"
    #: seconds of transforms kept, and how far outside the buffered range a lookup may be
    tf_cache: float = Field(30.0, gt=0)
    tf_tolerance: float = Field(0.05, ge=0)
    pending_frames: int = Field(64, ge=0, le=10_000)
    pending_timeout: float = Field(1.0, gt=0)
    queue_size: int = Field(256, ge=1, le=1_000_000)
    #: a calibration file (`octodiff calibrate solve`, or `calibrate mount` for a mobile
    #: robot's camera against the site map): its edge (``ee -> camera``, ``mast -> camera``)
    #: is a static transform that replaces the one the robot broadcasts on ``tf``
    calibration_file: Path | None = None
    #: publish the robot's base pose (``pose``) at most every this many seconds (0: never)
    pose_period: float = Field(0.5, ge=0.0)
    base_frame: str = "base"
    #: the robot's body, length x width x height (m), for the planner's "another robot"
    robot_size: tuple[float, float, float] = (0.9, 0.6, 1.2)


def subsample_depth(depth: np.ndarray, k: Intrinsics, stride: int
                    ) -> tuple[np.ndarray, Intrinsics]:
    """Every ``stride``-th pixel of ``depth`` with the intrinsics of that smaller image."""
    if stride == 1:
        return depth, k
    d = np.ascontiguousarray(depth[::stride, ::stride])
    s = float(stride)
    k2 = Intrinsics(width=d.shape[1], height=d.shape[0], fx=k.fx / s, fy=k.fy / s,
                    cx=k.cx / s, cy=k.cy / s)
    return d, k2


class IngestService(Service[IngestSettings, IngestParams]):
    name = "ingest"
    Settings = IngestSettings
    Params = IngestParams
    scope_kind = "robot"

    def setup(self) -> None:
        s = self.settings
        self.tree = FrameTree(cache_time=s.tf_cache, tolerance=s.tf_tolerance)
        self.calibrated_edge: tuple[str, str] | None = None
        if s.calibration_file is not None:
            cal = load_calibration(s.calibration_file)
            self.tree.set_static_transform(cal)
            self.calibrated_edge = (cal.parent, cal.child)
        self.skipped = 0
        self.published = 0
        self.tf_rejected = 0
        self.pending: deque[tuple[float, DepthImage | PointCloud]] = deque()
        rk = self.keys
        assert isinstance(rk, RobotKeys)
        self.out_depth = rk.scan_depth
        self.out_cloud = rk.scan_cloud
        self.declare_publisher(self.out_depth)
        self.declare_publisher(self.out_cloud)
        self.subscribe(rk.tf, TFMessage, self.on_tf)
        self.subscribe(rk.depth, DepthImage, self.on_depth)
        self.subscribe(rk.cloud, PointCloud, self.on_cloud)
        self.every(min(0.25, self.settings.pending_timeout / 2), self.expire)
        self.out_pose = rk.pose
        self._last_pose = -np.inf
        if s.pose_period > 0:
            self.declare_publisher(self.out_pose)

    def _publish_pose(self, stamp: float) -> None:
        """The base pose at ``stamp`` (sensor time), rate-capped by ``pose_period``."""
        s = self.settings
        if s.pose_period <= 0 or stamp - self._last_pose < s.pose_period:
            return
        try:
            m = self.tree.lookup(s.world_frame, s.base_frame, stamp)
        except FrameTreeError:
            return  # no base frame in this robot's tree (a fixed camera): nothing to say
        self._last_pose = stamp
        self.publish(self.out_pose, RobotPose(
            stamp=stamp, robot=self.scope, xyz=(float(m[0, 3]), float(m[1, 3]), float(m[2, 3])),
            yaw=float(np.arctan2(m[1, 0], m[0, 0])), size=s.robot_size))

    def on_tf(self, msg: TFMessage, key: str) -> None:
        for t in msg.transforms:
            if (t.parent, t.child) == self.calibrated_edge:
                continue  # the calibration file wins over what the robot broadcasts
            try:
                self.tree.set_transform(t, static=msg.static)
            except FrameTreeError as e:
                self.tf_rejected += 1
                self.set_metric("tf_rejected", self.tf_rejected)
                if self.tf_rejected == 1:
                    self.log.warning("transform ignored: %s (counted)", e)
        self.retry()
        if not msg.static:
            self._publish_pose(msg.stamp)

    def _skip(self, msg: DepthImage | PointCloud, why: str) -> None:
        self.skipped += 1
        self.set_metric("skipped_no_pose", self.skipped)
        if self.skipped == 1:
            self.log.warning("no pose for %s at %.3f: %s (counted, skipped)", msg.frame_id,
                             msg.stamp, why)

    def _lookup(self, msg: DepthImage | PointCloud) -> tuple[np.ndarray | None, str]:
        try:
            m = self.tree.lookup(self.settings.world_frame, msg.frame_id, msg.stamp)
        except FrameTreeError as e:
            return None, str(e)
        return np.asarray(m, dtype=np.float64), ""

    def _pose(self, msg: DepthImage | PointCloud) -> np.ndarray | None:
        """The pose now, or None (the frame is parked in the pending queue or skipped)."""
        pose, why = self._lookup(msg)
        if pose is not None:
            return pose
        if self._too_old(msg):
            self._skip(msg, why)
            return None
        if self.settings.pending_frames == 0:
            self._skip(msg, why)
            return None
        if len(self.pending) >= self.settings.pending_frames:
            self._skip(self.pending.popleft()[1], "pending queue full")
        self.pending.append((time.monotonic(), msg))
        self.set_metric("pending", len(self.pending))
        return None

    def _too_old(self, msg: DepthImage | PointCloud) -> bool:
        """Older than every buffered transform of the chain: waiting will not help."""
        try:
            latest = self.tree.latest_common_time(self.settings.world_frame, msg.frame_id)
        except FrameTreeError:
            return False
        return bool(msg.stamp < latest - self.settings.tf_cache)

    def retry(self) -> None:
        """Handle the pending frames whose pose is known now (in arrival order)."""
        if not self.pending:
            return
        keep: deque[tuple[float, DepthImage | PointCloud]] = deque()
        for t, msg in self.pending:
            pose, _ = self._lookup(msg)
            if pose is None:
                keep.append((t, msg))
            elif isinstance(msg, DepthImage):
                self._publish_depth(msg, pose)
            else:
                self._publish_cloud(msg, pose)
        self.pending = keep
        self.set_metric("pending", len(self.pending))

    def expire(self) -> None:
        """Skip pending frames older than ``pending_timeout``."""
        now = time.monotonic()
        while self.pending and now - self.pending[0][0] > self.settings.pending_timeout:
            _, msg = self.pending.popleft()
            self._skip(msg, f"no transform within {self.settings.pending_timeout} s")
        self.set_metric("pending", len(self.pending))

    def on_depth(self, msg: DepthImage, key: str) -> None:
        pose = self._pose(msg)
        if pose is not None:
            self._publish_depth(msg, pose)

    def _publish_depth(self, msg: DepthImage, pose: np.ndarray) -> None:
        p = self.params
        depth, k = subsample_depth(msg.depth, msg.intrinsics, p.stride)
        if p.max_depth > 0:
            depth = depth.copy()
            depth[depth > p.max_depth * msg.depth_scale] = 0
        self.publish(self.out_depth, PosedDepth(
            stamp=msg.stamp, frame_id=self.settings.world_frame, camera_frame=msg.frame_id,
            depth=depth, depth_scale=msg.depth_scale, intrinsics=k, pose=pose,
            seq=self.published))
        self.published += 1
        self.set_metric("published_scans", self.published)

    def on_cloud(self, msg: PointCloud, key: str) -> None:
        pose = self._pose(msg)
        if pose is not None:
            self._publish_cloud(msg, pose)

    def _publish_cloud(self, msg: PointCloud, pose: np.ndarray) -> None:
        pts = msg.points
        ok = np.isfinite(pts).all(axis=1)
        p = self.params
        if p.max_depth > 0:
            ok &= np.linalg.norm(pts - np.asarray(msg.sensor_origin, np.float32), axis=1
                                 ) <= p.max_depth
        idx = np.flatnonzero(ok)[:: p.stride]
        world = transform_points(pts[idx], pose)
        origin = pose[:3, :3] @ np.asarray(msg.sensor_origin, np.float64) + pose[:3, 3]
        colors = msg.colors[idx] if msg.colors is not None else None
        self.publish(self.out_cloud, PointCloud(
            stamp=msg.stamp, frame_id=self.settings.world_frame, points=world, colors=colors,
            sensor_origin=(float(origin[0]), float(origin[1]), float(origin[2]))))
        self.published += 1
        self.set_metric("published_scans", self.published)
