"""bench/worldmodel.py end to end, small: a router, the planner process and four robots (two
with a replica, two only counting deltas) on loopback for a few seconds. Every designed change
becomes one update, every replica reaches the final revision, every robot hears every delta,
and a delta is far smaller than the full state."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

WATCHDOG_SECONDS = 90  # see conftest._watchdog
BENCH = Path(__file__).resolve().parents[1] / "bench" / "worldmodel.py"


def test_bench_worldmodel_quick_run_delivers_every_update() -> None:
    out = subprocess.run(
        [sys.executable, str(BENCH), "--quick", "--robots", "4", "--seconds", "4",
         "--change-period", "3", "--procs", "1", "--replicas", "2", "--json"],
        capture_output=True, text=True, timeout=75)
    assert out.returncode == 0, out.stderr[-3000:]
    r = json.loads(out.stdout.strip().splitlines()[-1])
    assert r["updates_expected"] >= 2
    assert r["revision"] == r["updates_timed"] == r["updates_expected"]
    assert r["replicas"] == 2 and r["replicas_final"] == 2 and r["replica_errors"] == 0
    # each update reached every replica but its own robot's, each pair timed
    assert r["never"] == 0 and r["pairs"] == r["latency"]["n"] > 0
    assert 0 < r["latency"]["median"] <= r["latency"]["max"]
    assert r["listeners"] == 2 and r["listener_deltas"] == r["listener_deltas_expected"] > 0
    assert r["planner_received"] == r["reports"] and r["planner_dropped"] == 0
    assert 0 < r["delta_bytes"] * 10 < r["state_bytes"]
