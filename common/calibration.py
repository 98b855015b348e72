"""Hand-eye calibration of a wrist camera from touched points (the seed's three-point method,
dissertation 4.3.4), picking those points in a depth image, and the seed's "no ghost" check as a
number.

The method
----------
Side one: the arm's tool touches ``N >= 3`` points that are not on one line (the seed used
three points of a box face); their world positions come from the arm's frame tree at the touch
(or are typed in). Side two: the camera sees the same points at arm poses whose
``world_from_ee`` is known, and they are picked in its depth image. One observation ``i`` gives
the point in the end-effector frame, ``p_ee = inv(world_from_ee_i) @ p_world``, and in the
camera frame, ``p_cam``; the camera's pose on the mount ``X = ee_from_camera`` satisfies
``p_ee = X @ p_cam`` for every observation, so X is the rigid transform between two point sets
(Kabsch: the SVD of their cross-covariance), the least-squares one when there are more than
three. Seeing the points from several arm poses is just more observations. Three
non-collinear points fix a rigid transform; (nearly) collinear ones leave the rotation about
their line free, so they are refused.

Picking
-------
A pick ``(u, v)`` (column, row; integers are pixel centres, fractions allowed) is not read from
one noisy pixel: the pixels of a small window are back-projected, a plane is fitted to them
(after dropping those far from the window's median depth: an edge), and the ray through
``(u, v)`` is intersected with that plane. A Kinect-class pixel is a few mm off at 1 m; the
window's plane is a fraction of a mm off.

The check
---------
With a wrong calibration each arm pose puts the camera somewhere slightly different from where
it really is, and the views of one surface, fused, no longer coincide: the seed's "ghost".
:func:`surface_smear` measures it: the fused cloud is cut into voxels; in each flat voxel the
centroid of every view's points is compared with the others along the surface normal. The
sensor noise averages out over a view's points, so at the right calibration the RMS offset is a
fraction of a millimetre, and it grows with the calibration error (a few mm for 1-2 cm and
1-2 degrees on an arm sweep).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import numpy.typing as npt
import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from octodiff.common.camera import Intrinsics, depth_to_points
from octodiff.common.frames import (
    Transform,
    invert_transform,
    make_transform,
    matrix_to_rpy,
    quat_to_matrix,
    rpy_to_quat,
)

__all__ = [
    "CalibrationError",
    "CalibrationFile",
    "HandEyeResult",
    "SmearStats",
    "ee_points",
    "line_spread",
    "load_calibration",
    "pick_in_cloud",
    "pick_in_depth",
    "rigid_fit",
    "rotation_angle_deg",
    "save_calibration",
    "save_transform",
    "solve_hand_eye",
    "surface_smear",
]

F64 = npt.NDArray[np.float64]

#: Points closer than this (RMS) to one line do not fix a rotation.
MIN_SPREAD = 0.005


class CalibrationError(ValueError):
    """Input the calibration cannot use (what was wrong is in the message)."""


# --------------------------------------------------------------------------------------------
# Point-pair solve
# --------------------------------------------------------------------------------------------


def _points(a: npt.ArrayLike, what: str) -> F64:
    p = np.asarray(a, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise CalibrationError(f"{what} must be an (N, 3) array of points, got shape {p.shape}")
    bad = ~np.isfinite(p).all(axis=1)
    if bad.any():
        raise CalibrationError(f"{what}: point {int(np.argmax(bad))} is not finite")
    return p


def line_spread(points: npt.ArrayLike) -> float:
    """RMS distance (m) of ``points`` from their best-fitting line (0 for collinear points)."""
    p = _points(points, "points")
    s = np.linalg.svd(p - p.mean(axis=0), compute_uv=False)
    return float(math.sqrt(float(np.sum(s[1:] ** 2)) / p.shape[0]))


def rigid_fit(src: npt.ArrayLike, dst: npt.ArrayLike, *, min_spread: float = MIN_SPREAD) -> F64:
    """4x4 rigid transform ``T`` minimising ``sum |T @ src_i - dst_i|^2`` (Kabsch). Raises
    :class:`CalibrationError` for fewer than three pairs, mismatched or non-finite input, or
    point sets within ``min_spread`` (RMS, m) of a line."""
    s = _points(src, "source points")
    d = _points(dst, "target points")
    if s.shape != d.shape:
        raise CalibrationError(f"{s.shape[0]} source points but {d.shape[0]} target points")
    if s.shape[0] < 3:
        raise CalibrationError(f"need at least 3 point pairs, got {s.shape[0]}")
    for p, what in ((s, "source"), (d, "target")):
        spread = line_spread(p)
        if spread < min_spread:
            raise CalibrationError(
                f"the {what} points are (nearly) collinear: RMS {spread * 1000:.2f} mm from one "
                f"line, need >= {min_spread * 1000:.1f} mm; use points spread over a plane"
            )
    cs, cd = s.mean(axis=0), d.mean(axis=0)
    u, _, vt = np.linalg.svd((s - cs).T @ (d - cd))
    # the sign fix keeps a proper rotation when the best orthogonal fit is a reflection
    # (coplanar points: three points always are)
    flip = np.diag([1.0, 1.0, float(np.sign(np.linalg.det(vt.T @ u.T)) or 1.0)])
    r = vt.T @ flip @ u.T
    return make_transform(r, cd - r @ cs)


def ee_points(world_points: npt.ArrayLike, world_from_ee: npt.ArrayLike) -> F64:
    """World points expressed in the end-effector frame of the arm pose of each observation
    (``world_from_ee`` one 4x4 for all, or ``(N, 4, 4)``)."""
    p = _points(world_points, "world points")
    m = np.asarray(world_from_ee, dtype=np.float64)
    if m.shape == (4, 4):
        m = np.broadcast_to(m, (p.shape[0], 4, 4))
    if m.shape != (p.shape[0], 4, 4) or not np.isfinite(m).all():
        raise CalibrationError(
            f"world_from_ee must be finite, one 4x4 or one per point ({p.shape[0]}, 4, 4); "
            f"got shape {m.shape}"
        )
    inv = invert_transform(m)
    out: F64 = np.einsum("nij,nj->ni", inv[:, :3, :3], p) + inv[:, :3, 3]
    return out


def rotation_angle_deg(m: npt.ArrayLike) -> float:
    """Angle (degrees) of the rotation part of a 4x4 (or 3x3) matrix."""
    r = np.asarray(m, dtype=np.float64)[:3, :3]
    c = (float(np.trace(r)) - 1.0) / 2.0
    return math.degrees(math.acos(min(max(c, -1.0), 1.0)))


@dataclass(frozen=True)
class HandEyeResult:
    """``ee_from_camera`` (4x4; maps camera-frame points into the end-effector frame) and, per
    observation, the distance (m) between the point as the arm placed it and as the camera saw
    it, through the solved transform."""

    ee_from_camera: F64
    residuals: F64

    @property
    def observations(self) -> int:
        return int(self.residuals.shape[0])

    @property
    def rms(self) -> float:
        return float(np.sqrt(np.mean(self.residuals**2)))

    @property
    def max(self) -> float:
        return float(self.residuals.max())

    def transform(self, parent: str = "ee", child: str = "camera") -> Transform:
        return Transform.from_matrix(parent, child, 0.0, self.ee_from_camera)


def solve_hand_eye(
    world_points: npt.ArrayLike,
    camera_points: npt.ArrayLike,
    world_from_ee: npt.ArrayLike,
    *,
    min_spread: float = MIN_SPREAD,
) -> HandEyeResult:
    """The camera's pose on the end effector from ``N >= 3`` observations: ``world_points[i]``
    (side one) seen at ``camera_points[i]`` (side two) while the arm was at
    ``world_from_ee[i]`` (one 4x4 when every point was seen from the same pose)."""
    cam = _points(camera_points, "camera points")
    ee = ee_points(world_points, world_from_ee)
    if cam.shape != ee.shape:
        raise CalibrationError(f"{ee.shape[0]} world points but {cam.shape[0]} camera points")
    x = rigid_fit(cam, ee, min_spread=min_spread)
    fitted = cam @ x[:3, :3].T + x[:3, 3]
    return HandEyeResult(x, np.linalg.norm(fitted - ee, axis=1))


# --------------------------------------------------------------------------------------------
# Picking points in a depth image or an organised cloud
# --------------------------------------------------------------------------------------------


def _pixels(pixels: npt.ArrayLike, width: int, height: int, names: list[str] | None) -> F64:
    px = np.asarray(pixels, dtype=np.float64)
    if px.ndim != 2 or px.shape[1] != 2:
        raise CalibrationError(f"pixels must be (N, 2) [u, v] pairs, got shape {px.shape}")
    for i, (u, v) in enumerate(px):
        if not (math.isfinite(u) and math.isfinite(v)
                and -0.5 <= u < width - 0.5 and -0.5 <= v < height - 0.5):
            label = names[i] if names is not None and i < len(names) else str(i)
            raise CalibrationError(
                f"pick {label} at ({u:g}, {v:g}) is outside the {width}x{height} image"
            )
    return px


def _plane_picks(
    grid: npt.NDArray[np.floating], px: F64, rays: F64, radius: int, min_valid: int,
    max_plane_rms: float, names: list[str] | None,
) -> F64:
    """Intersect ``rays`` (N, 3) with the plane fitted to the valid points of the window of
    half-size ``radius`` around each pick of ``grid`` (H, W, 3; NaN or z <= 0 = no point)."""
    h, w = grid.shape[:2]
    label = names if names is not None else [str(i) for i in range(px.shape[0])]
    off = np.arange(-radius, radius + 1)
    du, dv = np.meshgrid(off, off)
    uu = np.rint(px[:, 0]).astype(np.int64)[:, None] + du.ravel()[None, :]
    vv = np.rint(px[:, 1]).astype(np.int64)[:, None] + dv.ravel()[None, :]
    inside = (uu >= 0) & (uu < w) & (vv >= 0) & (vv < h)
    pts = grid[np.clip(vv, 0, h - 1), np.clip(uu, 0, w - 1)].astype(np.float64)  # (N, K, 3)
    ok = inside & np.isfinite(pts).all(axis=2) & (pts[..., 2] > 0)
    z = np.where(ok, pts[..., 2], np.nan)
    with np.errstate(all="ignore"):
        med = np.nanmedian(np.where(ok.any(axis=1, keepdims=True), z, 0.0), axis=1)
    # pixels on another surface (the window straddles an edge) would tilt the plane
    tol = np.maximum(0.02, 0.05 * med)[:, None]
    ok &= np.abs(np.nan_to_num(z, nan=np.inf) - med[:, None]) <= tol
    n = ok.sum(axis=1)
    for i in np.flatnonzero(n < min_valid):
        raise CalibrationError(
            f"pick {label[i]} at ({px[i, 0]:g}, {px[i, 1]:g}): only {int(n[i])} pixels with "
            f"depth in its {2 * radius + 1}x{2 * radius + 1} window, need {min_valid}"
        )
    wgt = ok.astype(np.float64)
    c = np.einsum("nk,nki->ni", wgt, np.nan_to_num(pts)) / n[:, None]
    q = np.where(ok[..., None], np.nan_to_num(pts) - c[:, None, :], 0.0)
    cov = np.einsum("nki,nkj->nij", q, q) / n[:, None, None]
    evals, evecs = np.linalg.eigh(cov)
    normal = evecs[:, :, 0]
    rms = np.sqrt(np.maximum(evals[:, 0], 0.0))
    for i in np.flatnonzero(rms > max_plane_rms):
        raise CalibrationError(
            f"pick {label[i]} at ({px[i, 0]:g}, {px[i, 1]:g}) is not on a flat surface: its "
            f"window is {rms[i] * 1000:.1f} mm RMS off a plane (limit "
            f"{max_plane_rms * 1000:.1f} mm); pick inside a face, away from edges"
        )
    dn = np.einsum("ni,ni->n", normal, rays)
    cos = np.abs(dn) / np.linalg.norm(rays, axis=1)
    for i in np.flatnonzero(cos < math.cos(math.radians(80.0))):
        raise CalibrationError(
            f"pick {label[i]} at ({px[i, 0]:g}, {px[i, 1]:g}): the surface is seen at a "
            f"grazing angle ({math.degrees(math.acos(float(cos[i]))):.0f} deg); pick a face "
            "that faces the camera"
        )
    t = np.einsum("ni,ni->n", normal, c) / dn
    out: F64 = rays * t[:, None]
    return out


def pick_in_depth(
    depth: npt.NDArray[np.generic],
    intrinsics: Intrinsics,
    pixels: npt.ArrayLike,
    *,
    depth_scale: float = 1000.0,
    radius: int = 4,
    min_valid: int = 12,
    max_plane_rms: float = 0.01,
    names: list[str] | None = None,
) -> F64:
    """Camera-frame points (N, 3) at pixel picks ``[u, v]`` of a depth image (raw units,
    ``depth_scale`` per metre; 0 / NaN = no depth): the ray through each pick meets the plane
    fitted to its ``(2 radius + 1)^2`` window. ``names`` label the picks in errors."""
    k = intrinsics
    px = _pixels(pixels, k.width, k.height, names)
    if radius < 1:
        raise CalibrationError(f"radius must be >= 1, got {radius}")
    grid = depth_to_points(depth, k, depth_scale).reshape(k.height, k.width, 3)
    rays = np.stack(
        [(px[:, 0] - k.cx) / k.fx, (px[:, 1] - k.cy) / k.fy, np.ones(px.shape[0])], axis=1
    )
    return _plane_picks(grid, px, rays, radius, min_valid, max_plane_rms, names)


def _pinhole_from_cloud(grid: npt.NDArray[np.floating]) -> tuple[float, float, float, float]:
    """``(fx, cx, fy, cy)`` of the camera that produced an organised cloud, by fitting
    ``x / z = (u - cx) / fx`` and ``y / z = (v - cy) / fy`` over its valid points."""
    h, w = grid.shape[:2]
    p = grid.reshape(-1, 3).astype(np.float64)
    ok = np.isfinite(p).all(axis=1) & (p[:, 2] > 0)
    if ok.sum() < 100:
        raise CalibrationError(f"the organised cloud has only {int(ok.sum())} valid points")
    vv, uu = np.divmod(np.arange(h * w, dtype=np.float64), w)
    out = []
    for coord, pix in ((p[ok, 0] / p[ok, 2], uu[ok]), (p[ok, 1] / p[ok, 2], vv[ok])):
        slope, icpt = np.polyfit(pix, coord, 1)  # coord = slope * pix + icpt
        if not slope > 0:
            raise CalibrationError("the cloud is not organised like a pinhole camera image")
        out += [1.0 / slope, -icpt / slope]
    return out[0], out[1], out[2], out[3]


def pick_in_cloud(
    cloud: npt.ArrayLike,
    pixels: npt.ArrayLike,
    *,
    radius: int = 4,
    min_valid: int = 12,
    max_plane_rms: float = 0.01,
    names: list[str] | None = None,
) -> F64:
    """Like :func:`pick_in_depth` for an organised cloud ``(H, W, 3)`` in the camera frame (a
    Kinect PCD): the pinhole is recovered from the cloud itself to cast each pick's ray."""
    grid = np.asarray(cloud)
    if grid.ndim != 3 or grid.shape[2] != 3:
        raise CalibrationError(f"an organised cloud must be (H, W, 3), got shape {grid.shape}")
    if radius < 1:
        raise CalibrationError(f"radius must be >= 1, got {radius}")
    px = _pixels(pixels, grid.shape[1], grid.shape[0], names)
    fx, cx, fy, cy = _pinhole_from_cloud(grid)
    rays = np.stack([(px[:, 0] - cx) / fx, (px[:, 1] - cy) / fy, np.ones(px.shape[0])], axis=1)
    return _plane_picks(grid, px, rays, radius, min_valid, max_plane_rms, names)


# --------------------------------------------------------------------------------------------
# Smear of a fused cloud
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class SmearStats:
    """How far the views of one surface lie apart in a fused cloud.

    ``rms``: RMS over every (voxel, view) of the distance of that view's points from the
    voxel's common plane, along its normal, weighted by points (m); ``p90``: 90th percentile
    of the per-voxel RMS; ``noise``: median RMS of the points about their own view's plane
    (the sensor's noise at this voxel size, for scale); ``voxels``: planar voxels measured,
    each seen by ``>= 2`` views."""

    rms: float
    p90: float
    noise: float
    voxels: int


def _pack(keys: npt.NDArray[np.int64]) -> npt.NDArray[np.int64]:
    """One int64 per voxel key (21 bits per axis; +-10 km at 1 cm)."""
    k = keys + (1 << 20)
    if (k < 0).any() or (k >= 1 << 21).any():
        raise CalibrationError("points too far from the origin for the voxel size")
    out: npt.NDArray[np.int64] = (k[:, 0] << 42) | (k[:, 1] << 21) | k[:, 2]
    return out


def surface_smear(
    points: npt.ArrayLike,
    views: npt.ArrayLike,
    *,
    voxel: float = 0.05,
    min_points: int = 10,
    max_thickness: float = 0.01,
) -> SmearStats:
    """The ghost of a fused cloud as a number. ``points`` (N, 3) in the world, ``views`` (N,)
    which frame each point came from. Per voxel of edge ``voxel``: the plane fitted to the
    points about their own view's centroid (so the offsets between views do not tilt it); a
    voxel counts when that plane is ``<= max_thickness`` RMS thick and clearly flatter than
    wide (not an edge or corner) and ``>= 2`` views have ``>= min_points`` points in it. Each
    such view's centroid offset from the voxel's mean, along the normal, is its smear
    (the sensor noise averages out over the points of a view). Raises
    :class:`CalibrationError` when no voxel qualifies."""
    if not voxel > 0:
        raise CalibrationError(f"voxel must be positive, got {voxel}")
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    v = np.asarray(views).reshape(-1)
    if v.shape[0] != p.shape[0]:
        raise CalibrationError(f"{p.shape[0]} points but {v.shape[0]} view ids")
    ok = np.isfinite(p).all(axis=1)
    p, v = p[ok], v[ok].astype(np.int64)
    if p.shape[0] == 0:
        raise CalibrationError("no finite points to measure")
    _, vox = np.unique(_pack(np.floor(p / voxel).astype(np.int64)), return_inverse=True)
    _, view = np.unique(v, return_inverse=True)
    nviews = int(view.max()) + 1
    groups, g, gn = np.unique(vox.ravel() * nviews + view.ravel(), return_inverse=True,
                              return_counts=True)
    g = g.ravel()
    gvox = groups // nviews
    ng, nv = groups.shape[0], int(gvox.max()) + 1
    gc = np.stack([np.bincount(g, p[:, a], ng) for a in range(3)], axis=1) / gn[:, None]
    q = p - gc[g]
    within = np.empty((nv, 3, 3))
    for a in range(3):
        for b in range(a, 3):
            s = np.bincount(gvox, np.bincount(g, q[:, a] * q[:, b], ng), nv)
            within[:, a, b] = within[:, b, a] = s
    within /= np.bincount(gvox, gn, nv)[:, None, None]
    lam, vec = np.linalg.eigh(within)
    lam = np.maximum(lam, 0.0)
    wg = np.where(gn >= min_points, gn, 0).astype(np.float64)
    seen_by = np.bincount(gvox, wg > 0, nv)
    planar = (lam[:, 0] <= max_thickness**2) & (lam[:, 0] < 0.1 * lam[:, 1]) & (seen_by >= 2)
    if not planar.any():
        raise CalibrationError(
            f"no flat {voxel:g} m voxel is seen by two views with {min_points} points each: "
            "too few frames or points, or views that do not overlap"
        )
    sw = np.bincount(gvox, wg, nv)
    mean = np.stack([np.bincount(gvox, wg * gc[:, a], nv) for a in range(3)], axis=1
                    ) / np.maximum(sw, 1.0)[:, None]
    d = np.einsum("gi,gi->g", vec[gvox, :, 0], gc - mean[gvox])
    wg *= planar[gvox]
    per_voxel = np.sqrt(np.bincount(gvox, wg * d * d, nv)[planar] / sw[planar])
    return SmearStats(
        rms=float(np.sqrt(np.sum(wg * d * d) / np.sum(wg))),
        p90=float(np.percentile(per_voxel, 90)),
        noise=float(np.median(np.sqrt(lam[planar, 0]))),
        voxels=int(planar.sum()),
    )


# --------------------------------------------------------------------------------------------
# The calibration file the ingest service reads
# --------------------------------------------------------------------------------------------


class CalibrationFile(BaseModel):
    """``ee_from_camera`` as a YAML file: the camera frame's pose on its parent (the tool
    flange). ``rotation`` is a quaternion ``[x, y, z, w]``; ``rpy_deg`` the same rotation as
    fixed-axis roll/pitch/yaw in degrees, written for reading (give either; both must agree).
    The residual fields record how the calibration was made."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    parent: str = Field(min_length=1)
    child: str = Field(min_length=1)
    translation: tuple[float, float, float]
    rotation: tuple[float, float, float, float] | None = None
    rpy_deg: tuple[float, float, float] | None = None
    residual_rms_mm: float | None = None
    residual_max_mm: float | None = None
    observations: int | None = None

    @model_validator(mode="after")
    def _rotation(self) -> CalibrationFile:
        if self.rotation is None and self.rpy_deg is None:
            raise ValueError("give rotation (quaternion x, y, z, w) or rpy_deg")
        vals = list(self.translation) + list(self.rotation or ()) + list(self.rpy_deg or ())
        if not all(math.isfinite(v) for v in vals):
            raise ValueError("translation and rotation must be finite")
        if self.rotation is not None and self.rpy_deg is not None:
            a = quat_to_matrix(self.rotation)
            b = quat_to_matrix(rpy_to_quat(*np.radians(self.rpy_deg)))
            if rotation_angle_deg(a.T @ b) > 1e-3:
                raise ValueError("rotation and rpy_deg disagree: edit one and delete the other")
        return self

    def transform(self) -> Transform:
        q = self.rotation
        if q is None:
            r = rpy_to_quat(*np.radians(np.asarray(self.rpy_deg, dtype=np.float64)))
            q = (float(r[0]), float(r[1]), float(r[2]), float(r[3]))
        return Transform(parent=self.parent, child=self.child, stamp=0.0,
                         translation=self.translation, rotation=q)


def save_calibration(path: str | Path, result: HandEyeResult, parent: str = "ee",
                     child: str = "camera") -> CalibrationFile:
    """Write ``result`` as a :class:`CalibrationFile` (atomically: a failed write leaves any
    earlier file as it was)."""
    return save_transform(path, result.transform(parent, child),
                          "hand-eye calibration (octodiff calibrate solve)",
                          residual_rms_mm=round(result.rms * 1000, 3),
                          residual_max_mm=round(result.max * 1000, 3),
                          observations=result.observations)


def save_transform(path: str | Path, transform: Transform, how: str,
                   **residuals: float | int | None) -> CalibrationFile:
    """Write ``transform`` as a :class:`CalibrationFile` headed ``# parent -> child <how>``
    (atomically); ``residuals``: its ``residual_*`` / ``observations`` fields."""
    t = transform
    q = tuple(round(v, 9) for v in t.rotation)
    # rpy is derived from the rounded quaternion, so the two agree when read back
    rpy = np.degrees(matrix_to_rpy(quat_to_matrix(q)))
    f = CalibrationFile.model_validate({
        "parent": t.parent, "child": t.child,
        "translation": [round(v, 7) for v in t.translation], "rotation": q,
        "rpy_deg": [round(float(v), 6) + 0.0 for v in rpy],  # + 0.0: no "-0.0"
        **residuals,
    })
    p = Path(path)
    tmp = p.with_name(p.name + ".tmp")
    head = f"# {t.parent} -> {t.child} {how}\n"
    tmp.write_text(head + yaml.safe_dump(
        {k: list(v) if isinstance(v, tuple) else v for k, v in f.model_dump().items()},
        sort_keys=False, default_flow_style=None))
    tmp.replace(p)
    return f


def load_calibration(path: str | Path) -> Transform:
    """The ``parent -> child`` transform of a calibration file (a static edge for the frame
    tree). Raises :class:`CalibrationError` naming the file and what is wrong with it."""
    p = Path(path)
    try:
        data = yaml.safe_load(p.read_text(encoding="utf-8"))
    except OSError as e:
        raise CalibrationError(f"{p}: cannot read the calibration file: {e.strerror}") from None
    except yaml.YAMLError as e:
        raise CalibrationError(f"{p}: not valid YAML: {e}") from None
    if not isinstance(data, dict):
        raise CalibrationError(f"{p}: expected a mapping (parent, child, translation, ...)")
    try:
        return CalibrationFile.model_validate(data).transform()
    except ValidationError as e:
        errs = "; ".join(f"{'.'.join(map(str, x['loc'])) or 'file'}: {x['msg']}"
                         for x in e.errors())
        raise CalibrationError(f"{p}: {errs}") from None
