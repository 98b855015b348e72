"""Real data sets on disk as feeds: TUM RGB-D and 3DMatch sequences and PCD/PLY sequences
become the same wire messages a live camera sends (TFMessage + DepthImage, or PointCloud), so
they can be recorded to MCAP and replayed like any other feed.

A posed RGB-D frame becomes a ``TFMessage`` with the data set's world -> camera pose (edge
``world`` -> ``camera``, the optical frame) and a ``DepthImage`` in the ``camera`` frame; a
point cloud file becomes a ``PointCloud`` in the ``world`` frame with its sensor origin.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence
from pathlib import Path

import numpy as np

from octodiff.common import keys as K
from octodiff.common.cloud_io import (
    IntrinsicsSpec,
    ThreeDMatchSequence,
    TumRgbdSequence,
    detect_input_kind,
    open_inputs,
)
from octodiff.common.codec import Message
from octodiff.common.frames import Transform
from octodiff.common.messages import DepthImage, PointCloud, TFMessage

WORLD = "world"
CAMERA = "camera"

Feed = Iterator[tuple[str, Message, int]]  # (key, message, stamp in ns)


def _ns(stamp: float) -> int:
    return int(round(stamp * 1e9))


def dataset_feed(
    path: str | Path,
    fleet: str,
    robot: str,
    *,
    intrinsics: IntrinsicsSpec | None = None,
    depth_scale: float | None = None,
    stride: int = 1,
    period: float = 1.0 / 30.0,
) -> Feed:
    """Wire messages of one data set, in time order. Frames without a time stamp (plain
    PCD files) are spaced ``period`` seconds apart."""
    p = Path(path)
    rk = K.RobotKeys(fleet, robot)
    kind = detect_input_kind(p)
    if kind in ("tum", "3dmatch"):
        seq = (
            TumRgbdSequence(p, intrinsics=intrinsics if intrinsics is not None else "auto",
                            depth_scale=depth_scale or 5000.0, stride=stride)
            if kind == "tum"
            else ThreeDMatchSequence(p, intrinsics=intrinsics, depth_scale=depth_scale or 1000.0,
                                     stride=stride)
        )  # fmt: skip
        for i, fr in enumerate(seq):
            stamp = float(fr.stamp) if fr.stamp is not None else i * period
            ns = _ns(stamp)
            tf = Transform.from_matrix(WORLD, CAMERA, stamp, fr.camera_pose)
            yield rk.tf, TFMessage(transforms=(tf,)), ns
            yield rk.depth, DepthImage(stamp=stamp, frame_id=CAMERA, depth=fr.depth,
                                       depth_scale=fr.depth_scale,
                                       intrinsics=fr.intrinsics), ns
        return
    stream = open_inputs([p], intrinsics=intrinsics, depth_scale=depth_scale, stride=stride)
    last = -np.inf
    for i, scan in enumerate(stream):
        stamp = float(scan.stamp) if scan.stamp is not None else i * period
        stamp = max(stamp, last + 1e-6)  # keep time strictly increasing
        last = stamp
        yield rk.cloud, PointCloud(stamp=stamp, frame_id=WORLD,
                                   points=np.ascontiguousarray(scan.points, dtype=np.float32),
                                   colors=scan.colors,
                                   sensor_origin=tuple(float(x) for x in scan.origin)), _ns(stamp)


def record_dataset(
    paths: Sequence[str | Path],
    writer: object,
    fleet: str,
    robot: str,
    *,
    on_message: Callable[[str], None] | None = None,
    **kwargs: object,
) -> int:
    """Write the feeds of ``paths`` (one after the other) to a `RecordingWriter`; returns the
    number of messages written."""
    n = 0
    write = writer.write  # type: ignore[attr-defined]
    for path in paths:
        for key, msg, ns in dataset_feed(path, fleet, robot, **kwargs):  # type: ignore[arg-type]
            write(key, msg, ns)
            n += 1
            if on_message is not None:
                on_message(key)
    return n
