"""`mapper`: the robot's occupancy map, integrated from ``scan/depth`` and ``scan/cloud``.

* :class:`PosedDepth` frames are integrated with ``insert_depth_image`` (``fast`` mode by
  default: OctoMap semantics, rays traced only where a coarser pixel grid does not already
  cover them); world :class:`PointCloud` s with ``insert_point_cloud``.
* A :class:`MapDelta` of the changed 8^3 blocks (see :mod:`octodiff.common.map_delta`) goes
  out on ``map/delta`` right after an integrated frame, at most one per ``delta_period``
  seconds: a rate cap, so frames that come sooner share the next delta, which a timer sends
  if no frame comes to trigger it. (Holding deltas back while more frames are queued was
  tried: a mapper near its capacity nearly always has one queued, and held them far longer.)
* Delta numbers (``seq``) of a run start at its start time in Unix milliseconds, not at 0:
  a restarted mapper's deltas then number after its previous run's, so the comparator's
  replica sees a gap and re-syncs from ``map/full``, rather than dropping them as deltas it
  already applied (this holds while a run averages under one delta per millisecond; each
  needs an integrated scan).
* ``map/full`` answers a :class:`MapSnapshot` with the map as ``.bt`` bytes; a selector
  parameter ``bbox=x0,y0,z0,x1,y1,z1`` limits it to the leaves intersecting that box.
  Pending changes are flushed as a delta first, so ``snapshot.seq`` + later deltas is exact.
* ``settings.map_file``: an OctoMap file to start from (a map recorded earlier).
* ``settings.snapshot_file`` (``.ot``: full log-odds): the map is written there every
  ``snapshot_period`` seconds (if it changed) and at a clean stop, atomically (a temp file in
  the same folder, fsynced, renamed over the old one: a crash leaves the old or the new
  snapshot, never a torn one), and read back at start in preference to ``map_file``. A
  snapshot that does not load is logged, renamed to ``<name>.corrupt-<UTC time>`` and the
  mapper starts as if there were none.
"""

from __future__ import annotations

import glob
import os
import re
import time
from pathlib import Path

import numpy as np
import zenoh
from pydantic import BaseModel, ConfigDict, Field, field_validator

from octodiff.common.keys import RobotKeys
from octodiff.common.leaves import LeafSet, max_likelihood, prune_leaves
from octodiff.common.map_delta import make_delta
from octodiff.common.map_messages import MapSnapshot, PosedDepth
from octodiff.common.messages import PointCloud
from octodiff.common.occupancy_map import OccupancyMap
from octodiff.common.octomap_io import read_octomap, write_bt, write_ot
from octodiff.services.base import Service, ServiceSettings

__all__ = ["MapperParams", "MapperService", "MapperSettings", "parse_bbox", "read_snapshot",
           "snapshot_leaves", "write_snapshot"]


class MapperParams(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")

    max_range: float = Field(4.0, gt=0, description="rays longer than this only clear space")
    fast: bool = Field(True, description="fast mode for depth frames")
    enabled: bool = Field(True, description="false: scans are received but not integrated")


class MapperSettings(ServiceSettings):
    resolution: float = Field(0.05, gt=0)
    #: Shortest interval between two ``map/delta`` messages, seconds (see the module doc).
    delta_period: float = Field(0.1, gt=0)
    map_file: str | None = None
    #: ``.ot`` file the map is snapshotted to and started from (``None``: no snapshots).
    snapshot_file: Path | None = None
    #: Seconds between snapshots (written only if the map changed); 0: only at a clean stop.
    snapshot_period: float = Field(60.0, ge=0)
    queue_size: int = Field(256, ge=1, le=1_000_000)

    @field_validator("snapshot_file")
    @classmethod
    def _ot_only(cls, v: Path | None) -> Path | None:
        if v is not None and v.suffix.lower() != ".ot":
            raise ValueError(f"snapshot_file {str(v)!r} must end in .ot (a .bt file keeps "
                             "only occupied / free, not the log-odds)")
        return v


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


# A '#' line in the header: OctoMap's readHeader (and ours) skip it, so the snapshot stays a
# plain .ot file that octovis / octomap_server load.
_META = re.compile(rb"^# octodiff-mapper scans=(\d+) stamp=(\S+)\r?$", re.MULTILINE)


def _tmp_name(path: Path) -> Path:
    return path.with_name(f".{path.name}.tmp-{os.getpid()}")


def write_snapshot(path: Path, m: OccupancyMap, *, scans: int, stamp: float) -> int:
    """Write ``m`` to ``path`` as an ``.ot`` file, atomically (temp file in the same folder,
    fsync, rename, fsync of the folder). Returns the bytes written."""
    data = write_ot(m.leaves())
    nl = data.index(b"\n") + 1
    data = (data[:nl] + f"# octodiff-mapper scans={scans} stamp={stamp!r}\n".encode("ascii")
            + data[nl:])
    tmp = _tmp_name(path)
    try:
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    dfd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(dfd)  # the rename itself survives a power cut
    finally:
        os.close(dfd)
    return len(data)


def read_snapshot(path: Path) -> tuple[OccupancyMap, int, float]:
    """``(map, scans, stamp)`` from a snapshot ``.ot`` (``ValueError`` naming the problem)."""
    data = path.read_bytes()
    f = read_octomap(data)
    if f.file_format != "ot" or f.tree_id != "OcTree":
        raise ValueError(f"holds a .{f.file_format} {f.tree_id}, not an .ot OcTree")
    meta = _META.search(data, 0, data.find(b"\ndata\n") + 1)  # the header only
    scans, stamp = (int(meta.group(1)), float(meta.group(2))) if meta else (0, 0.0)
    return OccupancyMap.from_leaves(f.leaves), scans, stamp


def _free_name(path: Path) -> Path:
    """``path``, or ``path-1``, ``path-2``... the first that does not exist."""
    out, n = path, 0
    while out.exists():
        n += 1
        out = path.with_name(f"{path.name}-{n}")
    return out


class MapperService(Service[MapperSettings, MapperParams]):
    name = "mapper"
    Settings = MapperSettings
    Params = MapperParams
    scope_kind = "robot"

    def setup(self) -> None:
        rk = self.keys
        assert isinstance(rk, RobotKeys)
        s = self.settings
        self.seq = time.time_ns() // 1_000_000  # after any earlier run's (module doc)
        self.scans = 0
        self.stamp = 0.0
        self.integrate_s = 0.0
        self.map = self._initial_map()
        self._flushed_scans = self.scans  # scans already in a delta
        self._next_delta = 0.0  # monotonic time the rate cap allows the next delta
        self._snapshot_scans = self.scans  # scans already in the snapshot file
        self.snapshots = 0
        self.delta_key = rk.map_delta
        self.declare_publisher(self.delta_key)
        self.subscribe(rk.scan_depth, PosedDepth, self.on_depth)
        self.subscribe(rk.scan_cloud, PointCloud, self.on_cloud)
        self.queryable(rk.map_full, self.on_full)
        # the trailing edge of the rate cap: a timer a few times finer than the cap
        self.every(min(max(s.delta_period / 4, 0.005), 0.1), self._flush_if_due)
        if s.snapshot_file is not None and s.snapshot_period > 0:
            self.every(s.snapshot_period, self.snapshot)

    # ---- start / stop -----------------------------------------------------------------------

    def _initial_map(self) -> OccupancyMap:
        s = self.settings
        snap = s.snapshot_file
        if snap is not None:
            for stale in snap.parent.glob(f".{glob.escape(snap.name)}.tmp-*"):  # cut short
                stale.unlink(missing_ok=True)
            if snap.exists():
                try:
                    m, self.scans, self.stamp = read_snapshot(snap)
                    if abs(m.resolution - s.resolution) > 1e-9:
                        raise ValueError(f"its resolution {m.resolution:g} m differs from the "
                                         f"configured {s.resolution:g} m")
                except (OSError, ValueError) as e:
                    self.scans, self.stamp = 0, 0.0
                    aside = _free_name(snap.with_name(
                        f"{snap.name}.corrupt-{time.strftime('%Y%m%dT%H%M%SZ', time.gmtime())}"))
                    os.replace(snap, aside)
                    self.log.error("snapshot %s not used (%s): moved to %s; starting without "
                                   "it", snap, e, aside.name)
                else:
                    self.log.info("map from snapshot %s (%d scans)", snap, self.scans)
                    return m
        if s.map_file:
            return OccupancyMap.load(s.map_file)
        return OccupancyMap(s.resolution)

    def teardown(self) -> None:
        if self.settings.snapshot_file is not None:
            self.snapshot()

    def snapshot(self) -> None:
        """Write the snapshot file if the map changed since the last one."""
        path = self.settings.snapshot_file
        if path is None or self.scans == self._snapshot_scans:
            return
        t0 = time.perf_counter()
        n = write_snapshot(path, self.map, scans=self.scans, stamp=self.stamp)
        self._snapshot_scans = self.scans
        self.snapshots += 1
        self.set_metric("snapshots", self.snapshots)
        self.set_metric("snapshot_ms", 1e3 * (time.perf_counter() - t0))
        self.set_metric("snapshot_bytes", n)

    # ---- input ------------------------------------------------------------------------------

    def _done(self, stamp: float, t0: float) -> None:
        self.scans += 1
        self.stamp = max(self.stamp, stamp)
        self.integrate_s += time.perf_counter() - t0
        self.set_metric("scans", self.scans)
        self.set_metric("integrate_ms_mean", 1e3 * self.integrate_s / self.scans)
        self._flush_if_due()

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

    # ---- output -----------------------------------------------------------------------------

    def _flush_if_due(self) -> None:
        if self.scans != self._flushed_scans and time.monotonic() >= self._next_delta:
            self.flush()

    def flush(self) -> None:
        """Publish the delta of the blocks changed since the last one (if any)."""
        self._flushed_scans = self.scans
        blocks = self.map.take_changed_blocks()
        if blocks.size == 0:
            return
        self._next_delta = time.monotonic() + self.settings.delta_period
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
