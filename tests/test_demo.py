"""`octodiff demo` end to end as a subprocess: one JSON line, the true changes, an .rrd."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]


def near(center: list[float], box: list[float], margin: float = 0.1) -> bool:
    c, b = np.asarray(center), np.asarray(box)
    return bool(np.all(c >= b[:3] - margin) and np.all(c <= b[3:] + margin))


def test_demo(tmp_path: Path) -> None:
    exe = Path(sys.executable).with_name("octodiff")
    cmd = [str(exe)] if exe.exists() else [sys.executable, "-m", "octodiff.cli.main"]
    env = {**os.environ, "RERUN_ANALYTICS": "0"}
    p = subprocess.run([*cmd, "demo", "--out", str(tmp_path), "--quiet"], capture_output=True,
                       text=True, timeout=90, env=env, cwd=tmp_path)
    assert p.returncode == 0, p.stderr[-3000:]
    lines = [ln for ln in p.stdout.splitlines() if ln.strip()]
    assert len(lines) == 1, p.stdout
    out = json.loads(lines[0])
    assert out["worldmodel_revision"] >= 1
    truth = out["truth"]
    # the planner's World Model: the taken box removed (by id), a new box where one was added
    assert out["removed"] == sorted(truth["missing"]), out
    assert len(out["added"]) == len(truth["exceeding"]), out
    assert any("missing" in u for u in out["worldmodel_updates"]), out
    ex = [c for c in out["changes"] if c["kind"] == "exceeding"]
    mi = [c for c in out["changes"] if c["kind"] == "missing"]
    assert any(near(c["center"], b) for c in ex for b in truth["exceeding"].values()), out
    assert any(near(c["center"], b) for c in mi for b in truth["missing"].values()), out
    rrd = Path(out["rrd"])
    assert rrd.is_file() and rrd.stat().st_size > 50_000
    rerun = shutil.which("rerun", path=str(Path(sys.executable).parent))
    if rerun is not None:
        pr = subprocess.run([rerun, "rrd", "print", str(rrd)], capture_output=True, text=True,
                            timeout=60, env=env)
        if pr.returncode == 0:
            for path in ("/world/camera", "/world/map/occupied", "/world/changes/exceeding",
                         "/world/changes/missing", "/world/worldmodel/objects"):
                assert path in pr.stdout, path
