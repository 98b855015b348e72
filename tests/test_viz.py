"""The viz service and `octodiff view`: a short pipeline run recorded to .rrd and read back
with Rerun's own reader (entities, timelines, row and box counts, the blueprint); the data
served over gRPC (and the web viewer) and pulled by Rerun's CLI; the data sent to a Rerun
server started here; the viewer command `octodiff view` would run."""

from __future__ import annotations

import json
import os
import queue
import signal
import subprocess
import sys
import urllib.request
import uuid
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pytest
import zenoh
from netutil import alive, free_port, wait_alive, wait_for
from rerun.chunk import ChunkStore, RrdReader

from octodiff.cli.view_cmd import rerun_executable, viewer_command
from octodiff.common.camera import Intrinsics
from octodiff.common.change_messages import ChangeReports, WireChangeReport
from octodiff.common.change_report import ChangeKind
from octodiff.common.codec import ZENOH_ENCODING, decode, encode
from octodiff.common.keys import RobotKeys
from octodiff.common.map_messages import PosedDepth
from octodiff.common.regions import RegionModel, region_from_box
from octodiff.services.base import ServiceThread
from octodiff.services.clusterer import ClustererService
from octodiff.services.comparator import ComparatorService, ComparatorSettings
from octodiff.services.mapper import MapperService, MapperSettings
from octodiff.services.session import zenoh_config
from octodiff.services.viz import ENTITIES, TIMELINE, VizService, VizSettings
from octodiff.sim_feeds.camera import NoiseConfig, PoseErrorConfig, render_sequence
from octodiff.sim_feeds.scenarios import object_box
from octodiff.sim_feeds.scene import ObjectKind, lab_rack
from octodiff.sim_feeds.trajectory import ArmSweep

WATCHDOG_SECONDS = 120  # see conftest._watchdog
# files pulled from a live stream have no footer: Rerun's reader says so, and reads them whole
pytestmark = pytest.mark.filterwarnings("ignore:RRD file has no footer")

ENC = zenoh.Encoding(ZENOH_ENCODING)
BLOCK = zenoh.CongestionControl.BLOCK
DATA = Path(__file__).parent / "data"
KINECT = DATA / "pcl_kinect_sequence" / "frame_20121214T142255.814212.pcd"
ENV = {**os.environ, "RERUN_ANALYTICS": "0", "RUST_LOG": "warn"}
VIEW_NAMES = {"World", "Camera", "Changes", "Counters"}


@pytest.fixture
def hub() -> Iterator[tuple[zenoh.Session, str]]:
    ep = f"tcp/127.0.0.1:{free_port()}"
    with zenoh.open(zenoh_config(mode="peer", multicast_scouting=False, listen=[ep])) as s:
        yield s, ep


@pytest.fixture
def common(hub: tuple[zenoh.Session, str]) -> dict[str, Any]:
    return dict(fleet="t" + uuid.uuid4().hex[:10], robot="r1", zenoh_mode="peer",
                connect=[hub[1]], multicast_scouting=False)


def store_of(path: Path) -> ChunkStore:
    return RrdReader(path).stream().collect()


def chunks_of(path: Path, entity: str) -> list[Any]:
    return [c for c in RrdReader(path).stream() if c.entity_path == entity]


def column(chunks: list[Any], name: str) -> list[Any]:
    """Every row of component column ``name`` over ``chunks`` (in the order written)."""
    out: list[Any] = []
    for c in chunks:
        rb: pa.RecordBatch = c.to_record_batch()
        if name in rb.schema.names:
            out += rb.column(name).to_pylist()
    return out


def view_names(path: Path) -> set[str]:
    r = RrdReader(path)
    (bp,) = r.blueprints()
    names: set[str] = set()
    for c in r.stream(store=bp):
        rb = c.to_record_batch()
        if "ViewBlueprint:display_name" in rb.schema.names:
            for row in rb.column("ViewBlueprint:display_name").to_pylist():
                names |= set(row or ())
    return names


def report(kind: str, lo: tuple[float, float, float], hi: tuple[float, float, float]
           ) -> WireChangeReport:
    c = tuple((a + b) / 2 for a, b in zip(lo, hi, strict=True))
    v = float(np.prod(np.subtract(hi, lo)))
    return WireChangeReport(kind=ChangeKind(kind), center=c, volume=v, bbox_min=lo,
                            bbox_max=hi, cells=8, confidence=0.9)


# --------------------------------------------------------------------------------------------


def test_pipeline_run_recorded_and_read_back(hub: tuple[zenoh.Session, str],
                                             common: dict[str, Any], tmp_path: Path) -> None:
    """mapper -> comparator (regions) -> clusterer, with viz saving an .rrd."""
    s, _ = hub
    rk = RobotKeys(common["fleet"], "r1")
    scene = lab_rack(0)
    boxes = sorted(o.id for o in scene.of_kind(ObjectKind.BOX))
    # a region that should be free over a box that is there: one exceeding change in it
    b0 = object_box(scene, boxes[0])
    b1 = object_box(scene, boxes[1])
    regions = RegionModel(regions=[region_from_box("slot-free", b0, "free"),
                                   region_from_box("slot-occ", b1, "occupied")])
    regions_file = tmp_path / "regions.yaml"
    regions.save(regions_file)
    rrd = tmp_path / "run.rrd"
    traj = ArmSweep.for_rack(scene)
    k = Intrinsics.kinect_qvga()
    n_frames = 6
    frames = list(render_sequence(scene, traj, k, NoiseConfig.ideal(seed=1),
                                  fps=n_frames / traj.duration,
                                  pose_error=PoseErrorConfig.none()))
    mapper = MapperService(MapperSettings(**common, resolution=0.05, delta_period=0.1))
    comp = ComparatorService(ComparatorSettings(**common, regions_file=str(regions_file),
                                                period=0.2))
    clus = ClustererService(ClustererService.Settings(**common))
    viz = VizService(VizSettings(**common, save=str(rrd), background=str(KINECT),
                                 background_max_points=20_000, regions_period=0.2,
                                 params={"depth_every": 2, "map_period": 0.2}))
    got: queue.Queue[bytes] = queue.Queue()
    sub = s.declare_subscriber(rk.changes, lambda smp: got.put(smp.payload.to_bytes()))
    last: list[ChangeReports] = []
    with ServiceThread(comp), ServiceThread(clus), ServiceThread(mapper), ServiceThread(viz):
        wait_alive(s, comp, clus, mapper, viz)
        # viz shows the comparator's regions once it has a sensor time
        for i, f in enumerate(frames):
            s.put(rk.scan_depth, encode(PosedDepth(stamp=f.stamp, depth=f.depth,
                                                   intrinsics=f.intrinsics, pose=f.true_pose,
                                                   seq=i)), encoding=ENC,
                  congestion_control=BLOCK)

        def settled() -> bool:
            while not got.empty():
                last.append(decode(got.get(), ChangeReports))
            return bool(last) and last[-1].scans == n_frames and any(
                c.region == "slot-free" for c in last[-1].changes)

        wait_for(settled, 45, "changes over every frame")
        wait_for(lambda: viz.status().metrics.get("regions") == 2.0, 15, "regions in viz")

        def viz_caught_up() -> bool:  # the pipeline is quiet now: nothing more comes
            settled()
            st = viz.status()
            return sum(c.handled for c in st.keys if c.key == rk.changes) == len(last) and \
                sum(c.handled for c in st.keys if c.key == rk.scan_depth) == n_frames

        wait_for(viz_caught_up, 15, "viz handled what the test saw")
    sub.undeclare()
    final = last[-1]
    ex = [c for c in final.changes if c.kind is ChangeKind.EXCEEDING]
    assert any(c.region == "slot-free" for c in ex)

    r = RrdReader(rrd)
    assert len(r.recordings()) == 1 and r.recordings()[0].application_id == "octodiff"
    assert len(r.blueprints()) == 1
    assert view_names(rrd) == VIEW_NAMES
    st = store_of(rrd)
    schema = st.schema()
    paths = set(schema.entity_paths())
    for p in ("/world/background", "/world/camera", "/world/camera/image",
              "/world/camera/image/depth", "/world/map/occupied", "/world/regions/free",
              "/world/regions/occupied", "/world/changes/exceeding", "/world/changes/missing",
              "/log/changes", "/counters/frames", "/counters/changes/exceeding"):
        assert p in paths, (p, sorted(paths))
    # the documented tree is the whole tree
    assert paths - {"/__properties"} <= {"/" + e for e in ENTITIES}, sorted(paths)
    timelines = {c.name for c in schema.index_columns()}
    assert TIMELINE in timelines, timelines
    # one camera pose per frame, a depth image every second frame
    assert len(column(chunks_of(rrd, "/world/camera"), "Transform3D:translation")) == n_frames
    assert len(column(chunks_of(rrd, "/world/camera/image/depth"),
                      "DepthImage:buffer")) == n_frames // 2
    # the background: exactly the requested number of the real Kinect cloud's points
    (bg,) = column(chunks_of(rrd, "/world/background"), "Points3D:positions")
    assert len(bg) == 20_000
    # the regions: one free (its label is its id), one occupied
    assert column(chunks_of(rrd, "/world/regions/free"), "Boxes3D:labels")[-1] == ["slot-free"]
    assert column(chunks_of(rrd, "/world/regions/occupied"), "Boxes3D:labels")[-1] \
        == ["slot-occ"]
    # one row per ChangeReports handled; the last row holds the final exceeding boxes
    ex_rows = column(chunks_of(rrd, "/world/changes/exceeding"), "Boxes3D:half_sizes")
    assert len(ex_rows) == len(last)
    assert len(ex_rows[-1]) == len(ex)
    counts = column(chunks_of(rrd, "/counters/changes/exceeding"), "Scalars:scalars")
    assert [int(v[0]) for v in counts][-1] == len(ex)
    texts = [t for row in column(chunks_of(rrd, "/log/changes"), "TextLog:text") for t in row]
    assert any("exceeding" in t and "region slot-free" in t for t in texts), texts


def test_bad_background_fails_the_start(common: dict[str, Any], tmp_path: Path) -> None:
    bad = tmp_path / "scene.ply"
    bad.write_text("not a ply file\n")
    viz = VizService(VizSettings(**common, save=str(tmp_path / "x.rrd"), background=str(bad)))
    with pytest.raises(ValueError, match="scene.ply"):
        ServiceThread(viz).start()
    assert not (tmp_path / "x.rrd").exists()


def test_two_outputs_are_refused() -> None:
    with pytest.raises(ValueError, match="one output"):
        VizSettings(robot="r1", save="a.rrd", rerun_serve=True)


def _octodiff() -> list[str]:
    exe = Path(sys.executable).with_name("octodiff")
    return [str(exe)] if exe.exists() else [sys.executable, "-m", "octodiff.cli.main"]


def _pull(url: str, out: Path, until: Callable[[Path], bool], timeout: float = 30.0) -> None:
    """Rerun's CLI as a client of ``url``, saving what it receives to ``out``, until
    ``until(out)`` holds."""
    p = subprocess.Popen([rerun_executable(), "--connect", url, "--save", str(out), "--bind",
                          "127.0.0.1"], env=ENV, stdout=subprocess.DEVNULL,
                         stderr=subprocess.PIPE)
    try:
        wait_for(lambda: until(out), timeout, f"data from {url} in {out.name}")
    finally:
        p.send_signal(signal.SIGINT)
        try:
            p.wait(10)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()


def _rows(path: Path, entity: str, name: str) -> int:
    """Rows of ``entity``'s column ``name`` written to ``path`` so far (-1: none readable)."""
    if not path.exists() or path.stat().st_size == 0:
        return -1
    try:
        return len(column(chunks_of(path, entity), name))
    except Exception:  # still being written
        return -1


def test_serve_grpc_and_web_viewer(hub: tuple[zenoh.Session, str], common: dict[str, Any],
                                   tmp_path: Path) -> None:
    """`octodiff run viz --set rerun_serve=true`: a Rerun client pulls the data (with the
    blueprint) from its gRPC port; its web port serves the viewer's page."""
    s, ep = hub
    rk = RobotKeys(common["fleet"], "r1")
    grpc, web = free_port(), free_port()
    p = subprocess.Popen([*_octodiff(), "run", "viz", "--fleet", common["fleet"], "--robot",
                          "r1", "--mode", "peer", "--no-multicast", "--connect", ep,
                          "--set", "rerun_serve=true", "--set", f"rerun_grpc_port={grpc}",
                          "--set", f"rerun_web_port={web}", "--log-level", "WARNING"],
                         env=ENV, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        wait_for(lambda: alive(s, rk.alive("viz")), 60, "viz alive")
        msg = ChangeReports(stamp=3.0, source="r1", changes=(
            report("exceeding", (0.0, 0.0, 0.0), (0.2, 0.2, 0.2)),
            report("exceeding", (1.0, 0.0, 0.0), (1.1, 0.1, 0.1)),
            report("missing", (0.0, 1.0, 0.0), (0.3, 1.3, 0.3))))
        s.put(rk.changes, encode(msg), encoding=ENC, congestion_control=BLOCK)
        out = tmp_path / "pulled.rrd"
        _pull(f"rerun+http://127.0.0.1:{grpc}/proxy", out,
              lambda f: _rows(f, "/world/changes/missing", "Boxes3D:half_sizes") == 1)
        page = urllib.request.urlopen(f"http://127.0.0.1:{web}/", timeout=10).read()
        assert b"<html" in page.lower() or b"<!doctype html" in page.lower()
    finally:
        p.send_signal(signal.SIGINT)
        try:
            rc = p.wait(20)
        except subprocess.TimeoutExpired:
            p.kill()
            rc = p.wait()
    assert rc == 0, p.stderr.read() if p.stderr else ""
    ex = column(chunks_of(out, "/world/changes/exceeding"), "Boxes3D:half_sizes")
    assert [len(row) for row in ex] == [2]
    assert view_names(out) == VIEW_NAMES


def test_connect_to_a_rerun_server(hub: tuple[zenoh.Session, str], common: dict[str, Any],
                                   tmp_path: Path) -> None:
    """`rerun_connect`: the service streams to a Rerun gRPC server started here, which saves
    what it receives."""
    s, _ = hub
    rk = RobotKeys(common["fleet"], "r1")
    port = free_port()
    out = tmp_path / "server.rrd"
    server = subprocess.Popen([rerun_executable(), "--serve-grpc", "--bind", "127.0.0.1",
                               "--port", str(port), "--save", str(out)], env=ENV,
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        wait_for(lambda: out.exists(), 20, "rerun server up")
        viz = VizService(VizSettings(**common,
                                     rerun_connect=f"rerun+http://127.0.0.1:{port}/proxy"))
        with ServiceThread(viz):
            wait_alive(s, viz)
            for i in range(3):
                msg = ChangeReports(stamp=1.0 + i, source="r1", changes=tuple(
                    report("missing", (0.1 * j, 0.0, 0.0), (0.1 * j + 0.05, 0.05, 0.05))
                    for j in range(i + 1)))
                s.put(rk.changes, encode(msg), encoding=ENC, congestion_control=BLOCK)
            wait_for(lambda: viz.status().keys and sum(
                c.handled for c in viz.status().keys if c.key == rk.changes) == 3, 15,
                "changes handled")
        wait_for(lambda: _rows(out, "/world/changes/missing", "Boxes3D:half_sizes") == 3, 20,
                 "data saved")
    finally:
        server.send_signal(signal.SIGINT)
        try:
            server.wait(10)
        except subprocess.TimeoutExpired:
            server.kill()
            server.wait()
    rows = column(chunks_of(out, "/world/changes/missing"), "Boxes3D:half_sizes")
    assert [len(r) for r in rows] == [1, 2, 3]
    assert view_names(out) == VIEW_NAMES


# ---- octodiff view -------------------------------------------------------------------------


def test_view_dry_run_prints_the_viewer_command_and_writes_the_blueprint(tmp_path: Path
                                                                          ) -> None:
    rrd = tmp_path / "some.rrd"
    rrd.write_bytes(b"")  # only its existence is checked
    p = subprocess.run([*_octodiff(), "view", str(rrd), "--dry-run", "--blueprint-out",
                        str(tmp_path / "bp.rbl")], capture_output=True, text=True, env=ENV,
                       timeout=60)
    assert p.returncode == 0, p.stderr
    cmd = json.loads(p.stdout)["command"]
    assert Path(cmd[0]).name == "rerun" and Path(cmd[0]).is_file()
    assert cmd[1:] == [str(rrd), str(tmp_path / "bp.rbl")]
    assert view_names(tmp_path / "bp.rbl") == VIEW_NAMES
    assert RrdReader(tmp_path / "bp.rbl").blueprints()[0].application_id == "octodiff"


def test_view_connect_and_bad_input(tmp_path: Path) -> None:
    bp = tmp_path / "bp.rbl"
    cmd = viewer_command(None, "rerun+http://127.0.0.1:9876/proxy", bp)
    assert cmd[1:] == ["--connect", "rerun+http://127.0.0.1:9876/proxy", str(bp)]
    with pytest.raises(ValueError, match="no such file"):
        viewer_command(tmp_path / "nope.rrd", None, bp)
    with pytest.raises(ValueError, match="one of"):
        viewer_command(None, None, bp)
    with pytest.raises(ValueError, match="rerun"):
        viewer_command(None, "http://example.org/x", bp)
    p = subprocess.run([*_octodiff(), "view", str(tmp_path / "nope.rrd"), "--dry-run"],
                       capture_output=True, text=True, env=ENV, timeout=60)
    assert p.returncode == 2 and "nope.rrd" in p.stderr



def test_one_clock_per_timeline(hub: tuple[zenoh.Session, str], common: dict[str, Any],
                                tmp_path: Path) -> None:
    """A simulated run (stamps in seconds) that also gets a wall-clock stamp: one timeline
    takes one type, so the stranger is shown at the newest sensor time and the file stays
    valid (Rerun refuses to close a file whose timeline changed type)."""
    s, _ = hub
    rk = RobotKeys(common["fleet"], "r1")
    rrd = tmp_path / "clocks.rrd"
    viz = VizService(VizSettings(**common, save=str(rrd), comparator=""))
    stamps = (1.0, 1.7e9, 2.5)
    with ServiceThread(viz):
        wait_alive(s, viz)
        for t in stamps:
            msg = ChangeReports(stamp=t, source="r1", changes=(
                report("exceeding", (0.0, 0.0, 0.0), (0.1, 0.1, 0.1)),))
            s.put(rk.changes, encode(msg), encoding=ENC, congestion_control=BLOCK)
        wait_for(lambda: sum(c.handled for c in viz.status().keys if c.key == rk.changes)
                 == len(stamps), 15, "changes handled")
    times: list[Any] = []
    for c in chunks_of(rrd, "/world/changes/exceeding"):
        rb = c.to_record_batch()
        assert pa.types.is_duration(rb.schema.field(TIMELINE).type)
        times += rb.column(TIMELINE).cast(pa.int64()).to_pylist()
    assert sorted(times) == [1_000_000_000, 1_000_000_000, 2_500_000_000]
