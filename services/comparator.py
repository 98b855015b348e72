"""`comparator`: the model vs a live replica of the robot's map -> ``cells``.

The model is an OctoMap file (``model_file``, ``.bt`` / ``.ot``: mode 1, map vs map) or a
regions file (``regions_file``, YAML/JSON: mode 2). The target is a :class:`MapReplica` kept
from ``map/delta``; at start (``sync_on_start``) and whenever a delta is missing (a ``seq``
gap) it is re-synced from the mapper's ``map/full`` snapshot. At most every ``period``
seconds, and only if the replica changed, the comparison runs and an
:class:`InconsistentCellsMessage` goes out on ``cells``. The live parameters are the
:class:`ComparisonParams` (thresholds, search region, window), changed at runtime.
"""

from __future__ import annotations

import time

from pydantic import Field, model_validator

from octodiff.common.change_detection import compare_maps, compare_regions
from octodiff.common.change_messages import InconsistentCellsMessage
from octodiff.common.change_report import ComparisonParams
from octodiff.common.codec import DecodeError, decode
from octodiff.common.keys import RobotKeys
from octodiff.common.leaves import LeafSet
from octodiff.common.map_delta import MapReplica
from octodiff.common.map_messages import MapDelta, MapSnapshot
from octodiff.common.octomap_io import load_octomap, read_octomap
from octodiff.common.regions import RegionModel, load_regions
from octodiff.services.base import Service, ServiceSettings

__all__ = ["ComparatorService", "ComparatorSettings"]


class ComparatorSettings(ServiceSettings):
    model_file: str | None = None
    regions_file: str | None = None
    period: float = Field(1.0, gt=0)
    sync_on_start: bool = True
    sync_timeout: float = Field(3.0, gt=0)
    queue_size: int = Field(256, ge=1, le=1_000_000)

    @model_validator(mode="after")
    def _one_model(self) -> ComparatorSettings:
        if (self.model_file is None) == (self.regions_file is None):
            raise ValueError("set exactly one of model_file and regions_file")
        return self


class ComparatorService(Service[ComparatorSettings, ComparisonParams]):
    name = "comparator"
    Settings = ComparatorSettings
    Params = ComparisonParams
    scope_kind = "robot"

    def setup(self) -> None:
        rk = self.keys
        assert isinstance(rk, RobotKeys)
        s = self.settings
        self.model: LeafSet | RegionModel
        if s.model_file is not None:
            self.model = load_octomap(s.model_file).leaves
        else:
            assert s.regions_file is not None
            self.model = load_regions(s.regions_file)
        self.replica = MapReplica()
        self.dirty = False
        self.cycles = 0
        self.full_key = rk.map_full
        self.cells_key = rk.cells
        self.declare_publisher(self.cells_key)
        self.subscribe(rk.map_delta, MapDelta, self.on_delta)
        self.every(s.period, self.compare)
        if s.sync_on_start:
            self.sync()

    def set_regions(self, regions: RegionModel) -> None:
        """Replace the regions model (mode 2) while running (call in the service thread)."""
        self.model = regions
        self.dirty = True

    def sync(self) -> bool:
        """Load the replica from the mapper's ``map/full`` (True if a snapshot came)."""
        try:
            replies = list(self.session.get(self.full_key, timeout=self.settings.sync_timeout))
        except Exception as e:  # zenoh.ZError
            self.log.warning("map/full query failed: %s", e)
            return False
        for r in replies:
            if r.ok is None:
                continue
            try:
                snap = decode(r.ok.payload.to_bytes(), MapSnapshot,
                              max_bytes=self.settings.max_message_bytes)
                lv = read_octomap(snap.bt).leaves
            except (DecodeError, ValueError) as e:
                self.log.warning("bad map/full reply: %s", e)
                continue
            self.replica.load_leaves(lv)
            self.replica.seq, self.replica.scans = snap.seq, snap.scans
            self.replica.stamp = snap.stamp
            self.dirty = True
            return True
        return False

    def on_delta(self, msg: MapDelta, key: str) -> None:
        if self.replica.seq and msg.seq <= self.replica.seq:
            return  # already in the snapshot
        gap = bool(self.replica.seq) and msg.seq != self.replica.seq + 1
        if not self.replica.apply(msg):
            raise ValueError(f"delta resolution {msg.resolution} differs from the replica's "
                             f"{self.replica.resolution}")
        self.dirty = True
        if gap:
            self.set_metric("delta_gaps", self.replica.gaps)
            self.sync()

    def compare(self) -> None:
        if not self.dirty:
            return
        self.dirty = False
        t0 = time.perf_counter()
        target = self.replica.to_leaves()
        if len(target) == 0:
            return
        p = self.params
        if isinstance(self.model, RegionModel):
            cells = compare_regions(self.model, target, p)
        else:
            cells = compare_maps(self.model, target, p)
        self.cycles += 1
        self.publish(self.cells_key, InconsistentCellsMessage.from_cells(
            cells, stamp=self.replica.stamp, source=self.scope, map_seq=self.replica.seq,
            scans=self.replica.scans))
        self.set_metric("cycle_ms", 1e3 * (time.perf_counter() - t0))
        self.set_metric("cycles", self.cycles)
        self.set_metric("cells", len(cells))

    def on_params(self, old: ComparisonParams, new: ComparisonParams) -> None:
        self.dirty = True
