"""A simulated Kinect v1 / Xtion class depth camera: ray-cast depth (uint16 mm, 0 = no
return), a shaded per-object colour image and the object id seen at each pixel, with a seeded,
switchable noise model, plus pose errors (hand-eye calibration, odometry drift) and a frame
generator over a trajectory.

Noise model (:class:`NoiseConfig`; every part can be switched off)
-----------------------------------------------------------------
* **Axial noise** (Nguyen, Izadi, Lovell, "Modeling Kinect Sensor Noise for Improved 3D
  Reconstruction and Tracking", 3DIMPVT 2012): ``sigma_z(z) = 0.0012 + 0.0019 (z - 0.4)^2`` m,
  plus their angle term ``0.0001 / sqrt(z) * theta^2 / (pi/2 - theta)^2`` (``theta`` = angle
  between the ray and the surface normal; switchable). Nguyen's sigma was measured on the
  sensor's output, quantisation included, so the Gaussian part is drawn with variance
  ``sigma_z^2 - step^2 / 12`` when quantisation is on: the total error keeps std ``sigma_z``.
* **Lateral noise**: each pixel's ray passes through the pixel centre shifted by a Gaussian of
  ``lateral_px`` = 0.8 px std in u and v (Nguyen 2012: sigma_L ~ 0.8 px for theta < ~60 deg).
* **Quantisation** like Kinect v1 disparity: depth is rounded on a grid uniform in inverse
  depth, ``k = round(1 / (c z))``, ``z_q = 1 / (c k)``, so the step is ``c z^2``. With
  ``c = 2.85e-3 m^-1`` = ``1 / (8 b f)``: 1/8 px sub-pixel disparity, baseline ``b = 7.5 cm``,
  focal ``f = 580 px`` (Khoshelham & Elberink, Sensors 2012: 1/8 px disparity, step ~ 2.8e-3
  z^2 ... ~ 7 cm at 5 m). 1 mm at 0.6 m, 2.9 mm at 1 m, 11 mm at 2 m, 26 mm at 3 m.
* **Dropouts**: at depth edges (pixels within ``edge_width_px`` of a jump larger than
  ``max(edge_abs, edge_rel * z)`` between 4-neighbours, dropped with probability
  ``edge_prob``), at grazing angles (``theta > grazing_angle_deg``), outside
  ``[min_range, max_range]`` (applied to the measured depth) and random speckle
  (``speckle_prob`` per pixel).
* Output depth is rounded to whole millimetres (uint16).

Pose errors (:class:`PoseErrorConfig`): a fixed hand-eye calibration error (small rotation and
translation of the camera on its mount, drawn once from the seed or given explicitly) and, for a
mobile base, odometry: each frame's true planar base motion is corrupted by a scale error, a
yaw bias per metre and random-walk noise whose variance grows with the distance driven and the
angle turned; the believed base pose is the integral of the corrupted motions.

Not modelled: the IR projector's occlusion shadow (a second view point), spatially correlated
noise, flying pixels, reflective / dark materials, rolling shutter and colour-depth offset (the
colour image is registered to the depth image and uses the same intrinsics).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Iterator
from dataclasses import dataclass, field
from statistics import NormalDist

import numba as nb
import numpy as np
import numpy.typing as npt
from pydantic import BaseModel, ConfigDict, Field

from octodiff.common.camera import Intrinsics
from octodiff.common.frames import (
    Transform,
    invert_transform,
    rpy_to_matrix,
    transform_from_xyz_rpy,
)
from octodiff.sim_feeds.scene import Scene, SceneRaycaster, object_colours
from octodiff.sim_feeds.trajectory import Trajectory, transforms_from_matrices

FloatArray = npt.NDArray[np.float64]
Vec3 = tuple[float, float, float]

# Reasons a pixel has no depth (bit flags in Render.dropout)
NO_HIT = 1
GRAZING = 2
EDGE = 4
OUT_OF_RANGE = 8
SPECKLE = 16


class NoiseConfig(BaseModel):
    """Depth noise of a Kinect v1 class sensor (see the module doc for the sources)."""

    model_config = ConfigDict(frozen=True)

    seed: int = Field(default=0, ge=0)
    min_range: float = Field(default=0.45, ge=0.0)
    max_range: float = Field(default=4.5, gt=0.0)
    axial: bool = True
    axial_a: float = 0.0012
    axial_b: float = 0.0019
    axial_z0: float = 0.4
    axial_angle_term: bool = True
    lateral: bool = True
    lateral_px: float = 0.8
    quantisation: bool = True
    quant_coeff: float = 2.85e-3  # 1/m: step = quant_coeff * z^2
    edge_dropout: bool = True
    edge_abs: float = 0.02  # m
    edge_rel: float = 0.04  # fraction of the nearer depth
    edge_width_px: int = Field(default=1, ge=1)
    edge_prob: float = Field(default=0.9, ge=0.0, le=1.0)
    grazing_dropout: bool = True
    grazing_angle_deg: float = 78.0
    speckle: bool = True
    speckle_prob: float = Field(default=0.002, ge=0.0, le=1.0)

    @classmethod
    def ideal(cls, **kw: object) -> NoiseConfig:
        """No noise and no dropouts (only the range limits)."""
        off: dict[str, object] = {
            "axial": False,
            "lateral": False,
            "quantisation": False,
            "edge_dropout": False,
            "grazing_dropout": False,
            "speckle": False,
        }
        off.update(kw)
        return cls.model_validate(off)

    def axial_sigma(
        self, z: npt.ArrayLike, theta: npt.ArrayLike | None = None
    ) -> npt.NDArray[np.float64]:
        """Total axial std (m) at depth ``z`` (and incidence angle ``theta``, radians)."""
        za = np.asarray(z, dtype=np.float64)
        s = self.axial_a + self.axial_b * (za - self.axial_z0) ** 2
        if self.axial_angle_term and theta is not None:
            th = np.minimum(np.asarray(theta, dtype=np.float64), math.pi / 2 - 1e-3)
            s = s + 0.0001 / np.sqrt(np.maximum(za, 1e-3)) * th**2 / (math.pi / 2 - th) ** 2
        out: npt.NDArray[np.float64] = s
        return out

    def quant_step(self, z: npt.ArrayLike) -> npt.NDArray[np.float64]:
        out: npt.NDArray[np.float64] = self.quant_coeff * np.asarray(z, dtype=np.float64) ** 2
        return out


@dataclass
class Render:
    depth: npt.NDArray[np.uint16]  # (H, W) mm, 0 = no return
    colour: npt.NDArray[np.uint8]  # (H, W, 3) RGB
    object_index: npt.NDArray[np.int32]  # (H, W) index into object_ids of the surface hit, -1
    object_ids: list[str]
    true_depth: npt.NDArray[np.float32]  # (H, W) m along the optical axis, inf = no hit
    dropout: npt.NDArray[np.uint8]  # (H, W) bit flags why a pixel has no depth (0 = has depth)
    cos_incidence: npt.NDArray[np.float32]  # (H, W) |cos| of the angle ray/normal, nan = no hit

    @property
    def incidence(self) -> npt.NDArray[np.float32]:
        """(H, W) angle between the ray and the surface normal (radians), nan = no hit."""
        out: npt.NDArray[np.float32] = np.arccos(self.cos_incidence)
        return out

    def object_id_image(self) -> npt.NDArray[np.object_]:
        """(H, W) array of object id strings ('' where nothing was hit)."""
        table = np.array(self.object_ids + [""], dtype=object)
        out: npt.NDArray[np.object_] = table[self.object_index]
        return out


def depth_edges(
    z: npt.ArrayLike, abs_jump: float, rel_jump: float, width: int = 1
) -> npt.NDArray[np.bool_]:
    """Pixels within ``width`` px of a jump between 4-neighbours larger than
    ``max(abs_jump, rel_jump * min(z1, z2))`` (non-finite depths count as very far)."""
    za = np.ascontiguousarray(z, dtype=np.float32)
    out: npt.NDArray[np.bool_] = _edge_kernel(za, float(abs_jump), float(rel_jump), int(width))
    return out


# the 12 edges of a box whose 8 corners are indexed x * 4 + y * 2 + z (scene._CUBE_V order)
_BOX_EDGES = np.array(
    [(i, i | bit) for i in range(8) for bit in (1, 2, 4) if not i & bit], dtype=np.intp
)

# fast-math without the no-NaN / no-Inf assumptions: the kernels test for missed rays (inf)
_FASTMATH = {"nsz", "arcp", "contract", "afn", "reassoc"}


@functools.cache
def _normal_table() -> npt.NDArray[np.float32]:
    """65536 standard normal quantiles at (i + 0.5) / 65536 (std 0.99999, tails +-4.3):
    a uniform 16-bit random index into it is a standard normal draw, about 3x cheaper than
    ``Generator.standard_normal`` for a VGA image."""
    nd = NormalDist()
    return np.array([nd.inv_cdf((i + 0.5) / 65536.0) for i in range(65536)], dtype=np.float32)


@functools.cache
def _angle_table() -> npt.NDArray[np.float64]:
    """Nguyen's angle factor ``theta^2 / (pi/2 - theta)^2`` at 4097 values of cos(theta) in
    [0, 1] (theta capped 1 mrad short of 90 deg)."""
    th = np.minimum(np.arccos(np.linspace(0.0, 1.0, 4097)), math.pi / 2 - 1e-3)
    out: npt.NDArray[np.float64] = th**2 / (math.pi / 2 - th) ** 2
    return out


def _gauss_indices(rng: np.random.Generator, shape: tuple[int, ...]) -> npt.NDArray[np.uint16]:
    n = int(np.prod(shape))
    return np.frombuffer(rng.bytes(2 * n), dtype=np.uint16).reshape(shape)


@nb.njit(cache=True, fastmath=_FASTMATH)
def _rays_kernel(
    rot: npt.NDArray[np.float32],
    origin: npt.NDArray[np.float32],
    du: npt.NDArray[np.uint16],
    dv: npt.NDArray[np.uint16],
    table: npt.NDArray[np.float32],
    sigma: float,
    fx: float,
    fy: float,
    cx: float,
    cy: float,
    out: npt.NDArray[np.float32],
) -> None:  # pragma: no cover - compiled
    h, w = out.shape[0], out.shape[1]
    jitter = du.shape[0] == h
    for v in range(h):
        for u in range(w):
            x = u - cx
            y = v - cy
            if jitter:
                x += sigma * table[du[v, u]]
                y += sigma * table[dv[v, u]]
            x /= fx
            y /= fy
            out[v, u, 0] = origin[0]
            out[v, u, 1] = origin[1]
            out[v, u, 2] = origin[2]
            out[v, u, 3] = rot[0, 0] * x + rot[0, 1] * y + rot[0, 2]
            out[v, u, 4] = rot[1, 0] * x + rot[1, 1] * y + rot[1, 2]
            out[v, u, 5] = rot[2, 0] * x + rot[2, 1] * y + rot[2, 2]


@nb.njit(cache=True)
def _edge_kernel(
    z: npt.NDArray[np.float32], abs_jump: float, rel_jump: float, width: int
) -> npt.NDArray[np.bool_]:  # pragma: no cover - compiled
    h, w = z.shape
    m = np.zeros((h, w), dtype=np.bool_)
    for v in range(h):
        for u in range(w):
            a = z[v, u]
            if not np.isfinite(a):
                a = 1e4
            if u + 1 < w:
                b = z[v, u + 1]
                if not np.isfinite(b):
                    b = 1e4
                if abs(a - b) > max(abs_jump, rel_jump * min(a, b)):
                    m[v, u] = True
                    m[v, u + 1] = True
            if v + 1 < h:
                b = z[v + 1, u]
                if not np.isfinite(b):
                    b = 1e4
                if abs(a - b) > max(abs_jump, rel_jump * min(a, b)):
                    m[v, u] = True
                    m[v + 1, u] = True
    for _ in range(width - 1):
        d = m.copy()
        for v in range(h):
            for u in range(w):
                if m[v, u]:
                    if v > 0:
                        d[v - 1, u] = True
                    if v + 1 < h:
                        d[v + 1, u] = True
                    if u > 0:
                        d[v, u - 1] = True
                    if u + 1 < w:
                        d[v, u + 1] = True
        m = d
    return m


@nb.njit(cache=True, fastmath=_FASTMATH)
def _post_kernel(
    t_hit: npt.NDArray[np.float32],
    normals: npt.NDArray[np.float32],
    rays: npt.NDArray[np.float32],
    obj: npt.NDArray[np.int32],
    colours: npt.NDArray[np.float32],
    drop: npt.NDArray[np.uint8],
    gauss: npt.NDArray[np.uint16],
    table: npt.NDArray[np.float32],
    params: npt.NDArray[np.float64],
    depth: npt.NDArray[np.uint16],
    colour: npt.NDArray[np.uint8],
    angle_table: npt.NDArray[np.float64],
    cos_out: npt.NDArray[np.float32],
) -> None:  # pragma: no cover - compiled
    """Per pixel: incidence angle, grazing test, axial noise, quantisation, range, mm depth,
    shading. ``drop`` comes in with the edge / speckle flags set."""
    cos_graze = params[0]
    axial = params[1] > 0.5
    a, b, z0 = params[2], params[3], params[4]
    angle_term = params[5] > 0.5
    quant = params[6] > 0.5
    qc = params[7]
    zmin, zmax = params[8], params[9]
    graze_on = params[10] > 0.5
    n_ang = angle_table.shape[0] - 1
    h, w = t_hit.shape
    for v in range(h):
        for u in range(w):
            z = t_hit[v, u]
            if not np.isfinite(z):
                drop[v, u] = 1  # NO_HIT only
                cos_out[v, u] = np.nan
                depth[v, u] = 0
                colour[v, u, 0] = 20
                colour[v, u, 1] = 20
                colour[v, u, 2] = 20
                continue
            dx, dy, dz = rays[v, u, 3], rays[v, u, 4], rays[v, u, 5]
            nx, ny, nz = normals[v, u, 0], normals[v, u, 1], normals[v, u, 2]
            c = abs(nx * dx + ny * dy + nz * dz) / np.sqrt(dx * dx + dy * dy + dz * dz)
            if c > 1.0:
                c = 1.0
            cos_out[v, u] = c
            fl = drop[v, u]
            if graze_on and c < cos_graze:
                fl |= 2
            zm = z
            if axial:
                s = a + b * (z - z0) ** 2
                if angle_term:  # 0.0001 / sqrt(z) * f(theta), f tabulated over cos(theta)
                    x = c * n_ang
                    i0 = min(int(x), n_ang - 1)
                    fa = angle_table[i0] + (x - i0) * (angle_table[i0 + 1] - angle_table[i0])
                    s += 0.0001 / np.sqrt(max(z, 1e-3)) * fa
                var = s * s
                if quant:
                    step = qc * z * z
                    var = max(var - step * step / 12.0, 0.0)
                zm = z + table[gauss[v, u]] * np.sqrt(var)
            if quant:
                k = np.rint(1.0 / (qc * max(zm, 1e-3)))
                if k < 1.0:
                    k = 1.0
                zm = 1.0 / (qc * k)
            if zm < zmin or zm > zmax:
                fl |= 8
            drop[v, u] = fl
            if fl == 0:
                mm = np.rint(zm * 1000.0)
                depth[v, u] = np.uint16(min(max(mm, 1.0), 65535.0))
            else:
                depth[v, u] = 0
            shade = 0.35 + 0.65 * c
            o = obj[v, u]
            for ch in range(3):
                colour[v, u, ch] = np.uint8(min(colours[o, ch] * shade * 255.0 + 0.5, 255.0))


class DepthCamera:
    """Renders a :class:`~.scene.Scene` from camera poses (4x4 world-from-optical)."""

    def __init__(
        self,
        scene: Scene | SceneRaycaster,
        intrinsics: Intrinsics | None = None,
        noise: NoiseConfig | None = None,
    ) -> None:
        self.raycaster = scene if isinstance(scene, SceneRaycaster) else SceneRaycaster(scene)
        self.intrinsics = intrinsics or Intrinsics.kinect_vga()
        self.noise = noise if noise is not None else NoiseConfig()
        self._colours = np.ascontiguousarray(object_colours(self.raycaster.scene), np.float32)
        self._empty = np.empty((0, 0), dtype=np.uint16)

    def rays(
        self, world_from_camera: npt.ArrayLike, rng: np.random.Generator | None = None
    ) -> npt.NDArray[np.float32]:
        """(H, W, 6) world rays; direction = R @ (x/z, y/z, 1), so ``t_hit`` is the depth along
        the optical axis. With ``rng`` and lateral noise on, pixel centres are jittered by
        Gaussian offsets of ``lateral_px`` std."""
        m = np.asarray(world_from_camera, dtype=np.float64)
        if m.shape != (4, 4):
            raise ValueError(f"camera pose must be 4x4, got {m.shape}")
        k = self.intrinsics
        du = dv = self._empty
        if rng is not None and self.noise.lateral and self.noise.lateral_px > 0:
            du = _gauss_indices(rng, (k.height, k.width))
            dv = _gauss_indices(rng, (k.height, k.width))
        rays = np.empty((k.height, k.width, 6), dtype=np.float32)
        _rays_kernel(
            np.ascontiguousarray(m[:3, :3], dtype=np.float32),
            np.ascontiguousarray(m[:3, 3], dtype=np.float32),
            du,
            dv,
            _normal_table(),
            float(self.noise.lateral_px),
            float(k.fx),
            float(k.fy),
            float(k.cx),
            float(k.cy),
            rays,
        )
        return rays

    def visible_dynamic(
        self, world_from_camera: npt.ArrayLike, t: float
    ) -> tuple[list[str], npt.NDArray[np.intp]]:
        """Moving objects that may be in view at time ``t``, and the flat indices of the
        pixels they may cover: per object, the image rectangle bounding the projection of its
        box clipped to ``z >= 1 cm`` (exact for a convex box), widened for the lateral
        jitter."""
        ids, corners = self.raycaster.dynamic_boxes(t)
        if not ids:
            return [], np.empty(0, dtype=np.intp)
        k = self.intrinsics
        cam = invert_transform(np.asarray(world_from_camera, dtype=np.float64))
        pc = corners @ cam[:3, :3].T + cam[:3, 3]  # (N, 8, 3) in the optical frame
        z_near = 0.01
        margin = 4.0  # px
        mask = np.zeros((k.height, k.width), dtype=bool)
        vis: list[str] = []
        for oid, p in zip(ids, pc, strict=True):
            z = p[:, 2]
            a, b = _BOX_EDGES[:, 0], _BOX_EDGES[:, 1]
            cross = (z[a] - z_near) * (z[b] - z_near) < 0
            f = (z_near - z[a[cross]]) / (z[b[cross]] - z[a[cross]])
            pts = np.concatenate(
                [p[z >= z_near], p[a[cross]] + f[:, None] * (p[b[cross]] - p[a[cross]])]
            )
            if pts.shape[0] == 0:
                continue
            zz = np.maximum(pts[:, 2], z_near)
            u = k.fx * pts[:, 0] / zz + k.cx
            v = k.fy * pts[:, 1] / zz + k.cy
            u0 = max(math.floor(float(u.min()) - margin), 0)
            u1 = min(math.ceil(float(u.max()) + margin), k.width - 1)
            v0 = max(math.floor(float(v.min()) - margin), 0)
            v1 = min(math.ceil(float(v.max()) + margin), k.height - 1)
            if u0 <= u1 and v0 <= v1:
                vis.append(oid)
                mask[v0 : v1 + 1, u0 : u1 + 1] = True
        return vis, np.flatnonzero(mask)

    def render(self, world_from_camera: npt.ArrayLike, t: float = 0.0, frame: int = 0) -> Render:
        """Render at scene time ``t``. The noise is drawn from ``(noise.seed, frame)``, so a
        given frame number always gives the same image."""
        cfg = self.noise
        rng = np.random.default_rng([cfg.seed, int(frame)])
        rays = self.rays(world_from_camera, rng)
        vis, pix = self.visible_dynamic(world_from_camera, t)
        hits = self.raycaster.cast(rays, t, vis, pix)
        z_true = np.ascontiguousarray(hits.t_hit, dtype=np.float32)
        shape = z_true.shape
        drop = np.zeros(shape, dtype=np.uint8)
        if cfg.edge_dropout:
            edge = _edge_kernel(z_true, cfg.edge_abs, cfg.edge_rel, cfg.edge_width_px)
            idx = np.flatnonzero(edge)
            if cfg.edge_prob < 1.0:
                idx = idx[rng.random(idx.size) < cfg.edge_prob]
            drop.flat[idx] |= EDGE
        gauss = _gauss_indices(rng, shape) if cfg.axial else self._empty
        if cfg.speckle and cfg.speckle_prob > 0:
            n = int(rng.binomial(drop.size, cfg.speckle_prob))
            drop.flat[rng.integers(0, drop.size, n)] |= SPECKLE
        params = np.array(
            [
                math.cos(math.radians(cfg.grazing_angle_deg)),
                float(cfg.axial),
                cfg.axial_a,
                cfg.axial_b,
                cfg.axial_z0,
                float(cfg.axial_angle_term),
                float(cfg.quantisation),
                cfg.quant_coeff,
                cfg.min_range,
                cfg.max_range,
                float(cfg.grazing_dropout),
            ],
            dtype=np.float64,
        )
        depth = np.empty(shape, dtype=np.uint16)
        colour = np.empty(shape + (3,), dtype=np.uint8)
        cos_i = np.empty(shape, dtype=np.float32)
        _post_kernel(
            z_true,
            np.ascontiguousarray(hits.normals, dtype=np.float32),
            rays,
            np.ascontiguousarray(hits.object_index),
            self._colours,
            drop,
            gauss,
            _normal_table(),
            params,
            depth,
            colour,
            _angle_table(),
            cos_i,
        )
        return Render(
            depth=depth,
            colour=colour,
            object_index=hits.object_index,
            object_ids=hits.object_ids,
            true_depth=z_true,
            dropout=drop,
            cos_incidence=cos_i,
        )


# --------------------------------------------------------------------------------------------
# Pose errors
# --------------------------------------------------------------------------------------------


class PoseErrorConfig(BaseModel):
    """What the robot believes about its camera pose, versus the truth."""

    model_config = ConfigDict(frozen=True)

    seed: int = Field(default=0, ge=0)
    calibration: bool = True
    #: std of the hand-eye calibration error drawn once from the seed, per axis (the seed's
    #: three-point plane calibration is good to a few mm / under a degree)
    calib_translation_std: float = 0.003
    calib_rotation_std_deg: float = 0.4
    #: explicit calibration error (overrides the random draw): translation m, rpy degrees
    calib_xyz: Vec3 | None = None
    calib_rpy_deg: Vec3 | None = None
    odometry: bool = True
    odom_scale_error: float = 0.005  # systematic: believed distance = (1 + e) * true
    odom_yaw_bias: float = 0.002  # systematic rad per metre driven
    odom_xy_std: float = 0.01  # m per sqrt(m) driven, random walk per axis
    odom_yaw_std: float = 0.005  # rad per sqrt(m) driven
    odom_yaw_per_rad_std: float = 0.02  # rad per sqrt(rad) turned

    @classmethod
    def none(cls) -> PoseErrorConfig:
        return cls(calibration=False, odometry=False)

    def calibration_error(self) -> FloatArray:
        """4x4 ``E``: believed mount-from-camera = true mount-from-camera @ E."""
        if not self.calibration:
            return np.eye(4)
        rng = np.random.default_rng([self.seed, 1])
        xyz = rng.normal(0.0, self.calib_translation_std, 3)
        rpy = np.radians(rng.normal(0.0, self.calib_rotation_std_deg, 3))
        if self.calib_xyz is not None:
            xyz = np.asarray(self.calib_xyz, dtype=np.float64)
        if self.calib_rpy_deg is not None:
            rpy = np.radians(np.asarray(self.calib_rpy_deg, dtype=np.float64))
        return transform_from_xyz_rpy(xyz, rpy)

    def believed_base(self, true_world_from_base: npt.ArrayLike) -> FloatArray:
        """``(N, 4, 4)`` odometry-integrated base poses for a sequence of true ones (the first
        is taken as known). z, roll and pitch are kept from the truth (planar odometry)."""
        tb = np.asarray(true_world_from_base, dtype=np.float64)
        if not self.odometry or tb.shape[0] < 2:
            return tb.copy()
        rng = np.random.default_rng([self.seed, 2])
        yaw = np.arctan2(tb[:, 1, 0], tb[:, 0, 0])
        xy = tb[:, :2, 3]
        # body-frame increments of the true motion
        dxy_w = np.diff(xy, axis=0)
        c, s = np.cos(yaw[:-1]), np.sin(yaw[:-1])
        dx = c * dxy_w[:, 0] + s * dxy_w[:, 1]
        dy = -s * dxy_w[:, 0] + c * dxy_w[:, 1]
        dyaw = np.angle(np.exp(1j * np.diff(yaw)))
        dist = np.hypot(dx, dy)
        n = dist.size
        sx = self.odom_xy_std * np.sqrt(dist)
        dx_b = dx * (1 + self.odom_scale_error) + rng.normal(0.0, 1.0, n) * sx
        dy_b = dy * (1 + self.odom_scale_error) + rng.normal(0.0, 1.0, n) * sx
        syaw = np.sqrt(self.odom_yaw_std**2 * dist + self.odom_yaw_per_rad_std**2 * np.abs(dyaw))
        dyaw_b = dyaw + self.odom_yaw_bias * dist + rng.normal(0.0, 1.0, n) * syaw
        yaw_b = yaw[0] + np.concatenate([[0.0], np.cumsum(dyaw_b)])
        cb, sb = np.cos(yaw_b[:-1]), np.sin(yaw_b[:-1])
        step = np.stack([cb * dx_b - sb * dy_b, sb * dx_b + cb * dy_b], axis=-1)
        xy_b = xy[0] + np.concatenate([np.zeros((1, 2)), np.cumsum(step, axis=0)])
        # keep roll/pitch/z: replace the yaw part of the rotation
        corr = rpy_to_matrix(0.0 * yaw, 0.0 * yaw, yaw_b - yaw)
        out = tb.copy()
        out[:, :3, :3] = corr @ tb[:, :3, :3]
        out[:, :2, 3] = xy_b
        return out


# --------------------------------------------------------------------------------------------
# Frame sequences
# --------------------------------------------------------------------------------------------


@dataclass
class Frame:
    index: int
    stamp: float
    depth: npt.NDArray[np.uint16]
    colour: npt.NDArray[np.uint8]
    object_index: npt.NDArray[np.int32]  # (H, W) into object_ids, -1 = nothing hit
    object_ids: list[str]
    transforms: list[Transform]  # world->base->mount->camera as the robot believes them
    true_transforms: list[Transform]
    true_pose: FloatArray  # world-from-camera, truth
    believed_pose: FloatArray  # world-from-camera from ``transforms``
    intrinsics: Intrinsics
    render: Render | None = field(default=None, repr=False)

    def object_id_image(self) -> npt.NDArray[np.object_]:
        table = np.array(self.object_ids + [""], dtype=object)
        out: npt.NDArray[np.object_] = table[self.object_index]
        return out


def render_sequence(
    scene: Scene | SceneRaycaster,
    trajectory: Trajectory,
    intrinsics: Intrinsics | None = None,
    noise: NoiseConfig | None = None,
    fps: float = 30.0,
    duration: float | None = None,
    pose_error: PoseErrorConfig | None = None,
    start: float = 0.0,
    keep_render: bool = False,
) -> Iterator[Frame]:
    """Frames at ``fps`` from ``start`` for ``duration`` s (default: the trajectory's). The
    scene's moving objects are placed at each frame's stamp; the depth comes from the true
    camera pose, ``transforms`` carry the pose errors of ``pose_error`` (default: a
    :class:`PoseErrorConfig` with its defaults; odometry only for a mobile base)."""
    cam = DepthCamera(scene, intrinsics, noise)
    perr = pose_error if pose_error is not None else PoseErrorConfig()
    stamps = trajectory.stamps(fps, duration, start)
    if stamps.size == 0:
        return
    wb, bm, mc = trajectory.chain(stamps)
    wb_b = perr.believed_base(wb) if trajectory.mobile else wb
    mc_b = mc @ perr.calibration_error()
    edges = trajectory.edges()
    for i, ts in enumerate(stamps):
        true_pose = wb[i] @ bm[i] @ mc[i]
        believed = wb_b[i] @ bm[i] @ mc_b[i]
        r = cam.render(true_pose, float(ts), frame=i)
        yield Frame(
            index=i,
            stamp=float(ts),
            depth=r.depth,
            colour=r.colour,
            object_index=r.object_index,
            object_ids=r.object_ids,
            transforms=transforms_from_matrices(edges, float(ts), (wb_b[i], bm[i], mc_b[i])),
            true_transforms=transforms_from_matrices(edges, float(ts), (wb[i], bm[i], mc[i])),
            true_pose=true_pose,
            believed_pose=believed,
            intrinsics=cam.intrinsics,
            render=r if keep_render else None,
        )


__all__ = [
    "EDGE",
    "GRAZING",
    "NO_HIT",
    "OUT_OF_RANGE",
    "SPECKLE",
    "DepthCamera",
    "Frame",
    "NoiseConfig",
    "PoseErrorConfig",
    "Render",
    "depth_edges",
    "render_sequence",
]
