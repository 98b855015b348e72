"""bench/fleet.py end to end, small: a router, the planner, three report robots and one QVGA
camera robot (ingest -> mapper -> comparator -> clusterer on its one session) for 4 s. Every
report and every camera ``changes`` message reaches the planner, every frame is integrated,
the camera's frames stay on the robot, and the box its feed lacks becomes a World Model
update."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

WATCHDOG_SECONDS = 90  # see conftest._watchdog
BENCH = Path(__file__).resolve().parents[1] / "bench" / "fleet.py"


def test_bench_fleet_quick_run_delivers_reports_and_frames() -> None:
    out = subprocess.run(
        [sys.executable, str(BENCH), "--quick", "--robots", "3", "--seconds", "4",
         "--change-period", "3", "--procs", "1", "--replicas", "2", "--cameras", "1",
         "--camera", "qvga", "--sweep", "2", "--json"],
        capture_output=True, text=True, timeout=80)
    assert out.returncode == 0, out.stderr[-3000:]
    r = json.loads(out.stdout.strip().splitlines()[-1])
    # reports: all delivered, the designed updates made, each timed at the other replicas
    assert r["reports"] == r["reports_handled"] > 0
    assert r["planner_dropped"] == 0 and r["planner_errors"] == 0 and r["lost_in_zenoh"] == 0
    assert r["updates_from_reports"] == r["updates_expected"] >= 1
    assert r["never"] == 0 and r["latency"]["n"] > 0
    assert 0 < r["latency"]["median"] <= r["latency"]["max"] < math.inf
    # the robot without a replica heard every delta (the camera's update too)
    assert r["listeners"] == 1 and r["listener_deltas"] == r["listener_deltas_expected"] > 0
    # the camera robot: 4 s at 30 fps, each frame integrated, each changes message handled
    (c,) = r["cameras"]
    assert c["frames_sent"] == 120 and c["lost_in_zenoh"] == 0
    assert c["frames_integrated"] == 120 and c["errors"] == 0 and c["settled"]
    assert c["changes_at_planner"] == c["changes_published"] > 0
    lat = c["frame_to_planner"]
    assert lat["n"] == c["changes_at_planner"]
    assert 0 < lat["median"] <= lat["p99"] <= lat["max"] < math.inf
    assert c["every_frame_to_planner"]["n"] == 120  # the last message covers the last frame
    # depth frames (~150 kB each) stay on the robot: only changes, pose, tokens cross
    assert c["router_bytes"] is not None and c["router_bytes"][0] < 1_000_000
    assert c["found_box"], c["updates"]
    assert r["updates_from_cameras"] == len(c["updates"]) >= 1
