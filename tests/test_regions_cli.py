"""`octodiff regions list|add|remove FILE`, and the comparator's regions changed at runtime:
a running comparator (peer mode on loopback) picks up an added region and reports against
it, then forgets a removed one, without a restart."""

from __future__ import annotations

import json
import queue
import time
import uuid
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zenoh
from netutil import free_port, wait_alive
from typer.testing import CliRunner

from octodiff.cli.main import app
from octodiff.common.change_messages import ChangeReports
from octodiff.common.codec import ZENOH_ENCODING, decode, encode
from octodiff.common.keys import RobotKeys
from octodiff.common.map_delta import make_delta
from octodiff.common.map_messages import MapDelta
from octodiff.common.occupancy_map import OccupancyMap
from octodiff.common.regions import RegionModel, load_regions, region_from_box
from octodiff.services.base import ServiceThread
from octodiff.services.clusterer import ClustererService
from octodiff.services.comparator import ComparatorService, ComparatorSettings
from octodiff.services.session import zenoh_config

WATCHDOG_SECONDS = 90  # see conftest._watchdog

runner = CliRunner()
ENC = zenoh.Encoding(ZENOH_ENCODING)
#: The wall the synthetic map sees: a 0.4 x 0.4 m face at x = 1.0 m.
WALL_BOX = "0.9,-0.25,0.15,1.1,0.25,0.65"


def regions_cmd(*args: str) -> Any:
    return runner.invoke(app, ["regions", *args])


def wall_map() -> tuple[OccupancyMap, MapDelta]:
    """A map of one wall seen from the origin: occupied at x = 1 m, free in front of it."""
    rng = np.random.default_rng(7)
    pts = np.column_stack([np.full(4000, 1.0), rng.uniform(-0.2, 0.2, 4000),
                           rng.uniform(0.2, 0.6, 4000)])
    m = OccupancyMap(0.05)
    for _ in range(3):
        m.insert_point_cloud(pts, origin=[0.0, 0.0, 0.4], max_range=3.0)
    return m, make_delta(m, m.take_changed_blocks(), seq=1, stamp=2.0, scans=3)


# ---- the file commands ----------------------------------------------------------------------


def test_add_list_remove(tmp_path: Path) -> None:
    f = tmp_path / "regions.yaml"
    r = regions_cmd("add", str(f), "--id", "slot-1", "--state", "occupied", "--box",
                    "0,0,0,0.4,0.3,0.2")
    assert r.exit_code == 0, r.output
    assert json.loads(r.stdout) == {"added": "slot-1", "file": str(f), "regions": 1,
                                    "live": None}
    r = regions_cmd("add", str(f), "--id", "aisle", "--state", "free", "--box",
                    "1,0,0,2,1,1.5", "--yaw", "0.25")
    assert r.exit_code == 0, r.output
    m = load_regions(f)
    assert [str(i) for i in m.ids()] == ["slot-1", "aisle"]
    a = m.get("aisle")
    assert a.center == pytest.approx((1.5, 0.5, 0.75)) and a.size == pytest.approx((1, 1, 1.5))
    assert a.expect.value == "free" and a.yaw == 0.25
    assert m.get("slot-1").expect.value == "occupied"

    r = regions_cmd("list", str(f), "--format", "json")
    assert r.exit_code == 0
    assert RegionModel.model_validate(json.loads(r.stdout)) == m
    r = regions_cmd("list", str(f))
    assert r.exit_code == 0 and "slot-1" in r.stdout and "aisle" in r.stdout
    assert "2 region(s)" in r.stdout

    r = regions_cmd("remove", str(f), "--id", "slot-1")
    assert r.exit_code == 0, r.output
    assert json.loads(r.stdout)["regions"] == 1
    assert [str(i) for i in load_regions(f).ids()] == ["aisle"]


def test_integer_ids_in_a_file_match_their_text(tmp_path: Path) -> None:
    f = tmp_path / "regions.json"
    RegionModel(regions=[region_from_box(7, "0,0,0,1,1,1", "free")]).save(f)
    r = regions_cmd("add", str(f), "--id", "7", "--state", "free", "--box", "0,0,0,1,1,1")
    assert r.exit_code == 2 and "already exists" in r.output
    r = regions_cmd("remove", str(f), "--id", "7")
    assert r.exit_code == 0, r.output
    assert load_regions(f).regions == []


@pytest.mark.parametrize(("args", "message"), [
    (["--id", "a", "--state", "free", "--box", "0,0,0,1,1"], "6 numbers"),
    (["--id", "a", "--state", "free", "--box", "0,0,0,1,x,1"], "box value 5 ('x') is not a number"),
    (["--id", "a", "--state", "free", "--box", "0,0,1,1,1,1"], "not on z"),
    (["--id", "a", "--state", "full", "--box", "0,0,0,1,1,1"], "free or occupied"),
    (["--id", "slot-1", "--state", "free", "--box", "0,0,0,1,1,1"], "already exists"),
])
def test_bad_add_names_the_problem_and_leaves_the_file(tmp_path: Path, args: list[str],
                                                       message: str) -> None:
    f = tmp_path / "regions.yaml"
    assert regions_cmd("add", str(f), "--id", "slot-1", "--state", "occupied", "--box",
                       "0,0,0,0.4,0.3,0.2").exit_code == 0
    before = f.read_bytes()
    r = regions_cmd("add", str(f), *args)
    assert r.exit_code == 2
    assert message in r.output, r.output
    assert f.read_bytes() == before


def test_bad_files_and_ids(tmp_path: Path) -> None:
    f = tmp_path / "regions.yaml"
    RegionModel(regions=[region_from_box("a", "0,0,0,1,1,1", "free")]).save(f)
    before = f.read_bytes()
    r = regions_cmd("remove", str(f), "--id", "b")
    assert r.exit_code == 2 and "no region with id 'b' (known: a)" in r.output
    assert f.read_bytes() == before
    r = regions_cmd("list", str(tmp_path / "none.yaml"))
    assert r.exit_code == 2 and "none.yaml" in r.output
    r = regions_cmd("add", str(tmp_path / "r.txt"), "--id", "a", "--state", "free", "--box",
                    "0,0,0,1,1,1")
    assert r.exit_code == 2 and ".yaml" in r.output
    assert not (tmp_path / "r.txt").exists()
    broken = tmp_path / "broken.yaml"
    broken.write_text("regions:\n  - {id: a, center: [0, 0], size: [1, 1, 1], expect: free}\n")
    r = regions_cmd("remove", str(broken), "--id", "a")
    assert r.exit_code == 2 and "regions[0].center" in r.output
    r = regions_cmd("list", str(f), "--format", "xml")
    assert r.exit_code == 2 and "table or json" in r.output
    r = regions_cmd("remove", str(f), "--id", "a", "--fleet", "lab")
    assert r.exit_code == 2 and "--robot" in r.output
    assert f.read_bytes() == before


@pytest.mark.parametrize("command", [
    ["add", "--id", "b", "--state", "free", "--box", "0,0,0,1,1,1"],
    ["remove", "--id", "a"],
    ["from-worldmodel", "--worldmodel", "wm.json"],
])
def test_every_edit_has_the_live_options_and_checks_them_first(tmp_path: Path,
                                                               command: list[str]) -> None:
    name, *args = command
    f = tmp_path / "regions.yaml"
    RegionModel(regions=[region_from_box("a", "0,0,0,1,1,1", "free")]).save(f)
    before = f.read_bytes()
    r = regions_cmd(name, "--help")
    assert r.exit_code == 0
    for option in ("--robot", "--fleet", "--comparator", "--zenoh-config", "--mode",
                   "--connect", "--no-multicast", "--timeout"):
        assert option in r.output, (name, option)
    # a live option without --robot: refused before the edit (wm.json does not even exist)
    r = regions_cmd(name, str(f), *args, "--connect", "tcp/127.0.0.1:7447", "--timeout", "1")
    assert r.exit_code == 2 and "--fleet / --connect need --robot" in r.output, r.output
    assert f.read_bytes() == before
    r = regions_cmd(name, str(f), *args, "--timeout", "soon")
    assert r.exit_code == 2 and "Invalid value for '--timeout'" in r.output  # typed float


# ---- a running comparator -------------------------------------------------------------------


@pytest.fixture
def hub() -> Iterator[tuple[zenoh.Session, str]]:
    ep = f"tcp/127.0.0.1:{free_port()}"
    with zenoh.open(zenoh_config(mode="peer", multicast_scouting=False, listen=[ep])) as s:
        yield s, ep


def test_runtime_regions_reach_a_running_comparator(hub: tuple[zenoh.Session, str],
                                                    tmp_path: Path) -> None:
    s, ep = hub
    fleet = "t" + uuid.uuid4().hex[:10]
    common: dict[str, Any] = dict(fleet=fleet, robot="r1", zenoh_mode="peer", connect=[ep],
                                  multicast_scouting=False)
    live = ["--robot", "r1", "--fleet", fleet, "--mode", "peer", "--no-multicast", "--connect",
            ep]
    rk = RobotKeys(fleet, "r1")
    f = tmp_path / "regions.yaml"
    # the space in front of the wall should be free, and is: no change at first
    assert regions_cmd("add", str(f), "--id", "aisle", "--state", "free", "--box",
                       "0.3,-0.2,0.25,0.7,0.2,0.55").exit_code == 0
    _, delta = wall_map()
    comp = ComparatorService(ComparatorSettings(**common, regions_file=str(f), period=0.1))
    clus = ClustererService(ClustererService.Settings(**common))
    got: queue.Queue[bytes] = queue.Queue()
    sub = s.declare_subscriber(rk.changes, lambda smp: got.put(smp.payload.to_bytes()))

    def next_report(pred: Callable[[ChangeReports], bool]) -> ChangeReports:
        deadline = time.monotonic() + 15
        while time.monotonic() < deadline:
            try:
                rep = decode(got.get(timeout=0.5), ChangeReports)
            except queue.Empty:
                continue
            if pred(rep):
                return rep
        raise AssertionError("no such ChangeReports within 15 s")

    with ServiceThread(clus), ServiceThread(comp):
        wait_alive(s, clus, comp)
        s.put(rk.map_delta, encode(delta), encoding=ENC)
        first = next_report(lambda r: r.map_seq == 1)
        assert first.changes == ()
        # a region that should be free over the wall: the running comparator reports it
        r = regions_cmd("add", str(f), "--id", "wall", "--state", "free", "--box", WALL_BOX,
                        *live)
        assert r.exit_code == 0, r.output
        out = json.loads(r.stdout)
        assert out["live"]["robot"] == "r1" and out["live"]["service"] == "comparator"
        rep = next_report(lambda r: any(c.region == "wall" for c in r.changes))
        wall = [c for c in rep.changes if c.region == "wall"]
        assert len(wall) == 1 and wall[0].kind.value == "exceeding"
        assert 0.9 <= wall[0].center[0] <= 1.1
        assert all(c.region == "wall" for c in rep.changes)  # the aisle is still free
        assert comp.status().metrics["regions"] == 2
        assert [str(i) for i in comp.params.regions.ids()] == ["aisle", "wall"]  # type: ignore
        # removed again: the next cycle has no change
        r = regions_cmd("remove", str(f), "--id", "wall", *live)
        assert r.exit_code == 0, r.output
        next_report(lambda r: r.changes == ())
        assert comp.status().metrics["regions"] == 1
        assert comp.status().handler_errors == 0
    sub.undeclare()
    assert [str(i) for i in load_regions(f).ids()] == ["aisle"]


def test_live_update_refused_or_unanswered(hub: tuple[zenoh.Session, str],
                                           tmp_path: Path) -> None:
    s, ep = hub
    fleet = "t" + uuid.uuid4().hex[:10]
    live = ["--robot", "r1", "--fleet", fleet, "--mode", "peer", "--no-multicast", "--connect",
            ep, "--timeout", "1.5"]
    f = tmp_path / "regions.yaml"
    # nobody listening: the file changes, the command says the live update did not happen
    r = regions_cmd("add", str(f), "--id", "a", "--state", "free", "--box", "0,0,0,1,1,1",
                    *live)
    assert r.exit_code == 1 and "no confirmation" in r.output and "file is updated" in r.output
    assert [str(i) for i in load_regions(f).ids()] == ["a"]
    # a map-vs-map comparator refuses regions and keeps comparing against its map
    m, _ = wall_map()
    model = tmp_path / "model.bt"
    m.save(model)
    comp = ComparatorService(ComparatorSettings(fleet=fleet, robot="r1", zenoh_mode="peer",
                                                connect=[ep], multicast_scouting=False,
                                                model_file=str(model), sync_on_start=False))
    with ServiceThread(comp):
        wait_alive(s, comp)
        r = regions_cmd("add", str(f), "--id", "b", "--state", "free", "--box", "0,0,0,1,1,1",
                        *live)
        assert r.exit_code == 1 and "refused" in r.output and "mode 2" in r.output
        assert comp.params.regions is None
        assert comp.param_state().rejected == 1
