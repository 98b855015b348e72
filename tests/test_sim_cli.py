"""`octodiff sim scene | record | info`."""

from __future__ import annotations

import json
from pathlib import Path

from typer.testing import CliRunner

from octodiff.cli.main import app
from octodiff.common.keys import RobotKeys
from octodiff.common.messages import DepthImage
from octodiff.sim_feeds.recording import RecordingReader
from octodiff.sim_feeds.scene import Scene, lab_rack, supermarket

runner = CliRunner()


def last_json(output: str) -> dict[str, object]:
    line = [ln for ln in output.splitlines() if ln.startswith("{")][-1]
    out: dict[str, object] = json.loads(line)
    return out


def test_scene(tmp_path: Path) -> None:
    p = tmp_path / "scene.yaml"
    res = runner.invoke(app, ["sim", "scene", "lab-rack", "--seed", "4", "-o", str(p)])
    assert res.exit_code == 0, res.output
    assert Scene.load(p) == lab_rack(4)
    q = tmp_path / "market.json"
    res = runner.invoke(app, ["sim", "scene", "supermarket", "--seed", "2", "-o", str(q)])
    assert res.exit_code == 0, res.output
    assert Scene.load(q) == supermarket(2)
    assert last_json(res.output)["objects"] == len(supermarket(2).objects)
    res = runner.invoke(app, ["sim", "scene", "moon", "-o", str(q)])
    assert res.exit_code != 0


def test_record_and_info(tmp_path: Path) -> None:
    scene = tmp_path / "scene.yaml"
    run = tmp_path / "run.mcap"
    assert runner.invoke(app, ["sim", "scene", "lab-rack", "-o", str(scene)]).exit_code == 0
    res = runner.invoke(app, ["sim", "record", "--scene", str(scene), "--trajectory",
                              "arm-sweep", "--duration", "1", "--fps", "5", "-o", str(run),
                              "--fleet", "lab", "--robot", "ur5", "--quiet"])
    assert res.exit_code == 0, res.output
    assert last_json(res.output)["frames"] == 5
    rk = RobotKeys("lab", "ur5")
    with RecordingReader(run) as r:
        assert r.counts() == {rk.depth: 5, rk.color: 5, rk.tf: 5}
        msgs = [m for _, _, m in r.decoded(rk.depth, DepthImage)]
        assert [m.stamp for m in msgs] == [0.0, 0.2, 0.4, 0.6, 0.8]
        assert msgs[0].depth.shape == (480, 640) and (msgs[0].depth > 0).mean() > 0.5

    res = runner.invoke(app, ["sim", "info", str(run), "--format", "json"])
    assert res.exit_code == 0, res.output
    info = last_json(res.output)
    assert info["messages"] == 15 and info["duration_s"] == 0.8
    keys = info["keys"]
    assert isinstance(keys, dict)
    assert keys[rk.depth]["count"] == 5 and keys[rk.depth]["rate_hz"] == 5.0
    assert keys[rk.tf]["schema"] == "octodiff.TFMessage"
    res = runner.invoke(app, ["sim", "info", str(run), "--selector", "octodiff/lab/*/tf"])
    assert res.exit_code == 0, res.output
    assert rk.tf in res.output and rk.depth not in res.output


def test_record_loop_drive_qvga(tmp_path: Path) -> None:
    scene = tmp_path / "market.yaml"
    run = tmp_path / "drive.mcap"
    assert runner.invoke(app, ["sim", "scene", "supermarket", "-o", str(scene)]).exit_code == 0
    res = runner.invoke(app, ["sim", "record", "--scene", str(scene), "--trajectory",
                              "loop-drive", "--duration", "0.5", "--fps", "4", "--resolution",
                              "qvga", "--no-color", "--ideal", "-o", str(run)])
    assert res.exit_code == 0, res.output
    with RecordingReader(run) as r:
        assert r.counts() == {RobotKeys("sim", "robot1").depth: 2,
                              RobotKeys("sim", "robot1").tf: 2}


def test_errors(tmp_path: Path) -> None:
    scene = tmp_path / "scene.yaml"
    assert runner.invoke(app, ["sim", "scene", "lab-rack", "-o", str(scene)]).exit_code == 0
    out = str(tmp_path / "x.mcap")
    base = ["sim", "record", "--scene", str(scene), "--duration", "1", "--fps", "5", "-o", out]
    res = runner.invoke(app, [*base, "--robot", "a/b"])
    assert res.exit_code == 2 and "robot" in res.output
    res = runner.invoke(app, [*base, "--trajectory", "loop-drive"])  # the lab has no aisle
    assert res.exit_code == 2 and "loop" in res.output
    res = runner.invoke(app, [*base[:-2], "--fps", "0", "-o", out])
    assert res.exit_code == 2
    bad = tmp_path / "not.mcap"
    bad.write_bytes(b"nope")
    assert runner.invoke(app, ["sim", "info", str(bad)]).exit_code == 2
