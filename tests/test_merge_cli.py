"""`octodiff merge`: a simulated sweep recording and the real Kinect PCDs fused into one
cloud in the world frame, one point per voxel, readable by open3d."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import open3d as o3d
import pytest
from typer.testing import CliRunner

from octodiff.cli.main import app
from octodiff.cli.merge_cmd import VoxelMerge
from octodiff.common.calibration import HandEyeResult, save_calibration
from octodiff.common.camera import Intrinsics, depth_to_points, transform_points
from octodiff.common.cloud_io import read_cloud
from octodiff.sim_feeds.camera import NoiseConfig, PoseErrorConfig, render_sequence
from octodiff.sim_feeds.recording import RecordingWriter, record_frames
from octodiff.sim_feeds.scene import Scene, build_raycasting_scene, lab_rack
from octodiff.sim_feeds.trajectory import ArmSweep

QVGA = Intrinsics.kinect_qvga()
runner = CliRunner()


def read_ply(path: Path) -> tuple[np.ndarray, np.ndarray]:
    pc = o3d.io.read_point_cloud(str(path))
    return np.asarray(pc.points), np.asarray(pc.colors)


def distinct_voxels(points: np.ndarray, voxel: float) -> int:
    return int(np.unique(np.floor(points.astype(np.float64) / voxel).astype(np.int64),
                         axis=0).shape[0])


def last_json(output: str) -> dict[str, Any]:
    out: dict[str, Any] = json.loads(output.strip().splitlines()[-1])
    return out


@pytest.fixture(scope="module")
def sweep(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Scene, list[Any]]:
    scene = lab_rack(0)
    traj = ArmSweep.for_rack(scene)
    # a calibration error in the recorded tf: merge places frames as the robot believes
    fs = list(render_sequence(scene, traj, QVGA, NoiseConfig(seed=2), fps=6 / 90,
                              pose_error=PoseErrorConfig(calib_xyz=(0.01, 0.0, 0.0),
                                                         calib_rpy_deg=(0.0, 1.0, 0.0),
                                                         odometry=False)))
    path = tmp_path_factory.mktemp("merge") / "sweep.mcap"
    with RecordingWriter(path) as w:
        record_frames(fs, w, "lab", "ur5")
    return path, scene, fs


def world_points(fs: list[Any], key: str) -> np.ndarray:
    out = []
    for f in fs:
        p = depth_to_points(f.depth, QVGA)
        out.append(transform_points(p[np.isfinite(p).all(axis=1)], getattr(f, key)))
    return np.concatenate(out)


def test_merge_a_sim_recording(sweep: tuple[Path, Scene, list[Any]], tmp_path: Path) -> None:
    rec, scene, fs = sweep
    out = tmp_path / "scene.ply"
    r = runner.invoke(app, ["merge", str(rec), "-o", str(out), "--voxel", "0.02", "-q"])
    assert r.exit_code == 0, r.output
    d = last_json(r.stdout)
    pts, colors = read_ply(out)
    believed = world_points(fs, "believed_pose")
    assert d["frames"] == len(fs) and d["points"] == pts.shape[0]
    assert d["points_in"] == believed.shape[0] and d["colors"] and colors.shape == pts.shape
    # one point per occupied voxel, each the mean of its points (so inside its voxel)
    assert pts.shape[0] == distinct_voxels(believed, 0.02) == distinct_voxels(pts, 0.02)
    assert pts.shape[0] < believed.shape[0] / 3
    # in the world frame: on the scene's surfaces (within the noise and the recorded
    # calibration error), not where the camera-frame coordinates would be
    rc, _ = build_raycasting_scene(scene)
    dist = rc.compute_distance(o3d.core.Tensor(pts.astype(np.float32))).numpy()
    assert np.median(dist) < 0.03
    cam = depth_to_points(fs[0].depth, QVGA)
    cam = cam[np.isfinite(cam).all(axis=1)]
    assert np.median(rc.compute_distance(o3d.core.Tensor(cam)).numpy()) > 0.1


def test_merge_with_a_calibration_file_moves_the_frames_to_the_truth(
        sweep: tuple[Path, Scene, list[Any]], tmp_path: Path) -> None:
    rec, scene, fs = sweep
    cal = tmp_path / "cal.yaml"
    save_calibration(cal, HandEyeResult(ArmSweep.for_rack(scene).mount_from_camera(),
                                        np.zeros(1)))
    out = tmp_path / "fixed.ply"
    r = runner.invoke(app, ["merge", str(rec), "-o", str(out), "--voxel", "0.02", "-q",
                            "--calibration", str(cal), "--max-frames", "4"])
    assert r.exit_code == 0, r.output
    assert last_json(r.stdout)["frames"] == 4
    pts, _ = read_ply(out)
    truth = world_points([fs[i] for i in (0, 2, 3, 5)], "true_pose")
    assert pts.shape[0] == distinct_voxels(truth, 0.02)
    rc, _ = build_raycasting_scene(scene)
    fixed = np.median(rc.compute_distance(o3d.core.Tensor(pts.astype(np.float32))).numpy())
    believed = runner.invoke(app, ["merge", str(rec), "-o", str(tmp_path / "as-rec.ply"),
                                   "--voxel", "0.02", "-q", "--max-frames", "4"])
    assert believed.exit_code == 0, believed.output
    as_recorded = np.median(rc.compute_distance(o3d.core.Tensor(
        read_ply(tmp_path / "as-rec.ply")[0].astype(np.float32))).numpy())
    assert fixed < 0.012 and fixed < 0.75 * as_recorded, (fixed, as_recorded)


def test_merge_the_real_kinect_sequence(data_dir: Path, tmp_path: Path) -> None:
    seq = data_dir / "pcl_kinect_sequence"
    raw = np.concatenate([read_cloud(f).valid_points() for f in sorted(seq.glob("*.pcd"))])
    counts = []
    for voxel in (0.01, 0.03):
        out = tmp_path / f"desk-{voxel}.ply"
        r = runner.invoke(app, ["merge", str(seq), "-o", str(out), "--voxel", str(voxel), "-q"])
        assert r.exit_code == 0, r.output
        d = last_json(r.stdout)
        pts, colors = read_ply(out)
        assert d["frames"] == 3 and d["points_in"] == raw.shape[0]
        assert pts.shape[0] == distinct_voxels(raw, voxel) == d["points"]
        assert colors.shape == pts.shape and colors.std() > 0.05  # the desk's real colours
        # the PCDs' own frame (VIEWPOINT is not applied): within the raw points' bounds
        assert (pts.min(axis=0) >= raw.min(axis=0) - 1e-6).all()
        assert (pts.max(axis=0) <= raw.max(axis=0) + 1e-6).all()
        counts.append(pts.shape[0])
    assert counts[1] < counts[0] / 4


@pytest.mark.parametrize(("args", "words"), [
    (["nowhere.mcap"], "no such recording"),
    (["{seq}", "--voxel", "0"], "--voxel"),
    (["{seq}", "--voxel", "-0.1"], "--voxel"),
    (["{seq}", "--calibration", "{cal}"], "applies to a recording"),
    (["{seq}", "--pixel-stride", "0"], "--pixel-stride"),
    (["{seq}", "--stride", "0"], "stride"),
    (["{rec}", "--robot", "r9"], "robot 'r9'"),
])
def test_merge_refuses_bad_input_and_writes_nothing(args: list[str], words: str,
                                                    data_dir: Path, tmp_path: Path,
                                                    sweep: tuple[Path, Scene, list[Any]]
                                                    ) -> None:
    cal = tmp_path / "cal.yaml"
    save_calibration(cal, HandEyeResult(np.eye(4), np.zeros(1)))
    sub = {"{seq}": str(data_dir / "pcl_kinect_sequence"), "{cal}": str(cal),
           "{rec}": str(sweep[0])}
    out = tmp_path / "out.ply"
    r = runner.invoke(app, ["merge", *[sub.get(a, a) for a in args], "-o", str(out)])
    assert r.exit_code == 2 and words in r.output, r.output
    assert not out.exists()
    r = runner.invoke(app, ["merge", str(sweep[0]), "-o", str(tmp_path / "out.xyz")])
    assert r.exit_code == 2 and ".ply or .pcd" in r.output


def test_voxel_merge_batches_agree_with_one_pass() -> None:
    """Frames merged in several batches give the per-voxel means of all points at once."""
    rng = np.random.default_rng(9)
    frames = [rng.uniform(-1, 1, (5000, 3)) for _ in range(4)]
    colors = [rng.integers(0, 256, (5000, 3)) for _ in range(4)]
    grid = VoxelMerge(0.1)
    for p, c in zip(frames, colors, strict=True):
        grid.add(p, c)
        grid._flush()  # one batch per frame
    pts, rgb = grid.result()
    allp = np.concatenate(frames)
    keys, inv = np.unique(np.floor(allp / 0.1).astype(np.int64), axis=0, return_inverse=True)
    inv = inv.ravel()
    want = np.stack([np.bincount(inv, allp[:, a]) for a in range(3)], 1) / np.bincount(inv
                                                                                       )[:, None]
    order = np.lexsort(np.floor(pts / 0.1).astype(np.int64).T[::-1])
    np.testing.assert_allclose(pts[order], want, atol=1e-12)
    assert rgb is not None and rgb.shape == pts.shape
    assert keys.shape[0] == pts.shape[0]
    grid.add([[5.0, 5.0, 5.0]])  # a voxel with no coloured point: the output has no colours
    assert grid.result()[1] is None
    with pytest.raises(ValueError, match="too far"):
        grid.add([[1e6, 0.0, 0.0]])
