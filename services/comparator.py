"""`comparator`: the model vs a live replica of the robot's map -> ``cells``.

The model is an OctoMap file (``model_file``, ``.bt`` / ``.ot``: mode 1, map vs map) or a
regions file (``regions_file``, YAML/JSON: mode 2). The target is a :class:`MapReplica` kept
from ``map/delta``; at start (``sync_on_start``) and whenever a delta is missing (a ``seq``
gap) it is re-synced from the mapper's ``map/full`` snapshot. The comparison runs as soon as
the replica changed (a delta, a re-sync, a parameter change) and an
:class:`InconsistentCellsMessage` goes out on ``cells``; ``period`` is only a rate cap, counted
from the end of the previous cycle, and deltas already queued behind the one just applied
are applied first (at most ``MAX_HOLD_S``), so deltas that arrive during a cycle coalesce into
the next one and the comparator never falls behind the mapper.
The live parameters are the
:class:`ComparisonParams` (thresholds, search region, window), changed at runtime, plus, in
mode 2, ``regions``: the whole regions model (``search_region`` + ``regions``), starting as the
file's. Replacing it (``octodiff regions add|remove FILE --robot R`` puts the edited file
there) takes effect at the next cycle without a restart; the ``params/comparator`` queryable
answers the regions in use (the viz service shows them from there).

Mode 1 with ``fixed_file`` (JSON/YAML ``{id: [xmin, ymin, zmin, xmax, ymax, zmax]}`` or
``{id: {"box": [...], "group": row}}``, as
:func:`~octodiff.common.worldmodel_regions.fixed_from_worldmodel` makes it from the World
Model's racks) also registers each of those objects' cells against the model every cycle
(:func:`~octodiff.common.object_shift.estimate_shifts`, live parameters ``shift``) and sends
the shifts with the cells: a rack nudged by a cell or so, which the cells cannot show.

Mode 1 with a World Model (``worldmodel_file``, a scene-graph file, or ``worldmodel_live``,
the fleet planner's copy kept by a replica on this session) looks inside the objects the
cycle's missing cells touch (:func:`~octodiff.common.object_views.view_objects`) and sends
those views with the cells, so the planner reports an object missing only when the live map
sees through it; without a ``fixed_file`` its racks are also the fixed objects.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import yaml
import zenoh
from pydantic import Field, model_validator

from octodiff.common.association import WorldIndex
from octodiff.common.change_detection import compare_maps, compare_regions
from octodiff.common.change_messages import InconsistentCellsMessage
from octodiff.common.change_report import ComparisonParams
from octodiff.common.codec import DecodeError, decode
from octodiff.common.keys import RobotKeys
from octodiff.common.leaves import LeafSet
from octodiff.common.map_delta import MapReplica
from octodiff.common.map_messages import MapDelta, MapSnapshot
from octodiff.common.object_shift import (
    Box,
    ObjectShift,
    ShiftCache,
    ShiftParams,
    estimate_shifts,
    parse_fixed,
)
from octodiff.common.object_views import ObjectView, view_touched
from octodiff.common.octomap_io import load_octomap, read_octomap
from octodiff.common.regions import RegionModel, load_regions
from octodiff.common.worldmodel_regions import fixed_from_worldmodel
from octodiff.services.base import Service, ServiceSettings
from octodiff.services.worldmodel_source import WorldModelSource

#: Longest a change waits for a comparison because more deltas keep queueing.
MAX_HOLD_S = 0.25

__all__ = ["ComparatorParams", "ComparatorService", "ComparatorSettings", "load_fixed",
           "regions_in_use"]


class ComparatorParams(ComparisonParams):
    """The comparison thresholds plus the regions model of mode 2 (``None`` in mode 1)."""

    regions: RegionModel | None = Field(
        None, description="mode 2: the regions model in use (search_region + regions); "
        "replace it to change the regions at runtime")
    shift: ShiftParams = Field(default_factory=ShiftParams, description="mode 1 with a "
                               "fixed_file: how the fixed objects' shifts are estimated")


class ComparatorSettings(ServiceSettings):
    model_file: str | None = None
    regions_file: str | None = None
    period: float = Field(1.0, gt=0)
    sync_on_start: bool = True
    sync_timeout: float = Field(3.0, gt=0)
    queue_size: int = Field(256, ge=1, le=1_000_000)
    #: mode 1: objects whose shift is registered every cycle (JSON/YAML, see the module doc)
    fixed_file: str | None = None
    #: mode 1: the World Model whose objects are looked inside (and whose racks are
    #: registered when there is no fixed_file): a scene-graph file, fixed for the run ...
    worldmodel_file: str | None = None
    #: ... or the fleet planner's live copy (a replica on this service's session)
    worldmodel_live: bool = False

    @model_validator(mode="after")
    def _one_model(self) -> ComparatorSettings:
        if (self.model_file is None) == (self.regions_file is None):
            raise ValueError("set exactly one of model_file and regions_file")
        if self.fixed_file is not None and self.model_file is None:
            raise ValueError("fixed_file is for mode 1 (model_file): shifts are registered "
                             "against a model map")
        if (self.worldmodel_file is not None or self.worldmodel_live) \
                and self.model_file is None:
            raise ValueError("worldmodel_file / worldmodel_live are for mode 1 (model_file): "
                             "objects are looked inside against a model map")
        if self.worldmodel_file is not None and self.worldmodel_live:
            raise ValueError("set at most one of worldmodel_file and worldmodel_live")
        return self


class ComparatorService(Service[ComparatorSettings, ComparatorParams]):
    name = "comparator"
    Settings = ComparatorSettings
    Params = ComparatorParams
    scope_kind = "robot"

    def __init__(self, settings: ComparatorSettings | None = None, *,
                 session: zenoh.Session | None = None) -> None:
        s = settings if settings is not None else ComparatorSettings.load()
        if isinstance(s, ComparatorSettings) and s.regions_file is not None \
                and "regions" not in s.params:
            # the file is the initial value of the live `regions`, so the params queryable
            # always tells what is in use (a `regions` given in `params` wins over the file)
            regions = load_regions(s.regions_file).model_dump(mode="json")
            s = s.model_copy(update={"params": {**s.params, "regions": regions}})
        super().__init__(s, session=session)
        if self.settings.model_file is not None and self.params.regions is not None:
            raise ValueError("comparator: `regions` is for mode 2 (regions_file); this one "
                             "compares against model_file")

    def setup(self) -> None:
        rk = self.keys
        assert isinstance(rk, RobotKeys)
        s = self.settings
        self.model: LeafSet | RegionModel
        if s.model_file is not None:
            self.model = load_octomap(s.model_file).leaves
        else:
            assert self.params.regions is not None
            self.model = self.params.regions.model_copy(deep=True)
            self.set_metric("regions", len(self.model.regions))
        self.fixed: tuple[dict[str, Box], dict[str, str]] = ({}, {})
        self.shift_cache = ShiftCache()  # the model's cells per box, made once (not per cycle)
        if s.fixed_file is not None:
            self.fixed = load_fixed(s.fixed_file)
            self.set_metric("fixed_objects", len(self.fixed[0]))
        self.objects: WorldModelSource | None = None
        if s.worldmodel_file is not None:
            self.objects = WorldModelSource.from_file(s.worldmodel_file)
        elif s.worldmodel_live:
            self.objects = WorldModelSource.live(self.session, s.fleet)
        self._objects_rev = -1
        self.replica = MapReplica()
        self.dirty = False
        self.cycles = 0
        self.full_key = rk.map_full
        self.cells_key = rk.cells
        self.declare_publisher(self.cells_key)
        self.subscribe(rk.map_delta, MapDelta, self.on_delta)
        self._next_compare = 0.0  # monotonic time the rate cap allows the next cycle
        self._dirty_seen: float | None = None  # when a pending change was first seen
        self.delta_key = rk.map_delta
        # the trailing edge of the rate cap: a timer a few times finer than the cap
        self.every(min(max(s.period / 4, 0.005), 0.1), self._compare_if_due)
        if s.sync_on_start:
            self.sync()

    def set_regions(self, regions: RegionModel) -> None:
        """Replace the regions model (mode 2) while running (call in the service thread; from
        elsewhere put ``{"regions": ...}`` on ``params/comparator``)."""
        ok, err = self.apply_params({"regions": regions.model_dump(mode="json")})
        if not ok:
            raise ValueError(err)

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
        self._compare_if_due()

    def _compare_if_due(self) -> None:
        if not self.dirty:
            return
        now = time.monotonic()
        if self._dirty_seen is None:
            self._dirty_seen = now
        if now < self._next_compare:
            return
        if now < self._dirty_seen + MAX_HOLD_S and self.queued(self.delta_key):
            return  # the next delta's cycle covers this one's changes too
        self.compare()

    def compare(self) -> None:
        if not self.dirty:
            return
        self.dirty = False
        self._dirty_seen = None
        try:
            self._compare()
        finally:
            self._next_compare = time.monotonic() + self.settings.period

    def _compare(self) -> None:
        t0 = time.perf_counter()
        target = self.replica.to_leaves()
        if len(target) == 0:
            return
        p = self.params
        shifts: tuple[ObjectShift, ...] = ()
        views: tuple[ObjectView, ...] = ()
        if isinstance(self.model, RegionModel):
            cells = compare_regions(self.model, target, p)
        else:
            cells = compare_maps(self.model, target, p)
            index = self._world_index()
            if index is not None:
                views = tuple(view_touched(self.model, target, cells, index.solid_boxes(),
                                           params=p))
                self.set_metric("views", len(views))
            if self.fixed[0]:
                sp = p.shift.model_copy(update={"occupancy_threshold": p.occupancy_threshold})
                shifts = tuple(estimate_shifts(self.model, target, self.fixed[0], sp,
                                               self.fixed[1], cache=self.shift_cache))
                self.set_metric("shifts", len(shifts))
        self.cycles += 1
        self.publish(self.cells_key, InconsistentCellsMessage.from_cells(
            cells, stamp=self.replica.stamp, source=self.scope, map_seq=self.replica.seq,
            scans=self.replica.scans, shifts=shifts, views=views))
        self.set_metric("cycle_ms", 1e3 * (time.perf_counter() - t0))
        self.set_metric("cycles", self.cycles)
        self.set_metric("cells", len(cells))

    def _world_index(self) -> WorldIndex | None:
        """The World Model's index now; its racks become the fixed objects when no
        fixed_file was given (again whenever the revision changed)."""
        if self.objects is None:
            return None
        index = self.objects.index()
        graph = self.objects.current()
        if index is not None and graph is not None and self.settings.fixed_file is None \
                and self.objects.revision != self._objects_rev:
            self._objects_rev = self.objects.revision
            self.fixed = parse_fixed(fixed_from_worldmodel(graph))
            self.set_metric("fixed_objects", len(self.fixed[0]))
        return index

    def teardown(self) -> None:
        if self.objects is not None:
            self.objects.close()
        super().teardown()

    def on_params(self, old: ComparatorParams, new: ComparatorParams) -> None:
        if new.regions != old.regions:
            if not isinstance(self.model, RegionModel):
                raise ValueError("`regions` is for mode 2 (regions_file); this comparator "
                                 "compares against model_file")
            if new.regions is None:
                raise ValueError("mode 2 needs a regions model (got none)")
            # a copy: the params snapshot stays as it was validated
            self.model = new.regions.model_copy(deep=True)
            self.set_metric("regions", len(self.model.regions))
            self.log.info("regions replaced: %d region(s)", len(self.model.regions))
        self.dirty = True


#: largest fixed-objects file read (a site's racks are a few hundred)
MAX_FIXED_FILE_BYTES = 4 << 20


def load_fixed(path: str | Path) -> tuple[dict[str, Box], dict[str, str]]:
    """Boxes and groups of a fixed-objects file (JSON or YAML, see the module docstring)."""
    p = Path(path)
    try:
        if p.stat().st_size > MAX_FIXED_FILE_BYTES:
            raise ValueError(f"fixed_file {p}: larger than {MAX_FIXED_FILE_BYTES} bytes")
        doc = yaml.safe_load(p.read_text("utf-8"))  # YAML reads JSON too
    except (OSError, UnicodeDecodeError, yaml.YAMLError) as e:
        raise ValueError(f"fixed_file {p}: cannot read: {' '.join(str(e).split())}") from None
    try:
        return parse_fixed(doc)
    except ValueError as e:
        raise ValueError(f"fixed_file {p}: {e}") from None


def regions_in_use(values: dict[str, Any]) -> RegionModel | None:
    """The regions model in a comparator's :class:`ParamState` values (``None``: mode 1)."""
    raw = values.get("regions")
    return None if raw is None else RegionModel.model_validate(raw)
