"""Rigid registration of a target map to a model map (ICP on occupied cell centres).

A robot's map is built at the poses it *believes*: a hand-eye calibration error of a few mm
and a few tenths of a degree, or odometry drift, moves every surface of its map by one or two
cells against the model, and a cell-by-cell comparison then reports the whole scene's skin as
changed (a floor tilted by 0.4 deg is 1.4 cm off two metres away). `align_maps` estimates the
rigid transform ``model_from_target`` by point-to-plane ICP (open3d) between the occupied cell
centres of both maps around the search region; the static structure (floor, rack, unchanged
objects) dominates, and the changed objects are outliers beyond the correspondence distance.
Change detection then compares in the model's frame by looking the target up at the
transformed model cell centres (no map is resampled or rebuilt).

The estimate is only used when it is plausible: enough points on both sides, an inlier
fraction ``>= min_fitness`` and a correction within ``max_translation`` / ``max_rotation_deg``
(a larger one is a failed registration, not a calibration error); else the identity.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from octodiff.common.calibration import rotation_angle_deg
from octodiff.common.leaves import LeafSet
from octodiff.common.occupancy_map import OccupancyMap
from octodiff.common.octree_keys import KEY_OFFSET, TREE_DEPTH

__all__ = ["Alignment", "align_maps", "occupied_centres"]

F64 = npt.NDArray[np.float64]


@dataclass(frozen=True)
class Alignment:
    """``transform``: 4x4 model_from_target; ``applied``: False when the identity was kept
    (``reason`` says why)."""

    transform: F64
    applied: bool
    fitness: float = 0.0
    rmse: float = 0.0
    points: tuple[int, int] = (0, 0)
    reason: str = ""

    @property
    def translation(self) -> float:
        return float(np.linalg.norm(self.transform[:3, 3]))

    @property
    def rotation_deg(self) -> float:
        return rotation_angle_deg(self.transform[:3, :3])

    @staticmethod
    def identity(reason: str = "", points: tuple[int, int] = (0, 0)) -> Alignment:
        return Alignment(np.eye(4), False, points=points, reason=reason)


def occupied_centres(
    m: OccupancyMap | LeafSet, box_min: F64, box_max: F64, threshold: float
) -> F64:
    """Centres (N, 3) of the occupied leaves of ``m`` intersecting [box_min, box_max] (a
    pruned leaf gives its centre once)."""
    if isinstance(m, OccupancyMap):
        leaves = m.leaves(box_min, box_max, ordered=False)
    else:
        leaves = m
    if len(leaves) == 0:
        return np.zeros((0, 3))
    occ = leaves.log_odds >= threshold
    k = leaves.keys[occ].astype(np.float64)
    size = np.left_shift(1, TREE_DEPTH - leaves.depth[occ].astype(np.int64)).astype(np.float64)
    c = (k - KEY_OFFSET + 0.5 * size[:, None]) * float(m.resolution)
    inside = np.all((c >= box_min) & (c <= box_max), axis=1)
    return np.ascontiguousarray(c[inside])


def align_maps(
    model_points: F64,
    target_points: F64,
    resolution: float,
    *,
    max_distance_cells: float = 3.0,
    max_translation: float = 0.05,
    max_rotation_deg: float = 2.0,
    min_fitness: float = 0.5,
    min_points: int = 200,
    voxel_cells: float = 1.5,
) -> Alignment:
    """Point-to-plane ICP of ``target_points`` onto ``model_points`` (metres). Coarse to
    fine correspondence distances (``2 * max_distance_cells`` cells, then
    ``max_distance_cells``); both clouds thinned to one point per ``voxel_cells`` cells."""
    import open3d as o3d  # heavy import, only when aligning

    npts = (int(model_points.shape[0]), int(target_points.shape[0]))
    if min(npts) < min_points:
        return Alignment.identity("too few occupied cells", npts)

    def cloud(p: F64) -> o3d.geometry.PointCloud:
        c = o3d.geometry.PointCloud()
        c.points = o3d.utility.Vector3dVector(p)
        return c.voxel_down_sample(voxel_cells * resolution) if voxel_cells > 1 else c

    reg = o3d.pipelines.registration
    tgt = cloud(model_points)
    src = cloud(target_points)
    tgt.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=3.0 * resolution,
                                                              max_nn=20))  # fmt: skip
    t = np.eye(4)
    res = None
    for d in (2.0 * max_distance_cells, max_distance_cells):
        res = reg.registration_icp(
            src, tgt, d * resolution, t, reg.TransformationEstimationPointToPlane(),
            reg.ICPConvergenceCriteria(relative_fitness=1e-5, relative_rmse=1e-5,
                                       max_iteration=15),
        )  # fmt: skip
        t = np.asarray(res.transformation, dtype=np.float64)
    assert res is not None
    a = Alignment(t, True, float(res.fitness), float(res.inlier_rmse), npts)
    if a.fitness < min_fitness:
        return Alignment(np.eye(4), False, a.fitness, a.rmse, npts, "low fitness")
    if a.translation > max_translation or a.rotation_deg > max_rotation_deg:
        return Alignment(np.eye(4), False, a.fitness, a.rmse, npts, "implausibly large")
    return a
