"""Simulated depth camera, noise model, trajectories and frame sequences."""

from __future__ import annotations

import math

import numpy as np
import pytest

from octodiff.common.camera import Intrinsics, depth_to_points
from octodiff.common.frames import FrameTree, invert_transform, transform_points
from octodiff.sim_feeds.camera import (
    EDGE,
    GRAZING,
    OUT_OF_RANGE,
    DepthCamera,
    NoiseConfig,
    PoseErrorConfig,
    render_sequence,
)
from octodiff.sim_feeds.scene import (
    ObjectKind,
    Pose,
    Scene,
    SceneObject,
    SceneRaycaster,
    lab_rack,
    supermarket,
)
from octodiff.sim_feeds.trajectory import ArmSweep, LoopDrive, look_at

K = Intrinsics.kinect_vga()
EYE = np.array([0.0, 0.0, 1.0])
FORWARD_POSE = look_at(EYE, EYE + [1.0, 0.0, 0.0])  # optical z = world +x


def wall_scene(distance: float, extra: list[SceneObject] | None = None) -> Scene:
    """A 40 m x 40 m wall whose front face is ``distance`` m in front of EYE (world +x)."""
    wall = SceneObject(
        id="wall-1",
        kind=ObjectKind.WALL,
        size=(0.1, 40.0, 40.0),
        pose=Pose(xyz=(distance + 0.05, 0.0, 1.0)),
    )
    return Scene(objects=[wall] + (extra or []))


def sigma_model(z: float) -> float:
    return 0.0012 + 0.0019 * (z - 0.4) ** 2


def test_ideal_render_of_a_wall_matches_geometry() -> None:
    cam = DepthCamera(wall_scene(2.0), K, NoiseConfig.ideal())
    r = cam.render(FORWARD_POSE)
    assert r.depth.dtype == np.uint16 and r.depth.shape == (480, 640)
    assert np.all(np.abs(r.depth.astype(int) - 2000) <= 1)
    assert set(np.unique(r.object_id_image())) == {"wall-1"}
    assert r.colour.shape == (480, 640, 3) and r.colour.dtype == np.uint8


def test_back_projected_points_lie_on_a_tilted_plane() -> None:
    wall = SceneObject(
        id="wall-1",
        kind=ObjectKind.WALL,
        size=(0.1, 20.0, 20.0),
        pose=Pose(xyz=(2.5, 0.2, 1.1), rpy=(0.2, 0.1, 0.6)),
    )
    scene = Scene(objects=[wall])
    cam = DepthCamera(scene, K, NoiseConfig.ideal())
    r = cam.render(FORWARD_POSE)
    valid = r.depth > 0
    assert valid.mean() > 0.99
    pts_cam = depth_to_points(r.depth, K)
    pts = transform_points(FORWARD_POSE, pts_cam[valid.ravel()])
    m = scene.world_matrix("wall-1")
    n = m[:3, 0]  # thin axis = plane normal
    p0 = m[:3, 3] - 0.05 * n  # the face towards the camera
    dist = np.abs((pts - p0) @ n)
    assert dist.max() < 1.0e-3  # mm rounding of the depth only
    # and the depth really varies over the image (the plane is tilted)
    assert r.depth[valid].max() - r.depth[valid].min() > 500


@pytest.mark.parametrize("z", [1.0, 2.0, 3.0])
def test_noisy_residual_std_matches_the_axial_model(z: float) -> None:
    cfg = NoiseConfig(seed=11)
    cam = DepthCamera(wall_scene(z), K, cfg)
    r = cam.render(FORWARD_POSE, frame=1)
    valid = r.depth > 0
    assert valid.mean() > 0.95
    res = r.depth[valid].astype(np.float64) / 1000.0 - z
    assert abs(res.mean()) < 0.25 * sigma_model(z)
    assert res.std() == pytest.approx(sigma_model(z), rel=0.15)
    # the model's own helper agrees with the documented formula
    assert cfg.axial_sigma(z) == pytest.approx(sigma_model(z))


def test_quantisation_steps_grow_with_z_squared() -> None:
    cfg = NoiseConfig(seed=3, lateral=False, speckle=False)
    for z in (2.0, 3.0):
        r = DepthCamera(wall_scene(z), K, cfg).render(FORWARD_POSE)
        levels = np.unique(r.depth[r.depth > 0]).astype(np.float64)
        steps = np.diff(levels)
        central = steps[(levels[1:] > 1000 * z - 30) & (levels[1:] < 1000 * z + 30)]
        assert central.size > 0
        # Kinect v1 disparity quantisation: step ~ 2.85e-3 z^2 m (11.4 mm at 2 m, 25.7 at 3 m)
        assert np.median(central) == pytest.approx(2.85 * z * z, abs=1.5)
    # without quantisation: mm resolution
    r = DepthCamera(wall_scene(3.0), K, NoiseConfig(seed=3, quantisation=False)).render(
        FORWARD_POSE
    )
    assert np.median(np.diff(np.unique(r.depth[r.depth > 0]))) == 1


def test_grazing_angle_dropouts() -> None:
    floor = SceneObject(
        id="floor", kind=ObjectKind.FLOOR, size=(80.0, 80.0, 0.02), pose=Pose(xyz=(0, 0, -0.01))
    )
    h = 0.6
    pose = look_at([0.0, 0.0, h], [1.0, 0.0, h])
    cfg = NoiseConfig(seed=2, lateral=False, speckle=False, edge_dropout=False)
    r = DepthCamera(Scene(objects=[floor]), K, cfg).render(pose)
    u, v = np.meshgrid(np.arange(640), np.arange(480))
    xn, yn = (u - K.cx) / K.fx, (v - K.cy) / K.fy
    cos_t = np.abs(yn) / np.sqrt(xn**2 + yn**2 + 1)  # floor normal is -y in the optical frame
    theta = np.degrees(np.arccos(cos_t))
    z = np.where(yn > 0, h / np.maximum(yn, 1e-9), np.inf)
    in_range = (z > 0.6) & (z < 4.2)
    steep = in_range & (theta > cfg.grazing_angle_deg + 0.5)
    flat = in_range & (theta < cfg.grazing_angle_deg - 2.0)
    assert steep.sum() > 2000 and flat.sum() > 20000
    assert np.all(r.depth[steep] == 0)
    assert np.all(r.dropout[steep] & GRAZING)
    assert (r.depth[flat] > 0).mean() > 0.995
    # the reported incidence angle agrees with the analytic one
    np.testing.assert_allclose(np.degrees(r.incidence[in_range]), theta[in_range], atol=0.05)


def _box_in_front() -> Scene:
    box = SceneObject(
        id="box-1", kind=ObjectKind.OBSTACLE, size=(0.6, 0.6, 0.6), pose=Pose(xyz=(1.8, 0, 1.0))
    )
    return wall_scene(3.0, [box])


def _silhouette(obj: np.ndarray) -> np.ndarray:
    m = np.zeros(obj.shape, dtype=bool)
    dh = obj[:, 1:] != obj[:, :-1]
    dv = obj[1:, :] != obj[:-1, :]
    m[:, 1:] |= dh
    m[:, :-1] |= dh
    m[1:, :] |= dv
    m[:-1, :] |= dv
    return m


def _dilate(m: np.ndarray, n: int) -> np.ndarray:
    for _ in range(n):
        d = m.copy()
        d[1:, :] |= m[:-1, :]
        d[:-1, :] |= m[1:, :]
        d[:, 1:] |= m[:, :-1]
        d[:, :-1] |= m[:, 1:]
        m = d
    return m


def test_edge_dropouts_at_depth_discontinuities() -> None:
    scene = _box_in_front()
    ideal = DepthCamera(scene, K, NoiseConfig.ideal()).render(FORWARD_POSE)
    sil = _silhouette(ideal.object_index)
    assert 500 < sil.sum() < 5000
    cfg = NoiseConfig(seed=4, lateral=False, speckle=False, edge_prob=1.0)
    r = DepthCamera(scene, K, cfg).render(FORWARD_POSE)
    assert np.all(r.depth[sil] == 0)
    assert np.all(r.dropout[sil] & EDGE)
    far = ~_dilate(sil, 3)
    assert np.all(r.depth[far] > 0)
    # the default drops ~90 % of edge pixels, randomly
    rd = DepthCamera(scene, K, NoiseConfig(seed=4, lateral=False, speckle=False)).render(
        FORWARD_POSE
    )
    frac = (rd.depth[sil] == 0).mean()
    assert 0.85 < frac < 0.95


def test_min_and_max_range() -> None:
    cfg = NoiseConfig(seed=1)
    near = DepthCamera(wall_scene(0.3), K, cfg).render(FORWARD_POSE)
    assert np.all(near.depth == 0) and np.all(near.dropout & OUT_OF_RANGE)
    far = DepthCamera(wall_scene(6.0), K, cfg).render(FORWARD_POSE)
    assert np.all(far.depth == 0)
    edge = DepthCamera(wall_scene(4.52), K, cfg).render(FORWARD_POSE)
    d = edge.depth[edge.depth > 0]
    assert d.size > 1000 and d.max() <= 4500  # some noisy returns beyond 4.5 m are cut
    assert (edge.depth == 0).mean() > 0.1
    assert 0 < (DepthCamera(wall_scene(0.5), K, cfg).render(FORWARD_POSE).depth >= 450).mean()


def test_seeded_renders_are_reproducible() -> None:
    scene = lab_rack(0)
    rc = SceneRaycaster(scene)
    pose = ArmSweep.for_rack(scene).camera_pose(5.0)
    a = DepthCamera(rc, K, NoiseConfig(seed=9)).render(pose, frame=3)
    b = DepthCamera(rc, K, NoiseConfig(seed=9)).render(pose, frame=3)
    c = DepthCamera(rc, K, NoiseConfig(seed=9)).render(pose, frame=4)
    d = DepthCamera(rc, K, NoiseConfig(seed=10)).render(pose, frame=3)
    assert np.array_equal(a.depth, b.depth) and np.array_equal(a.colour, b.colour)
    assert not np.array_equal(a.depth, c.depth)
    assert not np.array_equal(a.depth, d.depth)
    # ground truth ids: the rack's boxes are in view, -1 exactly where nothing was hit
    ids = set(np.unique(a.object_id_image()))
    assert any(i.startswith("rack-1/L1/box-") for i in ids)
    assert np.array_equal(a.object_index == -1, ~np.isfinite(a.true_depth))
    valid = a.depth[a.depth > 0]
    assert valid.min() >= 450 and valid.max() <= 4500


def test_arm_sweep_geometry_and_frame_tree() -> None:
    scene = lab_rack(1)
    sweep = ArmSweep.for_rack(scene)
    assert sweep.duration == pytest.approx(90.0)
    ts = sweep.stamps(fps=5.0)
    assert ts.size == 450
    poses = sweep.camera_poses(ts)
    front_y = scene.meta["rack_front_y"]
    dist = front_y - poses[:, 1, 3]
    assert dist.min() > 1.0 and dist.max() < 1.5
    assert np.all(poses[:, :3, 2] @ np.array([0.0, 1.0, 0.0]) > 0.8)  # looking at the rack
    lateral = poses[:, 0, 3]
    assert lateral.max() - lateral.min() > 0.6  # sweeps left-right
    assert poses[:, 2, 3].max() - poses[:, 2, 3].min() > 0.4  # and up-down
    assert sweep.reach_used(ts).max() < sweep.reach
    step = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1) * 5.0
    assert step.max() < 0.5  # m/s, smooth
    # the frame tree rebuilt from the transforms gives the camera pose, also between stamps
    tree = FrameTree(cache_time=100.0)
    for t in ts[:20]:
        tree.set_transforms(sweep.transforms(float(t)))
    for t in (ts[3], ts[4]):
        np.testing.assert_allclose(
            tree.lookup("world", "camera", float(t)), sweep.camera_pose(float(t)), atol=1e-9
        )
    mid = 0.5 * (ts[3] + ts[4])
    np.testing.assert_allclose(
        tree.lookup("world", "camera", mid), sweep.camera_pose(mid), atol=2e-4
    )
    names = [(tf.parent, tf.child) for tf in sweep.transforms(0.0)]
    assert names == [("world", "base"), ("base", "ee"), ("ee", "camera")]


def _rounded_rect_sdf(p: np.ndarray, half: np.ndarray, r: float) -> np.ndarray:
    q = np.abs(p) - (half - r)
    return np.linalg.norm(np.maximum(q, 0.0), axis=-1) + np.minimum(np.max(q, axis=-1), 0.0) - r


def test_loop_drive_follows_the_aisle_and_looks_left() -> None:
    scene = supermarket(2)
    drive = LoopDrive.from_scene(scene)
    loop = scene.meta["loop"]
    ts = drive.stamps(fps=10.0)
    wb = drive.world_from_base(ts)
    xy = wb[:, :2, 3] - np.array(loop["centre"])
    sdf = _rounded_rect_sdf(xy, np.array(loop["half_extents"]), loop["corner_radius"])
    assert np.abs(sdf).max() < 1e-6
    speed = np.linalg.norm(np.diff(xy, axis=0), axis=1) * 10.0
    np.testing.assert_allclose(speed, drive.speed, rtol=0.02)
    # one full lap returns to the start
    np.testing.assert_allclose(drive.world_from_base([drive.duration])[0], wb[0], atol=1e-6)
    cams = drive.camera_poses(ts)
    left = wb[:, :3, 1]
    assert np.all(np.einsum("ij,ij->i", cams[:, :3, 2], left) > 0.8)
    assert np.all(cams[:, 2, 3] > 1.0)
    names = [(tf.parent, tf.child) for tf in drive.transforms(0.0)]
    assert names == [("world", "base"), ("base", "mast"), ("mast", "camera")]


def test_pose_errors_calibration_and_odometry() -> None:
    cfg = PoseErrorConfig(seed=5)
    e = cfg.calibration_error()
    assert 0.0 < np.linalg.norm(e[:3, 3]) < 0.02
    assert np.allclose(PoseErrorConfig.none().calibration_error(), np.eye(4))
    explicit = PoseErrorConfig(calib_xyz=(0.01, 0, 0), calib_rpy_deg=(0, 0, 1.0))
    np.testing.assert_allclose(explicit.calibration_error()[:3, 3], (0.01, 0, 0))
    drive = LoopDrive(duration=60.0)
    ts = drive.stamps(fps=30.0)
    true = drive.world_from_base(ts)
    believed = cfg.believed_base(true)
    err = np.linalg.norm(believed[:, :2, 3] - true[:, :2, 3], axis=1)
    assert err[0] == 0.0
    assert err[-1] > 0.02  # drift after 36 m
    assert err[len(err) // 10] < err[-1]
    # believed poses stay planar rigid transforms
    r = believed[:, :3, :3]
    np.testing.assert_allclose(
        r @ np.swapaxes(r, 1, 2), np.broadcast_to(np.eye(3), r.shape), atol=1e-9
    )
    # same seed, same drift
    np.testing.assert_array_equal(believed, cfg.believed_base(true))


def test_render_sequence_frames() -> None:
    scene = lab_rack(0)
    sweep = ArmSweep.for_rack(scene)
    frames = list(render_sequence(scene, sweep, K, NoiseConfig(seed=1), fps=10.0, duration=0.45))
    assert [f.index for f in frames] == [0, 1, 2, 3, 4]
    np.testing.assert_allclose([f.stamp for f in frames], [0.0, 0.1, 0.2, 0.3, 0.4])
    tree = FrameTree()
    for f in frames:
        tree.set_transforms(f.transforms)
        assert f.depth.dtype == np.uint16 and f.depth.shape == (480, 640)
        assert f.object_index.shape == (480, 640)
        np.testing.assert_allclose(f.true_pose, sweep.camera_pose(f.stamp), atol=1e-9)
        # the believed pose carries the fixed hand-eye calibration error
        e = invert_transform(f.true_pose) @ f.believed_pose
        np.testing.assert_allclose(e, PoseErrorConfig().calibration_error(), atol=1e-9)
    np.testing.assert_allclose(
        tree.lookup("world", "camera", 0.2), frames[2].believed_pose, atol=1e-9
    )
    # no pose error: the transforms give the true pose
    f0 = next(
        render_sequence(scene, sweep, K, NoiseConfig.ideal(), pose_error=PoseErrorConfig.none())
    )
    t2 = FrameTree()
    t2.set_transforms(f0.transforms)
    np.testing.assert_allclose(t2.lookup("world", "camera", 0.0), f0.true_pose, atol=1e-9)


def test_render_sequence_mobile_robot_in_supermarket() -> None:
    scene = supermarket(0)
    drive = LoopDrive.from_scene(scene)
    frames = list(render_sequence(scene, drive, K, fps=1.0, duration=3.0))
    assert len(frames) == 3
    assert np.allclose(
        frames[0].believed_pose, frames[0].true_pose @ PoseErrorConfig().calibration_error()
    )
    shift = [np.linalg.norm(f.believed_pose[:3, 3] - f.true_pose[:3, 3]) for f in frames]
    assert shift[-1] != shift[0]
    for f in frames:
        assert (f.depth > 0).mean() > 0.3
        ids = set(f.object_id_image()[f.depth > 0])
        assert ids  # sees something with ground-truth ids
    # people move: the scene is not the same at two stamps
    person = scene.of_kind(ObjectKind.PERSON)[0].id
    assert not np.allclose(scene.world_matrix(person, 0.0), scene.world_matrix(person, 1.0))
    assert math.isfinite(frames[-1].stamp)


def test_view_culling_of_moving_objects_is_exact() -> None:
    scene = supermarket(0)
    rc = SceneRaycaster(scene)
    drive = LoopDrive.from_scene(scene)
    cam = DepthCamera(rc, K, NoiseConfig.ideal())
    seen = 0
    for t in np.linspace(0.0, drive.duration, 12, endpoint=False):
        pose = drive.camera_pose(float(t))
        rays = cam.rays(pose)
        full = rc.cast(rays, float(t))  # every moving object against every ray
        vis, pix = cam.visible_dynamic(pose, float(t))
        part = rc.cast(rays, float(t), vis, pix)
        assert np.array_equal(full.object_index, part.object_index)
        dyn = {i for i, oid in enumerate(rc.object_ids) if scene.is_dynamic(oid)}
        seen += int(np.isin(full.object_index, list(dyn)).sum())
    assert seen > 0  # people / the other robot were actually in view sometimes


def test_intrinsics_presets_fields_of_view() -> None:
    from octodiff.common.camera import Intrinsics

    assert abs(Intrinsics.xtion_vga().horizontal_fov_deg() - 58.6) < 0.2
    assert abs(Intrinsics.kinect_vga().horizontal_fov_deg() - 62.7) < 0.2
    for vga, qvga in [(Intrinsics.kinect_vga(), Intrinsics.kinect_qvga()),
                      (Intrinsics.xtion_vga(), Intrinsics.xtion_qvga())]:
        assert (qvga.width, qvga.height) == (320, 240)
        assert abs(vga.horizontal_fov_deg() - qvga.horizontal_fov_deg()) < 0.2
