"""Pinhole camera intrinsics and depth-image back-projection (optical frame: x right, y down,
z forward), with presets for Kinect v1 / Xtion class sensors."""

from __future__ import annotations

import numba as nb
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

    @classmethod
    def xtion_vga(cls) -> Intrinsics:
        """ASUS Xtion PRO (the seed's camera) depth at 640x480: fx = fy = 570.3, 58.6 deg
        horizontal FOV (OpenNI's default for PrimeSense sensors)."""
        return cls(width=640, height=480, fx=570.3, fy=570.3, cx=319.5, cy=239.5)

    @classmethod
    def xtion_qvga(cls) -> Intrinsics:
        return cls(width=320, height=240, fx=285.15, fy=285.15, cx=159.5, cy=119.5)

    def horizontal_fov_deg(self) -> float:
        return float(np.degrees(2 * np.arctan2(self.width / 2, self.fx)))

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


@nb.njit(cache=True, parallel=True)
def _transform(points: np.ndarray, rot: np.ndarray, trans: np.ndarray, out: np.ndarray) -> None:
    for i in nb.prange(points.shape[0]):
        x, y, z = np.float64(points[i, 0]), np.float64(points[i, 1]), np.float64(points[i, 2])
        for a in range(3):
            out[i, a] = rot[a, 0] * x + rot[a, 1] * y + rot[a, 2] * z + trans[a]


def transform_points(points: npt.ArrayLike, pose: npt.ArrayLike) -> npt.NDArray[np.float32]:
    """``pose`` (4x4) applied to (N, 3) points, as float32; NaN rows stay NaN.

    Compiled rather than a BLAS matmul: OpenBLAS threads keep spinning after a call and
    starve the map's own parallel kernels on a small machine."""
    p = np.ascontiguousarray(points, dtype=np.float32).reshape(-1, 3)
    m = np.asarray(pose, dtype=np.float64)
    if m.shape != (4, 4):
        raise ValueError(f"pose must be 4x4, got {m.shape}")
    out = np.empty_like(p)
    _transform(p, np.ascontiguousarray(m[:3, :3]), np.ascontiguousarray(m[:3, 3]), out)
    return out
