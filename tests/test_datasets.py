"""Real data sets on disk as feeds: recorded to MCAP they decode to exactly the data read
from the files."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import open3d as o3d
from typer.testing import CliRunner

from octodiff.cli.main import app
from octodiff.common.cloud_io import read_cloud
from octodiff.common.codec import decode
from octodiff.common.messages import DepthImage, PointCloud, TFMessage
from octodiff.sim_feeds.datasets import dataset_feed
from octodiff.sim_feeds.recording import RecordingReader


def test_kinect_pcd_sequence_records_as_point_clouds(tmp_path: Path, data_dir: Path) -> None:
    out = tmp_path / "kinect.mcap"
    r = CliRunner().invoke(app, ["sim", "record-dataset", str(data_dir / "pcl_kinect_sequence"),
                                 "-o", str(out), "--fleet", "lab", "--robot", "r1", "-q"])
    assert r.exit_code == 0, r.output
    assert json.loads(r.stdout.splitlines()[-1])["messages"] == 3
    rec = list(RecordingReader(out))
    assert [k for k, _, _ in rec] == ["octodiff/lab/r1/cloud"] * 3
    stamps = [ns for _, ns, _ in rec]
    assert stamps == sorted(stamps) and len(set(stamps)) == 3
    files = sorted((data_dir / "pcl_kinect_sequence").glob("*.pcd"))
    for (_, _, data), f in zip(rec, files, strict=True):
        msg = decode(data, PointCloud)
        want = read_cloud(f).points
        assert msg.points.tobytes() == want.tobytes()  # NaN rows included, bit for bit


def test_tum_sequence_feeds_poses_and_depth(tmp_path: Path) -> None:
    root = tmp_path / "rgbd_dataset_freiburg3_x"
    (root / "depth").mkdir(parents=True)
    lines, gt = [], []
    for i, t in enumerate([10.0, 10.5]):
        d = np.full((480, 640), 4000 + 100 * i, dtype=np.uint16)
        name = f"depth/{t:.6f}.png"
        o3d.t.io.write_image(str(root / name), o3d.t.geometry.Image(d))
        lines.append(f"{t:.6f} {name}")
        gt.append(f"{t:.6f} {i:.1f} 2 3 0 0 0.7071068 0.7071068")
    (root / "depth.txt").write_text("\n".join(lines) + "\n")
    (root / "rgb.txt").write_text("")
    (root / "groundtruth.txt").write_text("\n".join(gt) + "\n")
    feed = list(dataset_feed(root, "lab", "r1"))
    assert [k.rsplit("/", 2)[-2:] for k, _, _ in feed] == [["r1", "tf"], ["camera", "depth"]] * 2
    tf, depth = feed[2][1], feed[3][1]
    assert isinstance(tf, TFMessage) and isinstance(depth, DepthImage)
    m = tf.transforms[0].matrix()
    np.testing.assert_allclose(m[:3, 3], [1.0, 2.0, 3.0])
    np.testing.assert_allclose(m[:3, :3], [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-6)
    assert depth.depth_scale == 5000.0 and int(depth.depth[0, 0]) == 4100
    assert depth.intrinsics.fx == 535.4  # Freiburg 3 preset from the folder name
    assert feed[2][2] == feed[3][2] == 10_500_000_000
