"""Scenario sets with ground truth, for measuring change detection (seed section 4.3.5).

A *scenario set* is a few scenes plus ordered (model, target) pairs, each with its ground
truth: which tracked objects are **exceeding** (in the target, not at that place in the model),
**missing** (in the model, not at that place in the target) or **unmoved** (the same in both),
by object id and world box, as in the seed's Table 7.

Two built-in sets:

* :func:`rack_protocol`: the seed's protocol. Five scenarios of one flow rack
  (:func:`~.scene.lab_rack`): ``scenario-0`` is the base, ``scenario-1..4`` each remove, add and
  shift a few boxes of it (shifts move a box 10-30 cm along its lane). All 20 ordered pairs.
* :func:`supermarket_situations`: the situations of MISSION row 9 in a supermarket
  (:func:`~.scene.supermarket`), each a (model, target) pair against one static base scene:
  pallet moved out of its area, pallet missing, rack nudged 3-5 cm, box missing, extra box,
  box shifted along its shelf, box emptied (fill 1 -> 0), a person walking through and another
  robot passing (both *not* changes), an obstacle left in the aisle.

Ground-truth conventions (see :func:`ground_truth`)
--------------------------------------------------
* Only objects of the set's ``tracked_kinds`` are scored (the rack protocol: boxes, as the
  seed counted its test objects; the rack's own boards and uprights are not objects there).
* **A shifted object is one missing entry at its old box and one exceeding entry at its new
  box.** The seed's Table 7 follows this: its counts are consistent with objects at places
  (e.g. scenario 1 has 3 objects, scenario 2 has 4: pair 1->2 is 2 exceeding + 1 missing + 2
  unmoved, pair 2->1 the mirror image), and the seed's detector can only report voxels, so a
  moved box is a hole where it was and a new blob where it is.
* A box whose content level (``fill``) changed is one entry for the content slab between the
  two levels: missing if it emptied, exceeding if it filled up; the box itself is unmoved.
* An object carried by a moved tracked ancestor (a box in a nudged rack) is ``carried``: not
  scored either way, the ancestor's entries stand for it.
* A moving object (a ``path``: people, other robots) is ``transient``: never a change, so
  scored as a negative like an unmoved object; its boxes are its footprints over the recording.
* Every entry records how much of it the sensor can see (``visible_px``: pixels of it in
  ideal QVGA renders from ``VISIBILITY_VIEWS`` poses of the set's sweep, in the scene where it
  exists: the model for missing, the target for exceeding, the smaller of both for unmoved).
  Entries below the set's ``min_visible_px`` cannot be judged from the maps (a box hidden
  behind another) and are excluded from the counts; the generators only change visible boxes.

On disk a set is a folder: ``set.yaml`` (this module's :class:`ScenarioSet` without the
scenes) and ``scenes/<name>.yaml`` (:class:`~.scene.Scene` files).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from enum import StrEnum
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import yaml
from pydantic import BaseModel, ConfigDict, Field, field_validator

from octodiff.common.camera import Intrinsics
from octodiff.sim_feeds.camera import DepthCamera, NoiseConfig
from octodiff.sim_feeds.scene import (
    CONTAINERS,
    ObjectKind,
    Pose,
    RackSpec,
    Scene,
    SceneObject,
    lab_rack,
    loop_pose,
    supermarket,
)
from octodiff.sim_feeds.trajectory import ArmSweep, LoopDrive, Trajectory

FloatArray = npt.NDArray[np.float64]
Vec3 = tuple[float, float, float]
Box6 = tuple[float, float, float, float, float, float]

SET_FILE = "set.yaml"
SCENE_DIR = "scenes"
#: poses sampled along the set's trajectory to measure what the sensor can see
VISIBILITY_VIEWS = 24
#: default threshold: pixels (QVGA, summed over the views) below which an entry is unjudgeable
MIN_VISIBLE_PX = 1000
#: a pose change below these is no change
POSE_TOL_M = 0.005
POSE_TOL_RAD = math.radians(0.5)
FILL_TOL = 0.02
#: default growth of every truth box when matching detections to it (seed: none stated)
MATCH_MARGIN = 0.05
#: step (s) between the footprints of a moving object
TRANSIENT_STEP = 1.0

BUILTIN_SETS = ("rack-protocol", "supermarket")


class Status(StrEnum):
    EXCEEDING = "exceeding"
    MISSING = "missing"
    UNMOVED = "unmoved"
    TRANSIENT = "transient"
    CARRIED = "carried"


POSITIVE = (Status.EXCEEDING, Status.MISSING)
NEGATIVE = (Status.UNMOVED, Status.TRANSIENT)


class TruthEntry(BaseModel):
    """One ground-truth fact of a pair: object ``id`` is ``status``, occupying ``boxes``
    (world axis-aligned ``[xmin, ymin, zmin, xmax, ymax, zmax]``; several for a moving
    object's footprints)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    id: str
    status: Status
    kind: str
    boxes: list[Box6] = Field(min_length=1)
    visible_px: int | None = Field(
        default=None,
        description="sensor pixels on it (see module doc); None: not measured (visible)",
    )
    note: str = ""

    def observable(self, min_visible_px: int) -> bool:
        return self.visible_px is None or self.visible_px >= min_visible_px

    def arrays(self, margin: float = 0.0) -> tuple[FloatArray, FloatArray]:
        b = np.asarray(self.boxes, dtype=np.float64).reshape(-1, 6)
        return b[:, :3] - margin, b[:, 3:] + margin


class SensorSpec(BaseModel):
    """How the robot records a scene: ``arm_sweep`` (:class:`ArmSweep.for_rack`, the seed's
    UR5 sweep) or ``loop_drive`` (:class:`LoopDrive.from_scene`); ``params`` go to the
    trajectory (e.g. ``look_yaw_deg`` of the loop drive)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    trajectory: str = "arm_sweep"
    rack: str | None = None
    laps: float = Field(default=1.0, gt=0)
    speed: float = Field(default=0.6, gt=0)
    duration: float | None = Field(default=None, gt=0)
    params: dict[str, Any] = Field(default_factory=dict)

    @field_validator("trajectory")
    @classmethod
    def _known(cls, v: str) -> str:
        if v not in ("arm_sweep", "loop_drive"):
            raise ValueError(f"trajectory must be arm_sweep or loop_drive, got {v!r}")
        return v

    def make(self, scene: Scene) -> Trajectory:
        kw: dict[str, Any] = dict(self.params)
        if self.duration is not None:
            kw["duration"] = self.duration
        if self.trajectory == "arm_sweep":
            return ArmSweep.for_rack(scene, self.rack, **kw)
        return LoopDrive.from_scene(scene, laps=self.laps, speed=self.speed, **kw)

    def key(self) -> str:
        return self.model_dump_json()


DEFAULT_SENSOR = SensorSpec()


class PairSpec(BaseModel):
    model_config = ConfigDict(extra="forbid")

    name: str
    model: str
    target: str
    situation: str | None = None
    sensor: SensorSpec | None = Field(default=None, description="overrides the set's sensor")
    truth: list[TruthEntry]

    def entries(self, status: Status | Iterable[Status]) -> list[TruthEntry]:
        want = {status} if isinstance(status, Status) else set(status)
        return [e for e in self.truth if e.status in want]

    def counts(self, min_visible_px: int = 0) -> dict[str, int]:
        """Entries per status (observable ones only, as scored), plus the unobservable."""
        out = {s.value: 0 for s in Status}
        out["unobservable"] = 0
        for e in self.truth:
            if e.status in POSITIVE + NEGATIVE and not e.observable(min_visible_px):
                out["unobservable"] += 1
            else:
                out[e.status.value] += 1
        return out


class ScenarioSet(BaseModel):
    """Scenes, pairs and ground truth. ``scenes`` live in their own files on disk."""

    model_config = ConfigDict(extra="forbid")

    name: str
    description: str = ""
    seed: int | None = None
    sensor: SensorSpec = DEFAULT_SENSOR
    search_region: Box6 | None = Field(
        default=None, description="where changes are looked for (seed: a box around the rack)"
    )
    match_margin: float = Field(default=MATCH_MARGIN, ge=0.0)
    min_visible_px: int = Field(default=MIN_VISIBLE_PX, ge=0)
    tracked_kinds: list[str] = Field(default_factory=lambda: [ObjectKind.BOX.value])
    scene_files: dict[str, str] = Field(default_factory=dict)
    scene_notes: dict[str, list[str]] = Field(default_factory=dict)
    pairs: list[PairSpec] = Field(default_factory=list)
    scenes: dict[str, Scene] = Field(default_factory=dict, exclude=True)

    def pair(self, name: str) -> PairSpec:
        for p in self.pairs:
            if p.name == name:
                return p
        raise KeyError(name)

    def find_pair(self, model: str, target: str) -> PairSpec:
        for p in self.pairs:
            if p.model == model and p.target == target:
                return p
        raise KeyError(f"{model} -> {target}")

    def sensor_for(self, pair: PairSpec) -> SensorSpec:
        return pair.sensor or self.sensor

    # ---- files -----------------------------------------------------------------------------

    def save(self, folder: str | Path) -> Path:
        """Write ``folder/set.yaml`` and ``folder/scenes/<name>.yaml``; returns the folder."""
        d = Path(folder)
        (d / SCENE_DIR).mkdir(parents=True, exist_ok=True)
        files = dict(self.scene_files)
        for name, sc in self.scenes.items():
            rel = files.get(name, f"{SCENE_DIR}/{name}.yaml")
            files[name] = rel
            sc.save(d / rel)
        self.scene_files = files
        data = self.model_dump(mode="json", exclude={"scenes"})
        text = yaml.dump(data, Dumper=_Dumper, sort_keys=False, width=100)
        (d / SET_FILE).write_text(text, encoding="utf-8")
        return d

    @classmethod
    def load(cls, folder: str | Path) -> ScenarioSet:
        d = Path(folder)
        f = d / SET_FILE
        if not f.is_file():
            raise FileNotFoundError(f"{d} is not a scenario set: no {SET_FILE}")
        data = yaml.safe_load(f.read_text(encoding="utf-8"))
        s = cls.model_validate(data)
        s.scenes = {name: Scene.load(d / rel) for name, rel in s.scene_files.items()}
        missing = {p.model for p in s.pairs} | {p.target for p in s.pairs}
        missing -= set(s.scenes)
        if missing:
            raise ValueError(f"{f}: pairs use scenes without files: {sorted(missing)}")
        return s


class _Dumper(yaml.SafeDumper):
    """Lists of scalars (boxes, vectors) on one line."""


def _repr_list(dumper: yaml.SafeDumper, data: Sequence[Any]) -> yaml.Node:
    flow = all(isinstance(v, (int, float, str, bool)) or v is None for v in data)
    return dumper.represent_sequence("tag:yaml.org,2002:seq", data, flow_style=flow)


_Dumper.add_representer(list, _repr_list)
_Dumper.add_representer(tuple, _repr_list)


# --------------------------------------------------------------------------------------------
# Geometry helpers
# --------------------------------------------------------------------------------------------

_UNIT_CORNERS = np.array(
    [[x, y, z] for x in (-0.5, 0.5) for y in (-0.5, 0.5) for z in (-0.5, 0.5)], dtype=np.float64
)


def _aabb(world_from_obj: FloatArray, size: Sequence[float], centre: Sequence[float] = (0, 0, 0)
          ) -> Box6:  # fmt: skip
    c = np.asarray(centre, dtype=np.float64) + _UNIT_CORNERS * np.asarray(size, dtype=np.float64)
    w = c @ world_from_obj[:3, :3].T + world_from_obj[:3, 3]
    lo, hi = w.min(axis=0), w.max(axis=0)
    return (
        round(float(lo[0]), 4), round(float(lo[1]), 4), round(float(lo[2]), 4),
        round(float(hi[0]), 4), round(float(hi[1]), 4), round(float(hi[2]), 4),
    )  # fmt: skip


def object_box(scene: Scene, object_id: str, t: float = 0.0) -> Box6:
    """World axis-aligned box of an object's cuboid at time ``t``."""
    return _aabb(scene.world_matrix(object_id, t), scene.get(object_id).size)


def content_box(obj: SceneObject, world_from_obj: FloatArray, f_lo: float, f_hi: float) -> Box6:
    """World box of an open box's content between fill levels ``f_lo < f_hi``."""
    lx, ly, lz = obj.size
    t = min(obj.wall, lx / 4, ly / 4, lz / 4)
    inner = lz - t
    zc = -lz / 2 + t + inner * (f_lo + f_hi) / 2
    return _aabb(world_from_obj, (lx - 2 * t, ly - 2 * t, inner * (f_hi - f_lo)), (0, 0, zc))


def _same_pose(a: FloatArray, b: FloatArray) -> bool:
    if float(np.linalg.norm(a[:3, 3] - b[:3, 3])) > POSE_TOL_M:
        return False
    r = a[:3, :3].T @ b[:3, :3]
    ang = math.acos(max(-1.0, min(1.0, (float(np.trace(r)) - 1.0) / 2.0)))
    return ang <= POSE_TOL_RAD


def grow_box(box: Sequence[float], margin: float) -> Box6:
    b = [float(v) for v in box]
    return (b[0] - margin, b[1] - margin, b[2] - margin, b[3] + margin, b[4] + margin,
            b[5] + margin)  # fmt: skip


# --------------------------------------------------------------------------------------------
# Visibility
# --------------------------------------------------------------------------------------------


def visible_pixels(
    scene: Scene, sensor: SensorSpec, views: int = VISIBILITY_VIEWS
) -> dict[str, int]:
    """Pixels of each object seen in noise-free QVGA renders from ``views`` poses spread over
    the sensor's trajectory (within the camera's range), summed (scaled to
    ``VISIBILITY_VIEWS`` views, so thresholds hold for any ``views``); an object's count includes
    its descendants' (a rack is seen through its boards and boxes). One ray cast per view."""
    traj = sensor.make(scene)
    cam = DepthCamera(scene, Intrinsics.kinect_qvga(), NoiseConfig.ideal())
    ids = scene.ids()
    counts = np.zeros(len(ids) + 1, dtype=np.int64)
    rng = cam.noise
    for t in np.linspace(0.0, traj.duration, max(views, 1), endpoint=False):
        pose = traj.camera_pose(float(t))
        rays = cam.rays(pose)
        hits = cam.raycaster.cast(rays, float(t))
        ok = np.isfinite(hits.t_hit) & (hits.t_hit >= rng.min_range) & (hits.t_hit <= rng.max_range)
        counts += np.bincount(hits.object_index[ok].ravel() + 1, minlength=len(counts))
    scale = VISIBILITY_VIEWS / max(views, 1)  # fewer views (tests): same scale of counts
    own = {oid: int(round(counts[i + 1] * scale)) for i, oid in enumerate(ids)}
    out = dict(own)
    for o in scene.objects:  # an assembly (a rack) is seen through its parts
        p = o.parent
        while p is not None:
            out[p] += own[o.id]
            p = scene.get(p).parent
    return out


# --------------------------------------------------------------------------------------------
# Ground truth
# --------------------------------------------------------------------------------------------


def _footprints(scene: Scene, oid: str, duration: float) -> list[Box6]:
    n = max(int(math.ceil(duration / TRANSIENT_STEP)), 1)
    return [object_box(scene, oid, float(t)) for t in np.linspace(0.0, duration, n + 1)]


def ground_truth(
    model: Scene,
    target: Scene,
    tracked_kinds: Iterable[str] = (ObjectKind.BOX.value,),
    duration: float = 90.0,
    model_px: dict[str, int] | None = None,
    target_px: dict[str, int] | None = None,
) -> list[TruthEntry]:
    """The truth entries of a (model, target) pair (conventions in the module doc). Objects
    are matched by id: same id, same world pose (5 mm, 0.5 deg) and fill -> unmoved; same id
    elsewhere -> missing + exceeding; only in one scene -> missing or exceeding."""
    kinds = {ObjectKind(k) for k in tracked_kinds}
    mm, tm = model.world_matrices(), target.world_matrices()
    m_ids = {o.id: o for o in model.objects if o.kind in kinds}
    t_ids = {o.id: o for o in target.objects if o.kind in kinds}
    order = [o.id for o in model.objects if o.id in m_ids]
    order += [o.id for o in target.objects if o.id in t_ids and o.id not in m_ids]

    def px(table: dict[str, int] | None, oid: str) -> int | None:
        return None if table is None else int(table.get(oid, 0))

    def moved(oid: str) -> bool:
        return oid in m_ids and oid in t_ids and not _same_pose(mm[oid], tm[oid])

    def carried_by(oid: str) -> str | None:
        """The nearest tracked ancestor (present in both) that moved, if ``oid`` kept its pose
        relative to it."""
        o = m_ids[oid]
        p = o.parent
        while p is not None:
            if p in m_ids and p in t_ids and moved(p):
                rel_m = np.linalg.inv(mm[p]) @ mm[oid]
                rel_t = np.linalg.inv(tm[p]) @ tm[oid]
                return p if _same_pose(rel_m, rel_t) else None
            p = model.get(p).parent
        return None

    out: list[TruthEntry] = []
    for oid in order:
        in_m, in_t = oid in m_ids, oid in t_ids
        obj = m_ids[oid] if in_m else t_ids[oid]
        kind = obj.kind.value
        dyn = (in_m and model.is_dynamic(oid)) or (in_t and target.is_dynamic(oid))
        if dyn:
            boxes: list[Box6] = []
            if in_m:
                boxes += _footprints(model, oid, duration)
            if in_t:
                boxes += _footprints(target, oid, duration)
            vis = px(target_px, oid) if in_t else px(model_px, oid)
            out.append(TruthEntry(id=oid, status=Status.TRANSIENT, kind=kind, boxes=boxes,
                                  visible_px=vis, note="moving: not a change"))  # fmt: skip
            continue
        if in_m and not in_t:
            out.append(TruthEntry(id=oid, status=Status.MISSING, kind=kind,
                                  boxes=[object_box(model, oid)], visible_px=px(model_px, oid),
                                  note="removed"))  # fmt: skip
            continue
        if in_t and not in_m:
            out.append(TruthEntry(id=oid, status=Status.EXCEEDING, kind=kind,
                                  boxes=[object_box(target, oid)], visible_px=px(target_px, oid),
                                  note="added"))  # fmt: skip
            continue
        mo, to = m_ids[oid], t_ids[oid]
        if moved(oid):
            anc = carried_by(oid)
            if anc is not None:
                out.append(TruthEntry(id=oid, status=Status.CARRIED, kind=kind,
                                      boxes=[object_box(target, oid)], visible_px=None,
                                      note=f"moved with {anc}"))  # fmt: skip
                continue
            d = tm[oid][:3, 3] - mm[oid][:3, 3]
            note = f"shifted {float(np.linalg.norm(d)):.3f} m"
            out.append(TruthEntry(id=oid, status=Status.MISSING, kind=kind,
                                  boxes=[object_box(model, oid)], visible_px=px(model_px, oid),
                                  note=note + " (old place)"))  # fmt: skip
            out.append(TruthEntry(id=oid, status=Status.EXCEEDING, kind=kind,
                                  boxes=[object_box(target, oid)], visible_px=px(target_px, oid),
                                  note=note + " (new place)"))  # fmt: skip
            continue
        if mo.kind == ObjectKind.BOX and abs(mo.fill - to.fill) > FILL_TOL:
            lo, hi = sorted((mo.fill, to.fill))
            st = Status.MISSING if to.fill < mo.fill else Status.EXCEEDING
            vis = px(model_px, oid) if st == Status.MISSING else px(target_px, oid)
            out.append(TruthEntry(id=f"{oid}#content", status=st, kind="content",
                                  boxes=[content_box(mo, mm[oid], lo, hi)], visible_px=vis,
                                  note=f"fill {mo.fill:g} -> {to.fill:g}"))  # fmt: skip
        vm, vt = px(model_px, oid), px(target_px, oid)
        vis = None if vm is None or vt is None else min(vm, vt)
        out.append(TruthEntry(id=oid, status=Status.UNMOVED, kind=kind,
                              boxes=[object_box(model, oid)], visible_px=vis))  # fmt: skip
    return out


def _duration(sensor: SensorSpec, scene: Scene) -> float:
    return float(sensor.make(scene).duration)


def make_pairs(
    scenes: dict[str, Scene],
    pairs: Sequence[tuple[str, str]] | None = None,
    sensor: SensorSpec = DEFAULT_SENSOR,
    tracked_kinds: Sequence[str] = (ObjectKind.BOX.value,),
    names: Sequence[str] | None = None,
    situations: Sequence[str | None] | None = None,
    sensors: Sequence[SensorSpec | None] | None = None,
    views: int = VISIBILITY_VIEWS,
) -> list[PairSpec]:
    """Pairs with their ground truth; default all ordered pairs of ``scenes``."""
    keys = list(scenes)
    pl = list(pairs) if pairs is not None else [(a, b) for a in keys for b in keys if a != b]
    vis_cache: dict[tuple[str, str], dict[str, int]] = {}

    def vis(name: str, sp: SensorSpec) -> dict[str, int]:
        k = (name, sp.key())
        if k not in vis_cache:
            vis_cache[k] = visible_pixels(scenes[name], sp, views)
        return vis_cache[k]

    out = []
    for i, (a, b) in enumerate(pl):
        own = sensors[i] if sensors is not None else None
        sp = own or sensor
        truth = ground_truth(scenes[a], scenes[b], tracked_kinds, _duration(sp, scenes[b]),
                             vis(a, sp), vis(b, sp))  # fmt: skip
        out.append(PairSpec(
            name=names[i] if names is not None else f"{a}->{b}", model=a, target=b,
            situation=situations[i] if situations is not None else None, sensor=own,
            truth=truth,
        ))  # fmt: skip
    return out


# --------------------------------------------------------------------------------------------
# Lanes of a flow rack (for generating edits)
# --------------------------------------------------------------------------------------------

_GAP = RackSpec().box_gap
_CLEAR = RackSpec().lane_clearance
_STOP = 0.02  # length of the lane taken by the stop bar


@dataclass
class Lane:
    """One lane of a rack layer: boxes queued along the layer's y axis at lateral ``x``."""

    layer: str
    feed: bool  # feed layer (queue at the front, -y) or evacuation slope (queue at +y)
    x: float
    width: float  # lateral room of the lane (box width + clearance)
    y_lo: float  # usable interval along the layer
    y_hi: float
    boxes: list[SceneObject]

    def extents(self, skip: str | None = None) -> list[tuple[float, float]]:
        return sorted(
            (b.pose.xyz[1] - b.size[0] / 2, b.pose.xyz[1] + b.size[0] / 2)
            for b in self.boxes
            if b.id != skip
        )

    def free_along(self, box: SceneObject) -> tuple[float, float]:
        """How far ``box`` can move towards -y and +y without touching others or the ends."""
        y = box.pose.xyz[1]
        half = box.size[0] / 2
        lo, hi = y - half, y + half
        back = self.y_lo
        fwd = self.y_hi
        for a, b in self.extents(skip=box.id):
            if b <= lo + 1e-9:
                back = max(back, b + _GAP)
            elif a >= hi - 1e-9:
                fwd = min(fwd, a - _GAP)
        return max(lo - back, 0.0), max(fwd - hi, 0.0)


def rack_lanes(scene: Scene, rack_id: str = "rack-1") -> list[Lane]:
    """The occupied lanes of a rack's layers (boxes grouped by lateral position)."""
    lanes: list[Lane] = []
    for layer in scene.children(rack_id):
        if layer.kind not in (ObjectKind.SHELF, ObjectKind.SLOPE):
            continue
        feed = layer.kind == ObjectKind.SHELF
        length = layer.size[1]
        y_lo, y_hi = (-length / 2 + _STOP, length / 2) if feed else (-length / 2,
                                                                     length / 2 - _STOP)
        groups: list[list[SceneObject]] = []
        for b in sorted(scene.children(layer.id), key=lambda o: o.pose.xyz[0]):
            if b.kind != ObjectKind.BOX:
                continue
            if groups and abs(groups[-1][0].pose.xyz[0] - b.pose.xyz[0]) < 0.05:
                groups[-1].append(b)
            else:
                groups.append([b])
        for g in groups:
            x = float(np.mean([b.pose.xyz[0] for b in g]))
            lanes.append(Lane(layer.id, feed, x, max(b.size[1] for b in g) + _CLEAR, y_lo,
                              y_hi, g))  # fmt: skip
    return lanes


def _free_x(scene: Scene, layer: SceneObject, lanes: list[Lane]) -> list[tuple[float, float]]:
    """Lateral intervals of a layer that no lane uses."""
    half = layer.size[0] / 2
    used = sorted((ln.x - ln.width / 2, ln.x + ln.width / 2) for ln in lanes
                  if ln.layer == layer.id and ln.boxes)  # fmt: skip
    out, x = [], -half
    for a, b in used:
        if a > x:
            out.append((x, a))
        x = max(x, b)
    if x < half:
        out.append((x, half))
    return out


def _new_box(layer: SceneObject, box_id: str, ctype: str, x: float, y: float, fill: float
             ) -> SceneObject:  # fmt: skip
    c = CONTAINERS[ctype]
    return SceneObject(
        id=box_id, kind=ObjectKind.BOX, size=c.size,
        pose=Pose(xyz=(round(x, 5), round(y, 5), round(layer.size[2] / 2 + c.size[2] / 2 + 1e-4,
                                                        5)),
                  rpy=(0.0, 0.0, round(math.pi / 2, 9))),
        parent=layer.id, ref=c.name, fill=round(fill, 3),
    )  # fmt: skip


def _replace(scene: Scene, objs: list[SceneObject]) -> Scene:
    return scene.model_copy(update={"objects": objs})


def _overlap(a: Box6, b: Box6, shrink: float = 0.03) -> bool:
    return all(
        min(a[i + 3], b[i + 3]) - max(a[i], b[i]) > 2 * shrink for i in range(3)
    )


@dataclass
class Claims:
    """Places boxes take in any scenario of a set (shared by the scenarios' editors), so a box
    added or shifted in one scenario never lands where another scenario has a box: every pair
    then differs by whole boxes, not by a box swapped for a look-alike in the same spot, and a
    box is shifted in at most one scenario (two shifts of one box would differ by less than
    the 10 cm minimum)."""

    places: dict[str, list[Box6]]
    shifted: set[str]

    @classmethod
    def of(cls, scene: Scene) -> Claims:
        return cls({b.id: [object_box(scene, b.id)] for b in scene.of_kind(ObjectKind.BOX)},
                   set())  # fmt: skip

    def free(self, oid: str, box: Box6) -> bool:
        return not any(
            _overlap(box, b) for k, bs in self.places.items() if k != oid for b in bs
        )

    def take(self, oid: str, box: Box6) -> None:
        self.places.setdefault(oid, []).append(box)


@dataclass
class _Editor:
    """Applies remove / add / shift edits to a rack scene, keeping every changed box visible
    to the sensor and clear of the places other scenarios use (``claims``)."""

    scene: Scene
    sensor: SensorSpec
    rng: np.random.Generator
    counters: dict[str, int]  # next box number per layer (shared across scenarios)
    min_px: int
    claims: Claims
    rack_id: str = "rack-1"
    views: int = VISIBILITY_VIEWS

    def __post_init__(self) -> None:
        self.touched: set[str] = set()
        self.notes: list[str] = []
        self._px = visible_pixels(self.scene, self.sensor, self.views)

    def _visible(self, scene: Scene, oid: str) -> bool:
        return visible_pixels(scene, self.sensor, self.views).get(oid, 0) >= self.min_px

    def _candidates(self) -> list[SceneObject]:
        return [b for ln in rack_lanes(self.scene, self.rack_id) for b in ln.boxes
                if b.id not in self.touched and self._px.get(b.id, 0) >= self.min_px]  # fmt: skip

    def remove(self) -> bool:
        cand = self._candidates()
        if not cand:
            return False
        b = cand[int(self.rng.integers(len(cand)))]
        self.scene = _replace(self.scene, [o for o in self.scene.objects if o.id != b.id])
        self.touched.add(b.id)
        self.notes.append(f"removed {b.id} ({b.ref})")
        return True

    def shift(self, lo: float = 0.10, hi: float = 0.30) -> bool:
        lanes = {b.id: ln for ln in rack_lanes(self.scene, self.rack_id) for b in ln.boxes}
        opts: list[tuple[SceneObject, int, float]] = []
        for b in self._candidates():
            if b.id in self.claims.shifted:
                continue
            back, fwd = lanes[b.id].free_along(b)
            for sign, room in ((-1, back), (1, fwd)):
                if room >= lo:
                    opts.append((b, sign, min(room, hi)))
        order = self.rng.permutation(len(opts))
        for k in order.tolist():
            b, sign, room = opts[k]
            d = sign * float(self.rng.uniform(lo, room))
            x, y, z = b.pose.xyz
            nb = b.model_copy(update={"pose": Pose(xyz=(x, round(y + d, 5), z), rpy=b.pose.rpy)})
            sc = _replace(self.scene, [nb if o.id == b.id else o for o in self.scene.objects])
            place = object_box(sc, b.id)
            if self.claims.free(b.id, place) and self._visible(sc, b.id):
                self.scene = sc
                self.touched.add(b.id)
                self.claims.shifted.add(b.id)
                self.claims.take(b.id, place)
                self.notes.append(f"shifted {b.id} ({b.ref}) {d:+.3f} m along its lane")
                return True
        return False

    def add(self) -> bool:
        lanes = rack_lanes(self.scene, self.rack_id)
        opts: list[tuple[SceneObject, str, float, float]] = []  # layer, ctype, x, y
        for ln in lanes:
            layer = self.scene.get(ln.layer)
            ctype = str(ln.boxes[0].ref)
            length = CONTAINERS[ctype].size[0]
            ext = ln.extents()
            if ln.feed:  # the back of the queue
                y = ext[-1][1] + _GAP + length / 2
                if y + length / 2 <= ln.y_hi:
                    opts.append((layer, ctype, ln.x, y))
            else:
                y = ext[0][0] - _GAP - length / 2
                if y - length / 2 >= ln.y_lo:
                    opts.append((layer, ctype, ln.x, y))
        for layer in self.scene.children(self.rack_id):
            if layer.kind not in (ObjectKind.SHELF, ObjectKind.SLOPE):
                continue
            feed = layer.kind == ObjectKind.SHELF
            for a, b in _free_x(self.scene, layer, lanes):
                for ctype, c in CONTAINERS.items():
                    w = c.size[1] + _CLEAR
                    if b - a < w:
                        continue
                    half_len = layer.size[1] / 2
                    y = (-half_len + _STOP + 0.02 + c.size[0] / 2 if feed
                         else half_len - _STOP - 0.02 - c.size[0] / 2)  # fmt: skip
                    for x in np.arange(a + w / 2, b - w / 2 + 1e-9, 0.05):
                        opts.append((layer, ctype, float(x), y))
        for k in self.rng.permutation(len(opts)).tolist():
            layer, ctype, x, y = opts[k]
            n = self.counters.get(layer.id, 1)
            bid = f"{layer.id}/box-{n:02d}"
            feed = layer.kind == ObjectKind.SHELF
            fill = float(self.rng.uniform(0.5, 1.0)) if feed else 0.0
            x_j = x + float(self.rng.normal(0.0, 0.003))
            box = _new_box(layer, bid, ctype, x_j, y, fill)
            sc = _replace(self.scene, [*self.scene.objects, box])
            place = object_box(sc, bid)
            if self.claims.free(bid, place) and self._visible(sc, bid):
                self.scene = sc
                self.claims.take(bid, place)
                self.counters[layer.id] = n + 1
                self.touched.add(bid)
                self.notes.append(f"added {bid} ({ctype}) on {layer.id} at x={x_j:+.3f}")
                return True
        return False


def _box_counters(scene: Scene) -> dict[str, int]:
    out: dict[str, int] = {}
    for o in scene.of_kind(ObjectKind.BOX):
        if o.parent is None:
            continue
        try:
            n = int(o.id.rsplit("box-", 1)[1])
        except (IndexError, ValueError):
            continue
        out[o.parent] = max(out.get(o.parent, 1), n + 1)
    return out


#: (removed, added, shifted) boxes of scenario 1, 2, ... against scenario 0
#: (scenario 4 is the heavy-removal one, like the seed's scenario with the emptied rack). An
#: edit with no free, visible place left is skipped and noted in ``scene_notes``.
RACK_PLAN: tuple[tuple[int, int, int], ...] = ((1, 1, 1), (2, 0, 1), (1, 2, 1), (3, 0, 0))


def rack_scenarios(
    seed: int = 0,
    n: int = 5,
    plan: Sequence[tuple[int, int, int]] = RACK_PLAN,
    sensor: SensorSpec = DEFAULT_SENSOR,
    min_visible_px: int = MIN_VISIBLE_PX,
    views: int = VISIBILITY_VIEWS,
) -> tuple[dict[str, Scene], dict[str, list[str]]]:
    """``scenario-0`` = ``lab_rack(seed)``; ``scenario-i`` applies ``plan[i-1]`` (removes,
    adds, shifts; cycled) to it with ``rng([seed, i])``. Returns scenes and edit notes."""
    base = lab_rack(seed)
    base = base.model_copy(update={"name": "scenario-0"})
    scenes = {"scenario-0": base}
    notes: dict[str, list[str]] = {"scenario-0": [f"base: lab_rack({seed})"]}
    counters = _box_counters(base)
    claims = Claims.of(base)
    for i in range(1, n):
        rem, add, sh = plan[(i - 1) % len(plan)]
        ed = _Editor(base, sensor, np.random.default_rng([seed, i]), counters, min_visible_px,
                     claims, views=views)  # fmt: skip
        for op, count in (("remove", rem), ("shift", sh), ("add", add)):
            for _ in range(count):
                if not getattr(ed, op)():
                    ed.notes.append(f"could not {op} a box: no free, visible place")
        name = f"scenario-{i}"
        scenes[name] = ed.scene.model_copy(update={"name": name})
        notes[name] = ed.notes
    return scenes, notes


def rack_search_region(scene: Scene, rack_id: str = "rack-1", margin: float = 0.05) -> Box6:
    """The seed's searchable region: the rack's box grown by ``margin``, above the floor."""
    b = object_box(scene, rack_id)
    g = grow_box(b, margin)
    return (round(g[0], 3), round(g[1], 3), 0.03, round(g[3], 3), round(g[4], 3), round(g[5], 3))


def rack_protocol(
    seed: int = 0,
    n: int = 5,
    plan: Sequence[tuple[int, int, int]] = RACK_PLAN,
    min_visible_px: int = MIN_VISIBLE_PX,
    views: int = VISIBILITY_VIEWS,
) -> ScenarioSet:
    """The seed's evaluation protocol (5 rack scenarios, all 20 ordered pairs). ``views``:
    renders per visibility check (fewer is faster and coarser)."""
    sensor = SensorSpec(trajectory="arm_sweep")
    scenes, notes = rack_scenarios(seed, n, plan, sensor, min_visible_px, views)
    pairs = make_pairs(scenes, None, sensor, (ObjectKind.BOX.value,), views=views)
    return ScenarioSet(
        name="rack-protocol",
        description=(
            f"Seed protocol (dissertation 4.3.5): {n} scenarios of lab_rack({seed}) with boxes "
            "removed, added and shifted 10-30 cm along their lanes; all ordered pairs."
        ),
        seed=seed,
        sensor=sensor,
        search_region=rack_search_region(scenes["scenario-0"]),
        min_visible_px=min_visible_px,
        tracked_kinds=[ObjectKind.BOX.value],
        scenes=scenes,
        scene_notes=notes,
        pairs=pairs,
    )


# --------------------------------------------------------------------------------------------
# Supermarket situations
# --------------------------------------------------------------------------------------------

SUPERMARKET_KINDS = tuple(k.value for k in (
    ObjectKind.BOX, ObjectKind.PALLET, ObjectKind.RACK, ObjectKind.OBSTACLE, ObjectKind.PERSON,
    ObjectKind.ROBOT,
))  # fmt: skip

#: situation name -> what it is and whether it is a change
SITUATIONS: dict[str, str] = {
    "pallet-moved": "a pallet put down 0.4-0.6 m out of its area (missing + exceeding)",
    "pallet-missing": "a pallet taken away (missing)",
    "rack-nudged": "a rack pushed 3-5 cm (missing + exceeding rack; its boxes move with it)",
    "box-missing": "a box taken from a rack (missing)",
    "extra-box": "a box added to a rack (exceeding)",
    "box-shifted": "a box 10-30 cm back along its lane (missing + exceeding)",
    "box-emptied": "a full box (fill 1) emptied (fill 0): its content is missing",
    "person-walking": "a person walks through the aisle: transient, not a change",
    "obstacle-in-aisle": "a trolley left in the aisle (exceeding)",
    "robot-passing": "another robot drives past: transient (its pose is in the World Model)",
}


def _static(scene: Scene) -> Scene:
    keep = [o for o in scene.objects if not scene.is_dynamic(o.id)]
    return _replace(scene, keep)


def _with(scene: Scene, name: str, objs: list[SceneObject]) -> Scene:
    return scene.model_copy(update={"name": name, "objects": objs})


def _swap(scene: Scene, new: SceneObject) -> list[SceneObject]:
    return [new if o.id == new.id else o for o in scene.objects]


#: what a pallet put down elsewhere keeps clear of every other object, m
PALLET_CLEARANCE = 0.05


def put_down_pallet(scene: Scene, pid: str, d: float, pallets: Sequence[str]
                    ) -> tuple[str, float, SceneObject]:
    """Pallet ``pid`` moved by ``d`` along x onto free floor: a pallet is never put down
    into another object. When ``d`` lands it in one, the other way (``-d``); when both do,
    the next pallet (in ``pallets`` order) that has room. The rng is not drawn from again,
    so sets where the first choice was free are unchanged."""
    # the others stay where they are: their boxes once
    others = {o.id: object_box(scene, o.id) for o in scene.objects if o.kind in (
        ObjectKind.PALLET, ObjectKind.RACK, ObjectKind.OBSTACLE, ObjectKind.WALL)}
    order = [pid, *[q for q in pallets if q != pid]]
    for cand in order:
        p = scene.get(cand)
        x, y, z = p.pose.xyz
        for dd in (d, -d):
            moved = p.model_copy(update={"pose": Pose(xyz=(round(x + dd, 5), y, z),
                                                      rpy=p.pose.rpy)})
            trial = _with(scene, "trial", _swap(scene, moved))
            box = grow_box(object_box(trial, cand), PALLET_CLEARANCE)
            if not any(_overlap(box, b, 0.0) for o, b in others.items() if o != cand):
                return cand, dd, moved
    raise RuntimeError("no pallet of the scene can be put down 0.4-0.6 m along x on free floor")


def supermarket_situations(
    seed: int = 0, min_visible_px: int = MIN_VISIBLE_PX, views: int = VISIBILITY_VIEWS
) -> ScenarioSet:
    """Definitions and ground truth of the MISSION row-9 situations (see :data:`SITUATIONS`),
    each a pair ``base -> <situation>``. The base is ``supermarket(seed)`` without its moving
    objects (the World Model's static view); the robot drives the loop aisle once looking at
    the racks (``look_yaw_deg`` 70, left) or, for the pallet situations, at the pallets along
    the walls (-70, right)."""
    full = supermarket(seed)
    rng = np.random.default_rng([seed, 99])
    base = _static(full).model_copy(update={"name": "base"})
    racks_view = SensorSpec(trajectory="loop_drive")
    pallet_view = SensorSpec(trajectory="loop_drive", params={"look_yaw_deg": -70.0})
    px_racks = visible_pixels(base, racks_view, views)
    px_pallets = visible_pixels(base, pallet_view, views)

    def pick(ids: list[str], px: dict[str, int]) -> str:
        vis = [i for i in ids if px.get(i, 0) >= min_visible_px] or ids
        return vis[int(rng.integers(len(vis)))]

    # the box to empty is full in the base, so the pair is "full vs empty"
    boxes = [o.id for o in base.of_kind(ObjectKind.BOX)]
    feed_boxes = [b for b in boxes if "/evac/" not in b]
    empty_id = pick(feed_boxes, px_racks)
    base = _with(base, "base", _swap(base, base.get(empty_id).model_copy(update={"fill": 1.0})))
    scenes: dict[str, Scene] = {"base": base}
    notes: dict[str, list[str]] = {"base": [f"supermarket({seed}) without moving objects"]}
    sensors: dict[str, SensorSpec] = {}

    # pallets
    pallets = [o.id for o in base.of_kind(ObjectKind.PALLET)]
    pid = pick(pallets, px_pallets)
    d = float(rng.uniform(0.4, 0.6)) * (1 if rng.random() < 0.5 else -1)
    pid, d, moved = put_down_pallet(base, pid, d, pallets)
    scenes["pallet-moved"] = _with(base, "pallet-moved", _swap(base, moved))
    notes["pallet-moved"] = [f"{pid} moved {d:+.2f} m along x"]
    sensors["pallet-moved"] = pallet_view
    pid2 = pick([q for q in pallets if q != pid], px_pallets)
    scenes["pallet-missing"] = _with(base, "pallet-missing",
                                     [o for o in base.objects if o.id != pid2])  # fmt: skip
    notes["pallet-missing"] = [f"{pid2} removed"]
    sensors["pallet-missing"] = pallet_view

    # rack nudged 3-5 cm in a random horizontal direction
    racks = [o.id for o in base.of_kind(ObjectKind.RACK)]
    rid = pick(racks, px_racks)
    r = base.get(rid)
    dist, ang = float(rng.uniform(0.03, 0.05)), float(rng.uniform(0, 2 * math.pi))
    rx, ry, rz = r.pose.xyz
    nudged = r.model_copy(update={"pose": Pose(
        xyz=(round(rx + dist * math.cos(ang), 5), round(ry + dist * math.sin(ang), 5), rz),
        rpy=r.pose.rpy)})  # fmt: skip
    scenes["rack-nudged"] = _with(base, "rack-nudged", _swap(base, nudged))
    notes["rack-nudged"] = [f"{rid} nudged {dist * 100:.1f} cm at {math.degrees(ang):.0f} deg"]

    # boxes: missing, extra, shifted (visible ones, via the rack editor)
    counters = _box_counters(base)
    claims = Claims.of(base)
    bid = pick([b for b in boxes if b != empty_id], px_racks)
    scenes["box-missing"] = _with(base, "box-missing", [o for o in base.objects if o.id != bid])
    notes["box-missing"] = [f"removed {bid}"]
    for sit, op in (("extra-box", "add"), ("box-shifted", "shift")):
        done = False
        for rk in rng.permutation(len(racks)).tolist():
            ed = _Editor(base, racks_view, rng, counters, min_visible_px, claims,
                         rack_id=racks[rk], views=views)  # fmt: skip
            ed.touched.add(empty_id)
            if getattr(ed, op)():
                scenes[sit] = _with(ed.scene, sit, list(ed.scene.objects))
                notes[sit] = ed.notes
                done = True
                break
        if not done:
            raise RuntimeError(f"no rack of supermarket({seed}) allows {sit}")
    # empty vs full
    scenes["box-emptied"] = _with(
        base, "box-emptied", _swap(base, base.get(empty_id).model_copy(update={"fill": 0.0}))
    )
    notes["box-emptied"] = [f"{empty_id} fill 1 -> 0"]

    # dynamic: a person walking, another robot passing (taken from the generated scene)
    person = next(o for o in full.of_kind(ObjectKind.PERSON))
    scenes["person-walking"] = _with(base, "person-walking", [*base.objects, person])
    notes["person-walking"] = [f"{person.id} walks along the aisle"]
    robot = next(o for o in full.of_kind(ObjectKind.ROBOT))
    scenes["robot-passing"] = _with(base, "robot-passing", [*base.objects, robot])
    notes["robot-passing"] = [f"{robot.id} drives the loop the other way"]

    # a trolley left in the aisle, on the island side of the driven line
    loop = base.meta["loop"]
    per_half = loop["half_extents"]
    s = float(rng.uniform(0.0, 1.0)) * 2 * (per_half[0] + per_half[1])
    xy, hd = loop_pose([s], loop["centre"], (per_half[0] - 0.7, per_half[1] - 0.7),
                       max(loop["corner_radius"] - 0.7, 0.05))  # fmt: skip
    trolley = SceneObject(
        id="obstacle-99", kind=ObjectKind.OBSTACLE, size=(0.8, 0.5, 1.0),
        pose=Pose(xyz=(round(float(xy[0, 0]), 4), round(float(xy[0, 1]), 4), 0.5),
                  rpy=(0.0, 0.0, round(float(hd[0]), 5))),
    )  # fmt: skip
    scenes["obstacle-in-aisle"] = _with(base, "obstacle-in-aisle", [*base.objects, trolley])
    notes["obstacle-in-aisle"] = [f"{trolley.id} (0.8 x 0.5 x 1.0 m) at {trolley.pose.xyz}"]

    sits = list(SITUATIONS)
    pairs = make_pairs(
        scenes, [("base", s_) for s_ in sits], racks_view, SUPERMARKET_KINDS,
        names=[f"base->{s_}" for s_ in sits], situations=sits,
        sensors=[sensors.get(s_) for s_ in sits], views=views,
    )  # fmt: skip
    hall = base.meta.get("hall", [14.0, 10.0])
    return ScenarioSet(
        name="supermarket",
        description=f"MISSION row 9 situations in supermarket({seed}), each base -> situation.",
        seed=seed,
        sensor=racks_view,
        search_region=(-hall[0] / 2, -hall[1] / 2, 0.03, hall[0] / 2, hall[1] / 2, 2.5),
        min_visible_px=min_visible_px,
        tracked_kinds=list(SUPERMARKET_KINDS),
        scenes=scenes,
        scene_notes=notes,
        pairs=pairs,
    )


# --------------------------------------------------------------------------------------------
# Built-in sets by name
# --------------------------------------------------------------------------------------------

_BUILTIN: dict[str, Callable[[int], ScenarioSet]] = {
    "rack-protocol": lambda s: rack_protocol(s),
    "supermarket": lambda s: supermarket_situations(s),
}


def builtin_set(name: str, seed: int = 0) -> ScenarioSet:
    if name not in _BUILTIN:
        raise KeyError(f"unknown scenario set {name!r}; built in: {', '.join(BUILTIN_SETS)}")
    return _BUILTIN[name](seed)


def open_set(source: str | Path, out_dir: str | Path | None = None, seed: int = 0) -> ScenarioSet:
    """A scenario set from a folder, or a built-in name (generated, and saved to
    ``out_dir/set`` when given, or loaded from there if it was generated before with the
    same seed: delete that folder to regenerate)."""
    p = Path(source)
    if (p / SET_FILE).is_file():
        return ScenarioSet.load(p)
    name = str(source)
    if name in _BUILTIN:
        if out_dir is not None:
            d = Path(out_dir) / "set"
            if (d / SET_FILE).is_file():
                s = ScenarioSet.load(d)
                if s.name == name and s.seed == seed:
                    return s
            s = builtin_set(name, seed)
            s.save(d)
            return s
        return builtin_set(name, seed)
    raise FileNotFoundError(
        f"{source}: neither a scenario set folder (with {SET_FILE}) nor a built-in set "
        f"({', '.join(BUILTIN_SETS)})"
    )


__all__ = [
    "BUILTIN_SETS",
    "MATCH_MARGIN",
    "Claims",
    "MIN_VISIBLE_PX",
    "NEGATIVE",
    "PALLET_CLEARANCE",
    "POSITIVE",
    "RACK_PLAN",
    "SITUATIONS",
    "Lane",
    "PairSpec",
    "ScenarioSet",
    "SensorSpec",
    "Status",
    "TruthEntry",
    "builtin_set",
    "content_box",
    "ground_truth",
    "grow_box",
    "make_pairs",
    "object_box",
    "open_set",
    "put_down_pallet",
    "rack_lanes",
    "rack_protocol",
    "rack_scenarios",
    "rack_search_region",
    "supermarket_situations",
    "visible_pixels",
]
