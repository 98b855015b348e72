"""Hand-eye calibration: the point-pair solve, picking in depth images and real clouds, the
sim arm sweep with a known calibration error (recovered within 2 mm / 0.2 deg, noise on), the
"no ghost" check, the `octodiff calibrate` commands and the ingest service's calibration
file (over a real Zenoh session)."""

from __future__ import annotations

import json
import queue
import time
import uuid
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml
import zenoh
from netutil import free_port
from typer.testing import CliRunner

from octodiff.cli.main import app
from octodiff.common.calibration import (
    CalibrationError,
    HandEyeResult,
    load_calibration,
    pick_in_cloud,
    pick_in_depth,
    rigid_fit,
    rotation_angle_deg,
    save_calibration,
    solve_hand_eye,
    surface_smear,
)
from octodiff.common.calibration import _pinhole_from_cloud as pinhole_from_cloud
from octodiff.common.camera import Intrinsics, depth_to_points, transform_points
from octodiff.common.cloud_io import read_cloud, read_depth_png
from octodiff.common.codec import ZENOH_ENCODING, decode, encode
from octodiff.common.frames import (
    invert_transform,
    transform_from_xyz_rpy,
)
from octodiff.common.keys import RobotKeys
from octodiff.common.map_messages import PosedDepth
from octodiff.common.messages import DepthImage, TFMessage
from octodiff.services.base import ServiceThread
from octodiff.services.ingest import IngestService, IngestSettings
from octodiff.services.session import zenoh_config
from octodiff.sim_feeds.camera import NoiseConfig, PoseErrorConfig, render_sequence
from octodiff.sim_feeds.recording import RecordingWriter, record_frames
from octodiff.sim_feeds.scene import Scene, lab_rack
from octodiff.sim_feeds.trajectory import ArmSweep

WATCHDOG_SECONDS = 120  # see conftest._watchdog

VGA = Intrinsics.kinect_vga()
QVGA = Intrinsics.kinect_qvga()
#: the calibration error the simulated robot believes in: 2.5 cm and about 2 degrees
CALIB_XYZ = (0.02, -0.012, 0.008)
CALIB_RPY_DEG = (1.2, -1.5, 0.9)
runner = CliRunner()


def pose_error() -> PoseErrorConfig:
    return PoseErrorConfig(calib_xyz=CALIB_XYZ, calib_rpy_deg=CALIB_RPY_DEG, odometry=False)


def errors(a: np.ndarray, b: np.ndarray) -> tuple[float, float]:
    """(translation mm, rotation deg) between two 4x4 poses."""
    e = invert_transform(a) @ b
    return float(np.linalg.norm(e[:3, 3]) * 1000), rotation_angle_deg(e)


def random_pose(rng: np.random.Generator) -> np.ndarray:
    return transform_from_xyz_rpy(rng.uniform(-0.2, 0.2, 3), rng.uniform(-np.pi, np.pi, 3))


def front_face_points(scene: Scene, box_id: str, spots: list[tuple[float, float]]
                      ) -> np.ndarray:
    """World points on the face of a box that faces the robot (-y), at ``spots`` = fractions
    of the face's half extents from its centre (the upper part: a stop bar hides the
    bottom)."""
    o, m = scene.get(box_id), scene.world_matrix(box_id)
    axis = int(np.argmax(np.abs(m[1, :3])))  # local axis along world y
    sign = -np.sign(m[1, axis])
    others = [a for a in range(3) if a != axis]
    out = []
    for f0, f1 in spots:
        loc = np.zeros(3)
        loc[axis] = sign * o.size[axis] / 2
        loc[others[0]] = f0 * o.size[others[0]] / 2
        loc[others[1]] = f1 * o.size[others[1]] / 2
        out.append(m[:3, :3] @ loc + m[:3, 3])
    return np.array(out)


def project(world_from_camera: np.ndarray, k: Intrinsics, pw: np.ndarray) -> np.ndarray:
    """Where the world points appear in the image (sub-pixel u, v): the operator's picks."""
    pc = transform_points(pw, invert_transform(world_from_camera)).astype(np.float64)
    return np.stack([k.fx * pc[:, 0] / pc[:, 2] + k.cx, k.fy * pc[:, 1] / pc[:, 2] + k.cy], 1)


SEED_POINTS = [(-0.7, 0.0), (0.7, 0.0), (0.0, 0.7)]  # three points of one box face, as the seed


# --------------------------------------------------------------------------------------------
# The solve
# --------------------------------------------------------------------------------------------


def test_rigid_fit_recovers_a_known_transform_exactly() -> None:
    rng = np.random.default_rng(1)
    for n in (3, 10):
        t = random_pose(rng)
        src = rng.uniform(-0.3, 0.3, (n, 3))
        if n == 3:
            src[:, 2] = 0.0  # coplanar: the best orthogonal fit could be a reflection
        dst = src @ t[:3, :3].T + t[:3, 3]
        got = rigid_fit(src, dst)
        np.testing.assert_allclose(got, t, atol=1e-9)
        assert np.linalg.det(got[:3, :3]) == pytest.approx(1.0)


def test_least_squares_with_more_than_three_points() -> None:
    """With 12 noisy pairs the solve is the least-squares optimum (any small change of it
    costs more) and far better than three of the pairs alone."""
    rng = np.random.default_rng(7)
    true = random_pose(rng)
    world_from_ee = np.stack([random_pose(rng) for _ in range(12)])
    cam = rng.uniform(-0.3, 0.3, (12, 3)) + [0.0, 0.0, 1.0]
    world = np.einsum("nij,nj->ni", world_from_ee[:, :3, :3], cam @ true[:3, :3].T + true[:3, 3]
                      ) + world_from_ee[:, :3, 3]
    noisy = cam + rng.normal(0.0, 0.001, cam.shape)
    res = solve_hand_eye(world, noisy, world_from_ee)
    ee = np.einsum("nij,nj->ni", invert_transform(world_from_ee)[:, :3, :3], world
                   ) + invert_transform(world_from_ee)[:, :3, 3]

    def cost(x: np.ndarray) -> float:
        return float(np.sum((noisy @ x[:3, :3].T + x[:3, 3] - ee) ** 2))

    best = cost(res.ee_from_camera)
    assert best == pytest.approx(float(np.sum(res.residuals**2)))
    for i in range(6):
        d = np.zeros(6)
        for sign in (-1.0, 1.0):
            d[i] = sign * 2e-4
            assert cost(res.ee_from_camera @ transform_from_xyz_rpy(d[:3], d[3:])) > best
    assert 0.0005 < res.rms < 0.002 and res.observations == 12
    t12, r12 = errors(true, res.ee_from_camera)
    t3, r3 = errors(true, solve_hand_eye(world[:3], noisy[:3], world_from_ee[:3]).ee_from_camera)
    assert t12 < 2.0 and r12 < 0.2
    assert t12 < t3


@pytest.mark.parametrize(("points", "words"), [
    ([[0, 0, 0], [0.1, 0, 0], [0.2, 0, 0]], "collinear"),
    ([[0, 0, 0], [0.1, 0, 0], [0.3, 0.001, 0]], "collinear"),
    ([[0, 0, 0], [0, 0, 0], [0.2, 0.1, 0]], "collinear"),
    ([[0, 0, 0], [0.1, 0, 0]], "at least 3"),
    ([[0, 0, 0], [0.1, 0, 0], [np.nan, 0.1, 0]], "point 2 is not finite"),
    ([[0, 0], [0.1, 0], [0, 0.1]], "(N, 3)"),
])
def test_degenerate_or_malformed_points_are_refused(points: list[Any], words: str) -> None:
    p = np.asarray(points, dtype=np.float64)
    with pytest.raises(CalibrationError, match=words.replace("(", r"\(").replace(")", r"\)")):
        rigid_fit(p, p)


def test_mismatched_point_counts_are_refused() -> None:
    rng = np.random.default_rng(2)
    with pytest.raises(CalibrationError, match="4 world points but 3 camera points"):
        solve_hand_eye(rng.normal(size=(4, 3)), rng.normal(size=(3, 3)), np.eye(4))
    with pytest.raises(CalibrationError, match="world_from_ee"):
        solve_hand_eye(rng.normal(size=(4, 3)), rng.normal(size=(4, 3)), np.eye(4)[None])


# --------------------------------------------------------------------------------------------
# Picking
# --------------------------------------------------------------------------------------------


def plane_depth(k: Intrinsics, n: np.ndarray, d: float) -> np.ndarray:
    """Depth (m) of the plane n . p = d seen by a pinhole camera at the origin."""
    u, v = np.meshgrid(np.arange(k.width), np.arange(k.height))
    rays = np.stack([(u - k.cx) / k.fx, (v - k.cy) / k.fy, np.ones_like(u, float)], -1)
    out: np.ndarray = d / (rays @ n)
    return out


def test_pick_in_depth_fits_the_plane_through_noise_and_holes() -> None:
    rng = np.random.default_rng(3)
    n = np.array([0.3, -0.2, 1.0])
    n /= np.linalg.norm(n)
    z = plane_depth(VGA, n, 1.2)
    depth = np.rint((z + rng.normal(0, 0.003, z.shape)) * 1000).astype(np.uint16)
    depth[rng.random(depth.shape) < 0.3] = 0  # no return at 30 % of the pixels
    px = np.array([[100.3, 80.7], [320.0, 240.0], [600.5, 420.2]])
    got = pick_in_depth(depth, VGA, px)
    rays = np.stack([(px[:, 0] - VGA.cx) / VGA.fx, (px[:, 1] - VGA.cy) / VGA.fy,
                     np.ones(3)], 1)
    want = rays * (1.2 / (rays @ n))[:, None]
    assert np.abs(got - want).max() < 0.0008
    # the raw pixel is 3 mm noisy; the window's plane is much closer
    raw = depth_to_points(depth, VGA).reshape(VGA.height, VGA.width, 3)[240, 320]
    assert np.isnan(raw).any() or np.linalg.norm(raw - want[1]) > np.linalg.norm(got[1] - want[1])


def test_pick_next_to_a_depth_step_keeps_the_surface_it_is_on() -> None:
    z = np.full((VGA.height, VGA.width), 1.0)
    z[:, 323:] = 1.6  # a step 3 px right of the pick: the far side is left out of the fit
    got = pick_in_depth((z * 1000).astype(np.uint16), VGA, [[320.0, 240.0]])
    np.testing.assert_allclose(got[0], [(320 - VGA.cx) / VGA.fx, (240 - VGA.cy) / VGA.fy, 1.0],
                               atol=1e-6)


def test_bad_picks_are_refused_with_the_pick_named() -> None:
    z = np.zeros((VGA.height, VGA.width), np.uint16)
    z[:, :300] = 1000
    with pytest.raises(CalibrationError, match="pick p2 .* outside the 640x480 image"):
        pick_in_depth(z, VGA, [[10, 10], [700, 10]], names=["p1", "p2"])
    with pytest.raises(CalibrationError, match=r"pick 0 at \(400, 200\): only 0 pixels"):
        pick_in_depth(z, VGA, [[400, 200]])
    # a 45-degree fold under the pick is not a plane
    u = np.arange(VGA.width, dtype=float)
    fold = 1.0 + np.abs(u - 320) * 1.0 / VGA.fx
    depth = np.rint(np.broadcast_to(fold, (VGA.height, VGA.width)) * 1000).astype(np.uint16)
    with pytest.raises(CalibrationError, match="not on a flat surface"):
        pick_in_depth(depth, VGA, [[320, 240]], radius=8, max_plane_rms=0.001)


def test_picking_in_the_real_kinect_cloud(data_dir: Path) -> None:
    """The organised Kinect frame: the camera recovered from the cloud is the one its
    intrinsics file gives (fx = fy = 525, cx = 320, cy = 240), and picks on the desk land
    on the stored surface."""
    f = sorted((data_dir / "pcl_kinect_sequence").glob("*.pcd"))[0]
    scan = read_cloud(f)
    assert scan.organized_shape == (480, 640)
    grid = scan.points.reshape(480, 640, 3)
    fx, cx, fy, cy = pinhole_from_cloud(grid)
    assert abs(fx - 525) < 1.0 and abs(fy - 525) < 1.0
    assert abs(cx - 320) < 1.0 and abs(cy - 240) < 1.0
    px = np.array([[200, 350], [320, 300], [450, 380]], dtype=float)
    got = pick_in_cloud(grid, px)
    stored = grid[px[:, 1].astype(int), px[:, 0].astype(int)]
    assert np.isfinite(stored).all()
    assert np.linalg.norm(got - stored, axis=1).max() < 0.01


def test_calibrate_pick_on_the_real_tum_frame(data_dir: Path, tmp_path: Path) -> None:
    png = data_dir / "tum_frame" / "TUM_depth.png"
    depth = read_depth_png(png)
    ok = np.argwhere(depth > 0)
    v, u = ok[len(ok) // 2]
    r = runner.invoke(app, ["calibrate", "pick", str(png), "--pixel", f"{u},{v}",
                            "--intrinsics", "fr1", "--depth-scale", "5000",
                            "--rrd", str(tmp_path / "pick.rrd")])
    assert r.exit_code == 0, r.output
    p = np.array(json.loads(r.stdout.strip().splitlines()[-1])["points"][0])
    assert abs(p[2] - depth[v, u] / 5000.0) < 0.02
    assert (tmp_path / "pick.rrd").stat().st_size > 1000
    holes = np.argwhere(depth == 0)
    hv, hu = holes[len(holes) // 2]
    bad = runner.invoke(app, ["calibrate", "pick", str(png), "--pixel", f"{hu},{hv}",
                              "--intrinsics", "fr1", "--depth-scale", "5000", "--radius", "1"])
    assert bad.exit_code == 2 and "pixels with depth" in bad.output


# --------------------------------------------------------------------------------------------
# The simulated arm sweep
# --------------------------------------------------------------------------------------------


def sweep_frames(n: int, k: Intrinsics, seed: int = 4) -> tuple[Scene, ArmSweep, list[Any]]:
    scene = lab_rack(0)
    traj = ArmSweep.for_rack(scene)
    fs = list(render_sequence(scene, traj, k, NoiseConfig(seed=seed), fps=n / 84.0, start=3.0,
                              duration=84.0, pose_error=pose_error()))
    return scene, traj, fs


def ee_pose(frame: Any) -> np.ndarray:
    """world_from_ee as the robot's frame tree has it (exact: only the camera edge is off)."""
    wb, be = frame.transforms[0].matrix(), frame.transforms[1].matrix()
    out: np.ndarray = wb @ be
    return out


@pytest.mark.parametrize(("boxes", "spots"), [
    (["rack-1/L2/box-01"], SEED_POINTS),
    (["rack-1/L2/box-01", "rack-1/L2/box-02"], SEED_POINTS + [(0.0, 0.3)]),
])
def test_sim_sweep_recovers_a_known_calibration_error(boxes: list[str],
                                                      spots: list[tuple[float, float]]) -> None:
    scene, traj, fs = sweep_frames(8, VGA)
    truth = traj.mount_from_camera()
    believed = fs[0].transforms[2].matrix()
    assert errors(truth, believed)[0] > 20 and errors(truth, believed)[1] > 1.5
    pw = np.concatenate([front_face_points(scene, b, spots) for b in boxes])
    world, cam, poses = [], [], []
    for f in fs:
        cam.append(pick_in_depth(f.depth, VGA, project(f.true_pose, VGA, pw)))
        world.append(pw)
        poses.append(np.broadcast_to(ee_pose(f), (len(pw), 4, 4)))
    res = solve_hand_eye(np.concatenate(world), np.concatenate(cam), np.concatenate(poses))
    dt, dr = errors(truth, res.ee_from_camera)
    assert dt < 2.0 and dr < 0.2, (dt, dr)
    assert res.observations == 8 * len(pw) and res.max < 0.005


def test_surface_smear_grows_with_the_calibration_error() -> None:
    _, _, fs = sweep_frames(24, QVGA, seed=1)

    def smear(key: str) -> float:
        pts, views = [], []
        for i, f in enumerate(fs):
            p = depth_to_points(f.depth, QVGA)
            p = p[np.isfinite(p).all(axis=1) & (p[:, 2] < 3.0)]
            pts.append(transform_points(p, getattr(f, key)))
            views.append(np.full(len(p), i))
        return surface_smear(np.concatenate(pts), np.concatenate(views)).rms

    right, wrong = smear("true_pose"), smear("believed_pose")
    assert right < 0.0012 < 0.003 < wrong, (right, wrong)
    with pytest.raises(CalibrationError, match="two views"):
        surface_smear(np.random.default_rng(0).normal(size=(500, 3)), np.zeros(500))


# --------------------------------------------------------------------------------------------
# The calibration file
# --------------------------------------------------------------------------------------------


def test_calibration_file_round_trip_and_bad_files(tmp_path: Path) -> None:
    rng = np.random.default_rng(5)
    x = random_pose(rng)
    p = tmp_path / "cal.yaml"
    save_calibration(p, HandEyeResult(x, np.array([0.001, 0.002, 0.0005])))
    t = load_calibration(p)
    assert (t.parent, t.child) == ("ee", "camera")
    np.testing.assert_allclose(t.matrix(), x, atol=1e-6)
    data = yaml.safe_load(p.read_text())
    assert data["residual_max_mm"] == 2.0 and data["observations"] == 3
    del data["rotation"]  # rpy_deg alone is enough
    p.write_text(yaml.safe_dump(data))
    np.testing.assert_allclose(load_calibration(p).matrix(), x, atol=1e-6)
    data["rotation"] = [0.0, 0.0, 0.0, 1.0]
    p.write_text(yaml.safe_dump(data))
    with pytest.raises(CalibrationError, match="disagree"):
        load_calibration(p)
    p.write_text("parent: ee\nchild: camera\nrpy_deg: [0, 0, 0]\n")
    with pytest.raises(CalibrationError, match="translation"):
        load_calibration(p)
    with pytest.raises(CalibrationError, match="cannot read"):
        load_calibration(tmp_path / "missing.yaml")


# --------------------------------------------------------------------------------------------
# The commands on a recorded sweep
# --------------------------------------------------------------------------------------------


def record(path: Path, fs: list[Any]) -> None:
    with RecordingWriter(path) as w:
        record_frames(fs, w, "lab", "ur5", color=False)


@pytest.fixture(scope="module")
def vga_sweep(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Scene, ArmSweep, list]:
    scene, traj, fs = sweep_frames(8, VGA)
    path = tmp_path_factory.mktemp("sweep") / "vga.mcap"
    record(path, fs)
    return path, scene, traj, fs


def points_file(tmp_path: Path, scene: Scene, fs: list[Any], swap: bool = False) -> Path:
    pw = front_face_points(scene, "rack-1/L2/box-01", SEED_POINTS)
    ids = ["p1", "p2", "p3"]
    views = []
    for i, f in enumerate(fs):
        uv = project(f.true_pose, VGA, pw)
        names = ids[::-1] if swap and i == 2 else ids  # the operator mixed up p1 and p3
        pixels = {n: [float(a), float(b)] for n, (a, b) in zip(names, uv, strict=True)}
        views.append({"stamp": f.stamp, "pixels": pixels})
    spec = {"points": {n: {"world": [float(c) for c in p]} for n, p in zip(ids, pw, strict=True)},
            "views": views}
    p = tmp_path / "points.yaml"
    p.write_text(yaml.safe_dump(spec))
    return p


def test_calibrate_solve_from_a_recording(vga_sweep: Any, tmp_path: Path) -> None:
    rec, scene, traj, fs = vga_sweep
    out = tmp_path / "calibration.yaml"
    spec_path = points_file(tmp_path, scene, fs)
    # p1 comes from the arm's tf instead: the probe tip touched it at the first frame's stamp
    spec = yaml.safe_load(spec_path.read_text())
    p1 = np.array(spec["points"]["p1"]["world"])
    tip = transform_points(p1[None], invert_transform(ee_pose(fs[0])))[0]
    spec["tip"] = [float(c) for c in tip]
    spec["points"]["p1"] = {"touch_stamp": fs[0].stamp}
    spec_path.write_text(yaml.safe_dump(spec))
    r = runner.invoke(app, ["calibrate", "solve", str(spec_path),
                            "--recording", str(rec), "-o", str(out)])
    assert r.exit_code == 0, r.output
    d = json.loads(r.stdout.strip().splitlines()[-1])
    assert d["observations"] == 24 and d["residual_max_mm"] < 5
    dt, dr = errors(traj.mount_from_camera(), load_calibration(out).matrix())
    assert dt < 2.0 and dr < 0.2, (dt, dr)
    # `calibrate pick` in the same recording: the camera point of p2 in frame 1
    pw = front_face_points(scene, "rack-1/L2/box-01", SEED_POINTS)
    u, v = project(fs[1].true_pose, VGA, pw)[1]
    r = runner.invoke(app, ["calibrate", "pick", str(rec), "--stamp", str(fs[1].stamp),
                            "--pixel", f"{u},{v}"])
    assert r.exit_code == 0, r.output
    got = np.array(json.loads(r.stdout.strip().splitlines()[-1])["points"][0])
    want = transform_points(pw[1:2], invert_transform(fs[1].true_pose))[0]
    assert np.linalg.norm(got - want) < 0.002


def test_calibrate_solve_refuses_bad_points_and_keeps_the_old_file(vga_sweep: Any,
                                                                   tmp_path: Path) -> None:
    rec, scene, _, fs = vga_sweep
    out = tmp_path / "calibration.yaml"
    out.write_text("previous calibration\n")
    r = runner.invoke(app, ["calibrate", "solve", str(points_file(tmp_path, scene, fs, True)),
                            "--recording", str(rec), "-o", str(out)])
    assert r.exit_code == 2 and "view 2" in r.output and "not written" in r.output
    assert out.read_text() == "previous calibration\n"
    spec = {"points": {"a": {"world": [0, 0, 0]}, "b": {"world": [0.1, 0, 0]},
                       "c": {"world": [0.2, 0, 0]}},
            "views": [{"ee_pose": {"xyz": [0, 0, 0], "rpy_deg": [0, 0, 0]},
                       "camera": {"a": [0, 0, 1], "b": [0.1, 0, 1], "c": [0.2, 0, 1]}}]}
    (tmp_path / "line.yaml").write_text(yaml.safe_dump(spec))
    r = runner.invoke(app, ["calibrate", "solve", str(tmp_path / "line.yaml"), "-o", str(out)])
    assert r.exit_code == 2 and "collinear" in r.output
    spec["views"][0]["camera"]["d"] = [0, 1, 1]
    (tmp_path / "unknown.yaml").write_text(yaml.safe_dump(spec))
    r = runner.invoke(app, ["calibrate", "solve", str(tmp_path / "unknown.yaml"), "-o", str(out)])
    assert r.exit_code == 2 and "unknown points d" in r.output
    r = runner.invoke(app, ["calibrate", "solve", str(points_file(tmp_path, scene, fs)),
                            "-o", str(out)])
    assert r.exit_code == 2 and "--recording" in r.output
    assert out.read_text() == "previous calibration\n"


def test_calibrate_solve_from_typed_poses_and_touches(tmp_path: Path) -> None:
    """Side one from touch poses (a probe tip on the flange), side two as camera points: the
    solve inverts what generated them."""
    rng = np.random.default_rng(11)
    x = random_pose(rng)
    tip = np.array([0.0, 0.0, 0.15])
    spec: dict[str, Any] = {"tip": tip.tolist(), "points": {}, "views": []}
    world = {}
    for i in range(4):
        touch = random_pose(rng)
        world[f"p{i}"] = touch[:3, :3] @ tip + touch[:3, 3]
        spec["points"][f"p{i}"] = {"touch_pose": {
            "xyz": touch[:3, 3].tolist(), "quat": _quat(touch)}}
    for _ in range(2):
        view = random_pose(rng)
        cam = transform_points(np.array(list(world.values())),
                               invert_transform(view @ x)).astype(float)
        spec["views"].append({"ee_pose": {"xyz": view[:3, 3].tolist(),
                                          "quat": _quat(view)},
                              "camera": {k: c.tolist() for k, c in zip(world, cam, strict=True)}})
    (tmp_path / "p.yaml").write_text(yaml.safe_dump(spec))
    out = tmp_path / "c.yaml"
    r = runner.invoke(app, ["calibrate", "solve", str(tmp_path / "p.yaml"), "-o", str(out),
                            "-q"])
    assert r.exit_code == 0, r.output
    dt, dr = errors(x, load_calibration(out).matrix())
    assert dt < 0.01 and dr < 1e-3


def _quat(m: np.ndarray) -> list[float]:
    from octodiff.common.frames import matrix_to_quat

    return [float(c) for c in matrix_to_quat(m[:3, :3])]


def test_calibrate_check_tells_the_right_calibration_from_the_wrong(tmp_path: Path) -> None:
    _, traj, fs = sweep_frames(24, QVGA, seed=1)
    rec = tmp_path / "sweep.mcap"
    record(rec, fs)
    good = tmp_path / "good.yaml"
    save_calibration(good, HandEyeResult(traj.mount_from_camera(), np.zeros(1)))
    r = runner.invoke(app, ["calibrate", "check", str(rec), "--calibration", str(good),
                            "--pixel-stride", "1", "-q"])
    assert r.exit_code == 0, r.output
    d = json.loads(r.stdout.strip().splitlines()[-1])
    assert d["verdict"] == "no ghost" and d["calibration"]["frames"] == 24
    # the recording's own (wrong) camera edge, measured alongside
    assert d["as_recorded"]["smear_mm"] > 2.5 * d["calibration"]["smear_mm"]
    r = runner.invoke(app, ["calibrate", "check", str(rec), "--pixel-stride", "1", "-q"])
    assert r.exit_code == 1
    assert json.loads(r.stdout.strip().splitlines()[-1])["verdict"] == "ghost"
    bad = tmp_path / "bad.yaml"
    bad.write_text("parent: flange\nchild: camera\ntranslation: [0, 0, 0]\nrpy_deg: [0, 0, 0]\n")
    r = runner.invoke(app, ["calibrate", "check", str(rec), "--calibration", str(bad)])
    assert r.exit_code == 2 and "'flange'" in r.output


# --------------------------------------------------------------------------------------------
# The ingest service reads the calibration file
# --------------------------------------------------------------------------------------------


def test_ingest_places_the_camera_with_the_calibration_file(tmp_path: Path) -> None:
    scene = lab_rack(0)
    traj = ArmSweep.for_rack(scene)
    fs = list(render_sequence(scene, traj, QVGA, NoiseConfig.ideal(seed=1), fps=3 / 90,
                              pose_error=pose_error()))
    cal = tmp_path / "cal.yaml"
    save_calibration(cal, HandEyeResult(traj.mount_from_camera(), np.zeros(1)))
    ep = f"tcp/127.0.0.1:{free_port()}"
    fleet = "t" + uuid.uuid4().hex[:10]
    rk = RobotKeys(fleet, "r1")
    enc = zenoh.Encoding(ZENOH_ENCODING)
    block = zenoh.CongestionControl.BLOCK
    got: queue.Queue[bytes] = queue.Queue()
    with zenoh.open(zenoh_config(mode="peer", multicast_scouting=False, listen=[ep])) as s:
        sub = s.declare_subscriber(rk.scan_depth, lambda smp: got.put(smp.payload.to_bytes()))
        svc = IngestService(IngestSettings(fleet=fleet, robot="r1", zenoh_mode="peer",
                                           connect=[ep], multicast_scouting=False,
                                           tf_cache=200.0, calibration_file=cal))
        with ServiceThread(svc):
            key = svc.keys.alive(svc.instance_name)
            deadline = time.monotonic() + 10
            while not any(r.ok is not None for r in s.liveliness().get(key, timeout=0.5)):
                assert time.monotonic() < deadline, "ingest did not come up"
            for f in fs:  # every frame's tf carries the robot's wrong camera edge
                s.put(rk.tf, encode(TFMessage(transforms=tuple(f.transforms))), encoding=enc,
                      congestion_control=block)
                s.put(rk.depth, encode(DepthImage(stamp=f.stamp, frame_id="camera",
                                                  depth=f.depth, intrinsics=f.intrinsics)),
                      encoding=enc, congestion_control=block)
            poses = [decode(got.get(timeout=10), PosedDepth).pose for _ in fs]
        sub.undeclare()
        with pytest.raises(CalibrationError, match="cannot read"):
            ServiceThread(IngestService(IngestSettings(
                fleet=fleet, robot="r1", zenoh_mode="peer", connect=[ep],
                multicast_scouting=False, calibration_file=tmp_path / "missing.yaml"))).start()
    for f, pose in zip(fs, poses, strict=True):
        np.testing.assert_allclose(pose, f.true_pose, atol=1e-6)
        assert errors(f.believed_pose, pose)[0] > 10
