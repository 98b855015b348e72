"""Tests for octodiff.common.cloud_io: PCD/PLY, depth PNGs, TUM RGB-D and 3DMatch layouts."""

from __future__ import annotations

import math
import shutil
import struct
from datetime import UTC, datetime
from pathlib import Path

import numpy as np
import numpy.typing as npt
import open3d as o3d
import pytest

from octodiff.common.camera import Intrinsics
from octodiff.common.cloud_io import (
    TUM_INTRINSICS,
    CloudFormatError,
    DepthFrame,
    Scan,
    ThreeDMatchSequence,
    TumRgbdSequence,
    depth_frame_to_scan,
    detect_input_kind,
    interpolate_poses,
    open_inputs,
    pose_matrix,
    read_cloud,
    read_depth_frame,
    read_depth_png,
    read_intrinsics_xml,
    read_pcd_header,
    read_tum_trajectory,
    resolve_intrinsics,
    stamp_from_filename,
    tum_intrinsics,
)

DATA = Path(__file__).parent / "data"
KINECT_DIR = DATA / "pcl_kinect_sequence"
KINECT = sorted(KINECT_DIR.glob("*.pcd"))
TUM_DEPTH = DATA / "tum_frame" / "TUM_depth.png"
TUM_COLOR = DATA / "tum_frame" / "TUM_color.png"
SHARED_CLOUDS = Path("/work/shared/data/pcl_clouds")


# --------------------------------------------------------------------------------------------
# An independent PCD reader (header + LZF, as PCL writes it), to check open3d's result against


def _lzf_decompress_py(src: bytes, out_len: int) -> bytes:
    out = bytearray(out_len)
    ip = op = 0
    n = len(src)
    while ip < n:
        ctrl = src[ip]
        ip += 1
        if ctrl < 32:
            length = ctrl + 1
            out[op : op + length] = src[ip : ip + length]
            ip += length
            op += length
        else:
            length = ctrl >> 5
            ref = op - ((ctrl & 0x1F) << 8) - 1
            if length == 7:
                length += src[ip]
                ip += 1
            ref -= src[ip]
            ip += 1
            length += 2
            if ref + length <= op:  # non-overlapping back reference: copy as a slice
                out[op : op + length] = out[ref : ref + length]
                op += length
            else:
                for _ in range(length):
                    out[op] = out[ref]
                    op += 1
                    ref += 1
    assert op == out_len
    return bytes(out)


def _independent_pcd(path: Path) -> dict[str, npt.NDArray[np.generic]]:
    """Parse a binary_compressed PCD without open3d: each field as an (N,) array."""
    raw = path.read_bytes()
    marker = b"DATA binary_compressed\n"
    end = raw.index(marker) + len(marker)
    lines = [ln.split() for ln in raw[:end].decode().splitlines() if ln and ln[0] != "#"]
    header = {ln[0]: ln[1:] for ln in lines}
    comp, uncomp = struct.unpack("<II", raw[end : end + 8])
    data = _lzf_decompress_py(raw[end + 8 : end + 8 + comp], uncomp)
    n = int(header["POINTS"][0])
    out: dict[str, npt.NDArray[np.generic]] = {}
    off = 0  # binary_compressed is field-major: all x, then all y, ...
    for name, size, typ in zip(header["FIELDS"], header["SIZE"], header["TYPE"], strict=True):
        dt = np.dtype({"F": "f", "U": "u", "I": "i"}[typ] + size).newbyteorder("<")
        out[name] = np.frombuffer(data, dtype=dt, count=n, offset=off)
        off += n * int(size)
    return out


@pytest.fixture(scope="module")
def kinect0_fields() -> dict[str, npt.NDArray[np.generic]]:
    return _independent_pcd(KINECT[0])


def test_independent_parse_agrees_on_a_second_real_file() -> None:
    path = SHARED_CLOUDS / "milk.pcd"
    if not path.is_file():
        pytest.skip("shared PCL clouds not available")
    ref = _independent_pcd(path)
    scan = read_cloud(path)
    xyz = np.stack([ref["x"], ref["y"], ref["z"]], axis=1)
    np.testing.assert_array_equal(scan.points, xyz)


# --------------------------------------------------------------------------------------------
# PCD: the real Kinect frames


def test_kinect_pcd_matches_independent_parse(
    kinect0_fields: dict[str, npt.NDArray[np.generic]],
) -> None:
    scan = read_cloud(KINECT[0])
    f = kinect0_fields
    xyz = np.stack([f["x"], f["y"], f["z"]], axis=1).astype(np.float32)
    assert scan.points.shape == (307_200, 3)
    assert scan.points.dtype == np.float32
    assert scan.organized_shape == (480, 640)
    n_nan = int(np.count_nonzero(np.isnan(xyz).any(axis=1)))
    assert n_nan == 35_625  # counted from the decompressed bytes, not through open3d
    assert scan.n_invalid == n_nan
    assert scan.valid_points().shape == (307_200 - n_nan, 3)
    np.testing.assert_array_equal(scan.points, xyz)  # NaN == NaN for assert_array_equal
    # PCL packs rgba as uint32 0xAARRGGBB
    rgba = f["rgba"].astype(np.uint32)
    rgb = np.stack([(rgba >> 16) & 255, (rgba >> 8) & 255, rgba & 255], axis=1).astype(np.uint8)
    assert scan.colors is not None
    np.testing.assert_array_equal(scan.colors, rgb)


def test_kinect_pcd_header_viewpoint_and_stamp() -> None:
    h = read_pcd_header(KINECT[0])
    assert h.fields == ("x", "y", "z", "rgba")
    assert (h.width, h.height, h.points, h.data) == (640, 480, 307_200, "binary_compressed")
    # the OpenNI grabber's display hint: 180 deg about x (qw qx qy qz = 0 1 0 0)
    assert h.viewpoint_quaternion_wxyz == (0.0, 1.0, 0.0, 0.0)
    np.testing.assert_allclose(h.viewpoint_matrix(), np.diag([1.0, -1.0, -1.0, 1.0]), atol=1e-12)
    scan = read_cloud(KINECT[0])
    np.testing.assert_array_equal(scan.origin, [0.0, 0.0, 0.0])
    expect = datetime(2012, 12, 14, 14, 22, 55, 814212, tzinfo=UTC).timestamp()
    assert scan.stamp == pytest.approx(expect, abs=1e-6)
    # default: stored as-is, the optical frame (z forward, positive depth)
    assert np.nanmin(scan.points[:, 2]) > 0.5
    # pcl_viewer's reading of the viewpoint: y and z flipped
    flipped = read_cloud(KINECT[0], apply_viewpoint=True)
    np.testing.assert_allclose(flipped.points, scan.points * [1, -1, -1], equal_nan=True)


def test_kinect_cloud_is_row_major_organised_with_the_xml_intrinsics() -> None:
    intr = read_intrinsics_xml(KINECT_DIR / "intrinsics_kinect.xml")
    assert (intr.fx, intr.fy, intr.cx, intr.cy) == (525.0, 525.0, 320.0, 240.0)
    assert (intr.width, intr.height) == (640, 480)
    rgb_intr = read_intrinsics_xml(KINECT_DIR / "intrinsics_kinect.xml", section="rgb")
    assert rgb_intr.fx == 525.0
    scan = read_cloud(KINECT[1])
    assert scan.organized_shape is not None
    img = scan.points.reshape(*scan.organized_shape, 3)
    v, u = np.mgrid[0 : intr.height, 0 : intr.width]
    ok = np.isfinite(img[..., 2])
    u_proj = intr.fx * img[..., 0] / img[..., 2] + intr.cx
    v_proj = intr.fy * img[..., 1] / img[..., 2] + intr.cy
    assert np.max(np.abs(u_proj[ok] - u[ok])) < 1e-2
    assert np.max(np.abs(v_proj[ok] - v[ok])) < 1e-2


def test_all_kinect_frames_and_shared_clouds_count_nans_like_open3d_legacy() -> None:
    paths = list(KINECT)
    if SHARED_CLOUDS.is_dir():
        paths += sorted(SHARED_CLOUDS.glob("*.pcd"))
    for p in paths:
        scan = read_cloud(p)
        legacy = o3d.io.read_point_cloud(str(p), remove_nan_points=False)
        n_all = len(legacy.points)
        n_finite = len(legacy.remove_non_finite_points().points)
        assert scan.n_points == n_all, p
        assert scan.n_invalid == n_all - n_finite, p
        h = read_pcd_header(p)
        assert scan.organized_shape == ((h.height, h.width) if h.height > 1 else None)


def test_read_intrinsics_xml_errors(tmp_path: Path) -> None:
    bad = tmp_path / "bad.xml"
    bad.write_text("<rgb><focal_length_x>525</focal_length_x></rgb>")
    with pytest.raises(CloudFormatError, match="depth"):
        read_intrinsics_xml(bad)
    bad.write_text("<depth><focal_length_x>525</focal_length_x></depth>")
    with pytest.raises(CloudFormatError, match="focal_length_y"):
        read_intrinsics_xml(bad)
    bad.write_text("<depth><focal_length_x>525</depth>")
    with pytest.raises(CloudFormatError):
        read_intrinsics_xml(bad)


# --------------------------------------------------------------------------------------------
# PCD / PLY written here


def _ascii_pcd(
    path: Path,
    pts: npt.NDArray[np.float64],
    viewpoint: str = "0 0 0 1 0 0 0",
    fields: str = "x y z",
    n_points: int | None = None,
) -> Path:
    n = len(pts) if n_points is None else n_points
    body = "\n".join(" ".join(f"{v:.6g}" for v in row) for row in pts)
    path.write_text(
        "# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\n"
        f"FIELDS {fields}\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\n"
        f"WIDTH {n}\nHEIGHT 1\nVIEWPOINT {viewpoint}\nPOINTS {n}\nDATA ascii\n{body}\n"
    )
    return path


def test_viewpoint_translation_is_the_origin_and_rotation_optional(tmp_path: Path) -> None:
    pts = np.array([[1.0, 0.0, 0.0], [0.0, 2.0, 0.5], [np.nan, np.nan, np.nan]])
    c, s = math.cos(math.pi / 4), math.sin(math.pi / 4)  # 90 deg about z: qw=c qz=s
    p = _ascii_pcd(tmp_path / "vp.pcd", pts, viewpoint=f"1 2 3 {c} 0 0 {s}")
    scan = read_cloud(p)
    np.testing.assert_array_equal(scan.origin, [1.0, 2.0, 3.0])
    np.testing.assert_allclose(scan.points, pts, equal_nan=True)
    assert scan.n_invalid == 1
    assert scan.organized_shape is None
    assert scan.colors is None
    moved = read_cloud(p, apply_viewpoint=True)
    expect = np.array([[1.0, 3.0, 3.0], [-1.0, 2.0, 3.5], [np.nan] * 3])  # Rz90 p + t
    np.testing.assert_allclose(moved.points, expect, atol=1e-6, equal_nan=True)
    np.testing.assert_array_equal(moved.origin, [1.0, 2.0, 3.0])


def test_max_range_blanks_far_points(tmp_path: Path) -> None:
    pts = np.array([[1.0, 0.0, 0.0], [0.0, 5.0, 0.0], [2.0, 2.0, 0.0]])
    p = _ascii_pcd(tmp_path / "r.pcd", pts, viewpoint="1 0 0 1 0 0 0")
    scan = read_cloud(p, max_range=2.5)  # distances from (1,0,0): 0, 5.10, 2.24
    assert scan.n_points == 3
    assert np.isnan(scan.points[1]).all()
    np.testing.assert_array_equal(scan.points[[0, 2]], pts[[0, 2]])
    with pytest.raises(ValueError, match="max_range"):
        read_cloud(p, max_range=0.0)


def test_ply_round_trip_with_colours(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(50, 3)).astype(np.float32)
    cols = rng.integers(0, 256, size=(50, 3), dtype=np.uint8)
    pc = o3d.t.geometry.PointCloud(o3d.core.Tensor(pts))
    pc.point.colors = o3d.core.Tensor(cols)
    p = tmp_path / "c.ply"
    o3d.t.io.write_point_cloud(str(p), pc)
    scan = read_cloud(p)
    np.testing.assert_array_equal(scan.points, pts)
    np.testing.assert_array_equal(scan.origin, np.zeros(3))
    assert scan.colors is not None
    np.testing.assert_array_equal(scan.colors, cols)
    assert p.read_bytes().startswith(b"ply\nformat binary_little_endian")
    cut = tmp_path / "cut.ply"
    cut.write_bytes(p.read_bytes()[:-20])  # open3d alone would return 50 points, some garbage
    with pytest.raises(CloudFormatError, match=r"\(truncated\) binary PLY"):
        read_cloud(cut)


def test_cloud_errors(tmp_path: Path) -> None:
    with pytest.raises(CloudFormatError, match="no such file"):
        read_cloud(tmp_path / "missing.pcd")
    (tmp_path / "a.xyz").write_text("1 2 3\n")
    with pytest.raises(CloudFormatError, match="suffix"):
        read_cloud(tmp_path / "a.xyz")
    (tmp_path / "empty.pcd").write_bytes(b"")
    with pytest.raises(CloudFormatError, match="empty"):
        read_cloud(tmp_path / "empty.pcd")
    (tmp_path / "garbage.pcd").write_bytes(b"\x89PNG\r\n\x1a\n\x00\x00binary junk")
    with pytest.raises(CloudFormatError, match="not a PCD"):
        read_cloud(tmp_path / "garbage.pcd")
    (tmp_path / "text.pcd").write_text("hello world\n")
    with pytest.raises(CloudFormatError, match="not a PCD"):
        read_cloud(tmp_path / "text.pcd")
    noxyz = _ascii_pcd(tmp_path / "noxyz.pcd", np.ones((2, 3)), fields="a b c")
    with pytest.raises(CloudFormatError, match="no x/y/z field"):
        read_cloud(noxyz)
    xy = _ascii_pcd(tmp_path / "xy.pcd", np.ones((2, 3)), fields="x y intensity")
    with pytest.raises(CloudFormatError, match="no z field"):
        read_cloud(xy)
    short = _ascii_pcd(tmp_path / "short.pcd", np.ones((2, 3)), n_points=3)
    with pytest.raises(CloudFormatError, match="truncated ASCII"):
        read_cloud(short)  # open3d alone returns 3 points, the last one garbage
    vp = _ascii_pcd(tmp_path / "vp.pcd", np.ones((2, 3)), viewpoint="0 0 0 1")
    with pytest.raises(CloudFormatError, match="VIEWPOINT"):
        read_cloud(vp)
    vp0 = _ascii_pcd(tmp_path / "vp0.pcd", np.ones((2, 3)), viewpoint="0 0 0 0 0 0 0")
    with pytest.raises(CloudFormatError, match="zero norm"):
        read_cloud(vp0)
    trunc = tmp_path / "trunc.pcd"
    trunc.write_bytes(KINECT[0].read_bytes()[:100_000])
    with pytest.raises(CloudFormatError, match="truncated binary_compressed"):
        read_cloud(trunc)
    ply = tmp_path / "bad.ply"
    ply.write_text("ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\n")
    with pytest.raises(CloudFormatError, match="end_header"):
        read_cloud(ply)
    ply.write_text(
        "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
        "property float z\nend_header\n1 2 3\n"
    )
    with pytest.raises(CloudFormatError, match="corrupt"):
        read_cloud(ply)
    ply.write_text(
        "ply\nformat ascii 1.0\nelement vertex 1\nproperty float u\nproperty float v\n"
        "element face 0\nproperty list uchar int vertex_indices\nend_header\n1 2\n"
    )
    with pytest.raises(CloudFormatError, match="x y z"):
        read_cloud(ply)
    assert issubclass(CloudFormatError, ValueError)


def test_scan_validation() -> None:
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        Scan(points=np.zeros((4, 2)), origin=np.zeros(3))
    with pytest.raises(ValueError, match="origin"):
        Scan(points=np.zeros((4, 3)), origin=np.array([0.0, np.nan, 0.0]))
    with pytest.raises(ValueError, match="colors"):
        Scan(points=np.zeros((4, 3)), origin=np.zeros(3), colors=np.zeros((3, 3)))
    with pytest.raises(ValueError, match="organized_shape"):
        Scan(points=np.zeros((4, 3)), origin=np.zeros(3), organized_shape=(3, 3))
    s = Scan(points=np.zeros((4, 3), dtype=np.float64), origin=[1, 2, 3])
    assert s.points.dtype == np.float32 and s.origin.dtype == np.float64


# --------------------------------------------------------------------------------------------
# Depth images


def _write_png(path: Path, img: npt.NDArray[np.generic]) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    assert o3d.t.io.write_image(str(path), o3d.t.geometry.Image(o3d.core.Tensor(img)))
    return path


def test_read_depth_png_real_and_errors(tmp_path: Path) -> None:
    d = read_depth_png(TUM_DEPTH, 5000.0)
    assert d.dtype == np.uint16 and d.shape == (480, 640)
    assert int(np.count_nonzero(d == 0)) == 58_950
    with pytest.raises(CloudFormatError, match="16-bit"):
        read_depth_png(_write_png(tmp_path / "g8.png", np.zeros((4, 5), dtype=np.uint8)))
    with pytest.raises(CloudFormatError, match="one channel"):
        read_depth_png(TUM_COLOR)
    with pytest.raises(CloudFormatError, match="one channel"):
        read_depth_png(_write_png(tmp_path / "c16.png", np.zeros((4, 5, 3), dtype=np.uint16)))
    with pytest.raises(CloudFormatError, match="no such file"):
        read_depth_png(tmp_path / "none.png")
    (tmp_path / "junk.png").write_bytes(b"not an image at all")
    with pytest.raises(CloudFormatError, match="not a readable"):
        read_depth_png(tmp_path / "junk.png")
    with pytest.raises(CloudFormatError, match="suffix"):
        read_depth_png(KINECT[0])
    with pytest.raises(ValueError, match="depth_scale"):
        read_depth_png(TUM_DEPTH, 0.0)


def test_tum_frame_back_projects_to_depth_over_5000() -> None:
    intr = TUM_INTRINSICS["fr1"]
    frame = read_depth_frame(TUM_DEPTH, "fr1", depth_scale=5000.0)
    np.testing.assert_array_equal(frame.camera_pose, np.eye(4))
    scan = depth_frame_to_scan(frame)
    depth = read_depth_png(TUM_DEPTH).astype(np.float64)
    assert scan.points.shape == (640 * 480, 3)
    assert scan.organized_shape == (480, 640)
    assert scan.n_invalid == int(np.count_nonzero(depth == 0))
    np.testing.assert_array_equal(scan.origin, np.zeros(3))
    z = depth.reshape(-1) / 5000.0
    ok = depth.reshape(-1) > 0
    np.testing.assert_allclose(scan.points[ok, 2], z[ok], rtol=1e-6)
    v, u = np.divmod(np.arange(640 * 480), 640)
    np.testing.assert_allclose(
        scan.points[ok, 0], (u[ok] - intr.cx) * z[ok] / intr.fx, rtol=1e-5, atol=1e-6
    )
    np.testing.assert_allclose(
        scan.points[ok, 1], (v[ok] - intr.cy) * z[ok] / intr.fy, rtol=1e-5, atol=1e-6
    )
    # the brightest farthest return is within Kinect range
    assert 0.3 < np.nanmax(scan.points[:, 2]) < 10.0


def test_depth_frame_pose_transforms_points_and_sets_origin() -> None:
    c, s = math.cos(0.3), math.sin(0.3)
    pose = np.array([[c, 0, s, 1.5], [0, 1, 0, -2.0], [-s, 0, c, 0.25], [0, 0, 0, 1]])  # about y
    base = depth_frame_to_scan(read_depth_frame(TUM_DEPTH, "ros_default", depth_scale=5000.0))
    moved = depth_frame_to_scan(
        read_depth_frame(
            TUM_DEPTH,
            "ros_default",
            depth_scale=5000.0,
            camera_pose=pose,
            color_path=TUM_COLOR,
        ),
        max_range=3.0,
    )
    np.testing.assert_array_equal(moved.origin, [1.5, -2.0, 0.25])
    ok = np.isfinite(base.points[:, 0]) & (np.linalg.norm(base.points, axis=1) <= 3.0)
    expect = np.einsum("ij,nj->ni", pose[:3, :3], base.points[ok].astype(np.float64)) + pose[:3, 3]
    np.testing.assert_allclose(moved.points[ok], expect, atol=1e-5)
    assert np.isnan(moved.points[~ok]).all()
    assert np.count_nonzero(np.linalg.norm(base.points, axis=1) > 3.0) > 0  # max_range bites
    # distance to the camera is preserved by the rigid transform
    np.testing.assert_allclose(
        np.linalg.norm(moved.points[ok] - moved.origin, axis=1),
        np.linalg.norm(base.points[ok], axis=1),
        rtol=1e-5,
    )
    assert moved.colors is not None and moved.colors.shape == (640 * 480, 3)


def test_depth_frame_validation() -> None:
    d = np.zeros((4, 5), dtype=np.uint16)
    intr = Intrinsics(width=5, height=4, fx=2, fy=2, cx=2, cy=1.5)
    with pytest.raises(ValueError, match="intrinsics"):
        DepthFrame(d, Intrinsics(width=4, height=4, fx=2, fy=2, cx=2, cy=2), np.eye(4), 1000.0)
    with pytest.raises(ValueError, match="uint16"):
        DepthFrame(d.astype(np.float32), intr, np.eye(4), 1000.0)
    bad = np.eye(4)
    bad[0, 0] = 2.0
    with pytest.raises(ValueError, match="rotation"):
        DepthFrame(d, intr, bad, 1000.0)
    with pytest.raises(ValueError, match="depth_scale"):
        DepthFrame(d, intr, np.eye(4), 0.0)
    with pytest.raises(ValueError, match="intrinsics are for"):
        resolve_intrinsics("fr2", 320, 240)
    with pytest.raises(ValueError, match="unknown intrinsics preset"):
        tum_intrinsics("fr9")
    assert tum_intrinsics("Freiburg3") == TUM_INTRINSICS["fr3"]
    assert tum_intrinsics("default").fx == 525.0


# --------------------------------------------------------------------------------------------
# Pose interpolation


def _rz(a: float) -> npt.NDArray[np.float64]:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def _qz(a: float) -> list[float]:  # xyzw
    return [0.0, 0.0, math.sin(a / 2), math.cos(a / 2)]


def test_interpolate_poses_slerp_nearest_and_rejects() -> None:
    stamps = np.array([10.00, 10.01, 10.10])
    trans = np.array([[0.0, 0, 0], [1.0, 2, 0], [5.0, 5, 5]])
    # second quaternion in the opposite hemisphere: same rotation, must take the short arc
    quats = np.array([_qz(0.0), [-v for v in _qz(0.2)], _qz(1.0)])
    q = np.array([10.0025, 10.01, 10.05, 10.085, 10.11, 10.2, 9.99])
    poses, ok = interpolate_poses(q, stamps, trans, quats, max_difference=0.02)
    np.testing.assert_array_equal(ok, [True, True, False, True, True, False, True])
    np.testing.assert_allclose(poses[0, :3, 3], [0.25, 0.5, 0.0])
    np.testing.assert_allclose(poses[0, :3, :3], _rz(0.05), atol=1e-12)
    np.testing.assert_allclose(poses[1, :3, :3], _rz(0.2), atol=1e-12)  # exact stamp
    np.testing.assert_allclose(poses[1, :3, 3], [1.0, 2.0, 0.0])
    # 10.085: 0.075 from 10.01 (too far) -> nearest in tolerance, 10.10, not interpolated
    np.testing.assert_allclose(poses[3, :3, 3], [5.0, 5.0, 5.0])
    np.testing.assert_allclose(poses[3, :3, :3], _rz(1.0), atol=1e-12)
    np.testing.assert_allclose(poses[4, :3, 3], [5.0, 5.0, 5.0])  # after the end, within 0.02
    np.testing.assert_allclose(poses[6, :3, 3], [0.0, 0.0, 0.0])  # before the start
    np.testing.assert_array_equal(poses[2], np.eye(4))
    # unsorted trajectory input gives the same answer
    perm = [2, 0, 1]
    poses2, ok2 = interpolate_poses(q, stamps[perm], trans[perm], quats[perm], 0.02)
    np.testing.assert_allclose(poses2, poses, atol=1e-12)
    np.testing.assert_array_equal(ok2, ok)


def test_pose_matrix_matches_known_rotation() -> None:
    m = pose_matrix([1, 2, 3], _qz(math.pi / 2))
    np.testing.assert_allclose(m[:3, :3], _rz(math.pi / 2), atol=1e-12)
    np.testing.assert_allclose(m[:3, 3], [1, 2, 3])
    with pytest.raises(ValueError, match="zero"):
        pose_matrix([0, 0, 0], [0, 0, 0, 0])


# --------------------------------------------------------------------------------------------
# TUM RGB-D layout built in tmp_path


def _tum_traj(t: float) -> tuple[npt.NDArray[np.float64], float]:
    """Ground-truth motion: translation linear in time, yaw linear in time."""
    return np.array([1.0 + 2.0 * (t - 100.0), -0.5, 0.3 * (t - 100.0)]), 0.5 * (t - 100.0)


def _make_tum(root: Path, depth_value: int = 5000) -> dict[str, float]:
    root.mkdir(parents=True)
    gt_stamps = np.round(np.arange(100.0, 100.5, 0.01), 6)
    gt_stamps = gt_stamps[(gt_stamps < 100.2) | (gt_stamps > 100.4)]  # a gap in tracking
    lines = ["# ground truth trajectory", "# timestamp tx ty tz qx qy qz qw"]
    for t in gt_stamps:
        tr, yaw = _tum_traj(float(t))
        qx, qy, qz, qw = _qz(yaw)
        lines.append(
            f"{t:.6f} {tr[0]:.9f} {tr[1]:.9f} {tr[2]:.9f} {qx:.9f} {qy:.9f} {qz:.9f} {qw:.9f}"
        )
    (root / "groundtruth.txt").write_text("\n".join(lines) + "\n")
    stamps = {
        "exact": 100.05,
        "between": 100.1234,
        "in_gap": 100.30,  # 0.1 s from any pose: skipped
        "late": 100.50,  # 0.01 after the last pose (100.49): nearest
        "first": 100.0,
    }
    depth_lines = ["# depth maps", "# timestamp filename"]
    rgb_lines = ["# color images"]
    d = np.full((480, 640), depth_value, dtype=np.uint16)
    d[0, :] = 0  # one invalid row
    col = np.zeros((480, 640, 3), dtype=np.uint8)
    for i, t in enumerate(stamps.values()):
        name = f"depth/{t:.6f}.png"
        _write_png(root / name, d)
        depth_lines.append(f"{t:.6f} {name}")
        col[...] = (i * 40, 7, 9)
        cname = f"rgb/{t + 0.004:.6f}.png"
        _write_png(root / cname, col)
        rgb_lines.append(f"{t + 0.004:.6f} {cname}")
    # out of order on purpose; the reader sorts by stamp
    (root / "depth.txt").write_text("\n".join([depth_lines[0], *reversed(depth_lines[1:])]) + "\n")
    (root / "rgb.txt").write_text("\n".join(rgb_lines) + "\n")
    return stamps


def _expected_pose(t: float) -> npt.NDArray[np.float64]:
    tr, yaw = _tum_traj(t)
    m = np.eye(4)
    m[:3, :3] = _rz(yaw)
    m[:3, 3] = tr
    return m


def test_tum_sequence_association_and_interpolation(tmp_path: Path) -> None:
    root = tmp_path / "rgbd_dataset_freiburg2_desk"
    stamps = _make_tum(root)
    seq = TumRgbdSequence(root, load_color=True)
    assert seq.intrinsics_spec == "fr2"
    assert len(seq) == 4 and seq.n_skipped == 1
    want = sorted(v for k, v in stamps.items() if k != "in_gap")
    np.testing.assert_allclose(seq.stamps, want)
    frames = list(seq)
    assert [f.stamp for f in frames] == pytest.approx(want)
    for f in frames:
        assert f.intrinsics == TUM_INTRINSICS["fr2"]
        assert f.depth_scale == 5000.0
        assert f.color is not None
    by_stamp = {round(float(f.stamp or 0), 4): f for f in frames}
    # exact and interpolated poses follow the (linear) ground-truth motion
    for key in ("exact", "between", "first"):
        t = stamps[key]
        np.testing.assert_allclose(by_stamp[round(t, 4)].camera_pose, _expected_pose(t), atol=1e-6)
    # after the last pose: the last pose itself (no extrapolation)
    np.testing.assert_allclose(by_stamp[100.5].camera_pose, _expected_pose(100.49), atol=1e-6)
    # colour: the rgb image 4 ms after each depth frame
    assert by_stamp[100.0].color is not None and by_stamp[100.0].color[0, 0, 0] == 4 * 40
    # a world point: pixel (u, v) at 1 m lands at pose @ ray
    scan = depth_frame_to_scan(by_stamp[round(stamps["between"], 4)])
    intr = TUM_INTRINSICS["fr2"]
    u, v = 100, 200
    ray = np.array([(u - intr.cx) / intr.fx, (v - intr.cy) / intr.fy, 1.0, 1.0])
    expect = (_expected_pose(stamps["between"]) @ ray)[:3]
    np.testing.assert_allclose(scan.points[v * 640 + u], expect, atol=1e-5)
    np.testing.assert_allclose(scan.origin, _tum_traj(stamps["between"])[0], atol=1e-9)
    assert scan.n_invalid == 640


def test_tum_sequence_options_and_errors(tmp_path: Path) -> None:
    root = tmp_path / "seq"
    _make_tum(root)
    seq = TumRgbdSequence(root)  # no freiburg in the name
    assert seq.intrinsics_spec == "ros_default"
    custom = Intrinsics(width=640, height=480, fx=600, fy=600, cx=320, cy=240)
    first = next(iter(TumRgbdSequence(root, intrinsics=custom, stride=2)))
    assert first.intrinsics == custom
    assert len(TumRgbdSequence(root, stride=2)) == 2
    # a tighter tolerance drops the frame 10 ms after the last pose, and the 'between' one
    # (3.4 ms from 100.12 but 6.6 ms from 100.13) falls back to the nearest pose
    tight = TumRgbdSequence(root, max_difference=0.005)
    assert len(tight) == 3
    t_b = 100.1234
    k = int(np.argmin(np.abs(tight.stamps - t_b)))
    np.testing.assert_allclose(tight.poses[k], _expected_pose(100.12), atol=1e-6)
    # a SLAM trajectory instead of the ground truth
    traj = tmp_path / "slam.txt"
    traj.write_text("100.05 9 8 7 0 0 0 1\n")
    only = TumRgbdSequence(root, trajectory=traj)
    assert len(only) == 1 and only.poses[0][0, 3] == 9.0
    (root / "groundtruth.txt").unlink()
    with pytest.raises(CloudFormatError, match="groundtruth"):
        TumRgbdSequence(root)
    with pytest.raises(CloudFormatError, match="depth.txt"):
        TumRgbdSequence(tmp_path)
    bad = tmp_path / "bad_traj.txt"
    bad.write_text("1 2 3 4\n")
    with pytest.raises(CloudFormatError, match="8 values"):
        read_tum_trajectory(bad)


# --------------------------------------------------------------------------------------------
# 3DMatch layout built in tmp_path


def _make_3dmatch(root: Path) -> list[npt.NDArray[np.float64]]:
    root.mkdir(parents=True)
    (root / "camera-intrinsics.txt").write_text("50 0 31.5\n0 50 23.5\n0 0 1\n")
    poses = []
    for k, (seq, idx) in enumerate([("seq-01", 0), ("seq-01", 1), ("seq-01", 2), ("seq-02", 0)]):
        d = np.full((48, 64), 1000 + 500 * k, dtype=np.uint16)
        base = root / seq / f"frame-{idx:06d}"
        _write_png(Path(f"{base}.depth.png"), d)
        pose = np.eye(4)
        pose[:3, :3] = _rz(0.1 * k)
        pose[:3, 3] = [k, 2 * k, 0.5]
        if (seq, idx) == ("seq-01", 1):
            Path(f"{base}.pose.txt").write_text("-inf -inf -inf -inf\n" * 4)
        else:
            np.savetxt(f"{base}.pose.txt", pose)
        poses.append(pose)
    return poses


def test_3dmatch_sequence(tmp_path: Path) -> None:
    root = tmp_path / "7-scenes-chess"
    poses = _make_3dmatch(root)
    seq = ThreeDMatchSequence(root)
    assert len(seq) == 4  # an upper bound: one pose is invalid
    frames = list(seq)
    assert seq.n_skipped == 1 and len(frames) == 3
    assert [Path(f.source).name for f in frames] == [
        "frame-000000.depth.png",
        "frame-000002.depth.png",
        "frame-000000.depth.png",
    ]
    intr = frames[0].intrinsics
    assert (intr.width, intr.height, intr.fx, intr.cx, intr.cy) == (64, 48, 50.0, 31.5, 23.5)
    for f, k in zip(frames, [0, 2, 3], strict=True):
        assert f.depth_scale == 1000.0 and f.stamp is None
        np.testing.assert_allclose(f.camera_pose, poses[k])
        scan = depth_frame_to_scan(f)
        z = (1000 + 500 * k) / 1000.0
        u, v = 10, 40
        cam = np.array([(u - 31.5) / 50 * z, (v - 23.5) / 50 * z, z])
        np.testing.assert_allclose(
            scan.points[v * 64 + u], poses[k][:3, :3] @ cam + poses[k][:3, 3], atol=1e-5
        )
        np.testing.assert_allclose(scan.origin, poses[k][:3, 3])
    one = ThreeDMatchSequence(root / "seq-02")
    assert len(one) == 1
    with pytest.raises(CloudFormatError, match="camera-intrinsics"):
        ThreeDMatchSequence(tmp_path)


# --------------------------------------------------------------------------------------------
# open_inputs


def test_open_inputs_mixed(tmp_path: Path) -> None:
    tum = tmp_path / "rgbd_dataset_freiburg1_xyz"
    _make_tum(tum)
    tdm = tmp_path / "3dm"
    _make_3dmatch(tdm)
    clouds = tmp_path / "clouds"
    clouds.mkdir()
    for p in KINECT[:2]:
        shutil.copy(p, clouds / p.name)  # tmp only, not the repo
    inputs = [KINECT[2], TUM_DEPTH, tum, tdm, clouds]
    assert [detect_input_kind(p) for p in inputs] == [
        "cloud",
        "depth_png",
        "tum",
        "3dmatch",
        "cloud_dir",
    ]
    with pytest.raises(ValueError, match="depth_scale"):
        open_inputs(inputs, intrinsics="ros_default")
    with pytest.raises(ValueError, match="needs intrinsics"):
        open_inputs(inputs, depth_scale=5000.0)
    # the PNG's intrinsics also override the TUM/3DMatch ones, so give each its own call
    s1 = open_inputs([KINECT[2], TUM_DEPTH], intrinsics="ros_default", depth_scale=5000.0)
    s2 = open_inputs([tum, tdm, clouds])
    assert len(s1) == 2 and len(s2) == 4 + 4 + 2
    scans1 = list(s1)
    assert [Path(s.source).name for s in scans1] == [KINECT[2].name, TUM_DEPTH.name]
    assert scans1[1].organized_shape == (480, 640)
    scans2 = list(s2)
    assert len(scans2) == 4 + 3 + 2  # one 3DMatch pose is invalid
    assert s2.produced == 9
    assert all(isinstance(s, Scan) for s in scans2)
    assert Path(scans2[0].source).parent.name == "depth"
    assert scans2[4].points.shape == (64 * 48, 3)
    assert [Path(s.source).name for s in scans2[-2:]] == [p.name for p in KINECT[:2]]
    assert [s.stamp is not None for s in scans2[:4]] == [True] * 4
    # stride and max_range are passed on
    s3 = open_inputs([tum, clouds], stride=2, max_range=0.5)
    assert len(s3) == 2 + 1
    for s in s3:
        d = np.linalg.norm(s.valid_points() - s.origin, axis=1)
        assert d.size == 0 or d.max() <= 0.5 + 1e-6


def test_open_inputs_checks_paths_up_front(tmp_path: Path) -> None:
    with pytest.raises(CloudFormatError, match="no such file"):
        open_inputs([KINECT[0], tmp_path / "nope.pcd"])
    (tmp_path / "x.las").write_bytes(b"LASF")
    with pytest.raises(CloudFormatError, match="unknown input suffix"):
        open_inputs([tmp_path / "x.las"])
    empty_dir = tmp_path / "empty"
    empty_dir.mkdir()
    with pytest.raises(CloudFormatError, match="neither"):
        open_inputs([empty_dir])
    with pytest.raises(ValueError, match="no inputs"):
        open_inputs([])
    # a bad file is only read when its turn comes
    bad = tmp_path / "bad.pcd"
    bad.write_text("nope\n")
    stream = open_inputs([KINECT[0], bad])
    assert len(stream) == 2
    assert next(stream).n_points == 307_200
    with pytest.raises(CloudFormatError):
        next(stream)


def test_stamp_from_filename() -> None:
    assert stamp_from_filename("1305031102.160407.png") == pytest.approx(1305031102.160407)
    assert stamp_from_filename("frame-000001.depth.png") is None
    assert stamp_from_filename("frame_20121214T142256.068683.pcd") == pytest.approx(
        datetime(2012, 12, 14, 14, 22, 56, 68683, tzinfo=UTC).timestamp()
    )
