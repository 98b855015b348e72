"""OctoMap itself (the ``octomap-python`` binding), as the reference our map must agree with.

Only tests and benchmarks use this; install it with ``pip install 'octodiff[dev]'``.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import numpy.typing as npt

from octodiff.common.leaves import LeafSet
from octodiff.common.octree_keys import KEY_OFFSET
from octodiff.common.sensor_model import SensorModel


def _octomap() -> Any:
    try:
        import octomap
    except ImportError as e:  # pragma: no cover - depends on the environment
        raise ImportError(
            "octomap-python is needed for the reference implementation: "
            "pip install 'octodiff[dev]'"
        ) from e
    return octomap


def new_tree(resolution: float, sensor_model: SensorModel | None = None) -> Any:
    """An ``octomap.OcTree`` with the given resolution and sensor model."""
    sm = sensor_model or SensorModel()
    tree = _octomap().OcTree(float(resolution))
    tree.setProbHit(sm.prob_hit)
    tree.setProbMiss(sm.prob_miss)
    tree.setClampingThresMin(sm.clamp_min)
    tree.setClampingThresMax(sm.clamp_max)
    tree.setOccupancyThres(sm.occupancy_threshold)
    return tree


def insert(
    tree: Any,
    points: npt.ArrayLike,
    origin: npt.ArrayLike,
    max_range: float = -1.0,
    discretize: bool = False,
) -> None:
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    pts = np.ascontiguousarray(pts[np.isfinite(pts).all(axis=1)])
    tree.insertPointCloud(
        pts, np.asarray(origin, dtype=np.float64), maxrange=float(max_range),
        discretize=discretize,
    )  # fmt: skip


def tree_leaves(tree: Any) -> LeafSet:
    """All leaves of an OctoMap tree (a Python loop over its iterator: for small trees)."""
    res = tree.getResolution()
    rows = [
        (*it.getCoordinate(), it.getSize(), it.getDepth(), it.getValue())
        for it in tree.begin_leafs()
    ]
    if not rows:
        return LeafSet.empty(res)
    a = np.asarray(rows, dtype=np.float64)
    keys = np.rint((a[:, :3] - a[:, 3:4] / 2) / res).astype(np.int64) + KEY_OFFSET
    return LeafSet(
        res, keys.astype(np.uint16), a[:, 4].astype(np.uint8), a[:, 5].astype(np.float32)
    ).sorted()
