"""Calibrating a robot's camera mount against the site's model map.

A camera's mount (base-from-camera) is known to a few mm and a few tenths of a degree. The
error is fixed in the robot's frame, so in the world it turns with the robot: what the robot
sees driving one way is displaced differently from what it sees driving the other way (0.4
deg of yaw is 1 cm sideways at 1.5 m). Against a model map the racks of one aisle then look
shifted alike, and a rack seen from a cross aisle looks shifted against its row by up to a
few cm: a rack nudge is 3-5 cm (docs/quality.md).

:func:`fit_mount` estimates the correction ``C`` (4x4, camera side: the corrected
world-from-camera of a view is ``world_from_camera @ C``) that puts the points of many views,
each at its own believed pose, best onto the model's surface: point-to-plane Gauss-Newton over
all views at once, solved in the camera frame, so every heading of the drive constrains the
same numbers. By default only the rotation is fitted: a mount's offset is measured to a few
mm and matters little, while its angle grows with range. The model's surface is its occupied
cells with a normal each from the cells around (:class:`ModelSurface`), and each cell's plane
passes through the centroid of those cells, not through its own centre: a surface lying
across two layers of cells is between them, which takes most of the grid's half-cell bias
out. A point's partner is the nearest such cell within the stage's correspondence distance
(a dense index grid). Changed objects are a small part of a lap's points and fall outside
the distance or are down-weighted (Cauchy weights).

What it gives: a lap with a 0.9 degree mount error against a map made with the true mount
is corrected to 0.05 degrees, and the racks' apparent shifts drop from up to 2.8 cm to 0.1 cm
(``tests/test_mount_calibration.py``). A map made with a mount error of its own is smeared
between headings, so one rigid correction matches it only so far (docs/quality.md). A fit
that turns the camera by more than ``max_rotation_deg`` (or moves it by more than
``max_translation``), or had fewer than ``min_partners`` partners, is refused (``applied``
False, the identity).
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass

import numba as nb
import numpy as np
import numpy.typing as npt
from pydantic import BaseModel, ConfigDict, Field

from octodiff.common.calibration import rotation_angle_deg
from octodiff.common.camera import Intrinsics, depth_to_points
from octodiff.common.frames import make_transform, matrix_to_rpy
from octodiff.common.leaves import LeafSet
from octodiff.common.object_shift import occupied_keys
from octodiff.common.occupancy_map import OccupancyMap, occupied_threshold
from octodiff.common.octree_keys import KEY_OFFSET

__all__ = ["MountFit", "MountFitParams", "ModelSurface", "View", "fit_mount", "view_points"]

F64 = npt.NDArray[np.float64]
I64 = npt.NDArray[np.int64]
#: largest dense index grid of a model surface, cells (int32 each: 256 MB; a 25 x 25 x 3 m
#: site at 0.04 m is 29e6)
MAX_GRID_CELLS = 1 << 26


class MountFitParams(BaseModel):
    """How :func:`fit_mount` fits (defaults chosen at 0.04 m cells)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    distances: tuple[float, ...] = Field(
        (0.12, 0.08, 0.06, 0.06), min_length=1, description="correspondence distance of each "
        "stage, m (a partner farther than this is not one)")
    iterations: int = Field(4, ge=1, le=50, description="Gauss-Newton steps per stage")
    scale: float = Field(0.02, gt=0.0, description="residual at which a point's weight "
                         "halves (Cauchy), m")
    normal_radius: int = Field(2, ge=1, le=4, description="neighbourhood of a model cell's "
                               "normal, cells each way")
    min_planarity: float = Field(0.6, ge=0.0, le=1.0, description="a model cell's normal is "
                                 "used when its neighbourhood is this flat (1 - 3 x smallest "
                                 "eigenvalue share)")
    fit_translation: bool = Field(False, description="also fit the mount's translation (a "
                                  "mount is measured to a few mm, and a cell centre is up to "
                                  "half a cell off its surface: left free, the translation "
                                  "takes up that bias, see the module docstring)")
    min_partners: int = Field(3000, ge=6, description="point-to-plane partners needed")
    max_translation: float = Field(0.05, gt=0.0, description="largest plausible correction, m")
    max_rotation_deg: float = Field(3.0, gt=0.0, description="largest plausible correction, "
                                    "degrees")
    occupancy_threshold: float = Field(0.5, gt=0.0, lt=1.0, description="occupied when P >= "
                                       "this, for LeafSet models")


@dataclass(frozen=True)
class View:
    """One view: points in the camera's optical frame and the believed world-from-camera."""

    points: F64
    world_from_camera: F64


def view_points(depth: npt.NDArray[np.generic], intrinsics: Intrinsics,
                world_from_camera: npt.ArrayLike, *, stride: int = 8, max_range: float = 3.5,
                depth_scale: float = 1000.0) -> View:
    """The :class:`View` of a depth image: every ``stride``-th pixel along each image axis
    (a VGA frame gives 80 x 60 points: the fit needs coverage, not every pixel) with depth
    up to ``max_range``, m."""
    pose = np.asarray(world_from_camera, np.float64)
    if pose.shape != (4, 4) or not np.all(np.isfinite(pose)):
        raise ValueError(f"world_from_camera must be a finite 4x4 matrix, got {pose.shape}")
    cam = depth_to_points(depth, intrinsics, depth_scale).reshape(intrinsics.height,
                                                                  intrinsics.width, 3)
    p = cam[stride // 2::stride, stride // 2::stride].reshape(-1, 3).astype(np.float64)
    keep = np.isfinite(p[:, 2]) & (np.linalg.norm(p, axis=1) <= max_range)
    return View(np.ascontiguousarray(p[keep]), pose)


@dataclass(frozen=True)
class MountFit:
    """``correction``: 4x4, applied on the camera side (``world_from_camera @ correction``);
    the identity when ``applied`` is False (``reason`` says why). RMS point-to-plane residual,
    m, as placed and after the correction, each over the points with a partner within the
    last stage's distance."""

    correction: F64
    applied: bool
    partners: int
    rms_before: float
    rms_after: float
    reason: str = ""

    @property
    def translation(self) -> float:
        return float(np.linalg.norm(self.correction[:3, 3]))

    @property
    def rotation_deg(self) -> float:
        return rotation_angle_deg(self.correction[:3, :3])

    def describe(self) -> str:
        if not self.applied:
            return f"mount kept ({self.reason})"
        rpy = np.degrees(matrix_to_rpy(self.correction[:3, :3]))
        t = self.correction[:3, 3] * 1000
        return (f"mount corrected by ({t[0]:+.1f}, {t[1]:+.1f}, {t[2]:+.1f}) mm, rpy "
                f"({rpy[0]:+.2f}, {rpy[1]:+.2f}, {rpy[2]:+.2f}) deg; RMS "
                f"{self.rms_before * 1000:.1f} -> {self.rms_after * 1000:.1f} mm over "
                f"{self.partners} points")


# ------------------------------------------------------------------------------ the surface

@nb.njit(cache=True, parallel=True)
def _normals(keys: np.ndarray, grid: np.ndarray, r: int
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per occupied cell: the covariance (6 numbers), mean offset (cells) and count of the
    occupied cells within ``r`` cells each way (keys are grid coordinates)."""
    n = keys.shape[0]
    cov = np.zeros((n, 6))
    mean = np.zeros((n, 3))
    cnt = np.zeros(n, np.int64)
    nx, ny, nz = grid.shape
    for i in nb.prange(n):
        x, y, z = keys[i, 0], keys[i, 1], keys[i, 2]
        s = np.zeros(3)
        ss = np.zeros(6)
        c = 0
        for a in range(max(x - r, 0), min(x + r + 1, nx)):
            for b in range(max(y - r, 0), min(y + r + 1, ny)):
                for d in range(max(z - r, 0), min(z + r + 1, nz)):
                    if grid[a, b, d] >= 0:
                        u, v, w = float(a - x), float(b - y), float(d - z)
                        s[0] += u
                        s[1] += v
                        s[2] += w
                        ss[0] += u * u
                        ss[1] += v * v
                        ss[2] += w * w
                        ss[3] += u * v
                        ss[4] += u * w
                        ss[5] += v * w
                        c += 1
        cnt[i] = c
        if c > 0:
            m0, m1, m2 = s[0] / c, s[1] / c, s[2] / c
            mean[i, 0], mean[i, 1], mean[i, 2] = m0, m1, m2
            cov[i, 0] = ss[0] / c - m0 * m0
            cov[i, 1] = ss[1] / c - m1 * m1
            cov[i, 2] = ss[2] / c - m2 * m2
            cov[i, 3] = ss[3] / c - m0 * m1
            cov[i, 4] = ss[4] / c - m0 * m2
            cov[i, 5] = ss[5] / c - m1 * m2
    return cov, mean, cnt


@nb.njit(cache=True, parallel=True)
def _partners(g: np.ndarray, grid: np.ndarray, r: int) -> np.ndarray:
    """Per point (grid coordinates, fractional): the index of the nearest surface cell
    within ``r`` cells each way, or -1."""
    n = g.shape[0]
    out = np.full(n, -1, np.int64)
    nx, ny, nz = grid.shape
    for i in nb.prange(n):
        fx, fy, fz = g[i, 0], g[i, 1], g[i, 2]
        x, y, z = int(math.floor(fx)), int(math.floor(fy)), int(math.floor(fz))
        best = 1e30
        for a in range(max(x - r, 0), min(x + r + 1, nx)):
            for b in range(max(y - r, 0), min(y + r + 1, ny)):
                for d in range(max(z - r, 0), min(z + r + 1, nz)):
                    k = grid[a, b, d]
                    if k >= 0:
                        u, v, w = a + 0.5 - fx, b + 0.5 - fy, d + 0.5 - fz
                        e = u * u + v * v + w * w
                        if e < best:
                            best = e
                            out[i] = k
    return out


class ModelSurface:
    """The occupied cells of a model map with a normal each, in a dense index grid (cells
    whose neighbourhood is not flat enough have no normal and are never partners)."""

    def __init__(self, centres: F64, normals: F64, grid: npt.NDArray[np.int32], origin: F64,
                 resolution: float) -> None:
        self.centres = centres
        self.normals = normals
        self.grid = grid
        self.origin = origin  # world position of the grid's (0, 0, 0) corner
        self.resolution = resolution

    def __len__(self) -> int:
        return int(self.centres.shape[0])

    @classmethod
    def of(cls, model: OccupancyMap | LeafSet, box_min: npt.ArrayLike | None = None,
           box_max: npt.ArrayLike | None = None, params: MountFitParams | None = None
           ) -> ModelSurface:
        """The surface of ``model`` (inside [box_min, box_max], else the whole map)."""
        p = params or MountFitParams()
        res = float(model.resolution)
        thr = occupied_threshold(model, p.occupancy_threshold)
        if isinstance(model, OccupancyMap):
            if box_min is None or box_max is None:
                b = model.bounds()
                if b is None:
                    raise ValueError("the model map is empty: nothing to calibrate against")
                box_min, box_max = b
        else:
            if box_min is None or box_max is None:
                c = model.centers()
                if len(c) == 0:
                    raise ValueError("the model map is empty: nothing to calibrate against")
                box_min, box_max = c.min(axis=0) - res, c.max(axis=0) + res
        lo = np.floor(np.asarray(box_min, np.float64) / res).astype(np.int64) + KEY_OFFSET
        hi = np.floor(np.asarray(box_max, np.float64) / res).astype(np.int64) + KEY_OFFSET
        keys = occupied_keys(model, lo, hi, thr)
        if len(keys) < 6:
            raise ValueError(f"the model map has {len(keys)} occupied cells in the box: "
                             "nothing to calibrate against")
        k0 = keys.min(axis=0) - p.normal_radius
        dims = keys.max(axis=0) - k0 + 1 + p.normal_radius
        if int(np.prod(dims)) > MAX_GRID_CELLS:
            raise ValueError(f"the model's box is {dims.tolist()} cells: too large for one "
                             "index grid (calibrate on a drive through part of the site)")
        g = (keys - k0).astype(np.int64)
        occ = np.full(tuple(int(v) for v in dims), -1, np.int32)
        occ[g[:, 0], g[:, 1], g[:, 2]] = np.arange(len(g), dtype=np.int32)
        cov, mean, cnt = _normals(g, occ, p.normal_radius)
        del occ  # the index grid below is as large: not both at once
        m = np.empty((len(g), 3, 3))
        m[:, 0, 0], m[:, 1, 1], m[:, 2, 2] = cov[:, 0], cov[:, 1], cov[:, 2]
        m[:, 0, 1] = m[:, 1, 0] = cov[:, 3]
        m[:, 0, 2] = m[:, 2, 0] = cov[:, 4]
        m[:, 1, 2] = m[:, 2, 1] = cov[:, 5]
        w, v = np.linalg.eigh(m)
        tot = np.maximum(w.sum(axis=1), 1e-12)
        flat = (1.0 - 3.0 * w[:, 0] / tot >= p.min_planarity) & (cnt >= 6)
        normals = v[:, :, 0]  # the smallest eigenvalue's vector
        # the index grid holds only the cells with a normal
        keep = np.flatnonzero(flat)
        grid = np.full(tuple(int(v) for v in dims), -1, np.int32)
        grid[g[keep, 0], g[keep, 1], g[keep, 2]] = np.arange(len(keep), dtype=np.int32)
        # a cell's plane passes through its neighbourhood's centroid, not its own centre: a
        # surface that straddles two layers of cells lies between them
        centres = (keys[keep] - KEY_OFFSET + 0.5 + mean[keep]) * res
        origin = (k0 - KEY_OFFSET).astype(np.float64) * res
        return cls(centres, np.ascontiguousarray(normals[keep]), grid, origin, res)

    def partners(self, world: F64, max_distance: float) -> I64:
        """Index of each point's partner, or -1: the surface cell whose centre is nearest,
        if its plane's anchor (the centroid, see :meth:`of`) is within ``max_distance``."""
        g = (world - self.origin) / self.resolution
        r = max(1, int(math.ceil(max_distance / self.resolution)))
        idx = _partners(np.ascontiguousarray(g), self.grid, r)
        ok = idx >= 0
        far = np.zeros(len(idx), np.bool_)
        far[ok] = np.linalg.norm(world[ok] - self.centres[idx[ok]], axis=1) > max_distance
        idx[far] = -1
        return idx


# ------------------------------------------------------------------------------ the fit

def _exp(xi: F64) -> F64:
    """4x4 rigid transform of a small twist (rotation vector, translation)."""
    w, t = xi[:3], xi[3:]
    th = float(np.linalg.norm(w))
    k = np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])
    if th < 1e-12:
        r = np.eye(3) + k
    else:
        r = np.eye(3) + math.sin(th) / th * k + (1 - math.cos(th)) / th ** 2 * (k @ k)
    return make_transform(r, t)


def _stack(views: list[View]) -> tuple[F64, F64, F64]:
    """All views' camera points, and per point its view's rotation and translation."""
    pts = np.concatenate([v.points for v in views])
    n = np.array([len(v.points) for v in views])
    rot = np.repeat(np.stack([v.world_from_camera[:3, :3] for v in views]), n, axis=0)
    tra = np.repeat(np.stack([v.world_from_camera[:3, 3] for v in views]), n, axis=0)
    return pts, rot, tra


def fit_mount(surface: ModelSurface, views: Iterable[View],
              params: MountFitParams | None = None) -> MountFit:
    """The camera-side correction that best puts ``views`` onto ``surface`` (see the module
    docstring)."""
    p = params or MountFitParams()
    vs = [v for v in views if len(v.points)]
    if not vs:
        return MountFit(np.eye(4), False, 0, 0.0, 0.0, "no points")
    raw, rot, tra = _stack(vs)
    c = np.eye(4)

    def residuals(dist: float) -> tuple[I64, F64, F64, npt.NDArray[np.bool_]]:
        """Partner, camera point and point-to-plane residual of the points with one."""
        cam = raw @ c[:3, :3].T + c[:3, 3]
        world = np.einsum("nij,nj->ni", rot, cam) + tra
        idx = surface.partners(world, dist)
        ok = idx >= 0
        r = np.einsum("ni,ni->n", surface.normals[idx[ok]],
                      world[ok] - surface.centres[idx[ok]])
        return idx[ok], cam[ok], r, ok

    # as placed, over the last stage's partners: what rms_after is measured over too
    r0 = residuals(p.distances[-1])[2]
    rms0 = float(np.sqrt(np.mean(r0 * r0))) if len(r0) else 0.0
    for dist in p.distances:
        for _ in range(p.iterations):
            idx, cam, r, ok = residuals(dist)
            if len(r) < p.min_partners:
                return MountFit(np.eye(4), False, len(r), rms0, rms0,
                                f"{len(r)} partners, {p.min_partners} needed")
            n_c = np.einsum("nji,nj->ni", rot[ok], surface.normals[idx])  # camera frame
            jac = np.cross(cam, n_c)
            if p.fit_translation:
                jac = np.concatenate([jac, n_c], axis=1)
            w = 1.0 / (1.0 + (r / p.scale) ** 2)
            h = (jac * w[:, None]).T @ jac
            g = (jac * w[:, None]).T @ r
            k = h.shape[0]
            xi = -np.linalg.solve(h + 1e-6 * np.trace(h) / k * np.eye(k), g)
            c = _exp(np.concatenate([xi, np.zeros(6 - k)])) @ c
    # the residual at the result, over the last stage's partners
    r = residuals(p.distances[-1])[2]
    used = len(r)
    rms = float(np.sqrt(np.mean(r * r))) if used else 0.0
    fit = MountFit(c, True, used, rms0, rms)
    if fit.translation > p.max_translation or fit.rotation_deg > p.max_rotation_deg:
        return MountFit(np.eye(4), False, used, fit.rms_before, fit.rms_after,
                        f"implausible: {fit.translation * 100:.1f} cm, "
                        f"{fit.rotation_deg:.2f} deg")
    return fit
