"""`octodiff compare`: the JSON contract, the table, exit codes and error messages."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from octodiff.cli.main import app
from octodiff.common.leaves import LeafSet
from octodiff.common.octomap_io import (
    CLAMPING_MAX_LOG_ODDS,
    CLAMPING_MIN_LOG_ODDS,
    save_octomap,
)
from octodiff.common.octree_keys import KEY_OFFSET, TREE_DEPTH

RES = 0.05
CHANGE_KEYS = ["kind", "center", "volume", "bbox_min", "bbox_max", "cells", "confidence",
               "region"]
runner = CliRunner()
OCTODIFF = Path(sys.executable).parent / "octodiff"


def _cells(grid: np.ndarray, res: float = RES) -> LeafSet:
    idx = np.argwhere(grid > 0)
    lo = np.where(grid[tuple(idx.T)] == 2, CLAMPING_MAX_LOG_ODDS, CLAMPING_MIN_LOG_ODDS)
    return LeafSet(res, (idx + KEY_OFFSET).astype(np.uint16),
                   np.full(len(idx), TREE_DEPTH, np.uint8), lo.astype(np.float32))


@pytest.fixture
def maps(tmp_path: Path) -> dict[str, Path]:
    """model.bt (a box on the floor), target.bt (the box removed, another one added),
    coarse.bt (another resolution), regions.yaml, junk.bt."""
    m = np.ones((32, 32, 16), np.int8)
    m[:, :, 0] = 2
    t = m.copy()
    m[4:9, 20:25, 1:6] = 2
    t[20:26, 4:8, 1:4] = 2
    out = {}
    for name, g, res in (("model", m, RES), ("target", t, RES), ("coarse", t, 0.1)):
        out[name] = tmp_path / f"{name}.bt"
        save_octomap(_cells(g, res), out[name])
    out["regions"] = tmp_path / "regions.yaml"
    out["regions"].write_text(
        "regions:\n"
        "  - {id: box, center: [0.325, 1.125, 0.175], size: [0.25, 0.25, 0.25],"
        " expect: occupied}\n"
        "  - {id: 3, center: [1.15, 0.3, 0.125], size: [0.3, 0.2, 0.15], expect: free}\n"
    )  # fmt: skip
    out["junk"] = tmp_path / "junk.bt"
    out["junk"].write_bytes(b"# Octomap OcTree binary file\nnot really\n")
    return out


def _run(*args: str) -> tuple[int, str, str]:
    r = runner.invoke(app, ["compare", *args])
    return r.exit_code, r.stdout, r.stderr


def test_json_contract_map_vs_map(maps: dict[str, Path]) -> None:
    # --ratio-window 0: the seed's per-cell test, so the whole added box counts (the default
    # window of 1 excuses the box's layer that touches the floor)
    code, out, err = _run("--model", str(maps["model"]), "--target", str(maps["target"]),
                          "--format", "json", "--ratio-window", "0")
    assert code == 0, err
    doc = json.loads(out)  # exactly one JSON object, nothing else on stdout
    assert list(doc) == ["changes", "elapsed_ms"]
    assert isinstance(doc["elapsed_ms"], float) and doc["elapsed_ms"] >= 0
    assert len(doc["changes"]) == 2
    for ch in doc["changes"]:
        assert list(ch) == CHANGE_KEYS
        assert ch["kind"] in ("exceeding", "missing")
        for k in ("center", "bbox_min", "bbox_max"):
            assert len(ch[k]) == 3 and all(isinstance(v, float) for v in ch[k])
        assert isinstance(ch["volume"], float) and isinstance(ch["cells"], int)
        assert 0.0 <= ch["confidence"] <= 1.0 and ch["region"] is None
    ex, mi = doc["changes"]
    assert ex["kind"] == "exceeding" and mi["kind"] == "missing"
    assert ex["center"] == pytest.approx([1.15, 0.3, 0.125]) and ex["cells"] == 72
    assert mi["center"] == pytest.approx([0.325, 1.125, 0.175]) and mi["cells"] == 125
    assert ex["volume"] == pytest.approx(72 * RES**3)
    code, out, _ = _run("--model", str(maps["model"]), "--target", str(maps["target"]))
    ex1 = json.loads(out)["changes"][0]  # default window 1: the floor layer is excused
    assert ex1["cells"] == 48 and ex1["center"] == pytest.approx([1.15, 0.3, 0.15])


def test_json_contract_regions_vs_map(maps: dict[str, Path]) -> None:
    code, out, err = _run("--model", str(maps["regions"]), "--target", str(maps["target"]))
    assert code == 0, err  # json is the default format
    doc = json.loads(out)
    assert [(c["kind"], c["region"]) for c in doc["changes"]] == \
        [("exceeding", 3), ("missing", "box")]
    assert all(list(c) == CHANGE_KEYS for c in doc["changes"])


def test_options_and_no_changes(maps: dict[str, Path]) -> None:
    base = ["--model", str(maps["model"]), "--target", str(maps["target"])]
    code, out, _ = _run(*base, "--search-region", "0.9,0.1,0.0,1.4,0.5,0.3")
    assert code == 0 and [c["kind"] for c in json.loads(out)["changes"]] == ["exceeding"]
    code, out, _ = _run(*base, "--min-volume", "0.02")
    assert code == 0 and json.loads(out)["changes"] == []  # exit 0 without changes too
    code, out, _ = _run(*base, "--exceeding-ratio", "0", "--missing-ratio", "0")
    assert code == 0 and json.loads(out)["changes"] == []
    code, out, _ = _run("--model", str(maps["target"]), "--target", str(maps["target"]))
    assert code == 0 and json.loads(out)["changes"] == []


def test_table_format(maps: dict[str, Path]) -> None:
    code, out, _ = _run("--model", str(maps["regions"]), "--target", str(maps["target"]),
                        "--format", "table")
    assert code == 0
    assert "exceeding" in out and "missing" in out and "box" in out and "ms" in out


@pytest.mark.parametrize(("which", "extra", "message"), [
    ("missing_file", [], "cannot read map"),
    ("junk", [], "cannot read map"),
    ("coarse", [], "resolutions differ: model 0.05 m, target 0.1 m"),
    (None, ["--search-region", "0,0,0,1,0,1"], "empty search region"),
    (None, ["--search-region", "0,0,0,0.01,1,1"], "empty search region"),
    (None, ["--search-region", "0,0,0,1,1"], "--search-region"),
    (None, ["--search-region", "a,b,c,d,e,f"], "six numbers"),
    (None, ["--exceeding-ratio", "2"], "--exceeding-ratio"),
    (None, ["--min-volume", "-1"], "--min-volume"),
    (None, ["--format", "xml"], "--format must be json or table"),
    ("bad_regions", [], "regions[0].size[0]"),
    ("txt_model", [], "must be a .bt/.ot map or a .yaml/.yml/.json regions file"),
])  # fmt: skip
def test_bad_input_exits_2_with_one_line(maps: dict[str, Path], tmp_path: Path,
                                         which: str | None, extra: list[str],
                                         message: str) -> None:
    model, target = maps["model"], maps["target"]
    if which == "missing_file":
        target = tmp_path / "nope.bt"
    elif which in ("junk", "coarse"):
        target = maps[which]
    elif which == "bad_regions":
        model = tmp_path / "bad.yaml"
        model.write_text("regions:\n  - {id: a, center: [0, 0, 0], size: [-1, 1, 1], "
                         "expect: free}\n")
    elif which == "txt_model":
        model = tmp_path / "model.txt"
        model.write_text("x")
    code, out, err = _run("--model", str(model), "--target", str(target), *extra)
    assert code == 2
    assert out == ""
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and message in lines[0], err


def test_console_script_end_to_end(maps: dict[str, Path]) -> None:
    """The installed `octodiff` command: stdout is one JSON document, exit codes 0 / 2."""
    exe = str(OCTODIFF) if OCTODIFF.exists() else "octodiff"
    r = subprocess.run([exe, "compare", "--model", str(maps["model"]), "--target",
                        str(maps["target"]), "--format", "json"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    doc = json.loads(r.stdout)
    assert sorted(c["kind"] for c in doc["changes"]) == ["exceeding", "missing"]
    r = subprocess.run([exe, "compare", "--model", str(maps["model"]), "--target",
                        str(maps["coarse"])], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and r.stdout == ""
    assert r.stderr.strip() == "error: resolutions differ: model 0.05 m, target 0.1 m"
