"""Change detection on maps built by OctoMap itself (octomap-python), at the default params.

Two scenes of the seed's lab rack, one with a box taken away, are rendered by the simulated
depth camera (QVGA, default noise model, a few frames of the arm sweep), turned into point
clouds and inserted into ``octomap.OcTree`` (OctoMap's own ray casting and pruning), written as
``.bt`` and loaded with `OccupancyMap.load`. The default `ComparisonParams` must find the box
as missing (model with it, target without) and as exceeding (the other way round), with no
report anywhere else (several clusters on the box are allowed: the protocol counts them as
one detection): the filters must not depend on our own mapper's details.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from octodiff.common.camera import Intrinsics, depth_to_points, transform_points
from octodiff.common.change_detection import detect_changes
from octodiff.common.change_report import ChangeKind, ComparisonParams
from octodiff.common.occupancy_map import OccupancyMap
from octodiff.common.regions import SearchRegion
from octodiff.sim_feeds.camera import NoiseConfig, PoseErrorConfig, render_sequence
from octodiff.sim_feeds.scenarios import SensorSpec, object_box, rack_search_region
from octodiff.sim_feeds.scene import Scene, lab_rack

octomap = pytest.importorskip("octomap")

RES = 0.02
FRAMES = 8
BOX = "rack-1/L2/box-02"


def _octomap_bt(scene: Scene, path: Path) -> OccupancyMap:
    traj = SensorSpec(trajectory="arm_sweep").make(scene)
    duration = float(traj.duration)
    frames = render_sequence(
        scene, traj, Intrinsics.kinect_qvga(), NoiseConfig(seed=3), fps=FRAMES / duration,
        duration=duration, pose_error=PoseErrorConfig.none(),
    )  # fmt: skip
    tree = octomap.OcTree(RES)
    for f in frames:
        pts = depth_to_points(f.depth, f.intrinsics)
        pts = pts[np.isfinite(pts).all(axis=1)]
        world = transform_points(pts, f.believed_pose).astype(np.float64)
        origin = np.asarray(f.believed_pose, dtype=np.float64)[:3, 3].copy()
        tree.insertPointCloud(np.ascontiguousarray(world), origin, maxrange=4.0)
    tree.writeBinary(str(path).encode())
    return OccupancyMap.load(path)


@pytest.fixture(scope="module")
def octomap_maps(tmp_path_factory: pytest.TempPathFactory) -> tuple[OccupancyMap, OccupancyMap,
                                                                     Scene]:
    d = tmp_path_factory.mktemp("bt")
    with_box = lab_rack(0)
    without = with_box.model_copy(update={
        "name": "without", "objects": [o for o in with_box.objects if o.id != BOX]})
    return _octomap_bt(with_box, d / "with.bt"), _octomap_bt(without, d / "without.bt"), with_box


@pytest.mark.parametrize("direction", ["missing", "exceeding"])
def test_octomap_built_maps_default_params(
    octomap_maps: tuple[OccupancyMap, OccupancyMap, Scene], direction: str
) -> None:
    with_box, without, scene = octomap_maps
    model, target = (with_box, without) if direction == "missing" else (without, with_box)
    params = ComparisonParams(
        search_region=SearchRegion.model_validate(list(rack_search_region(scene))))
    res = detect_changes(model, target, params)
    b = np.asarray(object_box(scene, BOX))
    lo, hi = b[:3] - 0.05, b[3:] + 0.05
    found = [(c.kind, c.center, c.volume) for c in res.changes]
    assert res.changes, "the box was not found"
    for c in res.changes:
        assert c.kind == ChangeKind(direction), found
        assert np.all((np.asarray(c.center) >= lo) & (np.asarray(c.center) <= hi)), found
