"""The mapper's snapshot file over real Zenoh sessions (peers on 127.0.0.1): written
periodically and at a clean stop, read back at start (same map, byte for byte), a corrupt one
moved aside, and a SIGKILL in the middle of a run never leaves a torn file."""

from __future__ import annotations

import logging
import os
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
from netutil import free_port, wait_for
from pydantic import ValidationError

from octodiff.common.camera import Intrinsics
from octodiff.common.codec import ZENOH_ENCODING, decode, encode
from octodiff.common.keys import RobotKeys
from octodiff.common.map_messages import MapSnapshot, PosedDepth
from octodiff.common.occupancy_map import OccupancyMap
from octodiff.common.octomap_io import read_octomap
from octodiff.services.base import ServiceThread
from octodiff.services.mapper import MapperService, MapperSettings, read_snapshot
from octodiff.services.session import zenoh_config
from octodiff.sim_feeds.camera import NoiseConfig, PoseErrorConfig, render_sequence
from octodiff.sim_feeds.scene import lab_rack
from octodiff.sim_feeds.trajectory import ArmSweep

WATCHDOG_SECONDS = 120  # see conftest._watchdog
ENC = zenoh.Encoding(ZENOH_ENCODING)
QVGA = Intrinsics.kinect_qvga()


@pytest.fixture
def hub() -> Iterator[tuple[zenoh.Session, str]]:
    ep = f"tcp/127.0.0.1:{free_port()}"
    with zenoh.open(zenoh_config(mode="peer", multicast_scouting=False, listen=[ep])) as s:
        yield s, ep


@pytest.fixture
def common(hub: tuple[zenoh.Session, str]) -> dict[str, Any]:
    return dict(fleet="t" + uuid.uuid4().hex[:10], robot="r1", zenoh_mode="peer",
                connect=[hub[1]], multicast_scouting=False)


@pytest.fixture(scope="module")
def scans() -> list[PosedDepth]:
    sc = lab_rack(0)
    traj = ArmSweep.for_rack(sc)
    return [PosedDepth(stamp=f.stamp, depth=f.depth, intrinsics=f.intrinsics, pose=f.true_pose)
            for f in render_sequence(sc, traj, QVGA, NoiseConfig(seed=3), fps=8 / traj.duration,
                                     pose_error=PoseErrorConfig.none(), keep_render=False)]


def alive(s: zenoh.Session, rk: RobotKeys) -> bool:
    return any(r.ok is not None for r in s.liveliness().get(rk.alive("mapper"), timeout=0.5))


def feed(s: zenoh.Session, rk: RobotKeys, scans: list[PosedDepth]) -> None:
    for p in scans:
        s.put(rk.scan_depth, encode(p), encoding=ENC,
              congestion_control=zenoh.CongestionControl.BLOCK)


def full_map(s: zenoh.Session, rk: RobotKeys) -> MapSnapshot:
    replies = [r.ok for r in s.get(rk.map_full, timeout=10) if r.ok is not None]
    assert len(replies) == 1
    return decode(replies[0].payload.to_bytes(), MapSnapshot)


def assert_same_leaves(a: OccupancyMap, b: OccupancyMap) -> None:
    la, lb = a.leaves(), b.leaves()
    np.testing.assert_array_equal(la.keys, lb.keys)
    np.testing.assert_array_equal(la.depth, lb.depth)
    np.testing.assert_array_equal(la.log_odds, lb.log_odds)  # full log-odds, not just states


def test_restart_from_snapshot_gives_the_same_map(hub: tuple[zenoh.Session, str],
                                                  common: dict[str, Any], tmp_path: Path,
                                                  scans: list[PosedDepth]) -> None:
    s, _ = hub
    rk = RobotKeys(common["fleet"], "r1")
    snap = tmp_path / "maps" / "r1.ot"
    snap.parent.mkdir()
    settings = MapperSettings(**common, snapshot_file=snap, snapshot_period=0.2)
    first = MapperService(settings)
    with ServiceThread(first):
        wait_for(lambda: alive(s, rk), 20)
        feed(s, rk, scans[:5])
        wait_for(lambda: first.status().metrics.get("scans") == 5, 20)
        # the periodic snapshot catches up with the live map while it runs
        wait_for(lambda: snap.exists() and read_snapshot(snap)[1] == 5, 20)
        periodic = first.status().metrics["snapshots"]
        feed(s, rk, scans[5:])
        wait_for(lambda: first.status().metrics.get("scans") == len(scans), 20)
        before = full_map(s, rk)
    # the clean stop wrote the last state
    m, n, stamp = read_snapshot(snap)
    assert n == len(scans) and stamp == scans[-1].stamp
    assert_same_leaves(m, first.map)
    assert read_octomap(snap.read_bytes()).file_format == "ot"
    assert periodic >= 1
    assert not list(snap.parent.glob(".*tmp*"))  # no temp file left behind

    second = MapperService(settings)
    with ServiceThread(second):
        wait_for(lambda: alive(s, rk), 20)
        after = full_map(s, rk)
        assert_same_leaves(second.map, first.map)
        # it goes on from there: one more scan lands on top of the restored map
        feed(s, rk, scans[:1])
        wait_for(lambda: second.status().metrics.get("scans") == len(scans) + 1, 20)
    assert after.bt == before.bt and after.leaves == before.leaves > 1000
    assert after.scans == before.scans == len(scans) and after.stamp == before.stamp
    assert read_snapshot(snap)[1] == len(scans) + 1


def test_corrupt_or_mismatched_snapshot_is_moved_aside(hub: tuple[zenoh.Session, str],
                                                       common: dict[str, Any], tmp_path: Path,
                                                       scans: list[PosedDepth],
                                                       caplog: pytest.LogCaptureFixture
                                                       ) -> None:
    s, _ = hub
    rk = RobotKeys(common["fleet"], "r1")
    good = OccupancyMap(0.05)
    for p in scans[:2]:
        good.insert_depth_image(p.depth, p.intrinsics, p.pose, max_range=4.0, fast=True)
    snap = tmp_path / "r1.ot"
    good.save(snap)
    whole = snap.read_bytes()
    cases = {"truncated": whole[: len(whole) // 2], "garbage": b"\x00\xffnot an octree" * 10}
    other = OccupancyMap(0.1)  # a valid .ot of another resolution: not this mapper's map
    other.insert_depth_image(scans[0].depth, scans[0].intrinsics, scans[0].pose,
                             max_range=4.0, fast=True)
    other.save(tmp_path / "other.ot")
    cases["resolution"] = (tmp_path / "other.ot").read_bytes()
    for what, data in cases.items():
        earlier = set(tmp_path.glob("r1.ot.corrupt-*"))  # kept: names never collide
        snap.write_bytes(data)
        stale = tmp_path / ".r1.ot.tmp-999999"  # a write some crash cut short
        stale.write_bytes(data[:10])
        caplog.clear()
        mapper = MapperService(MapperSettings(**common, snapshot_file=snap))
        with caplog.at_level(logging.ERROR, logger="octodiff.services.mapper"), \
                ServiceThread(mapper):
            wait_for(lambda: alive(s, rk), 20)
            empty = full_map(s, rk)
            assert mapper.status().handler_errors == 0
        assert empty.leaves == 0 and empty.scans == 0, what  # started empty
        aside = sorted(set(tmp_path.glob("r1.ot.corrupt-*")) - earlier)
        assert len(aside) == 1 and aside[0].read_bytes() == data, what  # kept, unchanged
        assert not snap.exists() and not stale.exists(), what  # nothing scanned: no snapshot
        msgs = [r.getMessage() for r in caplog.records]
        assert any(str(snap) in m and aside[0].name in m for m in msgs), (what, msgs)
        for old in earlier:  # and the earlier ones are untouched
            assert old.read_bytes() in cases.values()
        if what == "resolution":
            assert any("resolution 0.1" in m for m in msgs), msgs


def test_snapshot_settings_are_checked(tmp_path: Path) -> None:
    with pytest.raises(ValidationError, match=r"must end in \.ot"):
        MapperSettings(robot="r1", snapshot_file=tmp_path / "map.bt")
    with pytest.raises(ValidationError, match="snapshot_period"):
        MapperSettings(robot="r1", snapshot_file=tmp_path / "map.ot", snapshot_period=-1)


def kill_during_write(proc: subprocess.Popen[bytes], folder: Path, timeout: float) -> bool:
    """SIGKILL ``proc`` the moment a snapshot temp file exists in ``folder`` (a write is
    under way: the temp file lives from its open to its rename); False if none showed."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if any(n.startswith(".r1.ot.tmp-") for n in os.listdir(folder)):
            proc.send_signal(signal.SIGKILL)
            return True
        time.sleep(0.0005)
    return False


def test_sigkill_mid_run_leaves_old_or_new_snapshot(hub: tuple[zenoh.Session, str],
                                                    common: dict[str, Any], tmp_path: Path,
                                                    scans: list[PosedDepth]) -> None:
    """The mapper runs as its own process, snapshotting back to back (period 10 ms) while
    scans arrive, and is SIGKILLed: first in the middle of a snapshot write, then at a random
    moment. Each time the file is a whole snapshot (the previous or a newer one), and the
    next run starts from it (and removes the torn temp file)."""
    s, ep = hub
    rk = RobotKeys(common["fleet"], "r1")
    snap = tmp_path / "r1.ot"
    rng = np.random.default_rng(7)
    argv = [sys.executable, "-m", "octodiff.services.runner", "mapper", "--fleet",
            common["fleet"], "--robot", "r1", "--mode", "peer", "--connect", ep,
            "--no-multicast", "--set", f"snapshot_file={snap}", "--set",
            "snapshot_period=0.01", "--set", "resolution=0.02", "--log-level", "WARNING"]
    last_scans = 0
    for round_ in range(2):
        proc = subprocess.Popen(argv)
        try:
            wait_for(lambda: alive(s, rk), 60)
            start = full_map(s, rk)
            assert start.scans == last_scans, round_  # started from the last snapshot
            assert not list(tmp_path.glob(".r1.ot.tmp-*"))  # the torn temp file: removed
            feed(s, rk, scans)
            wait_for(lambda n=last_scans: snap.exists() and read_snapshot(snap)[1] > n, 20)
            before = read_snapshot(snap)[1]
            feed(s, rk, scans[:4])  # still changing while it dies
            if round_ == 0:
                assert kill_during_write(proc, tmp_path, 20), "no snapshot write seen"
            else:
                time.sleep(float(rng.uniform(0.0, 0.1)))
        finally:
            proc.send_signal(signal.SIGKILL)
            proc.wait(10)
        assert proc.returncode == -signal.SIGKILL
        m, n, _ = read_snapshot(snap)  # raises if the file were torn
        assert before <= n <= last_scans + len(scans) + 4, (round_, before, n)
        assert len(m.leaves()) > 1000
        if round_ == 0:  # killed mid-write: its temp file stayed, the snapshot did not change
            assert list(tmp_path.glob(".r1.ot.tmp-*")) or n > before, round_
        wait_for(lambda: not alive(s, rk), 20)
        last_scans = n
