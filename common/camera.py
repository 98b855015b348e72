"""Pinhole camera intrinsics and depth-image back-projection (optical frame: x right, y down,
z forward), with presets for Kinect v1 / Xtion class sensors."""

from __future__ import annotations

import numpy as np
import numpy.typing as npt
from pydantic import BaseModel, ConfigDict, Field


class Intrinsics(BaseModel):
    model_config = ConfigDict(frozen=True)

    width: int = Field(gt=0)
    height: int = Field(gt=0)
    fx: float = Field(gt=0)
    fy: float = Field(gt=0)
    cx: float
    cy: float

    @classmethod
    def kinect_vga(cls) -> Intrinsics:
        """Kinect v1 / Xtion depth at 640x480 (fx = fy = 525, ~62.7 deg horizontal FOV)."""
        return cls(width=640, height=480, fx=525.0, fy=525.0, cx=319.5, cy=239.5)

    @classmethod
    def kinect_qvga(cls) -> Intrinsics:
        return cls(width=320, height=240, fx=262.5, fy=262.5, cx=159.5, cy=119.5)

    def matrix(self) -> npt.NDArray[np.float64]:
        return np.array([[self.fx, 0, self.cx], [0, self.fy, self.cy], [0, 0, 1]], dtype=np.float64)


def depth_to_points(
    depth: npt.NDArray[np.generic],
    intrinsics: Intrinsics,
    depth_scale: float = 1000.0,
) -> npt.NDArray[np.float32]:
    """Back-project a depth image (raw units, ``depth_scale`` units per metre) into an
    (H*W, 3) float32 cloud in the camera's optical frame. Pixels with no depth (0, NaN, Inf)
    become NaN rows, so the cloud stays organised."""
    d = np.asarray(depth)
    if d.shape != (intrinsics.height, intrinsics.width):
        raise ValueError(
            f"depth image is {d.shape}, intrinsics say {(intrinsics.height, intrinsics.width)}"
        )
    if not depth_scale > 0:
        raise ValueError(f"depth_scale must be positive, got {depth_scale}")
    z = d.astype(np.float32) / np.float32(depth_scale)
    z[~np.isfinite(z) | (z <= 0)] = np.nan
    u = (np.arange(intrinsics.width, dtype=np.float32) - np.float32(intrinsics.cx)) / np.float32(
        intrinsics.fx
    )
    v = (np.arange(intrinsics.height, dtype=np.float32) - np.float32(intrinsics.cy)) / np.float32(
        intrinsics.fy
    )
    pts = np.empty((intrinsics.height, intrinsics.width, 3), dtype=np.float32)
    pts[..., 0] = z * u[None, :]
    pts[..., 1] = z * v[:, None]
    pts[..., 2] = z
    return pts.reshape(-1, 3)
