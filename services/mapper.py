"""`mapper`: the robot's occupancy map, integrated from ``scan/depth`` and ``scan/cloud``.

* :class:`PosedDepth` frames are integrated with ``insert_depth_image`` (``fast`` mode by
  default: OctoMap semantics, rays traced only where a coarser pixel grid does not already
  cover them); world :class:`PointCloud` s with ``insert_point_cloud``.
* Every ``delta_period`` seconds (if anything changed) a :class:`MapDelta` of the changed
  8^3 blocks goes out on ``map/delta`` (see :mod:`octodiff.common.map_delta`).
* ``map/full`` answers a :class:`MapSnapshot` with the map as ``.bt`` bytes; a selector
  parameter ``bbox=x0,y0,z0,x1,y1,z1`` limits it to the leaves intersecting that box.
  Pending changes are flushed as a delta first, so ``snapshot.seq`` + later deltas is exact.
* ``settings.map_file``: an OctoMap file to start from (a map recorded earlier).
"""

from __future__ import annotations

import time

import numpy as np
import zenoh
from pydantic import BaseModel, ConfigDict, Field

from octodiff.common.keys import RobotKeys
from octodiff.common.leaves import LeafSet, max_likelihood, prune_leaves
from octodiff.common.map_delta import make_delta
from octodiff.common.map_messages import MapSnapshot, PosedDepth
from octodiff.common.messages import PointCloud
from octodiff.common.occupancy_map import OccupancyMap
from octodiff.common.octomap_io import write_bt
from octodiff.services.base import Service, ServiceSettings

__all__ = ["MapperParams", "MapperService", "MapperSettings", "parse_bbox", "snapshot_leaves"]


class MapperParams(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")

    max_range: float = Field(4.0, gt=0, description="rays longer than this only clear space")
    fast: bool = Field(True, description="fast mode for depth frames")
    enabled: bool = Field(True, description="false: scans are received but not integrated")


class MapperSettings(ServiceSettings):
    resolution: float = Field(0.05, gt=0)
    delta_period: float = Field(0.5, gt=0)
    map_file: str | None = None
    queue_size: int = Field(256, ge=1, le=1_000_000)


def parse_bbox(text: str) -> tuple[float, float, float, float, float, float]:
    """``"x0,y0,z0,x1,y1,z1"`` -> six floats (``ValueError`` if malformed or empty)."""
    parts = [float(v) for v in text.replace(";", ",").split(",") if v.strip()]
    if len(parts) != 6 or not all(np.isfinite(parts)):
        raise ValueError(f"bbox needs 6 finite numbers, got {text!r}")
    if any(parts[i] > parts[i + 3] for i in range(3)):
        raise ValueError(f"empty bbox {text!r}")
    return (parts[0], parts[1], parts[2], parts[3], parts[4], parts[5])


def snapshot_leaves(m: OccupancyMap, bbox: tuple[float, ...] | None = None) -> LeafSet:
    """The leaves a ``.bt`` snapshot holds (maximum likelihood, pruned), optionally in a box."""
    lv = m.leaves(bbox[:3], bbox[3:]) if bbox is not None else m.leaves()
    sm = m.sensor_model
    return prune_leaves(max_likelihood(lv, float(sm.lo_threshold), float(sm.lo_min),
                                       float(sm.lo_max)))


class MapperService(Service[MapperSettings, MapperParams]):
    name = "mapper"
    Settings = MapperSettings
    Params = MapperParams
    scope_kind = "robot"

    def setup(self) -> None:
        rk = self.keys
        assert isinstance(rk, RobotKeys)
        s = self.settings
        if s.map_file:
            self.map = OccupancyMap.load(s.map_file)
        else:
            self.map = OccupancyMap(s.resolution)
        self.seq = 0
        self.scans = 0
        self.stamp = 0.0
        self.integrate_s = 0.0
        self.delta_key = rk.map_delta
        self.declare_publisher(self.delta_key)
        self.subscribe(rk.scan_depth, PosedDepth, self.on_depth)
        self.subscribe(rk.scan_cloud, PointCloud, self.on_cloud)
        self.queryable(rk.map_full, self.on_full)
        self.every(s.delta_period, self.flush)

    def _done(self, stamp: float, t0: float) -> None:
        self.scans += 1
        self.stamp = max(self.stamp, stamp)
        self.integrate_s += time.perf_counter() - t0
        self.set_metric("scans", self.scans)
        self.set_metric("integrate_ms_mean", 1e3 * self.integrate_s / self.scans)

    def on_depth(self, msg: PosedDepth, key: str) -> None:
        p = self.params
        if not p.enabled:
            return
        t0 = time.perf_counter()
        self.map.insert_depth_image(msg.depth, msg.intrinsics, msg.pose, msg.depth_scale,
                                    p.max_range, fast=p.fast)
        self._done(msg.stamp, t0)

    def on_cloud(self, msg: PointCloud, key: str) -> None:
        p = self.params
        if not p.enabled:
            return
        t0 = time.perf_counter()
        self.map.insert_point_cloud(msg.points, msg.sensor_origin, p.max_range)
        self._done(msg.stamp, t0)

    def flush(self) -> None:
        """Publish the delta of the blocks changed since the last one (if any)."""
        blocks = self.map.take_changed_blocks()
        if blocks.size == 0:
            return
        self.seq += 1
        delta = make_delta(self.map, blocks, seq=self.seq, stamp=self.stamp, scans=self.scans)
        self.publish(self.delta_key, delta)
        self.set_metric("delta_seq", self.seq)
        self.set_metric("leaves_in_last_delta", len(delta.depth))

    def on_full(self, query: zenoh.Query) -> MapSnapshot:
        self.flush()
        bbox_s = query.parameters.get("bbox")
        bbox = parse_bbox(bbox_s) if bbox_s else None
        lv = snapshot_leaves(self.map, bbox)
        bt = write_bt(lv, occupancy_threshold=float(self.map.sensor_model.lo_threshold))
        return MapSnapshot(stamp=self.stamp, resolution=self.map.resolution, seq=self.seq,
                           scans=self.scans, leaves=len(lv), bbox=bbox, bt=bt)
