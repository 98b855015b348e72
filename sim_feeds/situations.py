"""Object-level situations: does each supermarket situation end as the right World Model update?

For every situation of :func:`~.scenarios.supermarket_situations` (MISSION row 9) the robot is
driven through the situation scene as the live pipeline would see it (:func:`drive`):

* the **model map** is built once from the base scene (cached as ``.bt`` in ``cache_dir``);
* the robot's sensor trajectory is rendered frame by frame (moving objects at each frame's
  stamp) and integrated into a **live map**; every ``cycle_frames`` frames one comparison
  cycle runs on it (``compare_maps`` + ``cluster_changes`` at the default
  :class:`ComparisonParams` and the set's search region, stamp = sensor time), as the
  comparator and clusterer services do, and the World Model's racks are registered against
  the model map (:func:`~octodiff.common.object_shift.estimate_shifts`, as the comparator's
  ``fixed_file`` makes it do);
* after the lap the robot stands still for ``settle_seconds`` and the cycles go on, at the
  same period, on the final live map (a robot's services keep running when it parks);
* each cycle's reports go to :func:`associate` with the World Model's current index and the
  other robots' boxes over the planner's robot trail (their poses up to that stamp, as the
  worldmodel service keeps them from ``pose`` messages), then to a :class:`Confirmer`;
  confirmed events are applied with :meth:`WorldModel.accept` and turned into operator
  notifications with :func:`notifications_for`: the worldmodel service's own
  :class:`~octodiff.common.planner.Planner`, without the transport.

The World Model starts as :func:`~.world_model.world_model_of` the base scene (same ids).
What should come out is derived from the pair's ground truth (:func:`expectation_of`), and
:func:`judge` compares it with the accepted updates: the expected update must be there (a
move with its delta within ``max(2 cells, 20 %)`` of the truth) with its notification, and
every other accepted update counts as a false update.

Pose errors: each recording has its own hand-eye calibration error, but by default no
odometry drift (``odometry=False``): the robot is taken as localised in the site map. With a
whole lap of raw odometry (``odometry=True``, a few cm and ~2-3 degrees of drift) the two
maps disagree on every surface, which map-vs-map comparison cannot tell from change
(docs/quality.md).
"""

from __future__ import annotations

import hashlib
import json
import math
import time
import zlib
from collections import Counter
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import numpy.typing as npt
from pydantic import BaseModel, ConfigDict, Field

from octodiff.common.camera import Intrinsics
from octodiff.common.change_detection import cluster_changes, compare_maps
from octodiff.common.change_report import ChangeReport, ComparisonParams
from octodiff.common.mount_calibration import (
    ModelSurface,
    MountFit,
    fit_mount,
    view_points,
)
from octodiff.common.object_shift import ShiftCache, estimate_shifts, parse_fixed
from octodiff.common.object_views import view_touched
from octodiff.common.occupancy_map import OccupancyMap
from octodiff.common.planner import CycleOutcome, Planner, WorldModelParams, notifications_for
from octodiff.common.regions import SearchRegion
from octodiff.common.worldmodel import WorldModel
from octodiff.common.worldmodel_messages import (
    EventKind,
    Notification,
    ObjectEvent,
    WorldModelUpdate,
)
from octodiff.common.worldmodel_regions import fixed_from_worldmodel
from octodiff.sim_feeds.camera import Frame, NoiseConfig, PoseErrorConfig, render_sequence
from octodiff.sim_feeds.scenarios import (
    PairSpec,
    ScenarioSet,
    SensorSpec,
    Status,
    object_box,
)
from octodiff.sim_feeds.scene import ObjectKind, Scene
from octodiff.sim_feeds.world_model import world_model_of

__all__ = ["Expectation", "SituationConfig", "SituationResult", "SituationRun", "drive",
           "expectation_of", "judge", "markdown_table", "model_map", "robot_boxes",
           "run_situations"]

F64 = npt.NDArray[np.float64]
ProgressFn = Callable[[str], None]
ROBOT = "robot1"
MAP_CACHE_VERSION = 1
#: what a new object's evidence may be off its truth box by (cluster of its visible skin), m
NEW_OBJECT_MARGIN = 0.15
#: period of the other robots' pose messages the planner keeps, s
POSE_STEP = 0.5


class SituationConfig(BaseModel):
    """How the model map and the live drive are made."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    resolution: float = Field(0.04, gt=0, description="map leaf size, m")
    frames: int = Field(75, ge=1, description="live frames over the drive (the sensor's lap)")
    cycle_frames: int = Field(3, ge=1, description="frames integrated per comparison cycle")
    model_frames: int = Field(75, ge=1, description="frames of the model map's recording")
    intrinsics: Literal["vga", "qvga"] = "vga"
    max_range: float = Field(4.0, gt=0)
    noise: bool = True
    odometry: bool = Field(False, description="raw odometry drift on both recordings "
                           "(False: the robot is localised, only its calibration error)")
    seed: int = Field(0, ge=0, description="seed of the sensor noise and pose errors")
    mount_calibration: bool = Field(
        True, description="calibrate the robot's camera mount against the model map "
        "(:func:`~octodiff.common.mount_calibration.fit_mount`, rotation) from the "
        "recording's own frames before the drive, as a robot calibrated once on its site "
        "would be (False: the drive maps with the mount's calibration error)")
    settle_seconds: float = Field(
        5.0, ge=0.0, description="after the lap the robot stands still this long, its "
        "comparator still cycling on the final map (as a parked robot's services do): a "
        "change seen in the lap's last seconds gets its min_seconds too")

    def intrinsics_obj(self) -> Intrinsics:
        return Intrinsics.kinect_vga() if self.intrinsics == "vga" else Intrinsics.kinect_qvga()

    def noise_for(self, name: str) -> NoiseConfig:
        s = (zlib.crc32(name.encode()) + 7919 * self.seed) % 2**31
        return NoiseConfig(seed=s) if self.noise else NoiseConfig.ideal(seed=s)

    def pose_error_for(self, name: str) -> PoseErrorConfig:
        # one calibration error per recording, as the eval's per-scene default
        return PoseErrorConfig(seed=(zlib.crc32(name.encode()) + self.seed) % 2**31,
                               odometry=self.odometry)


# --------------------------------------------------------------------------------------------
# Expected answer per situation, from the ground truth
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Expectation:
    """The World Model update a situation should end as (``kind`` None: no update)."""

    kind: EventKind | None
    object_id: str | None = None  # the known object it is about
    parent: str | None = None  # new object: the rack it is in
    delta: F64 | None = None  # a move's true displacement
    box: tuple[F64, F64] | None = None  # where a new object is (truth)
    notifications: tuple[str, ...] = ()

    def text(self) -> str:
        if self.kind is None:
            return "no update"
        if self.kind is EventKind.MOVED and self.delta is not None:
            s = f"moved {self.object_id} by {np.linalg.norm(self.delta) * 100:.1f} cm"
        elif self.kind is EventKind.EXTRA:
            s = f"extra box in {self.parent}"
        elif self.kind is EventKind.OBSTACLE:
            s = "obstacle"
        else:
            s = f"{self.kind.value} {self.object_id}"
        return s + "".join(f" + {n}" for n in self.notifications)


def _rack_of(scene: Scene, oid: str) -> str | None:
    p: str | None = oid
    while p is not None:
        o = scene.get(p)
        if o.kind is ObjectKind.RACK:
            return o.id
        p = o.parent
    return None


def _centre(b: Sequence[float]) -> F64:
    a = np.asarray(b, np.float64)
    return np.asarray((a[:3] + a[3:]) / 2, np.float64)


def expectation_of(sset: ScenarioSet, pair: PairSpec, pallet_area: float = 0.2,
                   wm: WorldModel | None = None) -> Expectation:
    """The expected update of ``pair`` from its truth entries: one object missing and
    exceeding -> moved (delta = centre shift); missing content -> emptied; a missing object ->
    missing; a new box -> extra in its rack; another new object -> obstacle; only moving
    objects (transient) -> no update. Notifications: a pallet moved farther than
    ``pallet_area``, an obstacle inside an aisle node of ``wm``."""
    target = sset.scenes[pair.target]
    changed = [e for e in pair.truth if e.status in (Status.MISSING, Status.EXCEEDING)]
    if not changed:
        return Expectation(None)
    ids = Counter(e.id for e in changed)
    moved = [i for i, n in ids.items() if n == 2]
    if moved:
        oid = moved[0]
        mis = next(e for e in changed if e.id == oid and e.status is Status.MISSING)
        exc = next(e for e in changed if e.id == oid and e.status is Status.EXCEEDING)
        d = _centre(exc.boxes[0]) - _centre(mis.boxes[0])
        kind = mis.kind
        said: tuple[str, ...] = (("pallet_out_of_area",) if kind == "pallet"
                                 and float(np.hypot(d[0], d[1])) > pallet_area else ())
        if kind == "rack":
            said = ("rack_nudged",)
        return Expectation(EventKind.MOVED, oid, delta=d, notifications=said)
    e = changed[0]
    if e.status is Status.MISSING:
        if e.kind == "content":
            return Expectation(EventKind.EMPTIED, e.id.split("#", 1)[0])
        gone = (f"{e.kind}_missing",) if e.kind in ("pallet", "rack") else ()
        return Expectation(EventKind.MISSING, e.id, notifications=gone)
    lo, hi = (np.asarray(e.boxes[0][:3]), np.asarray(e.boxes[0][3:]))
    if e.kind == "box":
        return Expectation(EventKind.EXTRA, parent=_rack_of(target, e.id), box=(lo, hi))
    notes: tuple[str, ...] = ()
    if wm is not None:
        c = (lo + hi) / 2
        probe = ObjectEvent(kind=EventKind.OBSTACLE, name="obstacle",
                            center=(float(c[0]), float(c[1]), float(c[2])))
        notes = tuple(n.kind for n in notifications_for(probe, wm.graph, None, pallet_area))
    return Expectation(EventKind.OBSTACLE, box=(lo, hi), notifications=notes)


# --------------------------------------------------------------------------------------------
# Maps and the drive
# --------------------------------------------------------------------------------------------


def _frames(scene: Scene, sensor: SensorSpec, cfg: SituationConfig, n: int, name: str
            ) -> Iterator[Frame]:
    traj = sensor.make(scene)
    duration = float(traj.duration)
    return render_sequence(scene, traj, cfg.intrinsics_obj(), cfg.noise_for(name),
                           fps=n / duration, duration=duration,
                           pose_error=cfg.pose_error_for(name))


def model_map(scene: Scene, sensor: SensorSpec, cfg: SituationConfig, cache_dir: Path,
              name: str = "base") -> tuple[OccupancyMap, bool]:
    """The model map of ``scene`` (``cfg.model_frames`` frames of the sensor's drive), from
    ``cache_dir`` when built before with the same inputs; (map, was cached). Always the
    map as loaded from its ``.bt``, so a first run and a rerun compare the same maps."""
    d = {"v": MAP_CACHE_VERSION, "scene": scene.model_dump(mode="json"), "name": name,
         "sensor": sensor.model_dump(mode="json"),
         "cfg": cfg.model_dump(mode="json", include={
             "resolution", "model_frames", "intrinsics", "max_range", "noise", "odometry",
             "seed"})}
    key = hashlib.sha1(json.dumps(d, sort_keys=True).encode()).hexdigest()[:12]
    cache_dir.mkdir(parents=True, exist_ok=True)
    path = cache_dir / f"situations-{name}-{key}.bt"
    cached = path.is_file()
    if not cached:
        m = OccupancyMap(cfg.resolution)
        for f in _frames(scene, sensor, cfg, cfg.model_frames, name):
            m.insert_depth_image(f.depth, f.intrinsics, f.believed_pose,
                                 max_range=cfg.max_range, fast=True)
        tmp = path.with_suffix(".tmp.bt")
        m.save(tmp)
        tmp.replace(path)  # a crash mid-write never leaves a half map under the real name
    return OccupancyMap.load(path), cached


@dataclass
class SituationRun:
    """What one drive produced."""

    updates: list[WorldModelUpdate] = field(default_factory=list)
    notifications: list[Notification] = field(default_factory=list)
    rejected: Counter[str] = field(default_factory=Counter)
    cycles: int = 0
    #: per object id: how often each kind of observation was made of it (association output)
    observed: dict[str, Counter[str]] = field(default_factory=dict)
    #: cycles in which some change report overlapped the expected object / place
    evidence_cycles: int = 0
    reports_max: int = 0
    compare_s: float = 0.0
    render_s: float = 0.0
    #: the mount calibration the drive mapped with (None: ``mount_calibration`` off)
    mount: MountFit | None = None


def _overlaps(r: ChangeReport, lo: F64, hi: F64) -> bool:
    a, b = np.asarray(r.bbox_min), np.asarray(r.bbox_max)
    return bool(np.all(np.minimum(b, hi) > np.maximum(a, lo)))


def _record(run: SituationRun, out: CycleOutcome, planner: Planner) -> None:
    """Add one planner cycle's outcome to ``run``."""
    for e in out.events:
        run.observed.setdefault(e.object_id or f"new {e.name}", Counter())[e.kind.value] += 1
    run.updates += out.updates
    run.notifications += out.notifications
    run.rejected = Counter(planner.rejected)


def robot_boxes(scene: Scene, t: float, trail: float = 10.0
                ) -> dict[str, tuple[F64, F64]]:
    """Boxes of the scene's moving robots over their last ``trail`` seconds up to ``t``, one
    every ``POSE_STEP`` s: what the worldmodel service knows from their ``pose`` messages
    (a robot leaves a trail of cells in a map, not just its box at one time)."""
    out = {}
    stamps = np.arange(t, max(t - trail, 0.0) - 1e-9, -POSE_STEP)
    for o in scene.objects:
        if o.kind is ObjectKind.ROBOT and scene.is_dynamic(o.id):
            b = np.asarray([object_box(scene, o.id, float(s)) for s in stamps], np.float64)
            out[o.id] = (b[:, :3], b[:, 3:])
    return out


@dataclass(frozen=True)
class _Shot:
    """What the drive keeps of a rendered frame: the depth image at the believed pose."""

    index: int
    stamp: float
    depth: npt.NDArray[np.uint16]
    intrinsics: Intrinsics
    pose: F64  # world-from-camera as the robot believes it

    def corrected(self, correction: F64) -> _Shot:
        return _Shot(self.index, self.stamp, self.depth, self.intrinsics,
                     self.pose @ correction)


def _region(search_region: Sequence[float] | None) -> tuple[F64, F64] | tuple[()]:
    if search_region is None:
        return ()
    a = np.asarray(search_region, np.float64)
    return a[:3], a[3:]


def drive(model: OccupancyMap, scene: Scene, sensor: SensorSpec, wm: WorldModel,
          cfg: SituationConfig, search_region: Sequence[float] | None = None,
          watch: tuple[F64, F64] | None = None, name: str | None = None,
          params: WorldModelParams | None = None,
          on_cycle: Callable[[float, list[ChangeReport]], None] | None = None,
          surface: ModelSurface | None = None) -> SituationRun:
    """Drive ``sensor`` through ``scene`` against ``model``, updating ``wm`` (see the module
    docstring). ``watch``: a world box whose overlapping reports are counted as evidence;
    ``on_cycle(stamp, reports)`` sees every cycle's reports; ``surface``: the model's
    :class:`ModelSurface` for the mount calibration, if made before."""
    cp = ComparisonParams(search_region=None if search_region is None
                          else SearchRegion.model_validate(list(search_region)))
    out = SituationRun()
    planner = Planner(wm, params)
    # the racks whose shift the comparator registers: the World Model's as the model map was
    fixed, groups = parse_fixed(fixed_from_worldmodel(wm.graph))
    shift_cache = ShiftCache()  # the model map's side, made once for the drive
    live = OccupancyMap(cfg.resolution)

    def cycle(stamp: float) -> None:
        cells = compare_maps(model, live, cp)
        reports = cluster_changes(cells, cp, source=ROBOT, stamp=stamp)
        views = view_touched(model, live, cells, planner.index().solid_boxes(), params=cp)
        shifts = estimate_shifts(model, live, fixed, groups=groups, cache=shift_cache)
        out.cycles += 1
        out.reports_max = max(out.reports_max, len(reports))
        if watch is not None and any(_overlaps(r, *watch) for r in reports):
            out.evidence_cycles += 1
        if on_cycle is not None:
            on_cycle(stamp, reports)
        _record(out, planner.cycle(
            ROBOT, stamp, reports, now=stamp,
            robots=robot_boxes(scene, stamp, planner.params.robot_trail_seconds),
            views=views, shifts=shifts), planner)

    t0 = time.perf_counter()
    frames = [_Shot(f.index, f.stamp, f.depth, f.intrinsics, f.believed_pose)
              for f in _frames(scene, sensor, cfg, cfg.frames, name or scene.name)]
    if cfg.mount_calibration:
        # the robot's mount as calibrated against the site's map (rotation only: see
        # MountFitParams.fit_translation)
        if surface is None:
            surface = ModelSurface.of(model, *_region(search_region))
        out.mount = fit_mount(surface, (view_points(f.depth, f.intrinsics, f.pose)
                                        for f in frames))
        frames = [f.corrected(out.mount.correction) for f in frames]
    last, period = 0.0, 0.0
    for f in frames:
        live.insert_depth_image(f.depth, f.intrinsics, f.pose,
                                max_range=cfg.max_range, fast=True)
        if (f.index + 1) % cfg.cycle_frames and f.index != cfg.frames - 1:
            continue
        t1 = time.perf_counter()
        out.render_s += t1 - t0
        # the cycle period (the lap's last cycle may come after fewer frames)
        period, last = max(period, f.stamp - last), f.stamp
        cycle(f.stamp)
        t0 = time.perf_counter()
        out.compare_s += t0 - t1
    out.render_s += time.perf_counter() - t0
    # the robot stands at the end of its lap; its comparator goes on cycling on the map
    t1 = time.perf_counter()
    for i in range(math.ceil(cfg.settle_seconds / period) if period > 0 else 0):
        cycle(last + (i + 1) * period)
    out.compare_s += time.perf_counter() - t1
    return out


# --------------------------------------------------------------------------------------------
# Verdicts
# --------------------------------------------------------------------------------------------


def _inside(c: Sequence[float], box: tuple[F64, F64], margin: float) -> bool:
    p = np.asarray(c, np.float64)
    return bool(np.all(p >= box[0] - margin) and np.all(p <= box[1] + margin))


def matches(exp: Expectation, e: ObjectEvent, resolution: float) -> bool:
    """Is event ``e`` the expected update?"""
    if exp.kind is None or e.kind is not exp.kind:
        return False
    if exp.kind in (EventKind.EXTRA, EventKind.OBSTACLE):
        if exp.kind is EventKind.EXTRA and e.parent != exp.parent:
            return False
        return exp.box is None or _inside(e.center, exp.box, NEW_OBJECT_MARGIN)
    if e.object_id != exp.object_id:
        return False
    if exp.kind is EventKind.MOVED and exp.delta is not None:
        if e.delta is None:
            return False
        tol = max(2 * resolution, 0.2 * float(np.linalg.norm(exp.delta)))
        return float(np.linalg.norm(np.asarray(e.delta) - exp.delta)) <= tol
    return True


@dataclass
class SituationResult:
    name: str
    expected: Expectation
    run: SituationRun
    found: bool
    notified: bool
    false_updates: list[ObjectEvent]
    verdict: str
    seconds: float
    model_cached: bool = False

    @property
    def ok(self) -> bool:
        return (self.found or self.expected.kind is None) and self.notified \
            and not self.false_updates

    def reported(self) -> list[str]:
        ups = [u.event.describe() for u in self.run.updates if u.event is not None]
        notes = sorted(Counter(n.kind for n in self.run.notifications).items())
        return ups + [f"notify {k}" + (f" x{n}" if n > 1 else "") for k, n in notes]

    def to_doc(self) -> dict[str, Any]:
        r = self.run
        return {
            "situation": self.name, "expected": self.expected.text(), "ok": self.ok,
            "found": self.found, "notified": self.notified, "verdict": self.verdict,
            "false_updates": [e.describe() for e in self.false_updates],
            "updates": [u.event.model_dump(mode="json") for u in r.updates
                        if u.event is not None],
            "notifications": [n.model_dump(mode="json") for n in r.notifications],
            "rejected": dict(r.rejected), "cycles": r.cycles, "reports_max": r.reports_max,
            "evidence_cycles": r.evidence_cycles,
            "observed": {k: dict(v) for k, v in sorted(r.observed.items())},
            "seconds": round(self.seconds, 2), "compare_s": round(r.compare_s, 2),
            "render_s": round(r.render_s, 2), "model_cached": self.model_cached,
            "mount": None if r.mount is None else r.mount.describe(),
        }


def judge(name: str, exp: Expectation, run: SituationRun, resolution: float,
          cp: ComparisonParams | None = None, seconds: float = 0.0) -> SituationResult:
    """Compare the accepted updates with the expectation (module docstring); a miss says
    what the pipeline made of the object, and a move of about a cell why it is not seen."""
    cp = cp or ComparisonParams()
    events = [u.event for u in run.updates if u.event is not None]
    hit = next((e for e in events if matches(exp, e, resolution)), None)
    false = [e for e in events if e is not hit]
    kinds = {n.kind for n in run.notifications}
    notified = all(k in kinds for k in exp.notifications)
    if exp.kind is None:
        verdict = "correct" if not false else "wrong"
    elif hit is not None:
        verdict = "correct" if notified else "partly: no " + ", ".join(
            k for k in exp.notifications if k not in kinds)
    else:
        seen = run.observed.get(exp.object_id or "", Counter())
        shift = None if exp.delta is None else float(np.linalg.norm(exp.delta))
        w, thick = cp.ratio_window, cp.min_thickness_for("map")
        if shift is not None and shift <= (w + 1) * resolution:
            # a surface displaced by about a cell: the window excuses one cell, and what is
            # left of a thin surface is a sheet the thickness filter drops
            why = (f"a {shift * 100:.1f} cm move shifts each surface by "
                   f"{shift / resolution:.1f} cells: the comparison's +-{w}-cell ratio "
                   f"window and {thick:g}-cell min thickness take that for misregistration")
        elif run.evidence_cycles == 0:
            why = "not detected: no change report on it in any cycle"
        elif seen:
            why = "seen as " + ", ".join(f"{k} x{n}" for k, n in sorted(seen.items())) + \
                  ", never confirmed as expected"
        else:
            why = f"reports on it in {run.evidence_cycles} cycles, none associated with it"
        verdict = "missed: " + why
    if false:
        verdict += f"; {len(false)} false update" + ("s" if len(false) > 1 else "")
    return SituationResult(name, exp, run, hit is not None, notified, false, verdict,
                           seconds)


def _watch_box(pair: PairSpec, exp: Expectation) -> tuple[F64, F64] | None:
    boxes = [b for e in pair.truth if e.status in (Status.MISSING, Status.EXCEEDING)
             for b in e.boxes]
    if not boxes:  # moving objects: their footprints
        boxes = [b for e in pair.truth if e.status is Status.TRANSIENT for b in e.boxes]
    if not boxes:
        return None
    a = np.asarray(boxes, np.float64)
    return a[:, :3].min(axis=0) - 0.05, a[:, 3:].max(axis=0) + 0.05


def run_situations(sset: ScenarioSet, cfg: SituationConfig, cache_dir: Path,
                   only: Sequence[str] | None = None, progress: ProgressFn | None = None,
                   on_cycle: Callable[[str, float, list[ChangeReport]], None] | None = None,
                   params: WorldModelParams | None = None) -> list[SituationResult]:
    """Drive and judge every situation of ``sset`` (or those in ``only``) with the
    planner's ``params`` (default: the worldmodel service's defaults)."""
    say = progress or (lambda s: None)
    pairs = [p for p in sset.pairs if p.situation is not None]
    known = [p.situation for p in pairs]
    if only:
        unknown = sorted(set(only) - {str(k) for k in known})
        if unknown:
            raise ValueError(f"unknown situations: {', '.join(unknown)}; known: "
                             f"{', '.join(str(k) for k in known)}")
        pairs = [p for p in pairs if p.situation in only]
    wp = params or WorldModelParams()
    out: list[SituationResult] = []
    surfaces: dict[str, ModelSurface] = {}  # of the model maps, for the mount calibration
    for p in pairs:
        t0 = time.perf_counter()
        name = str(p.situation)
        sensor = sset.sensor_for(p)
        say(f"{name}: model map")
        model, cached = model_map(sset.scenes[p.model], sensor, cfg, cache_dir, p.model)
        wm = WorldModel(world_model_of(sset.scenes[p.model]),
                        move_tolerance=wp.move_tolerance)
        exp = expectation_of(sset, p, wp.pallet_area, wm)
        say(f"{name}: driving")
        hook = None if on_cycle is None else (
            lambda t, reps, n=name: on_cycle(n, t, reps))
        mk = f"{p.model} {sensor.key()}"  # one model map per scene and sensor
        if cfg.mount_calibration and mk not in surfaces:
            surfaces[mk] = ModelSurface.of(model, *_region(sset.search_region))
        run = drive(model, sset.scenes[p.target], sensor, wm, cfg, sset.search_region,
                    _watch_box(p, exp), p.target, wp, hook, surfaces.get(mk))
        res = judge(name, exp, run, cfg.resolution, seconds=time.perf_counter() - t0)
        res.model_cached = cached
        out.append(res)
    return out


def _cell(text: str) -> str:
    return text.replace("|", "\\|")


def markdown_table(results: Sequence[SituationResult]) -> str:
    rows = ["| situation | expected | reported | verdict |", "|---|---|---|---|"]
    for r in results:
        rep = "; ".join(r.reported()) or "nothing"
        rows.append(f"| {r.name} | {_cell(r.expected.text())} | {_cell(rep)} | "
                    f"{_cell(r.verdict)} |")
    return "\n".join(rows)
