"""Synthetic kitting-supermarket scenes: a pydantic scene model (saved as YAML or JSON),
seeded generators modelled on the seed dissertation's use case, and conversion to an open3d
``RaycastingScene`` with a map from hit triangles back to object ids.

Geometry conventions
--------------------
* Every object is a cuboid of ``size = [L, W, H]`` metres along its local x, y, z axes, with
  its local frame at the cuboid's **centre**. ``pose`` is that frame relative to the parent's
  frame (the world when ``parent`` is ``None``); rotations are fixed-axis roll/pitch/yaw.
* ``shape`` says how it is drawn: ``cuboid`` (solid), ``open_box`` (open-top container: a
  bottom and four walls of ``wall`` thickness, plus a content block filling ``fill`` of the
  inner height) or ``none`` (an assembly such as a rack: only its children are drawn).
* A moving object has a ``path`` (waypoints with times); the path gives the object's position
  and yaw in the parent frame at time t, its ``pose`` keeps roll and pitch.
* Racks: local x runs along the picking face, y from the front (y < 0, the picking side, faces
  -y) to the back, z up. Feed layers are inclined with their front end lower so full boxes slide
  to the front by gravity; the evacuation slope on top is inclined the other way, so empty boxes
  put on it at the front slide to the back.

Id scheme (stable, human readable; the World Model uses the same ids)
--------------------------------------------------------------------
``floor``, ``wall-1``..; ``rack-1``..; inside a rack ``rack-1/upright-1``..``-4``,
``rack-1/back`` (back panel), ``rack-1/L1``, ``rack-1/L2`` (inclined feed layers, bottom up),
``rack-1/evac`` (evacuation slope), ``rack-1/L1/stop`` (front stop bar of a layer), boxes
``rack-1/L1/box-01``.. (numbered lane by lane from -x to +x, front to back); ``pallet-1``..,
``person-1``.., ``robot-2``.. (``robot-1`` is the observing robot), ``obstacle-1``..
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from enum import StrEnum
from pathlib import Path as FsPath
from typing import Any

import numpy as np
import numpy.typing as npt
import open3d as o3d
import yaml
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from octodiff.common.frames import transform_from_xyz_rpy

Vec3 = tuple[float, float, float]
FloatArray = npt.NDArray[np.float64]

# --------------------------------------------------------------------------------------------
# Catalogue of the seed's containers and pallets (dissertation Tables 1 and 2)
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ContainerType:
    name: str  # unique key
    ref: str  # the use case's reference code
    size: Vec3  # L, W, H in metres
    stores: str


#: Small boxes (seed Table 1). 06432 comes in two sizes, hence two keys.
CONTAINERS: dict[str, ContainerType] = {
    c.name: c
    for c in (
        ContainerType("06432-594", "06432", (0.594, 0.396, 0.314), "engine pipe & thermal shield"),
        ContainerType(
            "06432-396", "06432", (0.396, 0.297, 0.213), "engine support & thermal shield"
        ),
        ContainerType("06422", "06422", (0.594, 0.396, 0.214), "engine support"),
        ContainerType("BNA20", "BNA20", (0.600, 0.400, 0.200), "engine support"),
        ContainerType("ANC20", "ANC20", (0.400, 0.300, 0.200), "engine support"),
    )
}

#: Large containers standing on the floor (seed Table 2).
PALLETS: dict[str, ContainerType] = {
    c.name: c
    for c in (
        ContainerType("00081", "00081", (1.150, 0.800, 0.730), "alternator & starter"),
        ContainerType("63396", "63396", (1.200, 1.000, 0.910), "alternator"),
        ContainerType("CCF75", "CCF75", (1.200, 1.000, 0.900), "alternator"),
        ContainerType("CAF75", "CAF75", (1.200, 1.000, 0.900), "starter"),
        ContainerType("CCF60", "CCF60", (1.200, 1.000, 0.900), "starter"),
        ContainerType("16396", "16396", (1.130, 0.970, 0.860), "air conditioning compressor"),
        ContainerType("17306", "17306", (1.130, 0.970, 0.700), "air conditioning compressor"),
    )
}


# --------------------------------------------------------------------------------------------
# Model
# --------------------------------------------------------------------------------------------


class ObjectKind(StrEnum):
    FLOOR = "floor"
    WALL = "wall"
    RACK = "rack"
    UPRIGHT = "upright"
    SHELF = "shelf"  # an inclined feed layer board
    SLOPE = "slope"  # the evacuation slope board
    BACK_PANEL = "back_panel"
    STOP = "stop"  # front stop bar of a layer
    BOX = "box"
    PALLET = "pallet"
    PERSON = "person"
    ROBOT = "robot"
    OBSTACLE = "obstacle"


class Shape(StrEnum):
    CUBOID = "cuboid"
    OPEN_BOX = "open_box"
    NONE = "none"


_DEFAULT_SHAPE = {ObjectKind.RACK: Shape.NONE, ObjectKind.BOX: Shape.OPEN_BOX}

#: Default colours (RGB 0..1) per kind, used by the colour renderer.
KIND_COLOURS: dict[ObjectKind, Vec3] = {
    ObjectKind.FLOOR: (0.55, 0.55, 0.52),
    ObjectKind.WALL: (0.85, 0.84, 0.80),
    ObjectKind.RACK: (0.6, 0.6, 0.6),
    ObjectKind.UPRIGHT: (0.20, 0.35, 0.70),
    ObjectKind.SHELF: (0.75, 0.55, 0.20),
    ObjectKind.SLOPE: (0.85, 0.65, 0.25),
    ObjectKind.BACK_PANEL: (0.70, 0.70, 0.72),
    ObjectKind.STOP: (0.9, 0.75, 0.1),
    ObjectKind.BOX: (0.15, 0.45, 0.80),
    ObjectKind.PALLET: (0.60, 0.45, 0.30),
    ObjectKind.PERSON: (0.85, 0.35, 0.25),
    ObjectKind.ROBOT: (0.95, 0.60, 0.10),
    ObjectKind.OBSTACLE: (0.30, 0.65, 0.30),
}


#: Box colours per container type (plastic KLT-like colours), so types are told apart.
REF_COLOURS: dict[str, Vec3] = {
    "06432-594": (0.15, 0.40, 0.80),
    "06432-396": (0.35, 0.60, 0.90),
    "06422": (0.45, 0.47, 0.50),
    "BNA20": (0.18, 0.18, 0.20),
    "ANC20": (0.20, 0.60, 0.35),
}


class Pose(BaseModel):
    """Position of the object's centre and fixed-axis roll/pitch/yaw (radians), relative to
    the parent. ``{"xyz": [...], "yaw": a}`` is accepted as shorthand for ``rpy=[0, 0, a]``."""

    model_config = ConfigDict(frozen=True)

    xyz: Vec3 = (0.0, 0.0, 0.0)
    rpy: Vec3 = (0.0, 0.0, 0.0)

    @model_validator(mode="before")
    @classmethod
    def _yaw_shorthand(cls, data: Any) -> Any:
        if isinstance(data, dict) and "yaw" in data:
            d = dict(data)
            yaw = float(d.pop("yaw"))
            if "rpy" in d:
                raise ValueError("give either yaw or rpy, not both")
            d["rpy"] = (0.0, 0.0, yaw)
            return d
        return data

    @property
    def yaw(self) -> float:
        return self.rpy[2]

    def matrix(self) -> FloatArray:
        return transform_from_xyz_rpy(self.xyz, self.rpy)


class Waypoint(BaseModel):
    model_config = ConfigDict(frozen=True)

    t: float
    xyz: Vec3
    yaw: float = 0.0


class ObjectPath(BaseModel):
    """Piecewise-linear motion through time-stamped waypoints (yaw interpolated along the
    shortest arc). Before the first / after the last waypoint the object holds still, unless
    ``loop``: then time wraps with period ``waypoints[-1].t - waypoints[0].t`` (make the last
    waypoint equal the first for a closed loop)."""

    model_config = ConfigDict(frozen=True)

    waypoints: list[Waypoint] = Field(min_length=1)
    loop: bool = False

    @field_validator("waypoints")
    @classmethod
    def _increasing(cls, v: list[Waypoint]) -> list[Waypoint]:
        ts = [w.t for w in v]
        if any(b <= a for a, b in zip(ts, ts[1:], strict=False)):
            raise ValueError("waypoint times must be strictly increasing")
        return v

    def at(self, t: float) -> tuple[FloatArray, float]:
        """Position and yaw at time ``t``."""
        ts = np.array([w.t for w in self.waypoints])
        xyz = np.array([w.xyz for w in self.waypoints], dtype=np.float64)
        yaw = np.unwrap(np.array([w.yaw for w in self.waypoints], dtype=np.float64))
        if len(ts) == 1:
            return xyz[0].copy(), float(yaw[0])
        if self.loop:
            t = ts[0] + (t - ts[0]) % (ts[-1] - ts[0])
        t = float(np.clip(t, ts[0], ts[-1]))
        j = int(np.clip(np.searchsorted(ts, t, side="right"), 1, len(ts) - 1))
        a = (t - ts[j - 1]) / (ts[j] - ts[j - 1])
        p = xyz[j - 1] + a * (xyz[j] - xyz[j - 1])
        return p, float(yaw[j - 1] + a * (yaw[j] - yaw[j - 1]))


class SceneObject(BaseModel):
    model_config = ConfigDict(frozen=True)

    id: str = Field(min_length=1)
    kind: ObjectKind
    size: Vec3
    pose: Pose = Pose()
    parent: str | None = None
    shape: Shape | None = None  # None: the kind's default (filled in on validation)
    path: ObjectPath | None = None
    ref: str | None = None  # catalogue reference (container / pallet type)
    fill: float = Field(default=1.0, ge=0.0, le=1.0)  # content level of an open box
    wall: float = Field(default=0.006, gt=0.0)  # wall thickness of an open box
    colour: Vec3 | None = None

    @field_validator("size")
    @classmethod
    def _positive(cls, v: Vec3) -> Vec3:
        if not all(c > 0 for c in v):
            raise ValueError(f"size must be positive, got {v}")
        return v

    @model_validator(mode="after")
    def _default_shape(self) -> SceneObject:
        if self.shape is None:
            object.__setattr__(self, "shape", _DEFAULT_SHAPE.get(self.kind, Shape.CUBOID))
        return self

    @property
    def moving(self) -> bool:
        return self.path is not None

    def local_matrix(self, t: float = 0.0) -> FloatArray:
        """Parent-from-object at time ``t``."""
        if self.path is None:
            return self.pose.matrix()
        p, yaw = self.path.at(t)
        r, pi, _ = self.pose.rpy
        return transform_from_xyz_rpy(p, (r, pi, yaw))


class _FlowListDumper(yaml.SafeDumper):
    """Writes lists of scalars (sizes, xyz, rpy) on one line: ``size: [0.594, 0.396, 0.314]``."""


def _represent_list(dumper: yaml.SafeDumper, data: list[Any]) -> yaml.Node:
    flow = all(isinstance(v, (int, float, str, bool)) or v is None for v in data)
    return dumper.represent_sequence("tag:yaml.org,2002:seq", data, flow_style=flow)


_FlowListDumper.add_representer(list, _represent_list)


class Scene(BaseModel):
    """A set of objects in a ``world`` frame. ``meta`` holds generator facts that feeds use
    (e.g. the loop aisle of a supermarket)."""

    name: str = "scene"
    seed: int | None = None
    objects: list[SceneObject] = Field(default_factory=list)
    meta: dict[str, Any] = Field(default_factory=dict)

    @model_validator(mode="after")
    def _check_ids(self) -> Scene:
        ids: dict[str, SceneObject] = {}
        for o in self.objects:
            if o.id in ids:
                raise ValueError(f"duplicate object id {o.id!r}")
            ids[o.id] = o
        for o in self.objects:
            seen = {o.id}
            p = o.parent
            while p is not None:
                if p not in ids:
                    raise ValueError(f"object {o.id!r} has unknown parent {p!r}")
                if p in seen:
                    raise ValueError(f"parent cycle through {p!r}")
                seen.add(p)
                p = ids[p].parent
        return self

    # ---- access ----------------------------------------------------------------------------

    def _index(self) -> dict[str, SceneObject]:
        return {o.id: o for o in self.objects}

    def get(self, object_id: str) -> SceneObject:
        for o in self.objects:
            if o.id == object_id:
                return o
        raise KeyError(object_id)

    def ids(self) -> list[str]:
        return [o.id for o in self.objects]

    def children(self, object_id: str | None) -> list[SceneObject]:
        return [o for o in self.objects if o.parent == object_id]

    def of_kind(self, kind: ObjectKind | str) -> list[SceneObject]:
        k = ObjectKind(kind)
        return [o for o in self.objects if o.kind == k]

    def is_dynamic(self, object_id: str) -> bool:
        """True if the object or one of its ancestors moves."""
        idx = self._index()
        o: SceneObject | None = idx[object_id]
        while o is not None:
            if o.path is not None:
                return True
            o = idx[o.parent] if o.parent is not None else None
        return False

    def world_matrix(self, object_id: str, t: float = 0.0) -> FloatArray:
        """World-from-object 4x4 at time ``t``."""
        idx = self._index()
        o = idx[object_id]
        m = o.local_matrix(t)
        while o.parent is not None:
            o = idx[o.parent]
            m = o.local_matrix(t) @ m
        return m

    def world_matrices(self, t: float = 0.0) -> dict[str, FloatArray]:
        """World-from-object for every object (each parent chain computed once)."""
        idx = self._index()
        out: dict[str, FloatArray] = {}

        def get(oid: str) -> FloatArray:
            if oid not in out:
                o = idx[oid]
                local = o.local_matrix(t)
                out[oid] = local if o.parent is None else get(o.parent) @ local
            return out[oid]

        for oid in idx:
            get(oid)
        return out

    # ---- files -----------------------------------------------------------------------------

    def to_json(self, indent: int | None = 2) -> str:
        return self.model_dump_json(indent=indent)

    @classmethod
    def from_json(cls, text: str) -> Scene:
        return cls.model_validate_json(text)

    def to_yaml(self) -> str:
        return yaml.dump(
            self.model_dump(mode="json", exclude_defaults=True),
            Dumper=_FlowListDumper,
            sort_keys=False,
            width=100,
        )

    @classmethod
    def from_yaml(cls, text: str) -> Scene:
        return cls.model_validate(yaml.safe_load(text))

    def save(self, path: str | FsPath) -> None:
        """Write ``.yaml``/``.yml`` as YAML, anything else as JSON."""
        p = FsPath(path)
        text = self.to_yaml() if p.suffix.lower() in (".yaml", ".yml") else self.to_json()
        p.write_text(text, encoding="utf-8")

    @classmethod
    def load(cls, path: str | FsPath) -> Scene:
        p = FsPath(path)
        text = p.read_text(encoding="utf-8")
        if p.suffix.lower() in (".yaml", ".yml"):
            return cls.from_yaml(text)
        return cls.model_validate(json.loads(text))


# --------------------------------------------------------------------------------------------
# Generators
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class RackSpec:
    """Dimensions of a gravity flow rack (metres, radians)."""

    width: float = 1.30  # along the picking face (x)
    depth: float = 1.20  # front to back (y)
    height: float = 1.80
    incline: float = math.radians(6.0)  # feed layers, front lower
    evac_incline: float = math.radians(6.0)  # evacuation slope, back lower
    layer_front_z: tuple[float, ...] = (0.30, 0.80)  # board top at the front, per feed layer
    evac_back_z: float = 1.36  # evacuation board top at the back
    board: float = 0.02  # board thickness
    post: float = 0.05  # upright section
    lane_clearance: float = 0.04  # side play of a box in its lane
    box_gap: float = 0.004  # gap between queued boxes


_HALF_PI = round(math.pi / 2, 9)


def _f3(a: Iterable[float]) -> Vec3:
    x, y, z = (float(v) for v in a)
    return (x, y, z)


def _round3(a: Iterable[float], nd: int = 5) -> Vec3:
    x, y, z = (round(float(v), nd) for v in a)
    return (x, y, z)


def make_rack(
    rng: np.random.Generator,
    rack_id: str,
    xyz_floor: Sequence[float],
    yaw: float,
    spec: RackSpec = RackSpec(),
    feed_fill: tuple[float, float] = (0.5, 1.0),
    evac_boxes: tuple[int, int] = (0, 3),
    min_boxes_per_lane: int = 0,
) -> list[SceneObject]:
    """A gravity flow rack: four uprights, a back panel, two inclined feed layers of boxes
    queued at the front, and an evacuation slope on top with empty boxes queued at the back.
    ``xyz_floor`` is the centre of the rack's footprint on the floor."""
    objs: list[SceneObject] = []
    w, d, h = spec.width, spec.depth, spec.height
    centre = (xyz_floor[0], xyz_floor[1], xyz_floor[2] + h / 2)
    objs.append(
        SceneObject(
            id=rack_id,
            kind=ObjectKind.RACK,
            size=(w, d, h),
            pose=Pose(xyz=_round3(centre), rpy=(0.0, 0.0, round(float(yaw), 6))),
        )
    )
    p = spec.post
    for i, (sx, sy) in enumerate(((-1, -1), (1, -1), (-1, 1), (1, 1)), start=1):
        objs.append(
            SceneObject(
                id=f"{rack_id}/upright-{i}",
                kind=ObjectKind.UPRIGHT,
                size=(p, p, h),
                pose=Pose(xyz=_round3((sx * (w - p) / 2, sy * (d - p) / 2, 0.0))),
                parent=rack_id,
            )
        )
    objs.append(
        SceneObject(
            id=f"{rack_id}/back",
            kind=ObjectKind.BACK_PANEL,
            size=(w - 2 * p, 0.012, h * 0.85),
            pose=Pose(xyz=_round3((0.0, d / 2 - p / 2, -h / 2 + h * 0.85 / 2 + 0.1))),
            parent=rack_id,
        )
    )
    inner_w = w - 2 * p
    layers: list[tuple[str, ObjectKind, float, float]] = []
    for k, zf in enumerate(spec.layer_front_z, start=1):
        layers.append((f"L{k}", ObjectKind.SHELF, spec.incline, zf))
    layers.append(("evac", ObjectKind.SLOPE, -spec.evac_incline, spec.evac_back_z))
    for name, kind, roll, z_ref in layers:
        lid = f"{rack_id}/{name}"
        run = d - 2 * p  # horizontal run between front and back uprights
        length = run / math.cos(roll)
        rise = run * math.tan(abs(roll))
        # z_ref is the board top at its lower end; board centre sits half the rise higher.
        z_top_mid = z_ref + rise / 2
        zc = z_top_mid - spec.board / (2 * math.cos(roll)) - h / 2
        objs.append(
            SceneObject(
                id=lid,
                kind=kind,
                size=_round3((inner_w, length, spec.board)),
                pose=Pose(xyz=_round3((0.0, 0.0, zc)), rpy=(round(roll, 6), 0.0, 0.0)),
                parent=rack_id,
            )
        )
        stop_y = -length / 2 + 0.01 if kind == ObjectKind.SHELF else length / 2 - 0.01
        objs.append(
            SceneObject(
                id=f"{lid}/stop",
                kind=ObjectKind.STOP,
                size=(inner_w, 0.02, 0.05),
                pose=Pose(xyz=_round3((0.0, stop_y, spec.board / 2 + 0.025))),
                parent=lid,
            )
        )
        # Lanes across the board, one container type per lane, left to right.
        names = list(CONTAINERS)
        lanes: list[ContainerType] = []
        used = 0.0
        while True:
            c = CONTAINERS[names[int(rng.integers(len(names)))]]
            lane_w = c.size[1] + spec.lane_clearance
            if used + lane_w > inner_w:
                break
            lanes.append(c)
            used += lane_w
        x = -inner_w / 2 + (inner_w - used) / 2
        nbox = 0
        usable = length - 0.04  # minus the stop bar and play
        for c in lanes:
            lane_w = c.size[1] + spec.lane_clearance
            lx = x + lane_w / 2
            x += lane_w
            cap = int((usable + spec.box_gap) // (c.size[0] + spec.box_gap))
            if kind == ObjectKind.SHELF:
                n = int(rng.integers(min(min_boxes_per_lane, cap), cap + 1))
            else:
                n = int(rng.integers(evac_boxes[0], min(evac_boxes[1], cap) + 1))
            for j in range(n):
                nbox += 1
                along = 0.02 + c.size[0] / 2 + j * (c.size[0] + spec.box_gap)
                # feed layers queue at the (lower) front end, evacuation at the (lower) back
                ly = -length / 2 + along if kind == ObjectKind.SHELF else length / 2 - along
                jitter = rng.normal(0.0, 0.003)
                if kind == ObjectKind.SHELF:
                    fill = float(rng.uniform(*feed_fill))
                else:
                    fill = 0.0
                objs.append(
                    SceneObject(
                        id=f"{lid}/box-{nbox:02d}",
                        kind=ObjectKind.BOX,
                        size=c.size,
                        # yaw 90 deg: the box's length (local x) runs along the lane (layer y)
                        pose=Pose(
                            xyz=_round3((lx + jitter, ly, spec.board / 2 + c.size[2] / 2 + 1e-4)),
                            rpy=(0.0, 0.0, _HALF_PI),
                        ),
                        parent=lid,
                        ref=c.name,
                        fill=round(fill, 3),
                    )
                )
    return objs


def _floor_and_walls(length: float, width: float, height: float = 3.0) -> list[SceneObject]:
    t = 0.2
    objs = [
        SceneObject(
            id="floor",
            kind=ObjectKind.FLOOR,
            size=(length, width, 0.02),
            pose=Pose(xyz=(0.0, 0.0, -0.01)),
        )
    ]
    walls = (
        ((0.0, -width / 2 - t / 2, height / 2), (length + 2 * t, t, height)),
        ((length / 2 + t / 2, 0.0, height / 2), (t, width, height)),
        ((0.0, width / 2 + t / 2, height / 2), (length + 2 * t, t, height)),
        ((-length / 2 - t / 2, 0.0, height / 2), (t, width, height)),
    )
    for i, (xyz, size) in enumerate(walls, start=1):
        objs.append(
            SceneObject(
                id=f"wall-{i}", kind=ObjectKind.WALL, size=_f3(size), pose=Pose(xyz=_f3(xyz))
            )
        )
    return objs


def lab_rack(seed: int = 0) -> Scene:
    """The seed's lab set-up: one flow rack in front of a UR5 on a table, a floor and the lab
    wall behind the rack. World origin on the floor below the UR5 base (at z = 0.8 m); the
    rack's picking face faces the robot (-y) with its front 1.25 m away (``meta``)."""
    rng = np.random.default_rng(seed)
    spec = RackSpec(width=1.30, depth=1.20, height=1.80)
    front_y = 1.25
    objs = _floor_and_walls(8.0, 8.0, 3.0)
    # keep only the floor and the wall behind the rack (index 3 = +y wall), moved closer
    objs = [objs[0]] + [
        SceneObject(
            id="wall-1",
            kind=ObjectKind.WALL,
            size=(8.0, 0.2, 3.0),
            pose=Pose(xyz=(0.0, front_y + spec.depth + 0.8, 1.5)),
        )
    ]
    rack_xy = (float(rng.normal(0.0, 0.01)), front_y + spec.depth / 2)
    objs += make_rack(rng, "rack-1", (rack_xy[0], rack_xy[1], 0.0), 0.0, spec, min_boxes_per_lane=1)
    return Scene(
        name="lab_rack",
        seed=seed,
        objects=objs,
        meta={
            "robot_base": [0.0, 0.0, 0.8],
            "rack": "rack-1",
            "rack_front_y": front_y,
        },
    )


def _loop_point(
    s: npt.ArrayLike, centre: Sequence[float], half: Sequence[float], radius: float
) -> tuple[FloatArray, FloatArray]:
    """Position (N, 2) and heading (N,) at arc length ``s`` on a rounded rectangle driven
    counter-clockwise, starting at the middle of the bottom (-y) straight."""
    sa = np.atleast_1d(np.asarray(s, dtype=np.float64))
    hx, hy = float(half[0]), float(half[1])
    r = radius
    lx, ly = 2 * (hx - r), 2 * (hy - r)
    arc = math.pi * r / 2
    per = 2 * lx + 2 * ly + 4 * arc
    u = np.mod(sa, per)
    # segments: bottom straight half (from middle), corner, right, corner, top, corner,
    # left, corner, bottom half
    seg_len = np.array([lx / 2, arc, ly, arc, lx, arc, ly, arc, lx / 2])
    bounds = np.concatenate([[0.0], np.cumsum(seg_len)])
    k = np.clip(np.searchsorted(bounds, u, side="right") - 1, 0, 8)
    a = u - bounds[k]
    x = np.zeros_like(u)
    y = np.zeros_like(u)
    h = np.zeros_like(u)
    # straight segments: start point, direction heading
    starts = {
        0: (0.0, -hy, 0.0),
        2: (hx, -hy + r, math.pi / 2),
        4: (hx - r, hy, math.pi),
        6: (-hx, hy - r, -math.pi / 2),
        8: (-hx + r, -hy, 0.0),
    }
    for seg, (sx, sy, hd) in starts.items():
        m = k == seg
        x[m] = sx + a[m] * math.cos(hd)
        y[m] = sy + a[m] * math.sin(hd)
        h[m] = hd
    corners = {
        1: (hx - r, -hy + r, -math.pi / 2),
        3: (hx - r, hy - r, 0.0),
        5: (-hx + r, hy - r, math.pi / 2),
        7: (-hx + r, -hy + r, math.pi),
    }
    for seg, (cx, cy, a0) in corners.items():
        m = k == seg
        ang = a0 + a[m] / r
        x[m] = cx + r * np.cos(ang)
        y[m] = cy + r * np.sin(ang)
        h[m] = ang + math.pi / 2
    xy = np.stack([x + centre[0], y + centre[1]], axis=-1)
    return xy, np.arctan2(np.sin(h), np.cos(h))


def loop_length(half: Sequence[float], radius: float) -> float:
    return 2 * (2 * (half[0] - radius)) + 2 * (2 * (half[1] - radius)) + 2 * math.pi * radius


def loop_pose(
    s: npt.ArrayLike, centre: Sequence[float], half: Sequence[float], radius: float
) -> tuple[FloatArray, FloatArray]:
    """Public form of the loop parametrisation (see :func:`_loop_point`)."""
    return _loop_point(s, centre, half, radius)


def supermarket(seed: int = 0) -> Scene:
    """A linear kitting supermarket with a loop aisle: an island of flow racks back to back in
    the middle, rows of pallets on the floor along the two long walls, the aisle looping
    around the island (``meta["loop"]``: centre, half extents and corner radius of the
    aisle's centre line, driven counter-clockwise), a few people walking, another robot
    driving the loop the other way, and static obstacles at the aisle's edges."""
    rng = np.random.default_rng(seed)
    n_racks = int(rng.integers(3, 5))  # per side of the island
    spec = RackSpec(width=1.30, depth=1.20, height=1.80)
    gap = 0.10
    island_len = n_racks * spec.width + (n_racks - 1) * gap
    island_depth = 2 * spec.depth + 0.1
    aisle = 2.2
    pallet_depth = 1.0
    margin = 1.0
    hall_len = island_len + 2 * aisle + 2 * margin + 2.0
    hall_w = island_depth + 2 * aisle + 2 * (pallet_depth + 0.3)
    objs = _floor_and_walls(round(hall_len, 3), round(hall_w, 3), 3.0)
    # island: rack-1..n face -y (south), rack-n+1..2n face +y (north), back to back
    k = 0
    for side in (-1, 1):
        for i in range(n_racks):
            k += 1
            x = -island_len / 2 + spec.width / 2 + i * (spec.width + gap)
            y = side * (spec.depth / 2 + 0.05)
            yaw = 0.0 if side < 0 else math.pi
            objs += make_rack(rng, f"rack-{k}", (x, y, 0.0), yaw, spec, min_boxes_per_lane=1)
    # pallets along both long walls, their long side along the wall
    k = 0
    names = list(PALLETS)
    for side in (-1, 1):
        x = -hall_len / 2 + margin
        wall_y = side * hall_w / 2
        while True:
            c = PALLETS[names[int(rng.integers(len(names)))]]
            if x + c.size[0] > hall_len / 2 - margin:
                break
            if rng.random() < 0.85:  # some pallet spots are empty
                k += 1
                y = wall_y - side * (0.3 + c.size[1] / 2)
                objs.append(
                    SceneObject(
                        id=f"pallet-{k}",
                        kind=ObjectKind.PALLET,
                        size=c.size,
                        pose=Pose(
                            xyz=_round3(
                                (
                                    x + c.size[0] / 2 + rng.normal(0, 0.03),
                                    y + rng.normal(0, 0.03),
                                    c.size[2] / 2,
                                )
                            ),
                            rpy=(0.0, 0.0, round(float(rng.normal(0, math.radians(1.5))), 5)),
                        ),
                        ref=c.name,
                    )
                )
            x += c.size[0] + 0.3
    # the loop aisle's centre line
    half = (island_len / 2 + aisle / 2, island_depth / 2 + aisle / 2)
    radius = 0.8
    per = loop_length(half, radius)
    # people: walk back and forth along a stretch of the aisle
    n_people = int(rng.integers(2, 4))
    for i in range(1, n_people + 1):
        s0 = float(rng.uniform(0, per))
        span = float(rng.uniform(3.0, 6.0))
        speed = float(rng.uniform(0.9, 1.4))
        lateral = float(rng.uniform(-0.5, 0.5))
        ss = np.linspace(s0, s0 + span, 7)
        xy, hd = _loop_point(ss, (0.0, 0.0), (half[0] + lateral, half[1] + lateral), radius)
        dt = span / 6 / speed
        wps = [
            Waypoint(t=round(j * dt, 4), xyz=_round3((xy[j, 0], xy[j, 1], 0.875)), yaw=float(hd[j]))
            for j in range(7)
        ]
        back = [
            Waypoint(
                t=round((7 + j) * dt + 1.0, 4),
                xyz=_round3((xy[5 - j, 0], xy[5 - j, 1], 0.875)),
                yaw=float(hd[5 - j] + math.pi),
            )
            for j in range(6)
        ]
        objs.append(
            SceneObject(
                id=f"person-{i}",
                kind=ObjectKind.PERSON,
                size=(0.30, 0.50, 1.75),
                pose=Pose(xyz=wps[0].xyz, rpy=(0.0, 0.0, wps[0].yaw)),
                path=ObjectPath(waypoints=wps + back, loop=True),
            )
        )
    # another robot driving the loop clockwise
    speed = 0.5
    n_wp = 48
    s_start = float(rng.uniform(0, per))
    ss = s_start - np.linspace(0, per, n_wp + 1)
    xy, hd = _loop_point(ss, (0.0, 0.0), half, radius)
    wps = [
        Waypoint(
            t=round(j * per / n_wp / speed, 4),
            xyz=_round3((xy[j, 0], xy[j, 1], 0.6)),
            yaw=float(hd[j] + math.pi),
        )
        for j in range(n_wp + 1)
    ]
    objs.append(
        SceneObject(
            id="robot-2",
            kind=ObjectKind.ROBOT,
            size=(0.90, 0.60, 1.20),
            pose=Pose(xyz=wps[0].xyz, rpy=(0.0, 0.0, wps[0].yaw)),
            path=ObjectPath(waypoints=wps, loop=True),
        )
    )
    # static obstacles near the outer edge of the aisle (a trolley, a bin)
    for i, size in enumerate(((0.8, 0.5, 1.0), (0.4, 0.4, 0.6)), start=1):
        s = float(rng.uniform(0, per))
        xy, hd = _loop_point([s], (0.0, 0.0), (half[0] + 0.75, half[1] + 0.75), radius)
        objs.append(
            SceneObject(
                id=f"obstacle-{i}",
                kind=ObjectKind.OBSTACLE,
                size=size,
                pose=Pose(
                    xyz=_round3((xy[0, 0], xy[0, 1], size[2] / 2)),
                    rpy=(0.0, 0.0, round(float(hd[0]), 5)),
                ),
            )
        )
    return Scene(
        name="supermarket",
        seed=seed,
        objects=objs,
        meta={
            "loop": {"centre": [0.0, 0.0], "half_extents": list(half), "corner_radius": radius},
            "hall": [hall_len, hall_w],
            "aisle_width": aisle,
        },
    )


# --------------------------------------------------------------------------------------------
# Meshes and ray casting
# --------------------------------------------------------------------------------------------

_CUBE_V = np.array(
    [[x, y, z] for x in (-0.5, 0.5) for y in (-0.5, 0.5) for z in (-0.5, 0.5)], dtype=np.float64
)
# 12 outward-facing triangles over the 8 corners indexed x*4 + y*2 + z
_CUBE_T = np.array(
    [
        [0, 1, 3], [0, 3, 2],  # -x
        [4, 6, 7], [4, 7, 5],  # +x
        [0, 4, 5], [0, 5, 1],  # -y
        [2, 3, 7], [2, 7, 6],  # +y
        [0, 2, 6], [0, 6, 4],  # -z
        [1, 5, 7], [1, 7, 3],  # +z
    ],
    dtype=np.int32,
)  # fmt: skip


def _cuboids_local(obj: SceneObject) -> list[tuple[Vec3, Vec3]]:
    """(centre, size) cuboids making up an object, in its local frame."""
    lx, ly, lz = obj.size
    if obj.shape == Shape.NONE:
        return []
    if obj.shape == Shape.CUBOID:
        return [((0.0, 0.0, 0.0), obj.size)]
    t = min(obj.wall, lx / 4, ly / 4, lz / 4)
    parts: list[tuple[Vec3, Vec3]] = [
        ((0.0, 0.0, -lz / 2 + t / 2), (lx, ly, t)),  # bottom
        ((-lx / 2 + t / 2, 0.0, t / 2), (t, ly, lz - t)),
        ((lx / 2 - t / 2, 0.0, t / 2), (t, ly, lz - t)),
        ((0.0, -ly / 2 + t / 2, t / 2), (lx - 2 * t, t, lz - t)),
        ((0.0, ly / 2 - t / 2, t / 2), (lx - 2 * t, t, lz - t)),
    ]
    ch = (lz - t) * obj.fill
    if ch > 1e-4:
        parts.append(((0.0, 0.0, -lz / 2 + t + ch / 2), (lx - 2 * t, ly - 2 * t, ch)))
    return parts


def object_mesh(
    obj: SceneObject, world_from_obj: npt.ArrayLike | None = None
) -> tuple[FloatArray, npt.NDArray[np.int32]]:
    """Vertices ``(V, 3)`` and triangles ``(T, 3)`` of an object, in the world if
    ``world_from_obj`` is given, else in its local frame."""
    parts = _cuboids_local(obj)
    if not parts:
        return np.empty((0, 3)), np.empty((0, 3), dtype=np.int32)
    c = np.array([p[0] for p in parts])
    s = np.array([p[1] for p in parts])
    v = (c[:, None, :] + _CUBE_V[None, :, :] * s[:, None, :]).reshape(-1, 3)
    tri = (_CUBE_T[None, :, :] + 8 * np.arange(len(parts), dtype=np.int32)[:, None, None]).reshape(
        -1, 3
    )
    if world_from_obj is not None:
        m = np.asarray(world_from_obj, dtype=np.float64)
        v = v @ m[:3, :3].T + m[:3, 3]
    return v, tri.astype(np.int32)


@dataclass
class SceneMesh:
    vertices: FloatArray  # (V, 3) world
    triangles: npt.NDArray[np.int32]  # (T, 3)
    tri_object: npt.NDArray[np.int32]  # (T,) index into object_ids
    object_ids: list[str]


def scene_mesh(scene: Scene, t: float = 0.0, include: Iterable[str] | None = None) -> SceneMesh:
    """All (or ``include``-d) objects at time ``t`` merged into one triangle mesh, with the
    index of the owning object for each triangle (into ``scene.ids()``)."""
    ids = scene.ids()
    pos = {oid: i for i, oid in enumerate(ids)}
    want = set(ids) if include is None else set(include)
    mats = scene.world_matrices(t)
    vs: list[FloatArray] = []
    ts: list[npt.NDArray[np.int32]] = []
    owners: list[npt.NDArray[np.int32]] = []
    nv = 0
    for o in scene.objects:
        if o.id not in want:
            continue
        v, tri = object_mesh(o, mats[o.id])
        if len(tri) == 0:
            continue
        vs.append(v)
        ts.append(tri + nv)
        owners.append(np.full(len(tri), pos[o.id], dtype=np.int32))
        nv += len(v)
    if not vs:
        return SceneMesh(np.empty((0, 3)), np.empty((0, 3), np.int32), np.empty(0, np.int32), ids)
    return SceneMesh(np.concatenate(vs), np.concatenate(ts), np.concatenate(owners), ids)


def _o3d_scene(mesh: SceneMesh) -> tuple[o3d.t.geometry.RaycastingScene, int]:
    sc = o3d.t.geometry.RaycastingScene()
    gid = -1
    if len(mesh.triangles):
        gid = sc.add_triangles(
            o3d.core.Tensor.from_numpy(np.ascontiguousarray(mesh.vertices, dtype=np.float32)),
            o3d.core.Tensor.from_numpy(np.ascontiguousarray(mesh.triangles, dtype=np.uint32)),
        )
    return sc, int(gid)


@dataclass
class RayHits:
    """Per-ray results of :meth:`SceneRaycaster.cast` (shape of the ray array minus the 6)."""

    t_hit: npt.NDArray[np.float32]  # inf where nothing was hit
    object_index: npt.NDArray[np.int32]  # index into object_ids, -1 where nothing was hit
    normals: npt.NDArray[np.float32]  # (..., 3) world-frame triangle normals (junk if no hit)
    object_ids: list[str]


def _owner(mesh: SceneMesh, prim: npt.NDArray[np.uint32]) -> npt.NDArray[np.int32]:
    """Object index per hit primitive id (-1 for open3d's INVALID_ID = no hit)."""
    table = np.append(mesh.tri_object, np.int32(-1))
    out: npt.NDArray[np.int32] = table[np.minimum(prim, np.uint32(len(mesh.tri_object)))]
    return out


class SceneRaycaster:
    """Open3d ray casting of a :class:`Scene`. The static objects are merged into one mesh
    and their ``RaycastingScene`` is built once; moving objects (with a ``path``, or below
    one) go into a small second scene rebuilt per time ``t``. ``cast`` returns the nearest hit
    of both."""

    def __init__(self, scene: Scene) -> None:
        self.scene = scene
        self.object_ids = scene.ids()
        self._dynamic = [o.id for o in scene.objects if scene.is_dynamic(o.id)]
        dyn = set(self._dynamic)
        static = [oid for oid in self.object_ids if oid not in dyn]
        self._static_mesh = scene_mesh(scene, 0.0, static)
        self._static, _ = _o3d_scene(self._static_mesh)
        self._dyn_key: tuple[float, tuple[str, ...]] | None = None
        self._dyn_mesh: SceneMesh | None = None
        self._dyn_scene: o3d.t.geometry.RaycastingScene | None = None

    @property
    def dynamic_ids(self) -> list[str]:
        return list(self._dynamic)

    def raycasting_scene(self, t: float = 0.0) -> tuple[o3d.t.geometry.RaycastingScene, SceneMesh]:
        """One ``RaycastingScene`` of the whole scene at time ``t`` (a single geometry, id 0)
        and its mesh, whose ``tri_object[primitive_id]`` gives the object index."""
        mesh = scene_mesh(self.scene, t)
        sc, _ = _o3d_scene(mesh)
        return sc, mesh

    def _dynamic_at(
        self, t: float, ids: tuple[str, ...]
    ) -> tuple[o3d.t.geometry.RaycastingScene | None, SceneMesh]:
        key = (t, ids)
        if self._dyn_key != key or self._dyn_mesh is None:
            self._dyn_mesh = scene_mesh(self.scene, t, ids)
            self._dyn_scene = (
                _o3d_scene(self._dyn_mesh)[0] if len(self._dyn_mesh.triangles) else None
            )
            self._dyn_key = key
        return self._dyn_scene, self._dyn_mesh

    def dynamic_boxes(self, t: float) -> tuple[list[str], FloatArray]:
        """Ids and world-frame corners ``(N, 8, 3)`` of the drawn moving objects at time
        ``t`` (for view culling)."""
        ids = [oid for oid in self._dynamic if self.scene.get(oid).shape != Shape.NONE]
        if not ids:
            return [], np.empty((0, 8, 3))
        mats = self.scene.world_matrices(t)
        out = np.empty((len(ids), 8, 3))
        for n, oid in enumerate(ids):
            m = mats[oid]
            local = _CUBE_V * np.asarray(self.scene.get(oid).size)
            out[n] = local @ m[:3, :3].T + m[:3, 3]
        return ids, out

    def cast(
        self,
        rays: npt.NDArray[np.float32],
        t: float = 0.0,
        dynamic_ids: Iterable[str] | None = None,
        dynamic_rays: npt.NDArray[np.intp] | None = None,
    ) -> RayHits:
        """Cast ``(..., 6)`` float32 rays ``[ox, oy, oz, dx, dy, dz]`` at time ``t``. ``t_hit``
        is in units of the direction's length (as open3d). ``dynamic_ids`` limits the moving
        objects considered (e.g. to those in view; default all) and ``dynamic_rays`` the flat
        indices of the rays tested against them (default all)."""
        r = o3d.core.Tensor.from_numpy(np.ascontiguousarray(rays, dtype=np.float32))
        res = self._static.cast_rays(r)
        t_hit = res["t_hit"].numpy()
        normals = res["primitive_normals"].numpy()
        obj = _owner(self._static_mesh, res["primitive_ids"].numpy())
        dyn = tuple(self._dynamic if dynamic_ids is None else dynamic_ids)
        if dyn and (dynamic_rays is None or dynamic_rays.size > 0):
            dsc, dmesh = self._dynamic_at(t, dyn)
            if dsc is not None:
                flat = rays.reshape(-1, 6)
                if dynamic_rays is None or dynamic_rays.size == flat.shape[0]:
                    sel = np.arange(flat.shape[0])
                    res2 = dsc.cast_rays(r)
                else:
                    sel = dynamic_rays
                    sub = o3d.core.Tensor.from_numpy(np.ascontiguousarray(flat[sel]))
                    res2 = dsc.cast_rays(sub)
                t2 = res2["t_hit"].numpy().reshape(-1)
                t_flat = t_hit.reshape(-1)
                closer = t2 < t_flat[sel]
                if np.any(closer):
                    idx = sel[closer]
                    t_hit = t_hit.copy()
                    obj = obj.copy()
                    normals = normals.copy()
                    t_hit.reshape(-1)[idx] = t2[closer]
                    prim2 = res2["primitive_ids"].numpy().reshape(-1)
                    obj.reshape(-1)[idx] = _owner(dmesh, prim2[closer])
                    nrm2 = res2["primitive_normals"].numpy().reshape(-1, 3)
                    normals.reshape(-1, 3)[idx] = nrm2[closer]
        return RayHits(t_hit.astype(np.float32, copy=False), obj, normals, self.object_ids)


def build_raycasting_scene(
    scene: Scene, t: float = 0.0
) -> tuple[o3d.t.geometry.RaycastingScene, SceneMesh]:
    """Convenience: the scene at time ``t`` as one ``RaycastingScene`` plus the mesh whose
    ``tri_object[primitive_id]`` indexes ``object_ids``."""
    return SceneRaycaster(scene).raycasting_scene(t)


def object_colours(scene: Scene) -> npt.NDArray[np.float32]:
    """``(N, 3)`` RGB 0..1 per object (explicit colour, else the kind's colour with a small
    deterministic variation per id; boxes darker the fuller they are not)."""
    out = np.empty((len(scene.objects), 3), dtype=np.float32)
    for i, o in enumerate(scene.objects):
        if o.colour is not None:
            out[i] = o.colour
            continue
        base = np.array(
            REF_COLOURS.get(o.ref or "", KIND_COLOURS[o.kind])
            if o.kind == ObjectKind.BOX
            else KIND_COLOURS[o.kind],
            dtype=np.float64,
        )
        h = (sum(ord(ch) * (k + 1) for k, ch in enumerate(o.id)) % 1000) / 1000.0
        out[i] = np.clip(base * (0.85 + 0.3 * h), 0.0, 1.0)
    return out


__all__ = [
    "CONTAINERS",
    "PALLETS",
    "ContainerType",
    "ObjectKind",
    "ObjectPath",
    "Pose",
    "RackSpec",
    "RayHits",
    "Scene",
    "SceneMesh",
    "SceneObject",
    "SceneRaycaster",
    "Shape",
    "Waypoint",
    "build_raycasting_scene",
    "lab_rack",
    "loop_length",
    "loop_pose",
    "make_rack",
    "object_colours",
    "object_mesh",
    "scene_mesh",
    "supermarket",
]
