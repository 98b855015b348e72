"""Readers that turn files on disk into `Scan`s (points in the map frame + sensor origin) for
map building.

Inputs understood:

* PCD and PLY point clouds (`read_cloud`). Points come from open3d; the PCD header is parsed
  here as well, for ``VIEWPOINT`` (open3d ignores it) and to catch truncated files that open3d
  would otherwise fill with garbage.
* 16-bit depth PNGs (`read_depth_png`, `read_depth_frame`), back-projected with
  `octodiff.common.camera.depth_to_points` (`depth_frame_to_scan`).
* TUM RGB-D sequences (`TumRgbdSequence`: ``depth.txt`` + ``groundtruth.txt``) and 3DMatch
  RGB-D fragments (`ThreeDMatchSequence`: ``camera-intrinsics.txt`` + ``seq-XX/frame-*``).
* Any mix of the above through `open_inputs`, which the ``octodiff map build`` command uses.

PCD ``VIEWPOINT`` convention
----------------------------
``VIEWPOINT tx ty tz qw qx qy qz`` is PCL's ``sensor_origin_`` / ``sensor_orientation_``
("sensor acquisition pose", ``common/include/pcl/point_cloud.h``). ``pcl::PCDReader::readHeader``
(``io/src/pcd_io.cpp``) only copies it into those members; it never changes the stored points,
and neither does ``pcl::transformPointCloud``. PCL code reads it two incompatible ways:

* ``NormalEstimation::setInputCloud`` (``features/include/pcl/features/normal_3d.h``) uses
  ``sensor_origin_`` directly as the viewpoint *in the coordinates of the stored points*,
  ignoring the orientation;
* ``PCLVisualizer::addPointCloud(..., sensor_origin, sensor_orientation, ...)`` (what
  ``pcl_viewer`` does) sets the pose as the actor's user matrix, i.e. draws ``R p + t``.

The old OpenNI grabber stamped every cloud ``VIEWPOINT 0 0 0 0 1 0 0`` (180 degrees about x),
only so that ``pcl_viewer``'s y-up camera shows the optical-frame cloud (y down) upright; the
Kinect frames in ``tests/data/pcl_kinect_sequence`` carry exactly that, with points in the
camera's optical frame. Applying that rotation would flip the map for no geometric reason.

So `read_cloud` by default keeps the points **as stored** and sets ``origin`` to the
``VIEWPOINT`` translation (the `NormalEstimation` reading, consistent whenever the translation
is non-zero); the orientation is kept in `PcdHeader` but not applied. ``apply_viewpoint=True``
gives the ``pcl_viewer`` reading instead: points become ``R p + t`` and the origin is ``t``.
"""

from __future__ import annotations

import math
import os
import re
import struct
import xml.etree.ElementTree as ET
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, Literal, TypeAlias

import numpy as np
import numpy.typing as npt

from octodiff.common.camera import Intrinsics, depth_to_points

PathLike: TypeAlias = str | os.PathLike[str]
F32: TypeAlias = npt.NDArray[np.float32]
F64: TypeAlias = npt.NDArray[np.float64]
U8: TypeAlias = npt.NDArray[np.uint8]
U16: TypeAlias = npt.NDArray[np.uint16]

CLOUD_SUFFIXES = (".pcd", ".ply")
DEPTH_SUFFIXES = (".png",)
TUM_DEPTH_SCALE = 5000.0
THREEDMATCH_DEPTH_SCALE = 1000.0
TUM_MAX_DIFFERENCE = 0.02  # seconds, as TUM's associate.py

__all__ = [
    "CLOUD_SUFFIXES",
    "TUM_DEPTH_SCALE",
    "TUM_INTRINSICS",
    "TUM_MAX_DIFFERENCE",
    "THREEDMATCH_DEPTH_SCALE",
    "CloudFormatError",
    "DepthFrame",
    "PcdHeader",
    "Scan",
    "ScanStream",
    "ThreeDMatchSequence",
    "TumRgbdSequence",
    "detect_input_kind",
    "depth_frame_to_scan",
    "interpolate_poses",
    "open_inputs",
    "pose_matrix",
    "quat_xyzw_to_matrix",
    "read_cloud",
    "read_color_png",
    "read_depth_frame",
    "read_depth_png",
    "read_intrinsics_matrix",
    "read_intrinsics_xml",
    "read_pcd_header",
    "read_tum_list",
    "read_tum_trajectory",
    "stamp_from_filename",
    "resolve_intrinsics",
    "tum_intrinsics",
]


class CloudFormatError(ValueError):
    """A file that is missing, of an unknown kind, empty, truncated or otherwise unreadable."""


# --------------------------------------------------------------------------------------------
# Data types


@dataclass(frozen=True, eq=False)
class Scan:
    """One sensor sweep: ``points`` (N, 3) float32 in the map frame, ``origin`` (3,) float64
    the sensor position in that frame. Organised clouds keep their invalid (NaN) rows so that
    ``points.reshape(*organized_shape, 3)`` is the image; `n_invalid` counts them and the map
    drops them. ``colors`` is (N, 3) uint8 RGB when the source has colour."""

    points: F32
    origin: F64
    stamp: float | None = None
    source: str = ""
    colors: U8 | None = None
    organized_shape: tuple[int, int] | None = None  # (height, width)

    def __post_init__(self) -> None:
        pts = np.ascontiguousarray(self.points, dtype=np.float32)
        if pts.ndim != 2 or pts.shape[1] != 3:
            raise ValueError(f"Scan.points must be (N, 3), got {pts.shape}")
        origin = np.asarray(self.origin, dtype=np.float64).reshape(-1)
        if origin.shape != (3,) or not np.all(np.isfinite(origin)):
            raise ValueError(f"Scan.origin must be 3 finite numbers, got {self.origin!r}")
        object.__setattr__(self, "points", pts)
        object.__setattr__(self, "origin", origin)
        if self.colors is not None:
            col = np.ascontiguousarray(self.colors, dtype=np.uint8)
            if col.shape != pts.shape:
                raise ValueError(f"Scan.colors is {col.shape}, points are {pts.shape}")
            object.__setattr__(self, "colors", col)
        if self.organized_shape is not None:
            h, w = self.organized_shape
            if h * w != pts.shape[0]:
                raise ValueError(f"organized_shape {self.organized_shape} != {pts.shape[0]} points")

    @property
    def n_points(self) -> int:
        return int(self.points.shape[0])

    def finite_mask(self) -> npt.NDArray[np.bool_]:
        f = np.isfinite(self.points)
        return f[:, 0] & f[:, 1] & f[:, 2]

    @property
    def n_invalid(self) -> int:
        """Rows with any NaN/Inf coordinate (no return; the map skips them)."""
        return self.n_points - int(np.count_nonzero(self.finite_mask()))

    def valid_points(self) -> F32:
        return self.points[self.finite_mask()]


@dataclass(frozen=True, eq=False)
class DepthFrame:
    """A depth image with what is needed to place it: ``camera_pose`` is the 4x4
    world-from-camera transform of the optical frame (x right, y down, z forward); ``depth`` is
    in raw units, ``depth_scale`` units per metre; ``color`` (H, W, 3) uint8 if loaded."""

    depth: U16
    intrinsics: Intrinsics
    camera_pose: F64
    depth_scale: float
    stamp: float | None = None
    color: U8 | None = None
    source: str = ""

    def __post_init__(self) -> None:
        depth = np.asarray(self.depth)
        if depth.dtype != np.uint16 or depth.ndim != 2:
            raise ValueError(f"depth must be a 2-D uint16 image, got {depth.dtype} {depth.shape}")
        if depth.shape != (self.intrinsics.height, self.intrinsics.width):
            raise ValueError(
                f"depth image is {depth.shape[1]}x{depth.shape[0]}, intrinsics are "
                f"{self.intrinsics.width}x{self.intrinsics.height}"
            )
        pose = np.asarray(self.camera_pose, dtype=np.float64)
        _check_pose(pose, "camera_pose")
        if not self.depth_scale > 0:
            raise ValueError(f"depth_scale must be positive, got {self.depth_scale}")
        object.__setattr__(self, "camera_pose", pose)
        if self.color is not None:
            col = np.asarray(self.color, dtype=np.uint8)
            if col.shape != (*depth.shape, 3):
                raise ValueError(f"color is {col.shape}, depth is {depth.shape}")
            object.__setattr__(self, "color", col)


def _check_pose(pose: F64, what: str) -> None:
    if pose.shape != (4, 4) or not np.all(np.isfinite(pose)):
        raise ValueError(f"{what} must be a finite 4x4 matrix, got shape {pose.shape}")
    if not np.allclose(pose[3], [0.0, 0.0, 0.0, 1.0]):
        raise ValueError(f"{what} last row must be [0 0 0 1], got {pose[3]}")
    r = pose[:3, :3]
    if not np.allclose(r @ r.T, np.eye(3), atol=1e-4) or np.linalg.det(r) <= 0:
        raise ValueError(f"{what} rotation part is not a rotation matrix")


# --------------------------------------------------------------------------------------------
# Geometry helpers (vectorised)


def quat_xyzw_to_matrix(q: npt.ArrayLike) -> F64:
    """Unit quaternions (..., 4) in (x, y, z, w) order -> rotation matrices (..., 3, 3).
    Inputs are normalised; a zero quaternion raises."""
    qa = np.asarray(q, dtype=np.float64)
    norm = np.linalg.norm(qa, axis=-1, keepdims=True)
    if np.any(norm < 1e-12) or not np.all(np.isfinite(norm)):
        raise ValueError("quaternion with zero or non-finite norm")
    x, y, z, w = np.moveaxis(qa / norm, -1, 0)
    m = np.empty((*qa.shape[:-1], 3, 3), dtype=np.float64)
    m[..., 0, 0] = 1 - 2 * (y * y + z * z)
    m[..., 0, 1] = 2 * (x * y - z * w)
    m[..., 0, 2] = 2 * (x * z + y * w)
    m[..., 1, 0] = 2 * (x * y + z * w)
    m[..., 1, 1] = 1 - 2 * (x * x + z * z)
    m[..., 1, 2] = 2 * (y * z - x * w)
    m[..., 2, 0] = 2 * (x * z - y * w)
    m[..., 2, 1] = 2 * (y * z + x * w)
    m[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return m


def pose_matrix(translation: npt.ArrayLike, quat_xyzw: npt.ArrayLike) -> F64:
    """(..., 3) translations and (..., 4) xyzw quaternions -> (..., 4, 4) transforms."""
    t = np.asarray(translation, dtype=np.float64)
    r = quat_xyzw_to_matrix(quat_xyzw)
    out = np.zeros((*r.shape[:-2], 4, 4), dtype=np.float64)
    out[..., :3, :3] = r
    out[..., :3, 3] = t
    out[..., 3, 3] = 1.0
    return out


def _slerp(q0: F64, q1: F64, alpha: F64) -> F64:
    """Row-wise slerp of unit xyzw quaternions (M, 4) with weights (M,) in [0, 1]."""
    q0 = q0 / np.linalg.norm(q0, axis=1, keepdims=True)
    q1 = q1 / np.linalg.norm(q1, axis=1, keepdims=True)
    dot = np.sum(q0 * q1, axis=1)
    q1 = np.where((dot < 0)[:, None], -q1, q1)  # shortest arc
    dot = np.clip(np.abs(dot), -1.0, 1.0)
    theta = np.arccos(dot)
    sin_t = np.sin(theta)
    small = sin_t < 1e-9
    safe = np.where(small, 1.0, sin_t)
    w0 = np.where(small, 1.0 - alpha, np.sin((1.0 - alpha) * theta) / safe)
    w1 = np.where(small, alpha, np.sin(alpha * theta) / safe)
    q = w0[:, None] * q0 + w1[:, None] * q1
    out: F64 = q / np.linalg.norm(q, axis=1, keepdims=True)
    return out


def interpolate_poses(
    query_stamps: npt.ArrayLike,
    stamps: npt.ArrayLike,
    translations: npt.ArrayLike,
    quats_xyzw: npt.ArrayLike,
    max_difference: float = TUM_MAX_DIFFERENCE,
) -> tuple[F64, npt.NDArray[np.bool_]]:
    """Poses (M, 4, 4) at ``query_stamps`` from a trajectory, and a validity mask (M,).

    A query gets a pose when a trajectory stamp lies within ``max_difference`` seconds of it
    (TUM associate.py's tolerance). If the poses on both sides are within that tolerance the
    pose is interpolated (linear translation, slerp rotation); otherwise the nearest one within
    tolerance is used as is. Nothing is extrapolated; invalid rows are identity."""
    qt = np.asarray(query_stamps, dtype=np.float64).reshape(-1)
    t = np.asarray(stamps, dtype=np.float64).reshape(-1)
    trans = np.asarray(translations, dtype=np.float64).reshape(-1, 3)
    quat = np.asarray(quats_xyzw, dtype=np.float64).reshape(-1, 4)
    if not (t.shape[0] == trans.shape[0] == quat.shape[0]):
        raise ValueError("stamps, translations and quaternions differ in length")
    m = qt.shape[0]
    poses = np.tile(np.eye(4), (m, 1, 1))
    if t.shape[0] == 0 or m == 0:
        return poses, np.zeros(m, dtype=bool)
    order = np.argsort(t, kind="stable")
    t, trans, quat = t[order], trans[order], quat[order]
    n = t.shape[0]
    idx = np.searchsorted(t, qt, side="left")  # t[idx - 1] < q <= t[idx]
    i0 = np.clip(idx - 1, 0, n - 1)
    i1 = np.clip(idx, 0, n - 1)
    near0 = (idx > 0) & (qt - t[i0] <= max_difference)
    near1 = (idx < n) & (t[i1] - qt <= max_difference)
    valid = near0 | near1
    span = t[i1] - t[i0]
    both = near0 & near1 & (span > 0)
    alpha = np.where(both, (qt - t[i0]) / np.where(span > 0, span, 1.0), 0.0)
    alpha = np.where(near1 & ~near0, 1.0, alpha)
    alpha = np.clip(alpha, 0.0, 1.0)
    tr = (1.0 - alpha)[:, None] * trans[i0] + alpha[:, None] * trans[i1]
    q = _slerp(quat[i0], quat[i1], alpha)
    poses[valid] = pose_matrix(tr[valid], q[valid])
    return poses, valid


def _transform(points: F32, pose: F64) -> F32:
    out = points.astype(np.float64) @ pose[:3, :3].T + pose[:3, 3]
    return out.astype(np.float32)


def _limit_range(points: F32, origin: F64, max_range: float | None) -> F32:
    """Points farther than ``max_range`` (Euclidean, from ``origin``) become NaN rows."""
    if max_range is None:
        return points
    if not max_range > 0:
        raise ValueError(f"max_range must be positive, got {max_range}")
    d2 = np.sum((points.astype(np.float64) - origin) ** 2, axis=1)
    far = d2 > max_range * max_range  # NaN rows compare False and stay NaN
    if not np.any(far):
        return points
    out = points.copy()
    out[far] = np.nan
    return out


# --------------------------------------------------------------------------------------------
# Point clouds


@dataclass(frozen=True)
class PcdHeader:
    """The parsed header of a PCD file (PCL's ``pcl::PCDReader::readHeader`` rules)."""

    version: str
    fields: tuple[str, ...]
    sizes: tuple[int, ...]
    types: tuple[str, ...]
    counts: tuple[int, ...]
    width: int
    height: int
    points: int
    data: Literal["ascii", "binary", "binary_compressed"]
    viewpoint_translation: tuple[float, float, float]
    viewpoint_quaternion_wxyz: tuple[float, float, float, float]
    header_bytes: int  # offset of the first data byte

    @property
    def point_step(self) -> int:
        return sum(s * c for s, c in zip(self.sizes, self.counts, strict=True))

    @property
    def is_organized(self) -> bool:
        return self.height > 1

    def viewpoint_matrix(self) -> F64:
        """The viewpoint as a 4x4 transform ``[R(q) t; 0 1]``."""
        w, x, y, z = self.viewpoint_quaternion_wxyz
        return pose_matrix(self.viewpoint_translation, (x, y, z, w))


_PCD_MAX_HEADER_LINES = 10_000


def _require_file(path: Path) -> None:
    if not path.exists():
        raise CloudFormatError(f"{path}: no such file")
    if not path.is_file():
        raise CloudFormatError(f"{path}: not a regular file")
    if path.stat().st_size == 0:
        raise CloudFormatError(f"{path}: file is empty")


def read_pcd_header(path: PathLike) -> PcdHeader:
    """Parse a PCD header (v0.5-0.7) and check that the file holds as much data as it says."""
    p = Path(path)
    _require_file(p)
    fields: list[str] = []
    sizes: list[int] = []
    types: list[str] = []
    counts: list[int] = []
    width = height = 0
    n_points: int | None = None
    version = ""
    vp_t: tuple[float, float, float] = (0.0, 0.0, 0.0)
    vp_q: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)
    data: str | None = None
    with p.open("rb") as f:
        for _ in range(_PCD_MAX_HEADER_LINES):
            raw = f.readline()
            if not raw:
                break
            try:
                line = raw.decode("ascii").strip()
            except UnicodeDecodeError as e:
                raise CloudFormatError(f"{p}: not a PCD file (binary bytes in header)") from e
            if not line or line.startswith("#"):
                continue
            key, *vals = line.split()
            try:
                if key == "VERSION":
                    version = vals[0] if vals else ""
                elif key in ("FIELDS", "COLUMNS"):
                    fields = vals
                elif key == "SIZE":
                    sizes = [int(v) for v in vals]
                elif key == "TYPE":
                    types = [v.upper() for v in vals]
                elif key == "COUNT":
                    counts = [int(v) for v in vals]
                elif key == "WIDTH":
                    width = int(vals[0])
                elif key == "HEIGHT":
                    height = int(vals[0])
                elif key == "POINTS":
                    n_points = int(vals[0])
                elif key == "VIEWPOINT":
                    if len(vals) < 7:
                        raise CloudFormatError(
                            f"{p}: VIEWPOINT needs 7 values (tx ty tz qw qx qy qz), got {vals}"
                        )
                    v = [float(s) for s in vals[:7]]
                    vp_t = (v[0], v[1], v[2])
                    vp_q = (v[3], v[4], v[5], v[6])
                elif key == "DATA":
                    data = vals[0].lower() if vals else ""
                    break
                else:
                    raise CloudFormatError(f"{p}: not a PCD file (unexpected header line {line!r})")
            except (IndexError, ValueError) as e:
                if isinstance(e, CloudFormatError):
                    raise
                raise CloudFormatError(f"{p}: bad PCD header line {line!r}") from e
        header_bytes = f.tell()
        if data is None:
            raise CloudFormatError(f"{p}: not a PCD file (no DATA line in the header)")
        if data not in ("ascii", "binary", "binary_compressed"):
            raise CloudFormatError(f"{p}: unknown PCD DATA type {data!r}")
        if not fields:
            raise CloudFormatError(f"{p}: PCD header has no FIELDS line")
        nf = len(fields)
        sizes = sizes or [4] * nf
        types = types or ["F"] * nf
        counts = counts or [1] * nf
        if not (len(sizes) == len(types) == len(counts) == nf):
            raise CloudFormatError(f"{p}: FIELDS/SIZE/TYPE/COUNT have different lengths")
        _check_pcd_fields(p, fields, sizes, types, counts)
        for name, value in (("WIDTH", width), ("HEIGHT", height), ("POINTS", n_points)):
            if value is not None and value < 0:
                raise CloudFormatError(f"{p}: PCD {name} {value} is negative")
        if not all(math.isfinite(c) for c in (*vp_t, *vp_q)):
            raise CloudFormatError(f"{p}: VIEWPOINT {(*vp_t, *vp_q)} is not finite")
        if width == 0 and height == 0:
            width, height = (n_points or 0), 1
        height = height or 1
        if n_points is None:
            n_points = width * height
        if width * height != n_points:
            raise CloudFormatError(f"{p}: WIDTH {width} x HEIGHT {height} != POINTS {n_points}")
        missing = [c for c in ("x", "y", "z") if c not in fields]
        if missing:
            raise CloudFormatError(
                f"{p}: PCD has no {'/'.join(missing)} field(s); fields are {' '.join(fields)}"
            )
        qn = math.sqrt(sum(c * c for c in vp_q))
        if not qn > 1e-12 or not math.isfinite(qn):
            raise CloudFormatError(f"{p}: VIEWPOINT quaternion {vp_q} has zero norm")
        vp_q = (vp_q[0] / qn, vp_q[1] / qn, vp_q[2] / qn, vp_q[3] / qn)
        header = PcdHeader(
            version=version,
            fields=tuple(fields),
            sizes=tuple(sizes),
            types=tuple(types),
            counts=tuple(counts),
            width=width,
            height=height,
            points=n_points,
            data=data,  # type: ignore[arg-type]  # checked above
            viewpoint_translation=vp_t,
            viewpoint_quaternion_wxyz=vp_q,
            header_bytes=header_bytes,
        )
        _check_pcd_payload(p, f, header)
    return header


# LZF's longest back-reference copies 264 bytes and costs 3: no stream unpacks further.
_LZF_MAX_RATIO = 88
# What a PCD field may be (PCL's TYPE letter -> allowed SIZEs), as PCL and open3d read them.
_PCD_TYPE_SIZES = {"F": (4, 8), "I": (1, 2, 4, 8), "U": (1, 2, 4, 8)}


def _check_pcd_fields(
    p: Path, fields: Sequence[str], sizes: Sequence[int], types: Sequence[str],
    counts: Sequence[int],
) -> None:
    for name, size, kind, count in zip(fields, sizes, types, counts, strict=True):
        allowed = _PCD_TYPE_SIZES.get(kind)
        if allowed is None:
            raise CloudFormatError(f"{p}: PCD field {name!r} has unknown TYPE {kind!r} "
                                   "(expected F, I or U)")
        if size not in allowed:
            raise CloudFormatError(f"{p}: PCD field {name!r} of TYPE {kind} has SIZE {size} "
                                   f"(allowed: {', '.join(map(str, allowed))})")
        if count < 1:
            raise CloudFormatError(f"{p}: PCD field {name!r} has COUNT {count} (must be >= 1)")


# Bytes an ASCII cloud's numbers are written with (PCL writes "nan"; "inf" too).
_NUMBER_BYTES = b"0123456789+-.eE" + b"nanNaNinfINF" + b" \t\r\n\v\f"


def _non_number_byte(chunk: bytes) -> int:
    """Index of the first byte that cannot be part of a number or whitespace, else -1
    (``bytes.translate`` deletes the allowed ones in C: no per-token loop)."""
    left = chunk.translate(None, _NUMBER_BYTES)
    return -1 if not left else chunk.index(left[:1])


def _count_tokens(p: Path, f: Any, block: int = 1 << 20) -> int:
    """Whitespace-separated numbers from ``f``'s position to its end, read in blocks (a
    token cut by a block boundary counts once), so memory stays one block whatever the file;
    a byte that belongs in no number raises (open3d would silently read it as 0)."""
    n = 0
    prev_open = False  # the previous block ended inside a token
    while True:
        at = f.tell()
        chunk = f.read(block)
        if not chunk:
            return n
        bad = _non_number_byte(chunk)
        if bad >= 0:
            raise CloudFormatError(f"{p}: ASCII data holds {chunk[bad:bad + 1]!r} at byte "
                                   f"{at + bad}, not a number")
        n += len(chunk.split())
        if prev_open and not chunk[:1].isspace():
            n -= 1
        prev_open = not chunk[-1:].isspace()


def _check_pcd_payload(p: Path, f: Any, h: PcdHeader) -> None:
    """Raise if the data section is shorter than the header promises (open3d would silently
    return garbage points for a truncated ASCII file)."""
    remaining = p.stat().st_size - h.header_bytes
    expected = h.points * h.point_step
    if h.data == "ascii":
        n_values = h.points * sum(h.counts)
        n_tokens = _count_tokens(p, f)
        if n_tokens < n_values:
            raise CloudFormatError(
                f"{p}: truncated ASCII PCD: {n_tokens} values for {h.points} points "
                f"({n_values} expected)"
            )
    elif h.data == "binary":
        if remaining < expected:
            raise CloudFormatError(
                f"{p}: truncated binary PCD: {remaining} data bytes, {expected} expected"
            )
    elif h.points > 0:
        if remaining < 8:
            raise CloudFormatError(f"{p}: truncated binary_compressed PCD (no size words)")
        comp, uncomp = struct.unpack("<II", f.read(8))
        if uncomp != expected:
            raise CloudFormatError(
                f"{p}: binary_compressed PCD unpacks to {uncomp} bytes, header needs {expected}"
            )
        if uncomp > _LZF_MAX_RATIO * comp:
            # the decoder allocates the unpacked size first: refuse what LZF cannot produce
            raise CloudFormatError(
                f"{p}: binary_compressed PCD claims {uncomp} bytes from {comp} compressed, "
                f"more than LZF can unpack (at most {_LZF_MAX_RATIO}x)"
            )
        if remaining - 8 < comp:
            raise CloudFormatError(
                f"{p}: truncated binary_compressed PCD: {remaining - 8} of {comp} bytes"
            )


_PLY_TYPE_SIZES = {
    "char": 1, "int8": 1, "uchar": 1, "uint8": 1,
    "short": 2, "int16": 2, "ushort": 2, "uint16": 2,
    "int": 4, "int32": 4, "uint": 4, "uint32": 4,
    "float": 4, "float32": 4, "double": 8, "float64": 8,
}  # fmt: skip


def _read_ply_vertex_count(p: Path) -> int:
    """Parse a PLY header, check the vertex element has x y z and that the data section is
    long enough to hold the vertices (open3d returns garbage for a truncated PLY), and return
    the vertex count."""
    with p.open("rb") as f:
        head = f.read(1 << 20)
    if not head.startswith(b"ply"):
        raise CloudFormatError(f"{p}: not a PLY file (no 'ply' magic)")
    m = re.search(rb"end_header[ \t]*\r?\n", head)
    if m is None:
        raise CloudFormatError(f"{p}: PLY header has no end_header (corrupt or too long)")
    header_bytes = m.end()
    fmt = ""
    # elements in file order: name, count, smallest row size in bytes (lists taken empty)
    elements: list[tuple[str, int, int, list[str]]] = []
    try:
        for raw in head[: m.start()].decode("ascii").splitlines()[1:]:
            tok = raw.split()
            if not tok or tok[0] in ("comment", "obj_info"):
                continue
            if tok[0] == "format":
                fmt = tok[1]
            elif tok[0] == "element":
                if not tok[2].isdigit():
                    raise CloudFormatError(f"{p}: PLY element {tok[1]!r} count {tok[2]!r} is "
                                           "not a non-negative integer")
                elements.append((tok[1], int(tok[2]), 0, []))
            elif tok[0] == "property" and elements:
                name, count, size, props = elements[-1]
                if tok[1] == "list":
                    # a list is at least its length field (it may hold no items)
                    _PLY_TYPE_SIZES[tok[3]]  # noqa: B018 - KeyError: unknown item type
                    size += _PLY_TYPE_SIZES[tok[2]]
                else:
                    size += _PLY_TYPE_SIZES[tok[1]]
                elements[-1] = (name, count, size, [*props, tok[-1]])
            else:
                raise CloudFormatError(f"{p}: bad PLY header line {raw!r}")
    except (UnicodeDecodeError, IndexError, KeyError, ValueError) as e:
        if isinstance(e, CloudFormatError):
            raise
        raise CloudFormatError(f"{p}: corrupt PLY header ({e!r})") from e
    names = [e[0] for e in elements]
    if "vertex" not in names:
        raise CloudFormatError(f"{p}: PLY has no vertex element")
    k = names.index("vertex")
    n_vertex = elements[k][1]
    if not {"x", "y", "z"} <= set(elements[k][3]):
        raise CloudFormatError(f"{p}: PLY vertices have no x y z properties")
    upto = elements[: k + 1]
    remaining = p.stat().st_size - header_bytes
    if fmt == "ascii":
        with p.open("rb") as f:
            f.seek(header_bytes)
            n_lines = 0
            at = header_bytes
            for ln in f:
                bad = _non_number_byte(ln)
                if bad >= 0:
                    raise CloudFormatError(f"{p}: ASCII data holds {ln[bad:bad + 1]!r} at byte "
                                           f"{at + bad}, not a number")
                n_lines += bool(ln.strip())
                at += len(ln)
        need = sum(e[1] for e in upto)
        if n_lines < need:
            raise CloudFormatError(
                f"{p}: corrupt (truncated) ASCII PLY: {n_lines} data lines, {need} expected"
            )
    elif fmt in ("binary_little_endian", "binary_big_endian"):
        # with list properties this is a lower bound, still enough to refuse absurd counts
        need = sum(e[1] * e[2] for e in upto)
        if remaining < need:
            raise CloudFormatError(
                f"{p}: corrupt (truncated) binary PLY: {remaining} data bytes, {need} expected"
            )
    else:
        raise CloudFormatError(f"{p}: unknown PLY format {fmt!r}")
    return n_vertex


def _o3d() -> Any:
    import open3d as o3d  # heavy import, done on first use

    return o3d


_ANSI = re.compile(r"\x1b\[[0-9;]*m")
_O3D_WHERE = re.compile(r"^.*\.(?:cpp|h):\d+: ", re.DOTALL)


def _o3d_error(p: Path, e: Exception) -> CloudFormatError:
    # open3d's message starts with the C++ function and source line; the reason follows
    text = _O3D_WHERE.sub("", _ANSI.sub("", str(e))).strip()
    return CloudFormatError(f"{p}: open3d cannot read it: {text[:300]}")


def _read_o3d_cloud(p: Path) -> tuple[F32, U8 | None]:
    o3d = _o3d()
    try:
        with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
            pc = o3d.t.io.read_point_cloud(
                str(p), remove_nan_points=False, remove_infinite_points=False
            )
    except RuntimeError as e:
        raise _o3d_error(p, e) from None
    if "positions" not in pc.point:
        return np.zeros((0, 3), dtype=np.float32), None
    pts = np.ascontiguousarray(pc.point.positions.numpy(), dtype=np.float32)
    colors: U8 | None = None
    if "colors" in pc.point:
        c = pc.point.colors.numpy()
        if c.dtype == np.uint8:
            colors = np.ascontiguousarray(c)
        elif np.issubdtype(c.dtype, np.floating):
            colors = (np.clip(np.nan_to_num(c), 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)
        elif np.issubdtype(c.dtype, np.integer):
            colors = np.clip(c, 0, 255).astype(np.uint8)
    return pts, colors


_ISO_STAMP = re.compile(r"(\d{8}T\d{6}(?:\.\d+)?)")
_FLOAT_STAMP = re.compile(r"^(\d{9,}\.\d+)$")


def stamp_from_filename(path: PathLike) -> float | None:
    """A time stamp encoded in a file name: PCL recorder names such as
    ``frame_20121214T142255.814212.pcd`` (ISO basic, taken as UTC) or TUM-style
    ``1305031102.160407.png``; None otherwise."""
    name = Path(path).name
    stem = name.rsplit(".", 1)[0]
    m = _FLOAT_STAMP.match(stem)
    if m:
        return float(m.group(1))
    m = _ISO_STAMP.search(name)
    if m:
        s = m.group(1)
        fmt = "%Y%m%dT%H%M%S.%f" if "." in s else "%Y%m%dT%H%M%S"
        try:
            return datetime.strptime(s, fmt).replace(tzinfo=UTC).timestamp()
        except ValueError:
            return None
    return None


def read_cloud(
    path: PathLike,
    *,
    apply_viewpoint: bool = False,
    max_range: float | None = None,
    stamp: float | None = None,
) -> Scan:
    """Read a PCD or PLY file into a `Scan`.

    PCD: points as stored, ``origin`` = ``VIEWPOINT`` translation (see the module docstring);
    ``apply_viewpoint=True`` maps points through the full viewpoint pose instead. PLY has no
    viewpoint: origin (0, 0, 0). NaN/Inf points are kept (organised clouds stay organised,
    ``organized_shape`` = (HEIGHT, WIDTH)) and counted by `Scan.n_invalid`. ``max_range``
    turns points farther than that from the origin into NaN rows. ``stamp`` defaults to one
    parsed from the file name, if any."""
    p = Path(path)
    suffix = p.suffix.lower()
    if suffix not in CLOUD_SUFFIXES:
        if not p.exists():
            raise CloudFormatError(f"{p}: no such file")
        raise CloudFormatError(
            f"{p}: unknown point cloud suffix {p.suffix!r} (expected .pcd or .ply)"
        )
    origin = np.zeros(3, dtype=np.float64)
    organized: tuple[int, int] | None = None
    if suffix == ".pcd":
        header = read_pcd_header(p)
        expected = header.points
        origin = np.asarray(header.viewpoint_translation, dtype=np.float64)
        if header.is_organized:
            organized = (header.height, header.width)
    else:
        _require_file(p)
        expected = _read_ply_vertex_count(p)
    pts, colors = _read_o3d_cloud(p)
    if pts.shape[0] != expected:
        raise CloudFormatError(
            f"{p}: corrupt or unsupported file: read {pts.shape[0]} points, header says {expected}"
        )
    if suffix == ".pcd" and apply_viewpoint:
        pts = _transform(pts, header.viewpoint_matrix())
    pts = _limit_range(pts, origin, max_range)
    return Scan(
        points=pts,
        origin=origin,
        stamp=stamp if stamp is not None else stamp_from_filename(p),
        source=str(p),
        colors=colors,
        organized_shape=organized,
    )


# --------------------------------------------------------------------------------------------
# Images


#: Most pixels an image file may declare (8192 x 4096): checked in the header before the
#: decoder allocates anything, so a few bytes claiming 100000 x 100000 cannot take 20 GB.
MAX_IMAGE_PIXELS = 1 << 25

_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def _check_png_header(p: Path) -> None:
    """Refuse a PNG whose IHDR declares no pixels or more than `MAX_IMAGE_PIXELS`
    (files that are not PNG are left to the decoder)."""
    with p.open("rb") as f:
        head = f.read(33)  # signature, IHDR length + type, width, height, depth, colour type
    if not head.startswith(_PNG_SIGNATURE):
        return
    if len(head) < 24 or head[12:16] != b"IHDR":
        raise CloudFormatError(f"{p}: truncated or corrupt PNG (no IHDR chunk first)")
    width, height = struct.unpack(">II", head[16:24])
    if width == 0 or height == 0 or width * height > MAX_IMAGE_PIXELS:
        raise CloudFormatError(
            f"{p}: PNG declares {width} x {height} pixels (must be non-zero, at most "
            f"{MAX_IMAGE_PIXELS} pixels)"
        )


def _read_image(path: PathLike) -> npt.NDArray[Any]:
    p = Path(path)
    _require_file(p)
    _check_png_header(p)
    o3d = _o3d()
    try:
        with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
            img = o3d.t.io.read_image(str(p))
    except RuntimeError as e:
        raise _o3d_error(p, e) from None
    if img.is_empty():
        raise CloudFormatError(f"{p}: not a readable PNG/JPEG image")
    arr: npt.NDArray[Any] = np.asarray(img.as_tensor().numpy())
    return arr


def read_depth_png(path: PathLike, depth_scale: float | None = None) -> U16:
    """A single-channel 16-bit depth PNG as a (H, W) uint16 array in raw units (0 = no
    return). Values are not scaled: ``depth_scale`` (units per metre) is only checked for
    being positive; it travels with the image in `DepthFrame`. 8-bit, colour or
    multi-channel images raise `CloudFormatError`."""
    if depth_scale is not None and not depth_scale > 0:
        raise ValueError(f"depth_scale must be positive, got {depth_scale}")
    p = Path(path)
    if p.suffix.lower() not in DEPTH_SUFFIXES:
        raise CloudFormatError(f"{p}: depth images must be 16-bit PNG, got suffix {p.suffix!r}")
    arr = _read_image(p)
    if arr.ndim == 3 and arr.shape[2] == 1:
        arr = arr[..., 0]
    if arr.ndim != 2:
        raise CloudFormatError(
            f"{p}: depth PNG must have one channel, it has {arr.shape[2]} ({arr.dtype})"
        )
    if arr.dtype != np.uint16:
        raise CloudFormatError(
            f"{p}: depth PNG must be 16-bit (uint16), it is {arr.dtype} - an 8-bit image "
            "cannot hold metric depth"
        )
    out: U16 = np.ascontiguousarray(arr)
    return out


def read_color_png(path: PathLike) -> U8:
    """An 8-bit colour PNG/JPEG as (H, W, 3) uint8 RGB (grey is replicated, alpha dropped)."""
    p = Path(path)
    arr = _read_image(p)
    if arr.dtype != np.uint8:
        raise CloudFormatError(f"{p}: colour image must be 8-bit, it is {arr.dtype}")
    if arr.ndim == 2:
        arr = arr[..., None]
    if arr.shape[2] == 1:
        arr = np.repeat(arr, 3, axis=2)
    out: U8 = np.ascontiguousarray(arr[..., :3])
    return out


# --------------------------------------------------------------------------------------------
# Intrinsics

# TUM RGB-D benchmark, "Intrinsic Camera Calibration of the Kinect" (640x480). The depth images
# of the benchmark are registered to the colour camera, so the colour intrinsics apply.
TUM_INTRINSICS: dict[str, Intrinsics] = {
    "fr1": Intrinsics(width=640, height=480, fx=517.3, fy=516.5, cx=318.6, cy=255.3),
    "fr2": Intrinsics(width=640, height=480, fx=520.9, fy=521.0, cx=325.1, cy=249.7),
    "fr3": Intrinsics(width=640, height=480, fx=535.4, fy=539.2, cx=320.1, cy=247.6),
    "ros_default": Intrinsics(width=640, height=480, fx=525.0, fy=525.0, cx=319.5, cy=239.5),
}
_TUM_ALIASES = {
    "freiburg1": "fr1",
    "freiburg2": "fr2",
    "freiburg3": "fr3",
    "default": "ros_default",
    "ros": "ros_default",
    "kinect": "ros_default",
}


def tum_intrinsics(name: str) -> Intrinsics:
    """A TUM preset by name: ``fr1``/``fr2``/``fr3`` (or ``freiburg1``...), ``ros_default``
    (alias ``default``, ``ros``, ``kinect``: fx = fy = 525, cx = 319.5, cy = 239.5)."""
    key = name.strip().lower()
    key = _TUM_ALIASES.get(key, key)
    try:
        return TUM_INTRINSICS[key]
    except KeyError:
        known = sorted({*TUM_INTRINSICS, *_TUM_ALIASES})
        raise ValueError(f"unknown intrinsics preset {name!r}; known: {', '.join(known)}") from None


def read_intrinsics_xml(
    path: PathLike, *, width: int = 640, height: int = 480, section: str = "depth"
) -> Intrinsics:
    """Intrinsics from a PCL grabber calibration XML (``<rgb>``/``<depth>`` blocks with
    ``focal_length_x/y`` and ``principal_point_x/y``; two top-level elements, so not strictly
    well-formed XML). The file has no image size: pass ``width``/``height``."""
    p = Path(path)
    _require_file(p)
    text = p.read_text(encoding="utf-8", errors="replace")
    text = re.sub(r"<\?xml[^>]*\?>", "", text, count=1)
    try:
        root = ET.fromstring(f"<calibration>{text}</calibration>")
    except ET.ParseError as e:
        raise CloudFormatError(f"{p}: not a PCL intrinsics XML ({e})") from e
    node = root.find(section)
    if node is None:
        raise CloudFormatError(f"{p}: no <{section}> block")

    def num(tag: str) -> float:
        el = node.find(tag)
        if el is None or el.text is None:
            raise CloudFormatError(f"{p}: <{section}> has no <{tag}>")
        try:
            value = float(el.text)
        except ValueError as e:
            raise CloudFormatError(f"{p}: <{section}><{tag}> is not a number") from e
        if not math.isfinite(value):
            raise CloudFormatError(f"{p}: <{section}><{tag}> is {value}, not a finite number")
        return value

    fx, fy = num("focal_length_x"), num("focal_length_y")
    cx, cy = num("principal_point_x"), num("principal_point_y")
    return _intrinsics(p, width, height, fx, fy, cx, cy)


def _intrinsics(p: Path, width: int, height: int, fx: float, fy: float, cx: float, cy: float
                ) -> Intrinsics:
    try:
        return Intrinsics(width=width, height=height, fx=fx, fy=fy, cx=cx, cy=cy)
    except ValueError as e:  # pydantic's ValidationError: a focal length <= 0
        text = " ".join(str(e).split())
        raise CloudFormatError(f"{p}: not valid intrinsics: {text[:300]}") from None


def read_intrinsics_matrix(path: PathLike, *, width: int, height: int) -> Intrinsics:
    """Intrinsics from a text file holding a 3x3 camera matrix (3DMatch's
    ``camera-intrinsics.txt``)."""
    p = Path(path)
    _require_file(p)
    try:
        k = np.loadtxt(p, dtype=np.float64, ndmin=2)
    except ValueError as e:
        raise CloudFormatError(f"{p}: not a 3x3 matrix ({e})") from e
    if k.shape != (3, 3) or not np.all(np.isfinite(k)):
        raise CloudFormatError(f"{p}: expected a 3x3 camera matrix, got shape {k.shape}")
    return _intrinsics(p, width, height, float(k[0, 0]), float(k[1, 1]), float(k[0, 2]),
                       float(k[1, 2]))


IntrinsicsSpec: TypeAlias = Intrinsics | str | os.PathLike[str]


def resolve_intrinsics(spec: IntrinsicsSpec, width: int, height: int) -> Intrinsics:
    """An `Intrinsics`, a TUM preset name, or a path to a PCL XML / 3x3 text matrix, for an
    image of ``width`` x ``height`` (checked against presets and given objects)."""
    if isinstance(spec, Intrinsics):
        intr = spec
    else:
        s = os.fspath(spec)
        p = Path(s)
        if p.suffix.lower() == ".xml":
            intr = read_intrinsics_xml(p, width=width, height=height)
        elif p.suffix.lower() == ".txt":
            intr = read_intrinsics_matrix(p, width=width, height=height)
        else:
            intr = tum_intrinsics(s)
    if (intr.width, intr.height) != (width, height):
        raise ValueError(
            f"intrinsics are for {intr.width}x{intr.height} images, the depth image is "
            f"{width}x{height}"
        )
    return intr


# --------------------------------------------------------------------------------------------
# Depth frames


def read_depth_frame(
    path: PathLike,
    intrinsics: IntrinsicsSpec,
    *,
    depth_scale: float,
    camera_pose: npt.ArrayLike | None = None,
    stamp: float | None = None,
    color_path: PathLike | None = None,
) -> DepthFrame:
    """A single depth PNG as a `DepthFrame`; ``camera_pose`` (world-from-optical-frame 4x4)
    defaults to identity, ``stamp`` to one parsed from the file name."""
    depth = read_depth_png(path, depth_scale)
    intr = resolve_intrinsics(intrinsics, depth.shape[1], depth.shape[0])
    pose = np.eye(4) if camera_pose is None else np.asarray(camera_pose, dtype=np.float64)
    color = read_color_png(color_path) if color_path is not None else None
    return DepthFrame(
        depth=depth,
        intrinsics=intr,
        camera_pose=pose,
        depth_scale=depth_scale,
        stamp=stamp if stamp is not None else stamp_from_filename(path),
        color=color,
        source=str(path),
    )


def depth_frame_to_scan(frame: DepthFrame, max_range: float | None = None) -> Scan:
    """Back-project a depth frame into the world: organised (H*W, 3) float32 points (NaN where
    there is no depth, or beyond ``max_range`` metres from the camera), origin = camera
    position (translation of ``camera_pose``)."""
    cam = depth_to_points(frame.depth, frame.intrinsics, frame.depth_scale)
    cam = _limit_range(cam, np.zeros(3), max_range)
    pts = _transform(cam, frame.camera_pose)
    colors = frame.color.reshape(-1, 3) if frame.color is not None else None
    return Scan(
        points=pts,
        origin=frame.camera_pose[:3, 3].copy(),
        stamp=frame.stamp,
        source=frame.source,
        colors=colors,
        organized_shape=(frame.intrinsics.height, frame.intrinsics.width),
    )


# --------------------------------------------------------------------------------------------
# TUM RGB-D


def read_tum_list(path: PathLike) -> tuple[F64, list[str]]:
    """A TUM ``rgb.txt``/``depth.txt``: ``timestamp filename`` lines, ``#`` comments."""
    p = Path(path)
    _require_file(p)
    stamps: list[float] = []
    names: list[str] = []
    try:
        text = p.read_text(encoding="utf-8")
    except UnicodeDecodeError as e:
        raise CloudFormatError(f"{p}: not a text file (byte {e.start} is not UTF-8)") from None
    for lineno, line in enumerate(text.splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.replace(",", " ").split()
        if len(parts) < 2:
            raise CloudFormatError(f"{p}:{lineno}: expected 'timestamp filename', got {line!r}")
        try:
            stamps.append(float(parts[0]))
        except ValueError as e:
            raise CloudFormatError(f"{p}:{lineno}: bad timestamp {parts[0][:40]!r}") from e
        if not math.isfinite(stamps[-1]):
            raise CloudFormatError(f"{p}:{lineno}: timestamp {parts[0][:40]!r} is not finite")
        names.append(parts[1])
    return np.asarray(stamps, dtype=np.float64), names


def read_tum_trajectory(path: PathLike) -> tuple[F64, F64, F64]:
    """A TUM trajectory (``timestamp tx ty tz qx qy qz qw`` lines): stamps (N,),
    translations (N, 3), quaternions (N, 4) in xyzw order. Rows with non-finite values are
    dropped."""
    p = Path(path)
    _require_file(p)
    try:
        a = np.loadtxt(p, dtype=np.float64, comments="#", ndmin=2, delimiter=None)
    except ValueError as e:
        raise CloudFormatError(f"{p}: not a TUM trajectory ({e})") from e
    if a.size == 0:
        raise CloudFormatError(f"{p}: trajectory has no poses")
    if a.shape[1] != 8:
        raise CloudFormatError(
            f"{p}: trajectory lines need 8 values (timestamp tx ty tz qx qy qz qw), got "
            f"{a.shape[1]}"
        )
    a = a[np.all(np.isfinite(a), axis=1)]
    return a[:, 0].copy(), a[:, 1:4].copy(), a[:, 4:8].copy()


_FREIBURG = re.compile(r"freiburg([123])|(?<![a-z0-9])fr([123])(?![0-9])", re.IGNORECASE)


def _guess_tum_preset(root: Path) -> str:
    m = _FREIBURG.search(root.resolve().name)
    if m is None:
        return "ros_default"
    return f"fr{m.group(1) or m.group(2)}"


def _nearest(
    stamps: F64, queries: F64, max_difference: float
) -> tuple[npt.NDArray[np.intp], npt.NDArray[np.bool_]]:
    """Index of the nearest of (unsorted) ``stamps`` for each query, and whether it is within
    ``max_difference``."""
    if stamps.size == 0:
        return np.zeros(queries.shape, dtype=np.intp), np.zeros(queries.shape, dtype=bool)
    order = np.argsort(stamps, kind="stable")
    t = stamps[order]
    hi = np.clip(np.searchsorted(t, queries), 0, t.size - 1)
    lo = np.clip(hi - 1, 0, t.size - 1)
    pick = np.where(np.abs(t[lo] - queries) <= np.abs(t[hi] - queries), lo, hi)
    ok = np.abs(t[pick] - queries) <= max_difference
    idx: npt.NDArray[np.intp] = order[pick]
    return idx, ok


class TumRgbdSequence:
    """A TUM RGB-D sequence folder (``depth.txt``, ``groundtruth.txt``, optional
    ``rgb.txt``) as a sized iterable of `DepthFrame`s in depth-stamp order.

    Each depth frame gets the ground-truth pose at its stamp (`interpolate_poses`, tolerance
    ``max_difference``); frames without one are skipped (``n_skipped``). ``intrinsics`` is an
    `Intrinsics`, a preset name (`tum_intrinsics`), a path, or ``"auto"``: the Freiburg preset
    named in the folder name (``rgbd_dataset_freiburg2_...``), else ``ros_default``.
    ``trajectory`` replaces ``groundtruth.txt`` (any TUM-format trajectory, e.g. from SLAM).
    ``load_color`` attaches the nearest ``rgb.txt`` image within ``max_difference``."""

    def __init__(
        self,
        root: PathLike,
        *,
        intrinsics: IntrinsicsSpec = "auto",
        depth_scale: float = TUM_DEPTH_SCALE,
        max_difference: float = TUM_MAX_DIFFERENCE,
        trajectory: PathLike | None = None,
        load_color: bool = False,
        stride: int = 1,
    ) -> None:
        self.root = Path(root)
        if not (self.root / "depth.txt").is_file():
            raise CloudFormatError(f"{self.root}: not a TUM RGB-D folder (no depth.txt)")
        traj = Path(trajectory) if trajectory is not None else self.root / "groundtruth.txt"
        if not traj.is_file():
            raise CloudFormatError(
                f"{self.root}: no {traj.name}: a TUM sequence needs poses to be mapped"
            )
        if stride < 1:
            raise ValueError(f"stride must be >= 1, got {stride}")
        if isinstance(intrinsics, str) and intrinsics == "auto":
            intrinsics = _guess_tum_preset(self.root)
        self.intrinsics_spec: IntrinsicsSpec = intrinsics
        self.depth_scale = float(depth_scale)
        stamps, names = read_tum_list(self.root / "depth.txt")
        order = np.argsort(stamps, kind="stable")
        stamps = stamps[order]
        names = [names[i] for i in order]
        gt_t, gt_trans, gt_quat = read_tum_trajectory(traj)
        poses, valid = interpolate_poses(stamps, gt_t, gt_trans, gt_quat, max_difference)
        keep = np.flatnonzero(valid)[::stride]
        self.n_skipped = int(np.count_nonzero(~valid))
        self.stamps: F64 = stamps[keep]
        self.poses: F64 = poses[keep]
        self.depth_files: list[Path] = [self.root / names[i] for i in keep]
        self.color_files: list[Path | None] = [None] * len(keep)
        if load_color:
            rgb_list = self.root / "rgb.txt"
            if not rgb_list.is_file():
                raise CloudFormatError(f"{self.root}: load_color needs rgb.txt")
            c_t, c_names = read_tum_list(rgb_list)
            j, ok = _nearest(c_t, self.stamps, max_difference)
            self.color_files = [
                self.root / c_names[jj] if o else None
                for jj, o in zip(j.tolist(), ok.tolist(), strict=True)
            ]

    def __len__(self) -> int:
        return len(self.depth_files)

    def __iter__(self) -> Iterator[DepthFrame]:
        intr: Intrinsics | None = None
        for k, path in enumerate(self.depth_files):
            depth = read_depth_png(path, self.depth_scale)
            if intr is None or (intr.height, intr.width) != depth.shape:
                intr = resolve_intrinsics(self.intrinsics_spec, depth.shape[1], depth.shape[0])
            cpath = self.color_files[k]
            color = read_color_png(cpath) if cpath is not None else None
            if color is not None and color.shape[:2] != depth.shape:
                color = None
            yield DepthFrame(
                depth=depth,
                intrinsics=intr,
                camera_pose=self.poses[k],
                depth_scale=self.depth_scale,
                stamp=float(self.stamps[k]),
                color=color,
                source=str(path),
            )


# --------------------------------------------------------------------------------------------
# 3DMatch


_FRAME_DEPTH = re.compile(r"^frame-(\d+)\.depth\.png$")


class ThreeDMatchSequence:
    """A 3DMatch RGB-D folder (``camera-intrinsics.txt`` and ``seq-XX/frame-NNNNNN.depth.png``
    + ``.pose.txt`` camera-to-world 4x4, depth in mm) as a sized iterable of `DepthFrame`s,
    sequences and frames in name order. ``root`` may also be one ``seq-XX`` folder whose parent
    holds the intrinsics. Frames whose pose file is missing or not a finite rigid transform
    (3DMatch marks lost tracking with ``-inf``) are skipped (``n_skipped`` after iterating);
    `len` counts depth images, so it is an upper bound. Stamps are None."""

    def __init__(
        self,
        root: PathLike,
        *,
        intrinsics: IntrinsicsSpec | None = None,
        depth_scale: float = THREEDMATCH_DEPTH_SCALE,
        load_color: bool = False,
        stride: int = 1,
    ) -> None:
        root = Path(root)
        if (root / "camera-intrinsics.txt").is_file():
            self.root = root
            seqs = sorted(d for d in root.iterdir() if d.is_dir() and d.name.startswith("seq-"))
        elif (root.parent / "camera-intrinsics.txt").is_file() and root.name.startswith("seq-"):
            self.root = root.parent
            seqs = [root]
        else:
            raise CloudFormatError(f"{root}: not a 3DMatch folder (no camera-intrinsics.txt)")
        if stride < 1:
            raise ValueError(f"stride must be >= 1, got {stride}")
        self.intrinsics_spec: IntrinsicsSpec = (
            intrinsics if intrinsics is not None else self.root / "camera-intrinsics.txt"
        )
        self.depth_scale = float(depth_scale)
        self.load_color = load_color
        files: list[Path] = []
        for s in seqs:
            frames = [f for f in s.iterdir() if _FRAME_DEPTH.match(f.name)]
            frames.sort(key=lambda f: int(_FRAME_DEPTH.match(f.name).group(1)))  # type: ignore[union-attr]
            files.extend(frames)
        if not files:
            raise CloudFormatError(f"{root}: 3DMatch folder has no seq-*/frame-*.depth.png")
        self.depth_files: list[Path] = files[::stride]
        self.n_skipped = 0

    def __len__(self) -> int:
        return len(self.depth_files)

    def _pose(self, depth_path: Path) -> F64 | None:
        p = depth_path.with_name(depth_path.name.replace(".depth.png", ".pose.txt"))
        if not p.is_file():
            return None
        try:
            pose = np.loadtxt(p, dtype=np.float64, ndmin=2)
            _check_pose(pose, str(p))
        except ValueError:
            return None
        return pose

    def __iter__(self) -> Iterator[DepthFrame]:
        self.n_skipped = 0
        intr: Intrinsics | None = None
        for path in self.depth_files:
            pose = self._pose(path)
            if pose is None:
                self.n_skipped += 1
                continue
            depth = read_depth_png(path, self.depth_scale)
            if intr is None or (intr.height, intr.width) != depth.shape:
                intr = resolve_intrinsics(self.intrinsics_spec, depth.shape[1], depth.shape[0])
            color = None
            if self.load_color:
                cpath = path.with_name(path.name.replace(".depth.png", ".color.png"))
                if cpath.is_file():
                    color = read_color_png(cpath)
                    if color.shape[:2] != depth.shape:
                        color = None
            yield DepthFrame(
                depth=depth,
                intrinsics=intr,
                camera_pose=pose,
                depth_scale=self.depth_scale,
                stamp=None,
                color=color,
                source=str(path),
            )


# --------------------------------------------------------------------------------------------
# Mixed inputs for `octodiff map build`

InputKind: TypeAlias = Literal["cloud", "depth_png", "tum", "3dmatch", "cloud_dir"]


def detect_input_kind(path: PathLike) -> InputKind:
    """What an input path is: a PCD/PLY file (``cloud``), a depth PNG (``depth_png``), a TUM
    folder (has ``depth.txt``), a 3DMatch folder (``camera-intrinsics.txt`` in it, or in the
    parent of a ``seq-XX`` folder) or a folder of PCD/PLY files (``cloud_dir``)."""
    p = Path(path)
    if not p.exists():
        raise CloudFormatError(f"{p}: no such file or folder")
    if p.is_dir():
        if (p / "depth.txt").is_file():
            return "tum"
        if (p / "camera-intrinsics.txt").is_file() or (
            p.name.startswith("seq-") and (p.parent / "camera-intrinsics.txt").is_file()
        ):
            return "3dmatch"
        if any(f.suffix.lower() in CLOUD_SUFFIXES for f in p.iterdir() if f.is_file()):
            return "cloud_dir"
        raise CloudFormatError(
            f"{p}: folder is neither a TUM sequence (depth.txt), a 3DMatch folder "
            "(camera-intrinsics.txt) nor a folder of .pcd/.ply files"
        )
    suffix = p.suffix.lower()
    if suffix in CLOUD_SUFFIXES:
        return "cloud"
    if suffix in DEPTH_SUFFIXES:
        return "depth_png"
    raise CloudFormatError(
        f"{p}: unknown input suffix {p.suffix!r} (expected .pcd, .ply, .png or a folder)"
    )


@dataclass
class _Source:
    count: int
    scans: Callable[[], Iterator[Scan]]


@dataclass
class ScanStream(Iterator[Scan]):
    """An iterator of `Scan`s with a length estimate (``len()``, ``total``) for progress bars.
    Some depth frames may turn out to have no pose, so fewer scans can come than `total`."""

    sources: list[_Source] = field(repr=False)
    total: int = 0
    produced: int = 0
    _it: Iterator[Scan] | None = field(default=None, init=False, repr=False)

    def __post_init__(self) -> None:
        self.total = sum(s.count for s in self.sources)

    def _chain(self) -> Iterator[Scan]:
        for s in self.sources:
            yield from s.scans()

    def __len__(self) -> int:
        return self.total

    def __length_hint__(self) -> int:
        return max(self.total - self.produced, 0)

    def __iter__(self) -> ScanStream:
        return self

    def __next__(self) -> Scan:
        if self._it is None:
            self._it = self._chain()
        scan = next(self._it)
        self.produced += 1
        return scan


def _frames_to_scans(frames: Iterable[DepthFrame], max_range: float | None) -> Iterator[Scan]:
    for fr in frames:
        yield depth_frame_to_scan(fr, max_range)


def open_inputs(
    paths: Sequence[PathLike],
    *,
    intrinsics: IntrinsicsSpec | None = None,
    depth_scale: float | None = None,
    camera_pose: npt.ArrayLike | None = None,
    max_range: float | None = None,
    apply_viewpoint: bool = False,
    load_color: bool = False,
    stride: int = 1,
) -> ScanStream:
    """Scans from a list of inputs, in order (see `detect_input_kind`). All paths are checked
    up front, so a typo fails before any work is done; files are read lazily.

    ``intrinsics``: for depth PNGs (required) and to override TUM/3DMatch intrinsics; an
    `Intrinsics`, a TUM preset name or a path to a PCL XML / 3x3 text matrix. ``depth_scale``
    (units per metre): required for depth PNGs, overrides TUM (5000) / 3DMatch (1000).
    ``camera_pose``: world-from-camera 4x4 for depth PNGs (default identity). ``max_range``:
    farther points become NaN rows. ``stride``: every n-th frame of a sequence or cloud
    folder. ``apply_viewpoint``: see `read_cloud`."""
    if stride < 1:
        raise ValueError(f"stride must be >= 1, got {stride}")
    if not paths:
        raise ValueError("no inputs given")
    sources: list[_Source] = []
    for raw in paths:
        p = Path(raw)
        kind = detect_input_kind(p)
        if kind == "cloud":
            sources.append(_Source(1, _cloud_scans([p], apply_viewpoint, max_range)))
        elif kind == "cloud_dir":
            files = sorted(f for f in p.iterdir() if f.suffix.lower() in CLOUD_SUFFIXES)
            files = files[::stride]
            sources.append(_Source(len(files), _cloud_scans(files, apply_viewpoint, max_range)))
        elif kind == "depth_png":
            if intrinsics is None:
                raise ValueError(f"{p}: a depth PNG needs intrinsics (preset name, file or object)")
            if depth_scale is None:
                raise ValueError(
                    f"{p}: a depth PNG needs depth_scale (units per metre: 1000 for mm, "
                    "5000 for TUM)"
                )
            sources.append(
                _Source(1, _png_scans(p, intrinsics, depth_scale, camera_pose, max_range))
            )
        elif kind == "tum":
            tum = TumRgbdSequence(
                p,
                intrinsics=intrinsics if intrinsics is not None else "auto",
                depth_scale=depth_scale if depth_scale is not None else TUM_DEPTH_SCALE,
                load_color=load_color,
                stride=stride,
            )
            sources.append(_Source(len(tum), _seq_scans(tum, max_range)))
        else:
            tdm = ThreeDMatchSequence(
                p,
                intrinsics=intrinsics,
                depth_scale=depth_scale if depth_scale is not None else THREEDMATCH_DEPTH_SCALE,
                load_color=load_color,
                stride=stride,
            )
            sources.append(_Source(len(tdm), _seq_scans(tdm, max_range)))
    return ScanStream(sources)


def _cloud_scans(
    files: list[Path], apply_viewpoint: bool, max_range: float | None
) -> Callable[[], Iterator[Scan]]:
    def gen() -> Iterator[Scan]:
        for f in files:
            yield read_cloud(f, apply_viewpoint=apply_viewpoint, max_range=max_range)

    return gen


def _png_scans(
    p: Path,
    intrinsics: IntrinsicsSpec,
    depth_scale: float,
    camera_pose: npt.ArrayLike | None,
    max_range: float | None,
) -> Callable[[], Iterator[Scan]]:
    def gen() -> Iterator[Scan]:
        frame = read_depth_frame(p, intrinsics, depth_scale=depth_scale, camera_pose=camera_pose)
        yield depth_frame_to_scan(frame, max_range)

    return gen


def _seq_scans(seq: Iterable[DepthFrame], max_range: float | None) -> Callable[[], Iterator[Scan]]:
    def gen() -> Iterator[Scan]:
        return _frames_to_scans(seq, max_range)

    return gen
