"""`octodiff worldmodel` (sample, from-scene, check, show, export of a live planner) and
`octodiff regions from-worldmodel`."""

from __future__ import annotations

import json
import uuid
from pathlib import Path

import zenoh
from netutil import free_port
from typer.testing import CliRunner

from octodiff.cli.main import app
from octodiff.common.regions import RegionModel
from octodiff.common.scene_graph import SceneGraph
from octodiff.services.base import ServiceThread
from octodiff.services.session import zenoh_config
from octodiff.services.worldmodel import WorldModelService, WorldModelSettings
from octodiff.sim_feeds.scene import lab_rack
from octodiff.sim_feeds.world_model import sample_world_model

WATCHDOG_SECONDS = 60
runner = CliRunner()


def test_sample_check_show(tmp_path: Path) -> None:
    f = tmp_path / "wm.json"
    r = runner.invoke(app, ["worldmodel", "sample", "-o", str(f)])
    assert r.exit_code == 0, r.output
    g, _ = SceneGraph.load(f)
    assert list(g) == list(sample_world_model())
    r = runner.invoke(app, ["worldmodel", "check", str(f)])
    assert r.exit_code == 0, r.output
    summary = json.loads(r.stdout)
    assert summary["nodes"] == len(g) and summary["by_name"]["pallet"] == 12
    r = runner.invoke(app, ["worldmodel", "show", str(f), "--name", "pallet", "--format",
                            "json"])
    rows = json.loads(r.stdout)["nodes"]
    assert len(rows) == 12 and {x["name"] for x in rows} == {"pallet"}
    p1 = next(x for x in rows if x["id"] == "pallet-1")
    assert p1["position"] == [round(float(v), 3) for v in g.world_position("pallet-1")]
    r = runner.invoke(app, ["worldmodel", "show", str(f), "--name", "rack"])
    assert r.exit_code == 0 and "rack-1" in r.stdout and "revision 0" in r.stdout


def test_check_refuses_a_broken_file(tmp_path: Path) -> None:
    f = tmp_path / "bad.json"
    f.write_text(json.dumps({"nodes": [{"id": "a", "name": "box", "parent": "shelf-9"}]}))
    r = runner.invoke(app, ["worldmodel", "check", str(f)])
    assert r.exit_code == 2 and "parent 'shelf-9' is not in the graph" in r.output


def test_from_scene(tmp_path: Path) -> None:
    scene = lab_rack(0)
    sf = tmp_path / "rack.yaml"
    scene.save(sf)
    out = tmp_path / "rack.json"
    r = runner.invoke(app, ["worldmodel", "from-scene", str(sf), "-o", str(out)])
    assert r.exit_code == 0, r.output
    g, _ = SceneGraph.load(out)
    assert {o.id for o in scene.objects if not scene.is_dynamic(o.id)} == set(g.ids())


def test_export_of_a_live_planner(tmp_path: Path) -> None:
    fleet = "f" + uuid.uuid4().hex[:8]
    ep = f"tcp/127.0.0.1:{free_port()}"
    wm_file = tmp_path / "wm.json"
    sample_world_model().save(wm_file)
    with zenoh.open(zenoh_config(mode="peer", listen=[ep], multicast_scouting=False)) as s:
        svc = WorldModelService(WorldModelSettings(
            fleet=fleet, zenoh_mode="peer", multicast_scouting=False,
            worldmodel_file=str(wm_file)), session=s)
        with ServiceThread(svc):
            out = tmp_path / "now.json"
            r = runner.invoke(app, ["worldmodel", "export", "-o", str(out), "--fleet", fleet,
                                    "--mode", "peer", "--connect", ep, "--no-multicast"])
            assert r.exit_code == 0, r.output
            g, rev = SceneGraph.load(out)
            assert rev == 0 and list(g) == list(sample_world_model())
    # nobody there: a clear error, not a hang
    r = runner.invoke(app, ["worldmodel", "show", "--fleet", fleet, "--mode", "peer",
                            "--connect", f"tcp/127.0.0.1:{free_port()}", "--no-multicast",
                            "--timeout", "0.5", "--discover", "0.1"])
    assert r.exit_code == 2 and "no World Model answered" in r.output


def test_regions_from_worldmodel(tmp_path: Path) -> None:
    f = tmp_path / "wm.json"
    sample_world_model().save(f)
    out = tmp_path / "regions.yaml"
    r = runner.invoke(app, ["regions", "from-worldmodel", str(out), "--worldmodel", str(f)])
    assert r.exit_code == 0, r.output
    m = RegionModel.load(out)
    by = {str(x.id): x for x in m.regions}
    assert by["pallet-3"].expect == "occupied" and by["aisle-north"].expect == "free"
    assert json.loads(r.stdout)["regions"] == len(m.regions) > 100
    r = runner.invoke(app, ["regions", "from-worldmodel", str(out), "--worldmodel",
                            str(tmp_path / "nope.json")])
    assert r.exit_code == 2 and "nope.json" in r.output
