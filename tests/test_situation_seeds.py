"""The situations over many seeds (sim_feeds/situation_seeds.py, `octodiff eval situations
--seeds`): seeds parsed, each seed run in its own worker process and folder, the counts per
seed and per situation, failures reported after the other seeds finished.

The drives are coarse (8 cm, QVGA, 40 frames) and the sets generated up front with few
visibility renders, so two seeds take seconds, not minutes.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from typer.testing import CliRunner

from octodiff.cli.main import app
from octodiff.sim_feeds.scenarios import ScenarioSet, supermarket_situations
from octodiff.sim_feeds.situation_seeds import (
    parse_seeds,
    run_seeds,
    seed_dir,
    summarize,
)
from octodiff.sim_feeds.situations import SituationConfig

COARSE = ["--resolution", "0.08", "--intrinsics", "qvga", "--frames", "40",
          "--cycle-frames", "2", "--quiet"]


def test_seeds_are_parsed_in_order_once_and_bad_ones_named() -> None:
    assert parse_seeds("4-6, 2,5,9") == [4, 5, 6, 2, 9]
    assert parse_seeds("7") == [7]
    for bad, what in (("3-1", "'3-1' is no range"), ("a-b", "'a-b' is neither"),
                      (" , ", "none given"), ("-2", "'-2' is neither")):
        with pytest.raises(ValueError, match=what):
            parse_seeds(bad)


def _doc(*rows: tuple[str, bool, bool, int]) -> dict[str, object]:
    return {"situations": [{"situation": n, "ok": ok, "found": found,
                            "expected": "no update" if n == "robot-passing" else "an update",
                            "false_updates": ["x"] * f} for n, ok, found, f in rows]}


def test_the_summary_counts_per_seed_and_per_situation() -> None:
    s = summarize({
        3: _doc(("box-missing", True, True, 0), ("extra-box", False, False, 0),
                ("robot-passing", False, False, 2)),
        1: _doc(("box-missing", False, True, 1), ("extra-box", True, True, 0),
                ("robot-passing", True, False, 0)),
    })
    assert [(r.seed, r.correct, r.situations, r.false_updates) for r in s.rows] == [
        (1, 2, 3, 1), (3, 1, 3, 2)]
    # a miss is told from a wrong one; "no update" expected is never missed
    assert s.rows[0].wrong == ["box-missing [1 false]"]
    assert s.rows[1].wrong == ["extra-box (missed)", "robot-passing [2 false]"]
    assert s.per_situation == {"box-missing": (1, 2, [1]), "extra-box": (1, 2, [3]),
                               "robot-passing": (1, 2, [3])}
    assert (s.correct, s.situations, s.false_updates) == (3, 6, 3)
    md = s.markdown()
    assert "| 3 | 1/3 | 2 | extra-box (missed), robot-passing [2 false] |" in md
    assert "| **all** | **3/6** | **3** | |" in md and "| extra-box | 1/2 | 3 |" in md
    with pytest.raises(ValueError, match="seed 2: not a situations document"):
        summarize({2: {"pairs": []}})


@pytest.fixture(scope="module")
def out(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("seeds")
    for s in (0, 1):  # what the workers load instead of generating the full set
        supermarket_situations(s, views=6).save(seed_dir(d, s) / "set")
    return d


def test_seeds_run_in_their_own_processes_and_folders(out: Path) -> None:
    r = CliRunner().invoke(app, ["eval", "situations", "--seeds", "0-1", "--jobs", "2",
                                 "--only", "pallet-missing", "--out", str(out), *COARSE])
    assert r.exit_code == 0, r.output
    docs = {s: json.loads((seed_dir(out, s) / "situations.json").read_text())
            for s in (0, 1)}
    assert [d["config"]["seed"] for d in docs.values()] == [0, 1]
    assert all(d["config"]["resolution"] == 0.08 for d in docs.values())
    # each seed is its own draw: the box that goes is its set's, and it is found
    gone = {}
    for s, d in docs.items():
        (sit,) = d["situations"]
        assert sit["situation"] == "pallet-missing" and sit["ok"], sit["verdict"]
        (u,) = sit["updates"]
        gone[s] = u["object_id"]
        pair = next(p for p in ScenarioSet.load(seed_dir(out, s) / "set").pairs
                    if p.situation == "pallet-missing")
        assert u["object_id"] in {e.id for e in pair.truth if e.status.value == "missing"}
    assert gone[0] != gone[1]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["per_situation"] == {"pallet-missing": {"correct": 2, "runs": 2,
                                                        "wrong_seeds": []}}
    assert "2/2 correct, 0 false update(s) over 2 seed(s)" in r.output
    # counted again from the folders alone, as Markdown
    r = CliRunner().invoke(app, ["eval", "situations", "--seeds", "1,0", "--summary-only",
                                 "--markdown", "--out", str(out)])
    assert r.exit_code == 0, r.output
    assert "| 0 | 1/1 | 0 | - |" in r.output and "| 1 | 1/1 | 0 | - |" in r.output


def test_bad_seed_options_are_refused_and_a_failing_seed_named(out: Path) -> None:
    for args, what in ((["--seeds", "0-1", "--seed", "0"], "not both"),
                       (["--seeds", "2-0"], "'2-0' is no range"),
                       (["--seeds", "0", "--jobs", "0"], "--jobs must be >= 1"),
                       (["--jobs", "2"], "go with --seeds"),
                       (["--seeds", "5", "--summary-only"], "seed 5 has not been run")):
        r = CliRunner().invoke(app, ["eval", "situations", *args, "--out", str(out)])
        assert r.exit_code == 2 and what in " ".join(r.output.split()), (args, r.output)
    # a seed that fails (its set unreadable) is named once the others are done
    bad = seed_dir(out, 7) / "set"
    bad.mkdir(parents=True)
    (bad / "set.yaml").write_text("{not: [yaml")
    cfg = SituationConfig(resolution=0.08, intrinsics="qvga", frames=40, model_frames=40,
                          cycle_frames=2)
    done: list[int] = []
    with pytest.raises(RuntimeError, match=r"^seed 7 failed: ") as e:
        run_seeds([7, 0], cfg, out, ["pallet-missing"], jobs=2,
                  progress=lambda s, d: done.append(s))
    assert "more seed" not in str(e.value) and done == [0]
    doc = json.loads((seed_dir(out, 0) / "situations.json").read_text())
    assert doc["config"]["model_frames"] == 40  # this run's, written
    assert [r["situation"] for r in doc["situations"]] == ["pallet-missing"]
    with pytest.raises(RuntimeError, match=r"seed 0 failed: unknown situations: nope.*"
                                           r"\(and 1 more seed"):
        run_seeds([1, 0], cfg, out, ["nope"], jobs=2)
