"""`octodiff map build|info|convert` from the command line, on real files."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import open3d as o3d
from typer.testing import CliRunner

from octodiff.cli.main import app
from octodiff.common.occupancy_map import CellState, OccupancyMap
from octodiff.common.octomap_io import load_octomap

runner = CliRunner()


def _last_json(output: str) -> dict:  # type: ignore[type-arg]
    return json.loads([ln for ln in output.splitlines() if ln.startswith("{")][-1])


def test_build_from_real_kinect_frames_then_info(tmp_path: Path, data_dir: Path) -> None:
    out = tmp_path / "kinect.bt"
    r = runner.invoke(app, ["map", "build", str(data_dir / "pcl_kinect_sequence"),
                            "--resolution", "0.05", "--max-range", "4", "-o", str(out), "-q"])
    assert r.exit_code == 0, r.output
    built = _last_json(r.stdout)
    assert built["scans"] == 3 and built["dropped_points"] > 0
    assert out.read_bytes().startswith(b"# Octomap OcTree binary file")
    m = OccupancyMap.load(out)
    assert built["leaves"] > 1000
    assert len(m.leaves()) > 1000
    # the desk is in front of the camera (optical z): occupied cells there, free in between
    occ = m.leaves()
    centers = occ.centers()[occ.log_odds >= 0]
    assert np.median(centers[:, 2]) > 0.5
    r = runner.invoke(app, ["map", "info", str(out), "--format", "json"])
    assert r.exit_code == 0, r.output
    info = json.loads(r.stdout)
    assert info["leaves"] == len(m.leaves())  # the .bt holds the max-likelihood, pruned tree
    assert info["occupied_leaves"] + info["free_leaves"] == info["leaves"]
    assert info["resolution"] == 0.05


def test_build_from_tum_layout_uses_poses(tmp_path: Path) -> None:
    """A tiny TUM sequence: two frames of a wall 1 m ahead, the camera moved 0.5 m along x
    between them; the map's wall spans both views."""
    root = tmp_path / "rgbd_dataset_freiburg1_test"
    (root / "depth").mkdir(parents=True)
    d = np.full((480, 640), 5000, dtype=np.uint16)  # 1.0 m at 5000 units per metre
    lines, gt = [], []
    for i, t in enumerate([1.0, 2.0]):
        name = f"depth/{t:.6f}.png"
        o3d.t.io.write_image(str(root / name), o3d.t.geometry.Image(d))
        lines.append(f"{t:.6f} {name}")
        gt.append(f"{t:.6f} {0.5 * i:.3f} 0 0 0 0 0 1")
    (root / "depth.txt").write_text("\n".join(lines) + "\n")
    (root / "rgb.txt").write_text("")
    (root / "groundtruth.txt").write_text("\n".join(gt) + "\n")
    out = tmp_path / "tum.ot"
    r = runner.invoke(app, ["map", "build", str(root), "-r", "0.05", "-o", str(out), "-q"])
    assert r.exit_code == 0, r.output
    m = OccupancyMap.load(out)
    q = m.query([[-0.2, 0.0, 1.02], [0.7, 0.0, 1.02], [0.25, 0.0, 0.5]])
    assert q.state.tolist() == [CellState.OCCUPIED, CellState.OCCUPIED, CellState.FREE]


def test_convert_round_trip_is_byte_identical(tmp_path: Path, data_dir: Path) -> None:
    src = data_dir / "octomap" / "geb079.bt"
    ot, bt = tmp_path / "g.ot", tmp_path / "g.bt"
    assert runner.invoke(app, ["map", "convert", str(src), str(ot)]).exit_code == 0
    assert runner.invoke(app, ["map", "convert", str(ot), str(bt)]).exit_code == 0
    assert bt.read_bytes() == src.read_bytes()
    assert load_octomap(ot).file_format == "ot"


def test_bad_input_gives_exit_2_and_a_message(tmp_path: Path, data_dir: Path) -> None:
    r = runner.invoke(app, ["map", "info", str(tmp_path / "missing.bt")])
    assert r.exit_code == 2 and "missing.bt" in r.output
    junk = tmp_path / "junk.bt"
    junk.write_bytes(b"# Octomap OcTree binary file\nid OcTree\nsize 10\nres 0.1\ndata\n\x03")
    r = runner.invoke(app, ["map", "info", str(junk)])
    assert r.exit_code == 2 and "truncated" in r.output
    r = runner.invoke(app, ["map", "build", str(data_dir / "pcl_kinect_sequence"), "-r", "0.05",
                            "-o", str(tmp_path / "x.txt")])
    assert r.exit_code == 2 and ".bt or .ot" in r.output
    r = runner.invoke(app, ["map", "build", str(data_dir / "pcl_kinect_sequence"), "-r", "-1",
                            "-o", str(tmp_path / "x.bt")])
    assert r.exit_code == 2 and "resolution" in r.output
    r = runner.invoke(app, ["map", "build", str(data_dir / "pcl_kinect_sequence"), "-r", "0.1",
                            "--origin", "1,2", "-o", str(tmp_path / "x.bt")])
    assert r.exit_code == 2 and "--origin" in r.output
