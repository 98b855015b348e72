"""The camera mount calibrated against a model map: a drive with a known mount error is put
back onto the model, and a fit that cannot be trusted is refused."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from octodiff.cli.main import app
from octodiff.common.calibration import load_calibration, rotation_angle_deg
from octodiff.common.camera import Intrinsics
from octodiff.common.frames import matrix_to_rpy
from octodiff.common.mount_calibration import (
    ModelSurface,
    MountFitParams,
    View,
    fit_mount,
    view_points,
)
from octodiff.common.object_shift import estimate_shifts
from octodiff.common.occupancy_map import OccupancyMap
from octodiff.sim_feeds.camera import Frame, NoiseConfig, PoseErrorConfig, render_sequence
from octodiff.sim_feeds.recording import RecordingWriter, record_frames
from octodiff.sim_feeds.scenarios import SensorSpec, object_box
from octodiff.sim_feeds.scene import ObjectKind, Scene, supermarket

RES = 0.04
#: the mount error of the drive: what the robot believes, against the truth (degrees)
ERROR_RPY = (0.6, -0.5, 0.45)


def _static() -> Scene:
    full = supermarket(3)
    return full.model_copy(update={"objects": [o for o in full.objects
                                                if not full.is_dynamic(o.id)]})


def _drive(error_rpy: tuple[float, float, float] | None, frames: int = 28
           ) -> tuple[Scene, list[Frame]]:
    scene = _static()
    sensor = SensorSpec(trajectory="loop_drive")
    traj = sensor.make(scene)
    err = (PoseErrorConfig(calib_xyz=(0.0, 0.0, 0.0), calib_rpy_deg=error_rpy, odometry=False)
           if error_rpy is not None else PoseErrorConfig.none())
    d = float(traj.duration)
    return scene, list(render_sequence(scene, traj, Intrinsics.kinect_qvga(),
                                       NoiseConfig.ideal(seed=1), fps=frames / d, duration=d,
                                       pose_error=err))


def _map(frames: list[Frame], correction: np.ndarray | None = None) -> OccupancyMap:
    m = OccupancyMap(RES)
    c = np.eye(4) if correction is None else correction
    for f in frames:
        m.insert_depth_image(f.depth, f.intrinsics, f.believed_pose @ c, max_range=4.0,
                             fast=True)
    return m


Drives = tuple[Scene, OccupancyMap, list[Frame]]


@pytest.fixture(scope="module")
def drives() -> Drives:
    """The base scene, its model map (true mount) and a drive with the mount error."""
    scene, truth = _drive(None)
    _, off = _drive(ERROR_RPY)
    return scene, _map(truth), off


def test_a_known_mount_error_is_found_and_the_racks_come_back(drives: Drives) -> None:
    scene, model, frames = drives
    surface = ModelSurface.of(model)
    views = [view_points(f.depth, f.intrinsics, f.believed_pose, stride=4) for f in frames]
    fit = fit_mount(surface, views)
    assert fit.applied, fit.reason
    err = PoseErrorConfig(calib_xyz=(0.0, 0.0, 0.0), calib_rpy_deg=ERROR_RPY).calibration_error()
    before = rotation_angle_deg(err[:3, :3])
    after = rotation_angle_deg((err @ fit.correction)[:3, :3])
    assert before > 0.85
    assert after < 0.2 * before, (before, after, np.degrees(matrix_to_rpy(fit.correction)))
    assert fit.rms_after < fit.rms_before
    assert np.allclose(fit.correction[:3, 3], 0.0)  # rotation only by default
    # what it is for: the racks no longer look shifted against the model
    racks = {o.id: object_box(scene, o.id) for o in scene.objects if o.kind is ObjectKind.RACK}
    raw = {s.object_id: np.hypot(*s.delta[:2]) for s in estimate_shifts(model, _map(frames),
                                                                         racks)}
    fixed = {s.object_id: np.hypot(*s.delta[:2])
             for s in estimate_shifts(model, _map(frames, fit.correction), racks)}
    common = sorted(set(raw) & set(fixed))
    assert len(common) >= 4
    assert max(raw[k] for k in common) > 0.02
    assert max(fixed[k] for k in common) < 0.3 * max(raw[k] for k in common)
    assert max(fixed[k] for k in common) < 0.01


def test_views_of_another_place_or_nothing_are_refused(drives: Drives) -> None:
    _, model, frames = drives
    surface = ModelSurface.of(model)
    away = np.eye(4)
    away[:3, 3] = (40.0, 0.0, 0.0)  # the same views 40 m off the map: no partners
    views = [view_points(f.depth, f.intrinsics, away @ f.believed_pose) for f in frames]
    fit = fit_mount(surface, views)
    assert not fit.applied and "partners" in fit.reason
    assert np.array_equal(fit.correction, np.eye(4))
    none = fit_mount(surface, [View(np.zeros((0, 3)), np.eye(4))])
    assert not none.applied and none.reason == "no points"
    # a correction beyond what a mount is off by is a failed fit, not a calibration
    tight = MountFitParams(max_rotation_deg=0.05)
    fit = fit_mount(surface, [view_points(f.depth, f.intrinsics, f.believed_pose)
                              for f in frames], tight)
    assert not fit.applied and fit.reason.startswith("implausible")


def test_bad_input_is_named() -> None:
    with pytest.raises(ValueError, match="empty"):
        ModelSurface.of(OccupancyMap(RES))
    k = Intrinsics.kinect_qvga()
    with pytest.raises(ValueError, match="4x4"):
        view_points(np.zeros((k.height, k.width), np.uint16), k, np.eye(3))


def test_calibrate_mount_writes_an_edge_that_puts_the_recording_onto_the_model(
        drives: Drives, tmp_path: Path) -> None:
    _, model, frames = drives
    model.save(tmp_path / "model.bt")
    rec = tmp_path / "drive.mcap"
    with RecordingWriter(rec) as w:
        record_frames(frames, w, "site", "r1", color=False)
    out = tmp_path / "mount.yaml"
    run = CliRunner().invoke(app, ["calibrate", "mount", str(rec), "--model",
                                   str(tmp_path / "model.bt"), "-o", str(out), "-q"])
    assert run.exit_code == 0, run.output
    doc = json.loads(run.stdout.strip().splitlines()[-1])
    assert doc["applied"] and doc["frames"] == len(frames)
    assert doc["rms_after_mm"] < doc["rms_before_mm"]
    edge = load_calibration(out)
    assert (edge.parent, edge.child) == (frames[0].transforms[-1].parent, "camera")
    # the written edge is the true mount, to a fraction of the error it had
    truth = frames[0].true_transforms[-1].matrix()
    recorded = frames[0].transforms[-1].matrix()
    before = rotation_angle_deg(recorded[:3, :3].T @ truth[:3, :3])
    after = rotation_angle_deg(edge.matrix()[:3, :3].T @ truth[:3, :3])
    assert after < 0.2 * before
    # placed with it, the recording needs no more correction
    again = CliRunner().invoke(app, ["calibrate", "mount", str(rec), "--model",
                                     str(tmp_path / "model.bt"), "--calibration", str(out),
                                     "-q"])
    assert again.exit_code == 0, again.output
    rpy = json.loads(again.stdout.strip().splitlines()[-1])["correction"]["rpy_deg"]
    assert max(abs(v) for v in rpy) < 0.1


def test_calibrate_mount_bad_input(drives: Drives, tmp_path: Path) -> None:
    _, model, frames = drives
    bad = tmp_path / "model.bt"
    bad.write_bytes(b"not an octree")
    rec = tmp_path / "drive.mcap"
    with RecordingWriter(rec) as w:
        record_frames(frames[:4], w, "site", "r1", color=False)
    r = CliRunner().invoke(app, ["calibrate", "mount", str(rec), "--model", str(bad)])
    assert r.exit_code == 2 and "cannot read the model map" in r.output
    r = CliRunner().invoke(app, ["calibrate", "mount", str(tmp_path / "none.mcap"),
                                 "--model", str(bad)])
    assert r.exit_code == 2
    # a model of somewhere else: refused, exit 1, nothing written
    elsewhere = OccupancyMap(RES)
    elsewhere.insert_point_cloud(np.random.default_rng(5).uniform(30, 32, (2000, 3)),
                                 np.array([29.0, 29.0, 29.0]))
    elsewhere.save(tmp_path / "elsewhere.bt")
    out = tmp_path / "mount.yaml"
    r = CliRunner().invoke(app, ["calibrate", "mount", str(rec), "--model",
                                 str(tmp_path / "elsewhere.bt"), "-o", str(out), "-q"])
    assert r.exit_code in (1, 2), r.output
    assert not out.exists()
