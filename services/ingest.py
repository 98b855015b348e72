"""`ingest`: camera frames + transforms in, posed scans for the mapper out.

Subscribes ``camera/depth`` (:class:`DepthImage`), ``cloud`` (:class:`PointCloud` in a sensor
frame) and ``tf`` (:class:`TFMessage`), keeps a :class:`FrameTree` (time-stamped, chained,
interpolated; static edges from ``static`` batches) and, for each frame whose sensor pose in
``world_frame`` is known at its stamp:

* a depth image -> :class:`PosedDepth` on ``scan/depth``: the image as it came (optionally
  subsampled by ``stride``, intrinsics scaled to match) plus the world-from-camera pose;
* a point cloud -> a world-frame :class:`PointCloud` on ``scan/cloud`` (NaN/Inf rows removed,
  optionally every ``stride``-th point, ``sensor_origin`` = the sensor position).

A frame whose pose is unknown (no transform yet, or its stamp outside the buffered range by
more than ``tf_tolerance``) is counted (metric ``skipped_no_pose``) and skipped.

Why :class:`PosedDepth` rather than a world cloud for depth cameras: at 30 fps a VGA frame is
0.6 MB as a depth image but 3.7 MB as a float32 cloud, the back-projection is cheaper done
once in the mapper than encoded, sent and decoded, and the mapper's fast mode
(``insert_depth_image(fast=True)``) needs the organised pixel grid that a cloud of the finite
points loses. Consumers that want points call :meth:`PosedDepth.world_points`.
"""

from __future__ import annotations

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from octodiff.common.camera import Intrinsics, transform_points
from octodiff.common.keys import RobotKeys
from octodiff.common.frames import FrameTree, FrameTreeError
from octodiff.common.map_messages import PosedDepth
from octodiff.common.messages import DepthImage, PointCloud, TFMessage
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
    queue_size: int = Field(256, ge=1, le=1_000_000)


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
        self.skipped = 0
        self.published = 0
        rk = self.keys
        assert isinstance(rk, RobotKeys)
        self.out_depth = rk.scan_depth
        self.out_cloud = rk.scan_cloud
        self.declare_publisher(self.out_depth)
        self.declare_publisher(self.out_cloud)
        self.subscribe(rk.tf, TFMessage, self.on_tf)
        self.subscribe(rk.depth, DepthImage, self.on_depth)
        self.subscribe(rk.cloud, PointCloud, self.on_cloud)

    def on_tf(self, msg: TFMessage, key: str) -> None:
        self.tree.set_transforms(msg.transforms, static=msg.static)

    def _pose(self, frame: str, stamp: float) -> np.ndarray | None:
        try:
            m = self.tree.lookup(self.settings.world_frame, frame, stamp)
        except FrameTreeError as e:
            self.skipped += 1
            self.set_metric("skipped_no_pose", self.skipped)
            if self.skipped == 1:
                self.log.warning("no pose for %s at %.3f: %s (counted, skipped)", frame,
                                 stamp, e)
            return None
        return np.asarray(m, dtype=np.float64)

    def on_depth(self, msg: DepthImage, key: str) -> None:
        pose = self._pose(msg.frame_id, msg.stamp)
        if pose is None:
            return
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
        pose = self._pose(msg.frame_id, msg.stamp)
        if pose is None:
            return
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
