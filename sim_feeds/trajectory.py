"""Camera trajectories as frame trees: ``world -> base -> ee | mast -> camera``.

* :class:`ArmSweep`: the seed's acquisition (Chapter 5): a UR5 fixed on a table in front of the
  rack moves a wrist-mounted depth camera through a series of poses for about 90 s. Here the
  camera moves on a Lissajous raster (left-right and up-down) in a plane 1.0-1.5 m in front of
  the rack's picking face, always looking at (a point near) the rack's centre.
* :class:`LoopDrive`: a mobile base drives the supermarket's loop aisle counter-clockwise with a
  camera on a mast, turned towards the island of racks on its left.

Frames: ``world`` (fixed), ``base`` (robot base; the arm's base link / the mobile base on the
floor), ``ee`` (UR5 tool flange, z out of the flange) or ``mast`` (top of the mast, x forward,
y left, z up), ``camera`` (optical frame: x right, y down, z forward). Each trajectory returns,
per stamp, the three edges as :class:`~octodiff.common.frames.Transform` objects, so
``FrameTree.lookup("world", "camera", t)`` gives the camera pose.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from typing import ClassVar

import numpy as np
import numpy.typing as npt
from pydantic import BaseModel, ConfigDict, Field

from octodiff.common.frames import (
    Transform,
    invert_transform,
    make_transform,
    rpy_to_matrix,
    transform_from_xyz_rpy,
)
from octodiff.sim_feeds.scene import Scene, loop_length, loop_pose

FloatArray = npt.NDArray[np.float64]
Vec3 = tuple[float, float, float]

#: Rotation taking optical-frame vectors (x right, y down, z forward) into a body frame with
#: x forward, y left, z up (ROS ``camera_link`` -> ``camera_optical_frame``).
BODY_FROM_OPTICAL = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])

WORLD, BASE, CAMERA = "world", "base", "camera"


def look_at(eye: npt.ArrayLike, target: npt.ArrayLike, up: npt.ArrayLike = (0, 0, 1)) -> FloatArray:
    """``(..., 4, 4)`` world-from-optical poses of cameras at ``eye`` looking at ``target``
    (optical z towards the target, x right, y down; ``up`` is the world up direction)."""
    e = np.asarray(eye, dtype=np.float64)
    z = np.asarray(target, dtype=np.float64) - e
    z = z / np.linalg.norm(z, axis=-1, keepdims=True)
    u = np.broadcast_to(np.asarray(up, dtype=np.float64), z.shape)
    x = np.cross(z, u)
    n = np.linalg.norm(x, axis=-1, keepdims=True)
    if np.any(n < 1e-9):
        raise ValueError("viewing direction parallel to up")
    x = x / n
    y = np.cross(z, x)
    return make_transform(np.stack([x, y, z], axis=-1), e)


class Trajectory(BaseModel, ABC):
    """A camera carried through the frame tree ``world -> base -> mount -> camera``."""

    model_config = ConfigDict(frozen=True)

    mount_frame: ClassVar[str] = "mount"
    #: does the base move (so odometry error applies to ``world -> base``)?
    mobile: ClassVar[bool] = False

    duration: float = Field(default=90.0, gt=0)

    @abstractmethod
    def world_from_base(self, t: npt.ArrayLike) -> FloatArray:
        """``(N, 4, 4)`` base poses in the world at stamps ``t``."""

    @abstractmethod
    def base_from_mount(self, t: npt.ArrayLike) -> FloatArray:
        """``(N, 4, 4)`` end effector / mast poses in the base frame."""

    @abstractmethod
    def mount_from_camera(self) -> FloatArray:
        """Static 4x4 pose of the camera's optical frame on the mount."""

    # ---- derived ----------------------------------------------------------------------------

    def edges(self) -> list[tuple[str, str]]:
        return [(WORLD, BASE), (BASE, self.mount_frame), (self.mount_frame, CAMERA)]

    def stamps(
        self, fps: float = 30.0, duration: float | None = None, start: float = 0.0
    ) -> FloatArray:
        d = self.duration if duration is None else duration
        n = int(math.ceil(d * fps - 1e-9))  # stamps start + i / fps < start + d
        return start + np.arange(n, dtype=np.float64) / fps

    def camera_poses(self, t: npt.ArrayLike) -> FloatArray:
        """``(N, 4, 4)`` world-from-camera (true) at stamps ``t``."""
        ts = np.atleast_1d(np.asarray(t, dtype=np.float64))
        out: FloatArray = (
            self.world_from_base(ts) @ self.base_from_mount(ts) @ self.mount_from_camera()
        )
        return out

    def camera_pose(self, t: float) -> FloatArray:
        out: FloatArray = self.camera_poses([t])[0]
        return out

    def chain(self, t: npt.ArrayLike) -> tuple[FloatArray, FloatArray, FloatArray]:
        """The three edge matrices ``(N, 4, 4)`` at stamps ``t``."""
        ts = np.atleast_1d(np.asarray(t, dtype=np.float64))
        m = np.broadcast_to(self.mount_from_camera(), (ts.size, 4, 4)).copy()
        return self.world_from_base(ts), self.base_from_mount(ts), m

    def transforms(self, t: float) -> list[Transform]:
        """The three edges at stamp ``t``."""
        wb, bm, mc = self.chain([t])
        return transforms_from_matrices(self.edges(), t, (wb[0], bm[0], mc[0]))

    def static_transforms(self) -> list[Transform]:
        """The edges that never change (stamp 0), for ``FrameTree.set_static_transform``."""
        return [Transform.from_matrix(self.mount_frame, CAMERA, 0.0, self.mount_from_camera())]


def transforms_from_matrices(
    edges: list[tuple[str, str]], stamp: float, mats: tuple[FloatArray, ...]
) -> list[Transform]:
    return [Transform.from_matrix(p, c, stamp, m) for (p, c), m in zip(edges, mats, strict=True)]


class ArmSweep(Trajectory):
    """UR5 on a table sweeping a wrist camera in front of a rack.

    The camera centre moves in a vertical plane ``distance`` in front of ``target`` (the centre
    of the rack's picking face), ``normal`` pointing from the rack towards the robot:
    ``lateral = half_width * sin(2 pi t / period_h)``, ``vertical = half_height * sin(2 pi t /
    period_v)``, distance varying slowly between ``distance[0]`` and ``distance[1]``. It looks
    at ``target`` shifted by ``look_follow`` times its own offset (so the view sweeps across
    the rack and is seen from varying angles). Defaults fit :func:`~.scene.lab_rack`."""

    mount_frame: ClassVar[str] = "ee"
    mobile: ClassVar[bool] = False

    duration: float = Field(default=90.0, gt=0)
    base_xyz: Vec3 = (0.0, 0.0, 0.8)
    base_yaw: float = math.pi / 2
    target: Vec3 = (0.0, 1.25, 0.95)
    normal: Vec3 = (0.0, -1.0, 0.0)
    distance: tuple[float, float] = (1.05, 1.45)
    half_width: float = 0.45
    half_height: float = 0.30
    height_offset: float = 0.0  # of the sweep centre above target height
    period_h: float = 18.0
    period_v: float = 30.0
    look_follow: float = 0.5
    #: camera optical frame on the tool flange: mounted 6 cm out and 4 cm aside, looking along
    #: the flange's z axis
    camera_xyz: Vec3 = (0.0, 0.04, 0.06)
    camera_rpy: Vec3 = (0.0, 0.0, 0.0)
    #: UR5 reach (m) from the shoulder, which sits 0.089 m above the base
    reach: float = 0.85

    @classmethod
    def for_rack(cls, scene: Scene, rack_id: str | None = None, **kw: object) -> ArmSweep:
        """Sweep in front of a rack of ``scene`` (its picking face, facing -y in rack frame);
        the UR5 base sits ``meta["robot_base"]`` if given, else 1.25 m in front of the face."""
        rid = rack_id or str(scene.meta.get("rack", "rack-1"))
        rack = scene.get(rid)
        m = scene.world_matrix(rid)
        front = m[:3, :3] @ np.array([0.0, -rack.size[1] / 2, -rack.size[2] / 2 + 0.95]) + m[:3, 3]
        n = -m[:3, 1]
        base = scene.meta.get("robot_base")
        if base is None or rack_id is not None:
            b = front + 1.25 * n
            base = [float(b[0]), float(b[1]), 0.8]
        args: dict[str, object] = {
            "base_xyz": tuple(float(v) for v in base),
            "base_yaw": float(math.atan2(-n[1], -n[0])),
            "target": tuple(float(v) for v in front),
            "normal": tuple(float(v) for v in n),
        }
        args.update(kw)
        return cls.model_validate(args)

    def _base(self) -> FloatArray:
        return transform_from_xyz_rpy(self.base_xyz, (0.0, 0.0, self.base_yaw))

    def world_from_camera_true(self, t: npt.ArrayLike) -> FloatArray:
        ts = np.atleast_1d(np.asarray(t, dtype=np.float64))
        n = np.asarray(self.normal, dtype=np.float64)
        n = n / np.linalg.norm(n)
        up = np.array([0.0, 0.0, 1.0])
        side = np.cross(up, n)  # horizontal, along the face
        lat = self.half_width * np.sin(2 * np.pi * ts / self.period_h)
        ver = self.half_height * np.sin(2 * np.pi * ts / self.period_v) + self.height_offset
        d0, d1 = self.distance
        dist = 0.5 * (d0 + d1) - 0.5 * (d1 - d0) * np.cos(2 * np.pi * ts / self.duration)
        tgt = np.asarray(self.target, dtype=np.float64)
        eye = tgt + dist[:, None] * n + lat[:, None] * side + ver[:, None] * up
        look = tgt + self.look_follow * (lat[:, None] * side + ver[:, None] * up)
        return look_at(eye, look)

    def world_from_base(self, t: npt.ArrayLike) -> FloatArray:
        ts = np.atleast_1d(np.asarray(t, dtype=np.float64))
        return np.broadcast_to(self._base(), (ts.size, 4, 4)).copy()

    def mount_from_camera(self) -> FloatArray:
        return transform_from_xyz_rpy(self.camera_xyz, self.camera_rpy)

    def base_from_mount(self, t: npt.ArrayLike) -> FloatArray:
        wc = self.world_from_camera_true(t)
        out: FloatArray = (
            invert_transform(self._base()) @ wc @ invert_transform(self.mount_from_camera())
        )
        return out

    def reach_used(self, t: npt.ArrayLike) -> FloatArray:
        """Distance of the flange from the UR5 shoulder at each stamp (must stay < reach)."""
        p = self.base_from_mount(t)[:, :3, 3] - np.array([0.0, 0.0, 0.089])
        out: FloatArray = np.linalg.norm(p, axis=-1)
        return out

    def static_transforms(self) -> list[Transform]:
        return [
            Transform.from_matrix(WORLD, BASE, 0.0, self._base()),
            Transform.from_matrix(self.mount_frame, CAMERA, 0.0, self.mount_from_camera()),
        ]


class LoopDrive(Trajectory):
    """A mobile base driving a rounded-rectangle loop counter-clockwise at constant speed,
    with a camera on a mast turned ``look_yaw_deg`` to the left of forward and tilted
    ``tilt_deg`` down. ``lateral_offset`` shifts the driven line outwards (+) or towards the
    island (-). Build it from a supermarket with :meth:`from_scene`."""

    mount_frame: ClassVar[str] = "mast"
    mobile: ClassVar[bool] = True

    duration: float = Field(default=60.0, gt=0)
    centre: tuple[float, float] = (0.0, 0.0)
    half_extents: tuple[float, float] = (4.0, 2.5)
    corner_radius: float = 0.8
    lateral_offset: float = 0.0
    speed: float = Field(default=0.6, gt=0)
    start_s: float = 0.0
    mast_height: float = 1.30
    mast_x: float = 0.0
    look_yaw_deg: float = 70.0
    tilt_deg: float = 15.0

    @classmethod
    def from_scene(
        cls, scene: Scene, laps: float = 1.0, speed: float = 0.6, **kw: object
    ) -> LoopDrive:
        """Drive the loop aisle of ``scene.meta["loop"]`` for ``laps`` laps at ``speed``."""
        loop = scene.meta.get("loop")
        if loop is None:
            raise ValueError(f"scene {scene.name!r} has no loop aisle in meta")
        half = loop["half_extents"]
        r = float(loop["corner_radius"])
        args: dict[str, object] = {
            "centre": tuple(loop["centre"]),
            "half_extents": tuple(half),
            "corner_radius": r,
            "speed": speed,
            "duration": laps * loop_length(half, r) / speed,
        }
        args.update(kw)
        return cls.model_validate(args)

    def _half(self) -> tuple[float, float]:
        o = self.lateral_offset
        return (self.half_extents[0] + o, self.half_extents[1] + o)

    def _radius(self) -> float:
        return max(self.corner_radius + self.lateral_offset, 0.05)

    @property
    def lap_time(self) -> float:
        return loop_length(self._half(), self._radius()) / self.speed

    def world_from_base(self, t: npt.ArrayLike) -> FloatArray:
        ts = np.atleast_1d(np.asarray(t, dtype=np.float64))
        xy, heading = loop_pose(
            self.start_s + self.speed * ts, self.centre, self._half(), self._radius()
        )
        xyz = np.concatenate([xy, np.zeros((ts.size, 1))], axis=-1)
        return make_transform(rpy_to_matrix(0.0 * heading, 0.0 * heading, heading), xyz)

    def base_from_mount(self, t: npt.ArrayLike) -> FloatArray:
        ts = np.atleast_1d(np.asarray(t, dtype=np.float64))
        m = transform_from_xyz_rpy((self.mast_x, 0.0, self.mast_height), (0.0, 0.0, 0.0))
        return np.broadcast_to(m, (ts.size, 4, 4)).copy()

    def mount_from_camera(self) -> FloatArray:
        r = rpy_to_matrix(0.0, math.radians(self.tilt_deg), math.radians(self.look_yaw_deg))
        return make_transform(r @ BODY_FROM_OPTICAL, (0.05, 0.0, 0.0))

    def static_transforms(self) -> list[Transform]:
        return [
            Transform.from_matrix(BASE, self.mount_frame, 0.0, self.base_from_mount([0.0])[0]),
            Transform.from_matrix(self.mount_frame, CAMERA, 0.0, self.mount_from_camera()),
        ]


__all__ = [
    "BODY_FROM_OPTICAL",
    "ArmSweep",
    "LoopDrive",
    "Trajectory",
    "look_at",
    "transforms_from_matrices",
]
