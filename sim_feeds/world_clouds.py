"""A feed's frames as point clouds in the world frame, offline: what `octodiff merge` fuses and
`octodiff calibrate check` measures.

Two kinds of feed:

* :class:`RecordingFeed`: one robot's ``camera/depth`` (with ``camera/color`` at the same
  stamp, if recorded) and ``cloud`` messages in an MCAP recording, posed by the recording's
  own ``tf``. The whole ``tf`` history is read first (a recording is finite, so a frame never
  waits for a transform that comes later). A calibration file's edge (``ee -> camera``)
  replaces the recorded one, to see a sweep as the new calibration would place it.
* :class:`DatasetFeed`: data sets on disk (TUM / 3DMatch sequences, PCD / PLY files or folders,
  depth PNGs), placed by :func:`~octodiff.common.cloud_io.open_inputs` (their own poses).

Both give :class:`WorldCloud` frames (finite points only), a chosen subset of them
(:func:`select_frames`: every n-th, at most m spread evenly), each depth image thinned to every
``pixel_stride``-th pixel in each direction.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import numpy.typing as npt

from octodiff.common import keys as K
from octodiff.common.camera import Intrinsics, depth_to_points, transform_points
from octodiff.common.cloud_io import IntrinsicsSpec, open_inputs
from octodiff.common.codec import DecodeError, decode
from octodiff.common.frames import FrameTree, FrameTreeError, Transform
from octodiff.common.messages import ColorImage, DepthImage, PointCloud, TFMessage
from octodiff.sim_feeds.recording import RecordedMessage, RecordingReader

__all__ = ["DatasetFeed", "FeedError", "RecordingFeed", "WorldCloud", "open_feed",
           "select_frames"]

F32 = npt.NDArray[np.float32]
F64 = npt.NDArray[np.float64]
U8 = npt.NDArray[np.uint8]

SENSOR_TOPICS = ("camera/depth", "cloud")


class FeedError(ValueError):
    """A feed that cannot be read or posed (the message says why)."""


@dataclass(frozen=True, eq=False)
class WorldCloud:
    """Frame ``index`` of a feed: finite ``points`` (N, 3) in the world frame, ``colors``
    (N, 3) RGB if known, the sensor ``origin`` and ``pose`` (world-from-sensor)."""

    index: int
    stamp: float
    points: F32
    colors: U8 | None
    origin: F64
    pose: F64 = field(repr=False)
    frame_id: str = ""  # the sensor's frame (recordings; "" for data sets)


def select_frames(count: int, stride: int = 1, max_frames: int | None = None) -> list[int]:
    """Every ``stride``-th of ``count`` frames, then at most ``max_frames`` of those, spread
    evenly (first and last kept)."""
    if stride < 1:
        raise FeedError(f"frame stride must be >= 1, got {stride}")
    if max_frames is not None and max_frames < 1:
        raise FeedError(f"max frames must be >= 1, got {max_frames}")
    idx = list(range(0, count, stride))
    if max_frames is not None and len(idx) > max_frames:
        pick = np.unique(np.rint(np.linspace(0, len(idx) - 1, max_frames)).astype(int))
        idx = [idx[i] for i in pick]
    return idx


def _thin_depth(depth: npt.NDArray[np.uint16], k: Intrinsics, s: int
                ) -> tuple[npt.NDArray[np.uint16], Intrinsics]:
    if s == 1:
        return depth, k
    d = np.ascontiguousarray(depth[::s, ::s])
    return d, Intrinsics(width=d.shape[1], height=d.shape[0], fx=k.fx / s, fy=k.fy / s,
                         cx=k.cx / s, cy=k.cy / s)


def _rgb(img: ColorImage) -> U8:
    a = img.image
    if img.encoding in ("bgr8", "bgra8"):
        return np.ascontiguousarray(a[..., 2::-1])
    if img.encoding == "mono8":
        return np.repeat(a, 3, axis=2)
    return np.ascontiguousarray(a[..., :3])


def _in_range(points: F32, origin: F64, max_range: float | None) -> npt.NDArray[np.bool_]:
    ok: npt.NDArray[np.bool_] = np.isfinite(points).all(axis=1)
    if max_range is not None:
        d = np.linalg.norm(points - origin.astype(np.float32), axis=1)
        ok = ok & np.less_equal(d, max_range)
    return ok


class RecordingFeed:
    """The sensor frames of one robot in an MCAP recording, posed by its ``tf`` (see the
    module doc). ``robot`` must be given when the recording holds several robots' sensors;
    ``calibration`` (a static ``parent -> child`` edge) replaces that recorded edge."""

    def __init__(self, path: str | Path, *, robot: str | None = None,
                 world_frame: str = "world", calibration: Transform | None = None) -> None:
        self.path = Path(path)
        self.world_frame = world_frame
        self.calibration = calibration
        if not self.path.is_file():
            raise FeedError(f"{self.path}: no such recording")
        try:
            self._reader = RecordingReader(self.path)
        except Exception as e:  # the mcap library raises its own types for non-MCAP files
            raise FeedError(f"{self.path}: not a readable MCAP recording ({e})") from None
        keys = self._reader.keys()
        sensors: dict[str, list[str]] = {}
        for k in keys:
            try:
                pk = K.parse_key(k)
            except K.KeyNameError:
                continue
            if pk.robot is not None and pk.topic in SENSOR_TOPICS:
                sensors.setdefault(pk.robot, []).append(k)
        if not sensors:
            self.close()
            raise FeedError(f"{self.path}: no camera/depth or cloud messages (keys: "
                            f"{', '.join(keys) or 'none'})")
        if robot is None:
            if len(sensors) > 1:
                self.close()
                raise FeedError(f"{self.path} holds several robots' sensors "
                                f"({', '.join(sorted(sensors))}): choose one")
            robot = next(iter(sensors))
        if robot not in sensors:
            self.close()
            raise FeedError(f"{self.path}: no sensor messages of robot {robot!r} (robots: "
                            f"{', '.join(sorted(sensors))})")
        self.robot = robot
        self.sensor_keys = sorted(sensors[robot])
        some = K.parse_key(self.sensor_keys[0])
        rk = K.RobotKeys(some.fleet, robot)
        self._color_key = rk.color if rk.color in keys else None
        self._tf_key = rk.tf if rk.tf in keys else None
        self.count = sum(self._reader.count(k) for k in self.sensor_keys)
        self.tree = self._load_tree()

    def _load_tree(self) -> FrameTree:
        # the whole recording's transforms: cache longer than the recording
        tree = FrameTree(cache_time=self._reader.duration + 3600.0, tolerance=0.05,
                         max_samples=10_000_000)
        cal = self.calibration
        if cal is not None:
            tree.set_static_transform(cal)
        if self._tf_key is None:
            return tree
        try:
            for _, _, msg in self._reader.decoded(self._tf_key, TFMessage):
                for t in msg.transforms:
                    if cal is not None and (t.parent, t.child) == (cal.parent, cal.child):
                        continue  # the calibration file's edge wins
                    tree.set_transform(t, static=msg.static)
        except (DecodeError, FrameTreeError) as e:
            self.close()
            raise FeedError(f"{self.path}: bad transform in {self._tf_key}: {e}") from None
        if cal is not None and not tree.can_transform(self.world_frame, cal.parent):
            known = ", ".join(sorted(tree.frames - {cal.parent, cal.child})) or "none"
            self.close()
            raise FeedError(f"the calibration's parent frame {cal.parent!r} is not connected to "
                            f"{self.world_frame!r} by the recording's tf (its frames: {known})")
        return tree

    def close(self) -> None:
        if hasattr(self, "_reader"):
            self._reader.close()

    def __enter__(self) -> RecordingFeed:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ---- poses -----------------------------------------------------------------------------

    def pose(self, frame_id: str, stamp: float) -> F64:
        """World-from-``frame_id`` at ``stamp``; :class:`FrameTreeError` if unknown."""
        if frame_id == self.world_frame:
            return np.eye(4)
        cal = self.calibration
        if cal is not None and frame_id != cal.child and cal.child not in self._ancestors(
                frame_id):
            raise FeedError(f"the calibration is for frame {cal.child!r}, but the sensor "
                            f"frame {frame_id!r} does not hang below it")
        out: F64 = self.tree.lookup(self.world_frame, frame_id, stamp)
        return out

    def _ancestors(self, frame: str) -> list[str]:
        out = []
        f: str | None = frame
        while f is not None and self.tree.has_frame(f):
            f = self.tree.parent_of(f)
            if f is not None:
                out.append(f)
        return out

    # ---- frames ----------------------------------------------------------------------------

    def _raw_sensor(self) -> Iterator[RecordedMessage]:
        for k in self.sensor_keys:
            yield from self._reader.messages(k)

    def depth_near(self, stamp: float, tolerance: float = 0.1) -> DepthImage:
        """The depth image whose stamp is nearest ``stamp`` (within ``tolerance`` s)."""
        best: RecordedMessage | None = None
        want = int(round(stamp * 1e9))
        for k in self.sensor_keys:
            if K.parse_key(k).topic != "camera/depth":
                continue
            for m in self._reader.messages(k):
                if best is None or abs(m.stamp_ns - want) < abs(best.stamp_ns - want):
                    best = m
        if best is None:
            raise FeedError(f"{self.path}: no depth images of robot {self.robot!r}")
        if abs(best.stamp_ns - want) > tolerance * 1e9:
            raise FeedError(f"{self.path}: no depth image within {tolerance:g} s of t={stamp:g} "
                            f"(nearest at t={best.stamp_ns / 1e9:.6f})")
        return decode(best.data, DepthImage)

    def frames(self, indices: Sequence[int], *, pixel_stride: int = 1,
               max_range: float | None = None, skipped: list[str] | None = None,
               ) -> Iterator[WorldCloud]:
        """The frames at ``indices`` (of the :attr:`count` sensor messages, in key then time
        order) in the world. Frames without a pose are left out; their reasons are appended
        to ``skipped``."""
        want = set(indices)
        colors = self._colors()
        for i, m in enumerate(self._raw_sensor()):
            if i not in want:
                continue
            try:
                msg = decode(m.data)
            except DecodeError as e:
                raise FeedError(f"{m.key} @ {m.stamp_ns} ns: {e.reason}") from None
            try:
                if isinstance(msg, DepthImage):
                    yield self._depth_cloud(i, msg, colors, m.stamp_ns, pixel_stride, max_range)
                elif isinstance(msg, PointCloud):
                    yield self._point_cloud(i, msg, pixel_stride, max_range)
            except FrameTreeError as e:
                if skipped is not None:
                    skipped.append(f"frame {i} (t={m.stamp_ns / 1e9:.3f}): {e}")

    def _colors(self) -> _ColorJoin | None:
        if self._color_key is None:
            return None
        return _ColorJoin(self._reader.messages(self._color_key))

    def _depth_cloud(self, i: int, msg: DepthImage, colors: _ColorJoin | None, stamp_ns: int,
                     stride: int, max_range: float | None) -> WorldCloud:
        pose = self.pose(msg.frame_id, msg.stamp)
        depth, k = _thin_depth(msg.depth, msg.intrinsics, stride)
        pts = depth_to_points(depth, k, msg.depth_scale)
        ok = _in_range(pts, np.zeros(3), max_range)
        rgb: U8 | None = None
        img = colors.at(stamp_ns) if colors is not None else None
        if img is not None and img.image.shape[:2] == msg.depth.shape:
            rgb = _rgb(img)[::stride, ::stride].reshape(-1, 3)[ok]
        return WorldCloud(i, msg.stamp, transform_points(pts[ok], pose), rgb,
                          pose[:3, 3].copy(), pose, msg.frame_id)

    def _point_cloud(self, i: int, msg: PointCloud, stride: int,
                     max_range: float | None) -> WorldCloud:
        pose = self.pose(msg.frame_id, msg.stamp)
        origin = np.asarray(msg.sensor_origin, dtype=np.float64)
        sel = slice(None, None, stride * stride)  # about as many points as a thinned image
        pts = msg.points[sel]
        ok = _in_range(pts, origin, max_range)
        rgb = msg.colors[sel][ok] if msg.colors is not None else None
        return WorldCloud(i, msg.stamp, transform_points(pts[ok], pose), rgb,
                          pose[:3, :3] @ origin + pose[:3, 3], pose, msg.frame_id)


class _ColorJoin:
    """Colour images looked up by stamp while the depth images are read in time order."""

    def __init__(self, messages: Iterator[RecordedMessage]) -> None:
        self._it = messages
        self._head: RecordedMessage | None = next(self._it, None)

    def at(self, stamp_ns: int) -> ColorImage | None:
        while self._head is not None and self._head.stamp_ns < stamp_ns:
            self._head = next(self._it, None)
        if self._head is None or self._head.stamp_ns != stamp_ns:
            return None
        try:
            return decode(self._head.data, ColorImage)
        except DecodeError:
            return None  # colour is optional: a bad image only loses the colour


class DatasetFeed:
    """Data sets on disk placed by their own poses (see
    :func:`~octodiff.common.cloud_io.open_inputs` for what is understood)."""

    def __init__(self, paths: Sequence[str | Path], *, intrinsics: IntrinsicsSpec | None = None,
                 depth_scale: float | None = None) -> None:
        self.paths = [Path(p) for p in paths]
        self._opts: dict[str, object] = {"intrinsics": intrinsics, "depth_scale": depth_scale}
        try:
            self.count = len(open_inputs(self.paths, **self._opts))  # type: ignore[arg-type]
        except (OSError, ValueError) as e:
            raise FeedError(str(e)) from None

    def __enter__(self) -> DatasetFeed:
        return self

    def __exit__(self, *exc: object) -> None:
        pass

    def close(self) -> None:
        pass

    def frames(self, indices: Sequence[int], *, pixel_stride: int = 1,
               max_range: float | None = None, skipped: list[str] | None = None,
               ) -> Iterator[WorldCloud]:
        want = set(indices)
        stream = open_inputs(self.paths, load_color=True, **self._opts)  # type: ignore[arg-type]
        try:
            for i, scan in enumerate(stream):
                if i not in want:
                    continue
                pts, rgb = scan.points, scan.colors
                if scan.organized_shape is not None and pixel_stride > 1:
                    h, w = scan.organized_shape
                    pts = pts.reshape(h, w, 3)[::pixel_stride, ::pixel_stride].reshape(-1, 3)
                    if rgb is not None:
                        rgb = rgb.reshape(h, w, 3)[::pixel_stride, ::pixel_stride].reshape(-1, 3)
                elif pixel_stride > 1:
                    pts = pts[:: pixel_stride * pixel_stride]
                    rgb = rgb[:: pixel_stride * pixel_stride] if rgb is not None else None
                ok = _in_range(pts, scan.origin, max_range)
                stamp = float(scan.stamp) if scan.stamp is not None else float(i)
                pose = np.eye(4)
                yield WorldCloud(i, stamp, np.ascontiguousarray(pts[ok]),
                                 rgb[ok] if rgb is not None else None, scan.origin, pose)
        except (OSError, ValueError) as e:
            raise FeedError(str(e)) from None


def open_feed(paths: Sequence[str | Path], *, robot: str | None = None,
              calibration: Transform | None = None, intrinsics: IntrinsicsSpec | None = None,
              depth_scale: float | None = None) -> RecordingFeed | DatasetFeed:
    """A recording (one ``.mcap`` path) or data sets on disk (anything else)."""
    ps = [Path(p) for p in paths]
    if not ps:
        raise FeedError("no feed given")
    mcap = [p for p in ps if p.suffix.lower() == ".mcap"]
    if mcap:
        if len(ps) != 1:
            raise FeedError("give one .mcap recording, or data set paths, not both or several")
        return RecordingFeed(ps[0], robot=robot, calibration=calibration)
    if calibration is not None:
        raise FeedError("a calibration applies to a recording with the arm's tf (.mcap); "
                        "data sets on disk carry their camera poses")
    if robot is not None:
        raise FeedError("--robot applies to a recording (.mcap)")
    return DatasetFeed(ps, intrinsics=intrinsics, depth_scale=depth_scale)
