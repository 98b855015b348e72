"""Sensor-side wire messages: depth and colour images, point clouds, transforms.

Conventions: ``stamp`` is seconds (float, the same clock as
:class:`~octodiff.common.frames.Transform` stamps: sim time or Unix time); ``frame_id`` is the
sensor frame the data is expressed in (the optical frame of a camera). Images are row-major
``(H, W[, C])``. See :mod:`octodiff.common.codec` for the encoding and for how to add a type
(subclass :class:`~octodiff.common.codec.Message`, set ``SCHEMA`` / ``VERSION``, done).
"""

from __future__ import annotations

from typing import Annotated, ClassVar, Literal

import numpy as np
import numpy.typing as npt
from pydantic import Field, FiniteFloat, PositiveFloat, model_validator

from octodiff.common.camera import Intrinsics
from octodiff.common.codec import ArraySpec, Message
from octodiff.common.frames import Transform

__all__ = [
    "ColorImage",
    "DepthImage",
    "FrameId",
    "PointCloud",
    "TFMessage",
]

#: A coordinate frame name.
FrameId = Annotated[str, Field(min_length=1, max_length=256)]

_CHANNELS = {"rgb8": 3, "bgr8": 3, "rgba8": 4, "bgra8": 4, "mono8": 1}


def _check_image_size(shape: tuple[int, ...], k: Intrinsics | None, what: str) -> None:
    if k is not None and shape[:2] != (k.height, k.width):
        raise ValueError(f"{what} is {shape[0]}x{shape[1]} (HxW) but the intrinsics say "
                         f"{k.height}x{k.width}")


class DepthImage(Message):
    """A depth image: ``depth`` in raw units (``depth_scale`` units per metre, 1000 = mm),
    0 = no return; ``intrinsics`` of the optical frame ``frame_id`` (x right, y down,
    z forward)."""

    SCHEMA: ClassVar[str] = "octodiff.DepthImage"
    VERSION: ClassVar[int] = 1

    stamp: float
    frame_id: FrameId
    depth: Annotated[npt.NDArray[np.uint16], ArraySpec("<u2", ("H", "W"))]
    depth_scale: float = Field(default=1000.0, gt=0)
    intrinsics: Intrinsics

    @model_validator(mode="after")
    def _size(self) -> DepthImage:
        _check_image_size(self.depth.shape, self.intrinsics, "depth image")
        return self

    def metres(self) -> npt.NDArray[np.float32]:
        """Depth in metres, NaN where there is no return."""
        z = self.depth.astype(np.float32) / np.float32(self.depth_scale)
        z[self.depth == 0] = np.nan
        return z


class ColorImage(Message):
    """An 8-bit colour (or mono) image, ``(H, W, C)`` with ``C`` given by ``encoding``
    (mono8: ``C = 1``). ``intrinsics`` if known (a registered RGB-D camera shares the depth
    image's)."""

    SCHEMA: ClassVar[str] = "octodiff.ColorImage"
    VERSION: ClassVar[int] = 1

    stamp: float
    frame_id: FrameId
    encoding: Literal["rgb8", "bgr8", "rgba8", "bgra8", "mono8"] = "rgb8"
    image: Annotated[npt.NDArray[np.uint8], ArraySpec("|u1", ("H", "W", None))]
    intrinsics: Intrinsics | None = None

    @model_validator(mode="after")
    def _channels(self) -> ColorImage:
        c = _CHANNELS[self.encoding]
        if self.image.shape[2] != c:
            raise ValueError(f"{self.encoding} needs {c} channels, image has "
                             f"{self.image.shape[2]}")
        _check_image_size(self.image.shape, self.intrinsics, "colour image")
        return self


class PointCloud(Message):
    """XYZ or XYZRGB points in ``frame_id``; ``sensor_origin`` is where the rays start (in
    ``frame_id``; the origin of a sensor frame). NaN/Inf rows are allowed (organised clouds
    from a camera); ingest drops them. ``colors`` (RGB), when present, has one row per
    point."""

    SCHEMA: ClassVar[str] = "octodiff.PointCloud"
    VERSION: ClassVar[int] = 1

    stamp: float
    frame_id: FrameId
    points: Annotated[npt.NDArray[np.float32], ArraySpec("<f4", ("N", 3))]
    colors: Annotated[npt.NDArray[np.uint8], ArraySpec("|u1", ("N", 3))] | None = None
    sensor_origin: tuple[float, float, float] = (0.0, 0.0, 0.0)

    @property
    def size(self) -> int:
        return int(self.points.shape[0])


class TFMessage(Message):
    """A batch of time-stamped transforms (ROS ``tf2_msgs/TFMessage``); each
    :class:`~octodiff.common.frames.Transform` is already a ``TransformStamped`` (parent,
    child, stamp, translation, quaternion). ``static``: edges that never change (``/tf_static``;
    for ``FrameTree.set_static_transform``)."""

    SCHEMA: ClassVar[str] = "octodiff.TFMessage"
    VERSION: ClassVar[int] = 1

    transforms: tuple[Transform, ...] = Field(min_length=1, max_length=4096)
    static: bool = False

    @property
    def stamp(self) -> float:
        """The newest stamp of the batch."""
        return max(t.stamp for t in self.transforms)


class RobotPose(Message):
    """Where a robot's base is (world frame) and how big it is: the planner tells another
    robot's cluster from a change with it (the seed: "another robot, its pose is in the World
    Model"). The robot occupies the box ``size`` = (length, width, height) centred on
    ``xyz`` in x-y, yawed by ``yaw``, from the floor (``xyz[2]``) up."""

    SCHEMA: ClassVar[str] = "octodiff.RobotPose"
    VERSION: ClassVar[int] = 1

    stamp: FiniteFloat
    robot: str = Field(min_length=1, max_length=64)
    xyz: tuple[FiniteFloat, FiniteFloat, FiniteFloat]
    yaw: FiniteFloat = 0.0
    size: tuple[PositiveFloat, PositiveFloat, PositiveFloat] = (0.9, 0.6, 1.2)

    def box(self) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
        """The world axis-aligned box of the robot."""
        c, s = np.cos(self.yaw), np.sin(self.yaw)
        hx, hy = self.size[0] / 2, self.size[1] / 2
        ex, ey = abs(c) * hx + abs(s) * hy, abs(s) * hx + abs(c) * hy
        x, y, z = self.xyz
        return (np.array([x - ex, y - ey, z]), np.array([x + ex, y + ey, z + self.size[2]]))
