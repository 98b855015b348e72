"""Time-stamped rigid transforms and a frame tree, in the manner of ROS tf.

Conventions (the same as ROS / tf2):

* A :class:`Transform` from ``parent`` to ``child`` is the pose of the child frame expressed in
  the parent frame, so its 4x4 :meth:`Transform.matrix` maps points given in the child frame
  into the parent frame: ``p_parent = T @ p_child``.
* :meth:`FrameTree.lookup` ``(target_frame, source_frame, stamp)`` returns the matrix that maps
  points from ``source_frame`` into ``target_frame``; ``lookup("world", "camera", t)`` is the
  camera pose in the world (world-from-camera).
* Quaternions are ``[x, y, z, w]`` (Hamilton, unit norm); roll/pitch/yaw are fixed-axis X-Y-Z
  angles, ``R = Rz(yaw) @ Ry(pitch) @ Rx(roll)`` (URDF / ``tf.transformations`` ``sxyz``).

Every helper accepts a single value or a stack (leading dimensions) and is vectorised.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt
from pydantic import BaseModel, ConfigDict, Field, field_validator

FloatArray = npt.NDArray[np.float64]

__all__ = [
    "DisconnectedFramesError",
    "ExtrapolationError",
    "FloatArray",
    "FrameTree",
    "FrameTreeError",
    "Transform",
    "UnknownFrameError",
    "invert_transform",
    "make_transform",
    "matrix_to_quat",
    "matrix_to_rpy",
    "quat_conjugate",
    "quat_multiply",
    "quat_slerp",
    "quat_to_matrix",
    "quat_to_rpy",
    "rpy_to_matrix",
    "rpy_to_quat",
    "transform_from_xyz_quat",
    "transform_from_xyz_rpy",
    "transform_points",
]


# --------------------------------------------------------------------------------------------
# Rotation helpers
# --------------------------------------------------------------------------------------------


def _as_float(a: npt.ArrayLike) -> FloatArray:
    return np.asarray(a, dtype=np.float64)


def normalize_quat(q: npt.ArrayLike) -> FloatArray:
    """Unit quaternion(s) ``[x, y, z, w]``; raises ``ValueError`` on a zero quaternion."""
    qa = _as_float(q)
    n = np.linalg.norm(qa, axis=-1, keepdims=True)
    if np.any(n < 1e-12) or not np.all(np.isfinite(n)):
        raise ValueError("quaternion has zero or non-finite norm")
    out: FloatArray = qa / n
    return out


def quat_conjugate(q: npt.ArrayLike) -> FloatArray:
    """Conjugate (= inverse for unit quaternions)."""
    qa = _as_float(q).copy()
    qa[..., :3] *= -1.0
    return qa


def quat_multiply(a: npt.ArrayLike, b: npt.ArrayLike) -> FloatArray:
    """Hamilton product ``a * b`` (apply ``b`` first, then ``a``)."""
    qa = _as_float(a)
    qb = _as_float(b)
    ax, ay, az, aw = qa[..., 0], qa[..., 1], qa[..., 2], qa[..., 3]
    bx, by, bz, bw = qb[..., 0], qb[..., 1], qb[..., 2], qb[..., 3]
    return np.stack(
        [
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
            aw * bw - ax * bx - ay * by - az * bz,
        ],
        axis=-1,
    )


def quat_to_matrix(q: npt.ArrayLike) -> FloatArray:
    """Rotation matrices ``(..., 3, 3)`` from quaternions ``(..., 4)`` (normalised first)."""
    qa = normalize_quat(q)
    x, y, z, w = qa[..., 0], qa[..., 1], qa[..., 2], qa[..., 3]
    xx, yy, zz = x * x, y * y, z * z
    xy, xz, yz = x * y, x * z, y * z
    wx, wy, wz = w * x, w * y, w * z
    m = np.empty(qa.shape[:-1] + (3, 3), dtype=np.float64)
    m[..., 0, 0] = 1 - 2 * (yy + zz)
    m[..., 0, 1] = 2 * (xy - wz)
    m[..., 0, 2] = 2 * (xz + wy)
    m[..., 1, 0] = 2 * (xy + wz)
    m[..., 1, 1] = 1 - 2 * (xx + zz)
    m[..., 1, 2] = 2 * (yz - wx)
    m[..., 2, 0] = 2 * (xz - wy)
    m[..., 2, 1] = 2 * (yz + wx)
    m[..., 2, 2] = 1 - 2 * (xx + yy)
    return m


def matrix_to_quat(r: npt.ArrayLike) -> FloatArray:
    """Quaternions ``(..., 4)`` with ``w >= 0`` from rotation matrices ``(..., 3, 3)`` (or the
    rotation block of 4x4 matrices). Shepperd's method, branch chosen per matrix."""
    ra = _as_float(r)
    if ra.shape[-2:] == (4, 4):
        ra = ra[..., :3, :3]
    if ra.shape[-2:] != (3, 3):
        raise ValueError(f"expected (..., 3, 3) rotation matrices, got {ra.shape}")
    m00, m01, m02 = ra[..., 0, 0], ra[..., 0, 1], ra[..., 0, 2]
    m10, m11, m12 = ra[..., 1, 0], ra[..., 1, 1], ra[..., 1, 2]
    m20, m21, m22 = ra[..., 2, 0], ra[..., 2, 1], ra[..., 2, 2]
    tr = m00 + m11 + m22
    # Four candidate solutions, each well conditioned when its diagonal term is the largest.
    s0 = np.sqrt(np.maximum(1.0 + tr, 1e-12)) * 2.0
    s1 = np.sqrt(np.maximum(1.0 + m00 - m11 - m22, 1e-12)) * 2.0
    s2 = np.sqrt(np.maximum(1.0 + m11 - m00 - m22, 1e-12)) * 2.0
    s3 = np.sqrt(np.maximum(1.0 + m22 - m00 - m11, 1e-12)) * 2.0
    c0 = np.stack([(m21 - m12) / s0, (m02 - m20) / s0, (m10 - m01) / s0, 0.25 * s0], axis=-1)
    c1 = np.stack([0.25 * s1, (m01 + m10) / s1, (m02 + m20) / s1, (m21 - m12) / s1], axis=-1)
    c2 = np.stack([(m01 + m10) / s2, 0.25 * s2, (m12 + m21) / s2, (m02 - m20) / s2], axis=-1)
    c3 = np.stack([(m02 + m20) / s3, (m12 + m21) / s3, 0.25 * s3, (m10 - m01) / s3], axis=-1)
    choice = np.argmax(np.stack([tr, m00, m11, m22], axis=-1), axis=-1)[..., None]
    q = np.where(choice == 0, c0, np.where(choice == 1, c1, np.where(choice == 2, c2, c3)))
    q = np.where(q[..., 3:4] < 0.0, -q, q)
    return normalize_quat(q)


def rpy_to_quat(roll: npt.ArrayLike, pitch: npt.ArrayLike, yaw: npt.ArrayLike) -> FloatArray:
    """Quaternion(s) for fixed-axis roll (x), pitch (y), yaw (z) in radians."""
    hr = _as_float(roll) * 0.5
    hp = _as_float(pitch) * 0.5
    hy = _as_float(yaw) * 0.5
    cr, sr = np.cos(hr), np.sin(hr)
    cp, sp = np.cos(hp), np.sin(hp)
    cy, sy = np.cos(hy), np.sin(hy)
    return np.stack(
        [
            sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy,
            cr * cp * cy + sr * sp * sy,
        ],
        axis=-1,
    )


def rpy_to_matrix(roll: npt.ArrayLike, pitch: npt.ArrayLike, yaw: npt.ArrayLike) -> FloatArray:
    """``Rz(yaw) @ Ry(pitch) @ Rx(roll)`` as ``(..., 3, 3)``."""
    return quat_to_matrix(rpy_to_quat(roll, pitch, yaw))


def matrix_to_rpy(r: npt.ArrayLike) -> FloatArray:
    """``(..., 3)`` roll, pitch, yaw from rotation matrices (pitch in [-pi/2, pi/2])."""
    ra = _as_float(r)
    if ra.shape[-2:] == (4, 4):
        ra = ra[..., :3, :3]
    pitch = np.arcsin(np.clip(-ra[..., 2, 0], -1.0, 1.0))
    gimbal = np.abs(ra[..., 2, 0]) > 1.0 - 1e-9
    roll = np.where(gimbal, 0.0, np.arctan2(ra[..., 2, 1], ra[..., 2, 2]))
    yaw = np.where(
        gimbal,
        np.arctan2(-ra[..., 0, 1], ra[..., 1, 1]),
        np.arctan2(ra[..., 1, 0], ra[..., 0, 0]),
    )
    return np.stack([roll, pitch, yaw], axis=-1)


def quat_to_rpy(q: npt.ArrayLike) -> FloatArray:
    """``(..., 3)`` roll, pitch, yaw from quaternions."""
    return matrix_to_rpy(quat_to_matrix(q))


def quat_slerp(q0: npt.ArrayLike, q1: npt.ArrayLike, t: npt.ArrayLike) -> FloatArray:
    """Spherical linear interpolation, shortest path; ``t`` broadcasts against the leading
    dimensions (``t = 0`` gives ``q0``, ``t = 1`` gives ``q1`` up to sign)."""
    a = normalize_quat(q0)
    b = normalize_quat(q1)
    ta = _as_float(t)[..., None]
    dot = np.sum(a * b, axis=-1, keepdims=True)
    b = np.where(dot < 0.0, -b, b)
    dot = np.abs(dot)
    near = dot > 0.9995
    theta = np.arccos(np.clip(dot, -1.0, 1.0))
    sin_theta = np.sin(theta)
    safe = np.where(near, 1.0, sin_theta)
    w0 = np.where(near, 1.0 - ta, np.sin((1.0 - ta) * theta) / safe)
    w1 = np.where(near, ta, np.sin(ta * theta) / safe)
    return normalize_quat(w0 * a + w1 * b)


def make_transform(rotation: npt.ArrayLike, translation: npt.ArrayLike) -> FloatArray:
    """4x4 homogeneous matrices from ``(..., 3, 3)`` rotations and ``(..., 3)`` translations."""
    r = _as_float(rotation)
    t = _as_float(translation)
    lead = np.broadcast_shapes(r.shape[:-2], t.shape[:-1])
    m = np.zeros(lead + (4, 4), dtype=np.float64)
    m[..., :3, :3] = r
    m[..., :3, 3] = t
    m[..., 3, 3] = 1.0
    return m


def transform_from_xyz_quat(xyz: npt.ArrayLike, quat: npt.ArrayLike) -> FloatArray:
    return make_transform(quat_to_matrix(quat), xyz)


def transform_from_xyz_rpy(xyz: npt.ArrayLike, rpy: npt.ArrayLike) -> FloatArray:
    e = _as_float(rpy)
    return make_transform(rpy_to_matrix(e[..., 0], e[..., 1], e[..., 2]), xyz)


def invert_transform(m: npt.ArrayLike) -> FloatArray:
    """Inverse of rigid 4x4 transform(s) (uses ``R^T``, not a general inverse)."""
    ma = _as_float(m)
    r = ma[..., :3, :3]
    rt = np.swapaxes(r, -1, -2)
    t = ma[..., :3, 3]
    return make_transform(rt, -np.einsum("...ij,...j->...i", rt, t))


def transform_points(m: npt.ArrayLike, points: npt.ArrayLike) -> FloatArray:
    """Apply a 4x4 transform to ``(N, 3)`` points."""
    ma = _as_float(m)
    p = _as_float(points)
    out: FloatArray = p @ ma[:3, :3].T + ma[:3, 3]
    return out


# --------------------------------------------------------------------------------------------
# Transform message
# --------------------------------------------------------------------------------------------


class Transform(BaseModel):
    """A time-stamped rigid transform: the pose of ``child`` in ``parent`` (ROS
    ``geometry_msgs/TransformStamped``). The rotation is normalised on construction."""

    model_config = ConfigDict(frozen=True)

    parent: str = Field(min_length=1)
    child: str = Field(min_length=1)
    stamp: float = 0.0
    translation: tuple[float, float, float] = (0.0, 0.0, 0.0)
    rotation: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 1.0)

    @field_validator("rotation")
    @classmethod
    def _unit_quaternion(
        cls, v: tuple[float, float, float, float]
    ) -> tuple[float, float, float, float]:
        q = normalize_quat(v)
        return (float(q[0]), float(q[1]), float(q[2]), float(q[3]))

    @field_validator("translation")
    @classmethod
    def _finite_translation(cls, v: tuple[float, float, float]) -> tuple[float, float, float]:
        if not all(math.isfinite(c) for c in v):
            raise ValueError("translation must be finite")
        return v

    def matrix(self) -> FloatArray:
        """4x4 parent-from-child matrix."""
        return transform_from_xyz_quat(self.translation, self.rotation)

    @classmethod
    def from_matrix(cls, parent: str, child: str, stamp: float, matrix: npt.ArrayLike) -> Transform:
        m = _as_float(matrix)
        if m.shape != (4, 4):
            raise ValueError(f"expected a 4x4 matrix, got {m.shape}")
        q = matrix_to_quat(m[:3, :3])
        t = m[:3, 3]
        return cls(
            parent=parent,
            child=child,
            stamp=float(stamp),
            translation=(float(t[0]), float(t[1]), float(t[2])),
            rotation=(float(q[0]), float(q[1]), float(q[2]), float(q[3])),
        )

    @classmethod
    def from_xyz_rpy(
        cls,
        parent: str,
        child: str,
        stamp: float,
        xyz: Sequence[float],
        rpy: Sequence[float] = (0.0, 0.0, 0.0),
    ) -> Transform:
        q = rpy_to_quat(rpy[0], rpy[1], rpy[2])
        return cls(
            parent=parent,
            child=child,
            stamp=float(stamp),
            translation=(float(xyz[0]), float(xyz[1]), float(xyz[2])),
            rotation=(float(q[0]), float(q[1]), float(q[2]), float(q[3])),
        )

    def inverse(self) -> Transform:
        """The same transform seen from the child: ``child -> parent``."""
        return Transform.from_matrix(
            self.child, self.parent, self.stamp, invert_transform(self.matrix())
        )

    def rpy(self) -> tuple[float, float, float]:
        e = quat_to_rpy(self.rotation)
        return (float(e[0]), float(e[1]), float(e[2]))


# --------------------------------------------------------------------------------------------
# Frame tree
# --------------------------------------------------------------------------------------------


class FrameTreeError(LookupError):
    """Base class of frame tree errors."""


class UnknownFrameError(FrameTreeError):
    """A frame that no transform mentions."""


class DisconnectedFramesError(FrameTreeError):
    """Both frames are known but lie in different trees."""


class ExtrapolationError(FrameTreeError):
    """The stamp lies outside the buffered time range of an edge (beyond the tolerance)."""


@dataclass
class _Edge:
    parent: str
    child: str
    static: bool = False
    stamps: FloatArray = field(default_factory=lambda: np.empty(0, dtype=np.float64))
    trans: FloatArray = field(default_factory=lambda: np.empty((0, 3), dtype=np.float64))
    quats: FloatArray = field(default_factory=lambda: np.empty((0, 4), dtype=np.float64))

    def insert(self, stamp: float, t: FloatArray, q: FloatArray) -> None:
        i = int(np.searchsorted(self.stamps, stamp))
        if i < self.stamps.size and self.stamps[i] == stamp:
            self.trans[i] = t
            self.quats[i] = q
            return
        self.stamps = np.insert(self.stamps, i, stamp)
        self.trans = np.insert(self.trans, i, t, axis=0)
        self.quats = np.insert(self.quats, i, q, axis=0)

    def prune(self, cache_time: float, max_samples: int) -> None:
        if self.static or self.stamps.size == 0:
            return
        keep = self.stamps >= self.stamps[-1] - cache_time
        start = max(int(np.argmax(keep)), self.stamps.size - max_samples)
        if start > 0:
            self.stamps = self.stamps[start:]
            self.trans = self.trans[start:]
            self.quats = self.quats[start:]

    def sample(self, stamps: FloatArray, tolerance: float) -> FloatArray:
        """``(N, 4, 4)`` parent-from-child matrices at ``stamps`` (sorted or not)."""
        n = stamps.shape[0]
        if self.static:
            m = transform_from_xyz_quat(self.trans[0], self.quats[0])
            return np.broadcast_to(m, (n, 4, 4)).copy()
        lo, hi = float(self.stamps[0]), float(self.stamps[-1])
        bad = (stamps < lo - tolerance) | (stamps > hi + tolerance)
        if np.any(bad):
            t_bad = float(stamps[np.argmax(bad)])
            side = "before the oldest" if t_bad < lo else "after the newest"
            raise ExtrapolationError(
                f"transform {self.parent!r} -> {self.child!r} requested at t={t_bad:.6f}, "
                f"{side} buffered stamp (buffer [{lo:.6f}, {hi:.6f}], "
                f"{self.stamps.size} samples, tolerance {tolerance:g} s)"
            )
        s: FloatArray = np.clip(stamps, lo, hi)
        if self.stamps.size == 1:
            return np.broadcast_to(
                transform_from_xyz_quat(self.trans[0], self.quats[0]), (n, 4, 4)
            ).copy()
        j = np.clip(np.searchsorted(self.stamps, s, side="right"), 1, self.stamps.size - 1)
        i = j - 1
        t0, t1 = self.stamps[i], self.stamps[j]
        alpha = (s - t0) / (t1 - t0)
        trans = self.trans[i] + alpha[:, None] * (self.trans[j] - self.trans[i])
        quats = quat_slerp(self.quats[i], self.quats[j], alpha)
        return transform_from_xyz_quat(trans, quats)


class FrameTree:
    """Buffers transforms per ``(parent, child)`` edge over time and answers lookups between
    any two connected frames, like a tf2 buffer.

    * Every frame has at most one parent (a tree); a transform that would give a frame a second
      parent or close a cycle raises :class:`FrameTreeError`.
    * Dynamic edges keep the samples of the last ``cache_time`` seconds (relative to the newest
      sample of that edge) and at most ``max_samples`` of them.
    * Lookups interpolate translation linearly and rotation by slerp between the two bracketing
      samples; a stamp up to ``tolerance`` seconds outside an edge's buffered range uses the
      nearest sample, further out raises :class:`ExtrapolationError`.
    * Static edges are valid at all times.
    """

    def __init__(
        self, cache_time: float = 10.0, tolerance: float = 0.0, max_samples: int = 100_000
    ) -> None:
        if cache_time <= 0:
            raise ValueError("cache_time must be positive")
        if tolerance < 0:
            raise ValueError("tolerance must be >= 0")
        if max_samples < 1:
            raise ValueError("max_samples must be >= 1")
        self.cache_time = float(cache_time)
        self.tolerance = float(tolerance)
        self.max_samples = int(max_samples)
        self._edges: dict[str, _Edge] = {}  # keyed by child frame
        self._frames: set[str] = set()

    # ---- filling -------------------------------------------------------------------------

    def set_transform(self, transform: Transform, static: bool = False) -> None:
        """Add one sample of an edge (``static=True``: valid at all times, replaces history)."""
        parent, child = transform.parent, transform.child
        if parent == child:
            raise FrameTreeError(f"transform from {parent!r} to itself")
        edge = self._edges.get(child)
        if edge is not None and edge.parent != parent:
            raise FrameTreeError(
                f"frame {child!r} already has parent {edge.parent!r}; "
                f"cannot also attach it to {parent!r}"
            )
        if edge is None:
            node: str | None = parent
            while node is not None:
                if node == child:
                    raise FrameTreeError(f"transform {parent!r} -> {child!r} would close a cycle")
                e = self._edges.get(node)
                node = e.parent if e is not None else None
            edge = _Edge(parent=parent, child=child, static=static)
            self._edges[child] = edge
        t = np.asarray(transform.translation, dtype=np.float64)
        q = np.asarray(transform.rotation, dtype=np.float64)
        if static:
            edge.static = True
            edge.stamps = np.array([transform.stamp], dtype=np.float64)
            edge.trans = t[None, :].copy()
            edge.quats = q[None, :].copy()
        else:
            if edge.static:
                raise FrameTreeError(
                    f"edge {parent!r} -> {child!r} is static; a dynamic sample cannot be added"
                )
            edge.insert(float(transform.stamp), t, q)
            edge.prune(self.cache_time, self.max_samples)
        self._frames.add(parent)
        self._frames.add(child)

    def set_static_transform(self, transform: Transform) -> None:
        self.set_transform(transform, static=True)

    def set_transforms(self, transforms: Iterable[Transform], static: bool = False) -> None:
        for tf in transforms:
            self.set_transform(tf, static=static)

    def clear(self) -> None:
        self._edges.clear()
        self._frames.clear()

    # ---- queries -------------------------------------------------------------------------

    @property
    def frames(self) -> frozenset[str]:
        return frozenset(self._frames)

    def has_frame(self, frame: str) -> bool:
        return frame in self._frames

    def parent_of(self, frame: str) -> str | None:
        self._check_known(frame)
        e = self._edges.get(frame)
        return e.parent if e is not None else None

    def edges(self) -> list[tuple[str, str, bool]]:
        """``(parent, child, static)`` for every edge."""
        return [(e.parent, e.child, e.static) for e in self._edges.values()]

    def time_range(self, parent: str, child: str) -> tuple[float, float] | None:
        """Buffered ``(oldest, newest)`` stamps of an edge; ``None`` for a static edge."""
        e = self._edges.get(child)
        if e is None or e.parent != parent:
            raise UnknownFrameError(f"no edge {parent!r} -> {child!r}")
        if e.static:
            return None
        return float(e.stamps[0]), float(e.stamps[-1])

    def _check_known(self, frame: str) -> None:
        if frame not in self._frames:
            known = ", ".join(sorted(self._frames)) or "none"
            raise UnknownFrameError(f"unknown frame {frame!r} (known frames: {known})")

    def _ancestors(self, frame: str) -> list[str]:
        chain = [frame]
        e = self._edges.get(frame)
        while e is not None:
            chain.append(e.parent)
            e = self._edges.get(e.parent)
        return chain

    def _path(self, target: str, source: str) -> tuple[list[str], list[str]]:
        """Frames strictly below the common ancestor on the source side and the target side."""
        self._check_known(target)
        self._check_known(source)
        up_s = self._ancestors(source)
        up_t = self._ancestors(target)
        on_t = set(up_t)
        common = next((f for f in up_s if f in on_t), None)
        if common is None:
            raise DisconnectedFramesError(
                f"frames {target!r} and {source!r} are not connected "
                f"(roots {up_t[-1]!r} and {up_s[-1]!r})"
            )
        return up_s[: up_s.index(common)], up_t[: up_t.index(common)]

    def latest_common_time(self, target_frame: str, source_frame: str) -> float:
        """Newest stamp at which every dynamic edge on the path has data (0 if all static)."""
        side_s, side_t = self._path(target_frame, source_frame)
        newest = [
            float(self._edges[f].stamps[-1]) for f in side_s + side_t if not self._edges[f].static
        ]
        return min(newest) if newest else 0.0

    def can_transform(
        self, target_frame: str, source_frame: str, stamp: float | None = None
    ) -> bool:
        try:
            self.lookup(target_frame, source_frame, stamp)
        except FrameTreeError:
            return False
        return True

    def _chain(self, frames: list[str], stamps: FloatArray) -> FloatArray:
        """Ancestor-from-frame for the bottom frame of ``frames`` (ordered bottom-up)."""
        out = np.broadcast_to(np.eye(4), (stamps.shape[0], 4, 4)).copy()
        for f in frames:
            out = self._edges[f].sample(stamps, self.tolerance) @ out
        return out

    def lookup_many(
        self, target_frame: str, source_frame: str, stamps: npt.ArrayLike
    ) -> FloatArray:
        """``(N, 4, 4)`` target-from-source matrices at each of ``stamps``."""
        s = np.atleast_1d(_as_float(stamps)).ravel()
        side_s, side_t = self._path(target_frame, source_frame)
        a_s = self._chain(side_s, s)
        a_t = self._chain(side_t, s)
        out: FloatArray = invert_transform(a_t) @ a_s
        return out

    def lookup(
        self, target_frame: str, source_frame: str, stamp: float | None = None
    ) -> FloatArray:
        """4x4 matrix mapping points in ``source_frame`` to ``target_frame`` at ``stamp``
        (``None``: the latest time at which the whole chain has data)."""
        if stamp is None:
            stamp = self.latest_common_time(target_frame, source_frame)
        out: FloatArray = self.lookup_many(target_frame, source_frame, [stamp])[0]
        return out

    def lookup_transform(
        self, target_frame: str, source_frame: str, stamp: float | None = None
    ) -> Transform:
        """The lookup as a :class:`Transform` with ``parent=target_frame``."""
        if stamp is None:
            stamp = self.latest_common_time(target_frame, source_frame)
        return Transform.from_matrix(
            target_frame, source_frame, stamp, self.lookup(target_frame, source_frame, stamp)
        )
