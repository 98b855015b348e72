"""`octodiff watch`: run against real services (comparator + clusterer, peer mode on
loopback) while a change flows through them and the World Model announces an update and a
notification; the rendered view names the robot, the services, the change and the update."""

from __future__ import annotations

import os
import queue
import signal
import subprocess
import sys
import time
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zenoh
from netutil import free_port

from octodiff.cli.watch_cmd import WatchState, notification_type, wm_updates
from octodiff.common.change_messages import ChangeReports
from octodiff.common.codec import ZENOH_ENCODING, decode, encode
from octodiff.common.keys import RobotKeys, WorldModelKeys
from octodiff.common.map_delta import make_delta
from octodiff.common.occupancy_map import OccupancyMap
from octodiff.common.regions import RegionModel, region_from_box
from octodiff.common.scene_graph import SceneNode
from octodiff.common.worldmodel_messages import (
    EventKind,
    Notification,
    ObjectEvent,
    WorldModelDelta,
    WorldModelUpdate,
)
from octodiff.services.base import ServiceThread
from octodiff.services.clusterer import ClustererService
from octodiff.services.comparator import ComparatorService, ComparatorSettings
from octodiff.services.session import zenoh_config

WATCHDOG_SECONDS = 90  # see conftest._watchdog

ENC = zenoh.Encoding(ZENOH_ENCODING)
BLOCK = zenoh.CongestionControl.BLOCK


@pytest.fixture
def hub() -> Iterator[tuple[zenoh.Session, str]]:
    ep = f"tcp/127.0.0.1:{free_port()}"
    with zenoh.open(zenoh_config(mode="peer", multicast_scouting=False, listen=[ep])) as s:
        yield s, ep


def wall_delta() -> Any:
    """The map delta of one wall seen from the origin (occupied at x = 1 m)."""
    rng = np.random.default_rng(7)
    pts = np.column_stack([np.full(4000, 1.0), rng.uniform(-0.2, 0.2, 4000),
                           rng.uniform(0.2, 0.6, 4000)])
    m = OccupancyMap(0.05)
    for _ in range(3):
        m.insert_point_cloud(pts, origin=[0.0, 0.0, 0.4], max_range=3.0)
    return make_delta(m, m.take_changed_blocks(), seq=1, stamp=2.0, scans=3)


def wm_delta(revision: int, object_id: str) -> WorldModelDelta:
    node = SceneNode(id=object_id, name="obstacle", revision=revision)
    ev = ObjectEvent(kind=EventKind.OBSTACLE, object_id=object_id, name="obstacle",
                     center=(1.0, 0.0, 0.4), size=(0.1, 0.4, 0.4))
    return WorldModelDelta(from_revision=revision - 1, to_revision=revision, updates=(
        WorldModelUpdate(revision=revision, event=ev, nodes=(node,)),))


def test_watch_shows_robots_services_changes_and_world_model(
        hub: tuple[zenoh.Session, str], tmp_path: Path) -> None:
    s, ep = hub
    fleet = "t" + uuid.uuid4().hex[:10]
    common: dict[str, Any] = dict(fleet=fleet, robot="r7", zenoh_mode="peer", connect=[ep],
                                  multicast_scouting=False)
    rk, wk = RobotKeys(fleet, "r7"), WorldModelKeys(fleet)
    regions = tmp_path / "regions.yaml"
    RegionModel(regions=[region_from_box("wall", "0.9,-0.25,0.15,1.1,0.25,0.65", "free")]
                ).save(regions)
    comp = ComparatorService(ComparatorSettings(**common, regions_file=str(regions),
                                                period=0.1))
    clus = ClustererService(ClustererService.Settings(**common))
    got: queue.Queue[bytes] = queue.Queue()
    sub = s.declare_subscriber(rk.changes, lambda smp: got.put(smp.payload.to_bytes()))
    exe = Path(sys.executable).with_name("octodiff")
    cmd = [str(exe)] if exe.exists() else [sys.executable, "-m", "octodiff.cli.main"]
    with ServiceThread(clus), ServiceThread(comp):
        p = subprocess.Popen([*cmd, "watch", "--fleet", fleet, "--mode", "peer",
                              "--no-multicast", "--connect", ep, "--refresh", "0.3",
                              "--discover", "0.5"], stdout=subprocess.PIPE,
                             stderr=subprocess.PIPE, text=True, env=dict(os.environ))
        try:
            assert p.stderr is not None
            line = p.stderr.readline()  # said once its subscribers are declared
            assert line.startswith(f"watching fleet {fleet}"), line
            s.put(rk.map_delta, encode(wall_delta()), encoding=ENC, congestion_control=BLOCK)
            rep = decode(got.get(timeout=15), ChangeReports)
            assert [c.region for c in rep.changes] == ["wall"]
            s.put(wk.delta, encode(wm_delta(1, "r7-obstacle-1")), encoding=ENC,
                  congestion_control=BLOCK)
            s.put(wk.notify, encode(Notification(stamp=2.0, kind="obstacle_in_aisle",
                                                 text="obstacle in aisle 3")),
                  encoding=ENC, congestion_control=BLOCK)
            time.sleep(1.0)  # the view's peer gets them a moment after ours
        finally:
            p.send_signal(signal.SIGINT)
            out, err = p.communicate(timeout=20)
    sub.undeclare()
    assert p.returncode == 0, err
    assert "robots r7" in out
    lines = out.splitlines()
    for svc in ("comparator", "clusterer"):
        row = [ln for ln in lines if f" {svc} " in ln]
        assert len(row) == 1 and "r7" in row[0] and "running" in row[0], out
    rows = [ln for ln in out.splitlines() if "exceeding" in ln]
    assert len(rows) == 1 and "wall" in rows[0] and "r7" in rows[0], out
    assert "World Model revision 1" in out
    assert any("obstacle" in ln and "r7-obstacle-1" in ln for ln in out.splitlines()), out
    assert "obstacle in aisle 3" in out
    # the counters came from the services' status replies: the comparator ran its cycles
    comp_row = next(ln for ln in lines if " comparator " in ln)
    assert "regions=1" in comp_row and "cycles=" in comp_row, comp_row


def test_world_model_adapter_and_state() -> None:
    ups = wm_updates(wm_delta(4, "box-9"))
    assert [(u.op, u.object_id, u.revision) for u in ups] == [("obstacle", "box-9", 4)]
    edit = WorldModelDelta(from_revision=4, to_revision=5, updates=(WorldModelUpdate(
        revision=5, nodes=(SceneNode(id="rack-1", name="rack"),)),))
    assert [(u.op, u.object_id) for u in wm_updates(edit)] == [("edit", "rack-1")]
    st = WatchState("f", keep=2)
    for d in (wm_delta(1, "a"), wm_delta(2, "b"), wm_delta(3, "c")):
        st.on_wm_delta(wm_updates(d))
    assert st.wm_revision == 3 and [u.object_id for u in st.wm_log] == ["b", "c"]
    st.on_alive("octodiff/f/r1/alive/mapper", True)
    st.on_alive("octodiff/f/worldmodel/alive/worldmodel", True)
    st.on_alive("not/an/octodiff/key", True)
    assert st.alive == {("r1", "mapper"), ("worldmodel", "worldmodel")}
    assert st.robots == ["r1"]
    st.on_alive("octodiff/f/r1/alive/mapper", False)
    assert st.alive == {("worldmodel", "worldmodel")}


def test_notifications_follow_the_registered_type() -> None:
    assert notification_type() is Notification
