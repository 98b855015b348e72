"""The evaluation protocol (`sim_feeds.evaluation`): counting, rates, best point, detectors and
an end-to-end run on a tiny set."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from octodiff.cli.main import app
from octodiff.common.leaves import LeafSet
from octodiff.common.occupancy_map import OccupancyMap
from octodiff.common.octree_keys import KEY_OFFSET
from octodiff.sim_feeds.evaluation import (
    ClassCounts,
    DetectedChange,
    DetectorParams,
    EvalConfig,
    baseline_detector,
    best_point,
    evaluate,
    filter_volume,
    real_available,
    real_detector,
    score_class,
)
from octodiff.sim_feeds.scenarios import ScenarioSet, Status, TruthEntry, rack_protocol


def _e(oid: str, status: str, box: tuple[float, ...], px: int | None = None) -> TruthEntry:
    return TruthEntry(id=oid, status=Status(status), kind="box", boxes=[box],  # type: ignore[list-item]
                      visible_px=px)  # fmt: skip


TRUTH = [
    _e("A", "exceeding", (0, 0, 0, 1, 1, 1)),
    _e("B", "missing", (2, 0, 0, 3, 1, 1)),
    _e("U1", "unmoved", (4, 0, 0, 5, 1, 1)),
    _e("U2", "unmoved", (6, 0, 0, 7, 1, 1)),
    _e("H", "exceeding", (8, 0, 0, 9, 1, 1), px=10),  # hidden from the sensor
]


def _d(kind: str, x: float, vol: float = 0.001) -> DetectedChange:
    c = (x, 0.5, 0.5)
    return DetectedChange(kind, c, (x - 0.1, 0.4, 0.4), (x + 0.1, 0.6, 0.6), vol)


def test_counting_rules_on_hand_made_detections() -> None:
    dets = [
        _d("exceeding", 1.04),  # inside A grown by 5 cm: TP
        _d("exceeding", 0.5),  # A again: a duplicate, not an FP
        _d("exceeding", 1.5),  # on nothing: stray FP
        _d("exceeding", 2.5),  # on the missing box B, wrong kind: stray FP
        _d("exceeding", 4.5),  # on unmoved U1: FP, and U1 is no longer a TN
        _d("exceeding", 4.9),  # U1 again: one object, one FP
        _d("exceeding", 8.5),  # on the hidden box: ignored
        _d("missing", 2.5),  # B: TP of the other class
    ]
    s = score_class(TRUTH, dets, "exceeding", margin=0.05, min_visible_px=100)
    c = s.counts
    assert (c.tp, c.fn, c.fp, c.tn) == (1, 0, 3, 1)
    assert (c.fp_objects, c.fp_stray, c.duplicates, c.ignored) == (1, 2, 1, 1)
    assert s.detected == ["A"] and s.flagged == ["U1"]
    assert c.tpr == 1.0 and c.fpr == pytest.approx(3 / 4)
    m = score_class(TRUTH, dets, "missing", margin=0.05, min_visible_px=100)
    assert (m.counts.tp, m.counts.fn, m.counts.fp, m.counts.tn) == (1, 0, 0, 2)
    # just outside the grown box: no match
    out = score_class(TRUTH, [_d("exceeding", 1.06)], "exceeding", 0.05, 100).counts
    assert (out.tp, out.fn, out.fp_stray) == (0, 1, 1)
    assert score_class(TRUTH, [_d("exceeding", 1.04)], "exceeding", 0.0, 100).counts.tp == 0
    # with no visibility threshold the hidden box is a positive: found, then missed
    seen = score_class(TRUTH, dets, "exceeding", 0.05, 0).counts
    assert (seen.tp, seen.fn, seen.ignored) == (2, 0, 0)
    assert score_class(TRUTH, [], "exceeding", 0.05, 0).counts.fn == 2


def test_a_cluster_between_a_changed_and_an_unmoved_box_goes_to_the_change() -> None:
    truth = [_e("new", "exceeding", (0, 0, 0, 1, 1, 1)),
             _e("old", "unmoved", (1.02, 0, 0, 2, 1, 1))]  # fmt: skip
    c = score_class(truth, [_d("exceeding", 1.01)], "exceeding", 0.05).counts
    assert (c.tp, c.fp, c.tn) == (1, 0, 1)


def test_rates() -> None:
    c = ClassCounts(tp=3, fn=1, fp=1, tn=3)
    assert c.tpr == 0.75 and c.fpr == 0.25
    assert ClassCounts().tpr is None and ClassCounts().fpr is None
    total = ClassCounts(tp=1, fn=1)
    total.add(c)
    assert (total.tp, total.fn, total.tpr) == (4, 2, pytest.approx(4 / 6))
    d = c.as_dict()
    assert d["tpr"] == 0.75 and d["fp"] == 1


def _g(etpr: float, efpr: float, mtpr: float | None = 0.0, mfpr: float | None = 0.0
       ) -> dict:  # type: ignore[type-arg]  # fmt: skip
    return {"exceeding": {"tpr": etpr, "fpr": efpr}, "missing": {"tpr": mtpr, "fpr": mfpr}}


def test_best_point_selection() -> None:
    grid = [_g(1.0, 0.6), _g(0.9, 0.3), _g(0.5, 0.0), _g(0.75, 0.1)]
    assert best_point(grid, ("exceeding",)) == 3  # J = 0.4, 0.6, 0.5, 0.65
    grid = [_g(0.9, 0.2), _g(0.8, 0.1), _g(0.8, 0.1)]  # equal J: lower FPR, then the first
    assert best_point(grid, ("exceeding",)) == 1
    grid = [_g(0.9, 0.5, 1.0, 0.0), _g(0.9, 0.1, 0.5, 0.0), _g(0.7, 0.0, 0.2, None)]
    assert best_point(grid, ("exceeding",)) == 1
    assert best_point(grid, ("missing",)) == 0
    assert best_point(grid, ("exceeding", "missing")) == 0  # 0.4 + 1.0 beats 0.8 + 0.5
    with pytest.raises(ValueError):
        best_point([], ("exceeding",))


def test_volume_filter_keeps_the_threshold_itself() -> None:
    cells = 125 * [8e-6]  # 125 cells of 2 cm: 0.001 m^3 up to rounding
    v = float(np.sum(cells))
    d = [DetectedChange("exceeding", (0, 0, 0), (0, 0, 0), (1, 1, 1), v)]
    assert len(filter_volume(d, 0.001)) == 1
    assert filter_volume(d, 0.0010001) == []


# ---- detectors on hand-built maps -----------------------------------------------------------

RES = 0.05


def _map(occupied: list[tuple[int, int, int]], n: int = 12) -> OccupancyMap:
    """A 12^3 block of free cells (cell keys 0..n-1 from the origin) with some occupied."""
    idx = np.array([(i, j, k) for i in range(n) for j in range(n) for k in range(n)])
    lo = np.where([tuple(c) in set(occupied) for c in idx], 2.0, -2.0).astype(np.float32)
    keys = (idx + KEY_OFFSET).astype(np.uint16)
    return OccupancyMap.from_leaves(
        LeafSet(RES, keys, np.full(len(idx), 16, np.uint8), lo).sorted()
    )


def _cube(x0: int, y0: int, z0: int, s: int = 2) -> list[tuple[int, int, int]]:
    return [(x0 + i, y0 + j, z0 + k) for i in range(s) for j in range(s) for k in range(s)]


@pytest.mark.parametrize("window", [0, 1])
def test_baseline_detector_finds_new_and_removed_blocks(window: int) -> None:
    keep = _cube(8, 8, 8)
    model = _map(_cube(1, 1, 1) + keep)  # block A at cells 1-2
    target = _map(_cube(5, 1, 1) + keep)  # A removed, block B at cells 5-6
    dets = baseline_detector(model, target, DetectorParams(0.0, 0.0, None, window))
    by = {d.kind: d for d in dets}
    assert sorted(by) == ["exceeding", "missing"] and len(dets) == 2
    assert by["exceeding"].center == pytest.approx((6 * RES, 2 * RES, 2 * RES))
    assert by["missing"].center == pytest.approx((2 * RES, 2 * RES, 2 * RES))
    assert by["missing"].volume == pytest.approx(8 * RES**3)
    assert by["exceeding"].bbox_min == pytest.approx((5 * RES, RES, RES))
    assert by["exceeding"].bbox_max == pytest.approx((7 * RES, 3 * RES, 3 * RES))
    assert baseline_detector(model, target, DetectorParams(0.0, 9 * RES**3, None, window)) == []
    # a search region around A only
    region = (0.0, 0.0, 0.0, 0.2, 0.2, 0.2)
    only = baseline_detector(model, target, DetectorParams(0.0, 0.0, region, window))
    assert [d.kind for d in only] == ["missing"]


def test_occupation_ratio_threshold_excuses_cells_next_to_old_occupied_ones() -> None:
    old = [(4, 4, 4)]  # occupied in both maps
    new = [(5, 4, 4), (6, 4, 4)]  # new cells; (5,4,4) touches the old one
    model, target = _map(old), _map(old + new)
    # window 1: (5,4,4) sees 1 occupied of 27 known model cells, (6,4,4) sees none
    strict = baseline_detector(model, target, DetectorParams(0.0, 0.0, None, 1))
    assert [(d.kind, round(d.volume / RES**3)) for d in strict] == [("exceeding", 1)]
    assert strict[0].center == pytest.approx((6.5 * RES, 4.5 * RES, 4.5 * RES))
    loose = baseline_detector(model, target, DetectorParams(0.1, 0.0, None, 1))
    assert [(d.kind, round(d.volume / RES**3)) for d in loose] == [("exceeding", 2)]


@pytest.mark.skipif(not real_available(), reason="octodiff.common.change_detection missing")
@pytest.mark.parametrize("ratio", [0.0, 0.1])
def test_real_detector_agrees_with_the_baseline(ratio: float) -> None:
    old = [(4, 4, 4)]
    model = _map(old + _cube(1, 1, 1))
    target = _map(old + [(5, 4, 4), (6, 4, 4)] + _cube(8, 8, 1))
    # the baseline is the plain diff: compare with the shape filters off
    p = DetectorParams(ratio, 0.0, None, 1, neck_ratio=0.0, min_thickness=0.0)

    def key(ds: list[DetectedChange]) -> list[tuple[str, float, tuple[float, ...]]]:
        return sorted((d.kind, round(d.volume, 9), tuple(np.round(d.center, 6))) for d in ds)

    assert key(real_detector(model, target, p)) == key(baseline_detector(model, target, p))


# ---- end to end --------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def tiny_set(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("tiny") / "set"
    rack_protocol(0, n=2, views=6).save(d)
    return d


TINY = EvalConfig(resolution=0.05, frames=6, intrinsics="qvga", ratios=(0.0, 0.2),
                  volumes=(0.0001, 0.001, 0.004))  # fmt: skip


def _png(p: Path) -> None:
    b = p.read_bytes()
    assert b[:8] == b"\x89PNG\r\n\x1a\n" and b[12:16] == b"IHDR", p
    w, h = int.from_bytes(b[16:20], "big"), int.from_bytes(b[20:24], "big")
    assert w >= 300 and h >= 300 and len(b) > 10_000, p


def test_end_to_end_tiny_protocol(tiny_set: Path, tmp_path: Path) -> None:
    sset = ScenarioSet.load(tiny_set)
    res = evaluate(sset, tmp_path, TINY)
    doc = json.loads((tmp_path / "results.json").read_text())
    assert doc == json.loads(json.dumps(res))
    assert {"scenario_set", "detector", "config", "grid", "best", "seed", "pairs", "timing",
            "truth_totals", "conventions"} <= set(doc)  # fmt: skip
    assert doc["scenario_set"]["pairs"] == 2 and len(doc["pairs"]) == 2
    assert len(doc["grid"]) == 6  # 2 ratios x 3 volumes
    assert [(g["occupation_ratio"], g["min_volume"]) for g in doc["grid"]] == [
        (r, v) for r in TINY.ratios for v in TINY.volumes
    ]
    npos = {k: sum(p["truth"][k] for p in doc["pairs"]) for k in ("exceeding", "missing")}
    nneg = sum(p["truth"]["unmoved"] for p in doc["pairs"])
    for g in doc["grid"]:
        for k in ("exceeding", "missing"):
            c = g[k]
            assert c["tp"] + c["fn"] == npos[k]  # every positive is a TP or an FN
            assert c["tn"] + c["fp_objects"] == nneg  # every negative is a TN or flagged
            assert c["fp"] == c["fp_objects"] + c["fp_stray"]
            if c["tp"] + c["fn"]:
                assert c["tpr"] == pytest.approx(c["tp"] / (c["tp"] + c["fn"]))
            if c["fp"] + c["tn"]:
                assert c["fpr"] == pytest.approx(c["fp"] / (c["fp"] + c["tn"]))
    # a bigger volume threshold never finds more
    for r in TINY.ratios:
        tps = [g["exceeding"]["tp"] for g in doc["grid"] if g["occupation_ratio"] == r]
        assert tps == sorted(tps, reverse=True)
    for k in ("exceeding", "missing", "joint"):
        b = doc["best"][k]
        assert 0 <= b["index"] < 6
        assert (b["occupation_ratio"], b["min_volume"]) == (
            doc["grid"][b["index"]]["occupation_ratio"], doc["grid"][b["index"]]["min_volume"])
    assert doc["seed"]["exceeding"]["tpr"] == 0.881 and doc["seed"]["missing"]["tpr"] == 0.878
    assert doc["grid"][0]["exceeding"]["tp"] >= 1  # the tiny maps still see a change
    for k in ("exceeding", "missing"):
        _png(tmp_path / f"roc_{k}.png")
    assert all(not m["cached"] for m in doc["timing"]["maps"].values())
    assert len(list((tmp_path / "maps").glob("*.bt"))) == 2
    # a rerun uses the cached maps and gives the same counts
    again = evaluate(sset, tmp_path, TINY)
    assert all(m["cached"] for m in again["timing"]["maps"].values())
    assert again["grid"] == res["grid"]
    # the baseline detector runs the same protocol on the same maps
    base = evaluate(sset, tmp_path / "b", TINY.model_copy(update={"detector": "baseline"}))
    assert base["detector"].startswith("baseline")


def test_eval_command(tiny_set: Path, tmp_path: Path) -> None:
    out = tmp_path / "out"
    r = CliRunner().invoke(app, [
        "eval", str(tiny_set), "--out", str(out), "--resolution", "0.05", "--frames", "4",
        "--intrinsics", "qvga", "--ratios", "0,0.1", "--volumes", "0.0005,0.002", "--quiet",
        "--pairs", "scenario-0->scenario-1",
    ])  # fmt: skip
    assert r.exit_code == 0, r.output
    assert "TPR" in r.output and "88.1" in r.output
    doc = json.loads((out / "results.json").read_text())
    assert len(doc["grid"]) == 4 and doc["scenario_set"]["pairs"] == 1
    _png(out / "roc_missing.png")
    bad = CliRunner().invoke(app, ["eval", "no-such-set", "--out", str(out)])
    assert bad.exit_code == 2
