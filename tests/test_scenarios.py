"""Scenario sets with ground truth (`sim_feeds.scenarios`)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from octodiff.sim_feeds.scenarios import (
    PALLET_CLEARANCE,
    SITUATIONS,
    ScenarioSet,
    Status,
    ground_truth,
    object_box,
    open_set,
    put_down_pallet,
    rack_lanes,
    rack_protocol,
    supermarket_situations,
)
from octodiff.sim_feeds.scene import ObjectKind, Pose, Scene, lab_rack, supermarket


@pytest.fixture(scope="module")
def protocol() -> ScenarioSet:
    return rack_protocol(0)


def _ids(pair_truth: list, status: Status) -> set[str]:  # type: ignore[type-arg]
    return {e.id for e in pair_truth if e.status == status}


def test_all_twenty_ordered_pairs(protocol: ScenarioSet) -> None:
    assert sorted(protocol.scenes) == [f"scenario-{i}" for i in range(5)]
    pairs = {(p.model, p.target) for p in protocol.pairs}
    assert len(protocol.pairs) == 20 and len(pairs) == 20
    assert pairs == {(a, b) for a in protocol.scenes for b in protocol.scenes if a != b}
    assert all(p.name == f"{p.model}->{p.target}" for p in protocol.pairs)


def test_hand_checked_pair_scenario_0_vs_2(protocol: ScenarioSet) -> None:
    # scenario-2 = lab_rack(0) minus L2/box-02 and L1/box-01, with L1/box-05 shifted back
    assert protocol.scene_notes["scenario-2"] == [
        "removed rack-1/L2/box-02 (BNA20)",
        "removed rack-1/L1/box-01 (06422)",
        "shifted rack-1/L1/box-05 (06432-396) +0.214 m along its lane",
    ]
    p = protocol.find_pair("scenario-0", "scenario-2")
    assert _ids(p.truth, Status.EXCEEDING) == {"rack-1/L1/box-05"}
    assert _ids(p.truth, Status.MISSING) == {
        "rack-1/L2/box-02", "rack-1/L1/box-01", "rack-1/L1/box-05",
    }  # fmt: skip
    assert _ids(p.truth, Status.UNMOVED) == {
        "rack-1/L1/box-02", "rack-1/L1/box-03", "rack-1/L1/box-04", "rack-1/L2/box-01",
    }  # fmt: skip
    assert len(p.truth) == 8  # 4 unmoved + 3 missing + 1 exceeding, nothing else
    c = p.counts(protocol.min_visible_px)
    assert (c["exceeding"], c["missing"], c["unmoved"], c["unobservable"]) == (1, 3, 4, 0)
    # the shift: missing at the old box, exceeding at the new one, 21.4 cm apart along y
    old = next(e for e in p.truth if e.id == "rack-1/L1/box-05" and e.status == Status.MISSING)
    new = next(e for e in p.truth if e.id == "rack-1/L1/box-05" and e.status == "exceeding")
    assert old.boxes[0] == object_box(protocol.scenes["scenario-0"], "rack-1/L1/box-05")
    assert new.boxes[0] == object_box(protocol.scenes["scenario-2"], "rack-1/L1/box-05")
    d = np.subtract(new.boxes[0], old.boxes[0])
    assert d[1] == pytest.approx(0.214 * np.cos(np.radians(6)), abs=2e-3)  # along the lane
    assert abs(d[0]) < 1e-3


def test_swapping_model_and_target_swaps_exceeding_and_missing(protocol: ScenarioSet) -> None:
    for p in protocol.pairs:
        q = protocol.find_pair(p.target, p.model)

        def facts(pair, status):  # type: ignore[no-untyped-def]
            return sorted((e.id, tuple(e.boxes[0])) for e in pair.truth if e.status == status)

        assert facts(p, Status.EXCEEDING) == facts(q, Status.MISSING)
        assert facts(p, Status.MISSING) == facts(q, Status.EXCEEDING)
        assert _ids(p.truth, Status.UNMOVED) == _ids(q.truth, Status.UNMOVED)


def test_edits_are_real_and_physical(protocol: ScenarioSet) -> None:
    base = protocol.scenes["scenario-0"]
    for name, sc in protocol.scenes.items():
        # no two boxes of a lane overlap, and every box stays on its board
        for ln in rack_lanes(sc):
            ext = ln.extents()
            assert all(b[1] <= c[0] + 1e-9 for b, c in zip(ext, ext[1:], strict=False)), name
            assert ext[0][0] >= ln.y_lo - 1e-9 and ext[-1][1] <= ln.y_hi + 1e-9, name
        if name == "scenario-0":
            continue
        assert sc.model_dump(exclude={"name"}) != base.model_dump(exclude={"name"})
        for b in sc.of_kind(ObjectKind.BOX):  # shifts move along the lane by 10-30 cm
            if b.id in base.ids() and b.pose != base.get(b.id).pose:
                o = base.get(b.id).pose.xyz
                assert b.pose.xyz[0] == o[0] and b.pose.xyz[2] == o[2]
                assert 0.10 <= abs(b.pose.xyz[1] - o[1]) <= 0.30
    # every changed box is visible to the sweep; the seed's counts are small like ours
    for p in protocol.pairs:
        assert p.counts(protocol.min_visible_px)["unobservable"] == 0
        assert 1 <= len(p.entries([Status.EXCEEDING, Status.MISSING])) <= 9


def test_ground_truth_of_hand_made_edits() -> None:
    base = lab_rack(0)
    gone, moved = "rack-1/L2/box-02", "rack-1/L2/box-01"
    objs = []
    for o in base.objects:
        if o.id == gone:
            continue
        if o.id == moved:
            x, y, z = o.pose.xyz
            o = o.model_copy(update={"pose": Pose(xyz=(x, y + 0.15, z), rpy=o.pose.rpy)})
        if o.id == "rack-1/L1/box-01":
            o = o.model_copy(update={"fill": 0.0})
        objs.append(o)
    extra = base.get(gone).model_copy(update={"id": "rack-1/evac/box-09", "parent": "rack-1/evac"})
    target = base.model_copy(update={"objects": [*objs, extra]})
    t = ground_truth(base, target)
    by = {(e.id, e.status.value) for e in t}
    assert (gone, "missing") in by and ("rack-1/evac/box-09", "exceeding") in by
    assert (moved, "missing") in by and (moved, "exceeding") in by
    # emptied box: its content is missing, the box itself is unmoved
    assert ("rack-1/L1/box-01#content", "missing") in by and ("rack-1/L1/box-01", "unmoved") in by
    unmoved = {e.id for e in t if e.status == Status.UNMOVED}
    assert unmoved == {b.id for b in base.of_kind(ObjectKind.BOX)} - {gone, moved}
    content = next(e for e in t if e.id.endswith("#content"))
    box = object_box(base, "rack-1/L1/box-01")
    assert all(box[i] - 1e-3 <= content.boxes[0][i] for i in range(3))
    assert all(content.boxes[0][i + 3] <= box[i + 3] + 1e-3 for i in range(3))


def test_supermarket_situations_ground_truth() -> None:
    s = supermarket_situations(0, views=6)
    assert {p.situation for p in s.pairs} == set(SITUATIONS)
    assert all(p.model == "base" for p in s.pairs)
    assert not any(s.scenes["base"].is_dynamic(o.id) for o in s.scenes["base"].objects)

    def changes(sit: str) -> set[tuple[str, str]]:
        p = next(q for q in s.pairs if q.situation == sit)
        return {(e.kind, e.status.value) for e in p.truth
                if e.status not in (Status.UNMOVED, Status.CARRIED)}  # fmt: skip

    assert changes("pallet-moved") == {("pallet", "missing"), ("pallet", "exceeding")}
    assert changes("pallet-missing") == {("pallet", "missing")}
    assert changes("rack-nudged") == {("rack", "missing"), ("rack", "exceeding")}
    assert changes("box-missing") == {("box", "missing")}
    assert changes("extra-box") == {("box", "exceeding")}
    assert changes("box-shifted") == {("box", "missing"), ("box", "exceeding")}
    assert changes("box-emptied") == {("content", "missing")}
    assert changes("obstacle-in-aisle") == {("obstacle", "exceeding")}
    # moving things are never changes
    assert changes("person-walking") == {("person", "transient")}
    assert changes("robot-passing") == {("robot", "transient")}
    # the nudged rack carries its boxes; they are not scored on their own
    nudged = next(q for q in s.pairs if q.situation == "rack-nudged")
    rack = next(e.id for e in nudged.truth if e.kind == "rack" and e.status == "missing")
    carried = {e.id for e in nudged.truth if e.status == Status.CARRIED}
    assert carried and all(c.startswith(rack + "/") for c in carried)
    # the person's truth is its footprints over the recording, not one box
    walk = next(q for q in s.pairs if q.situation == "person-walking")
    assert len(next(e for e in walk.truth if e.kind == "person").boxes) > 10


def test_a_moved_pallet_is_put_down_on_free_floor() -> None:
    # supermarket(2): pallet-5 sits 0.28 m from pallet-4 and 0.24 m from pallet-6, so a move
    # of 0.48 m either way would put it into a neighbour; another pallet is moved instead
    base = supermarket(2)
    pallets = [o.id for o in base.of_kind(ObjectKind.PALLET)]
    others = [o.id for o in base.objects if o.kind in (
        ObjectKind.PALLET, ObjectKind.RACK, ObjectKind.OBSTACLE, ObjectKind.WALL)]

    def clear(pid: str, moved: object) -> bool:
        scene = base.model_copy(update={"objects": [
            moved if o.id == pid else o for o in base.objects]})
        b = np.asarray(object_box(scene, pid))
        b[:3] -= PALLET_CLEARANCE
        b[3:] += PALLET_CLEARANCE
        return all(not np.all(np.minimum(b[3:], np.asarray(object_box(scene, o))[3:])
                              > np.maximum(b[:3], np.asarray(object_box(scene, o))[:3]))
                   for o in others if o != pid)

    pid, d, moved = put_down_pallet(base, "pallet-5", -0.4785, pallets)
    assert pid != "pallet-5" and abs(d) == 0.4785 and clear(pid, moved)
    assert moved.pose.xyz[0] == pytest.approx(base.get(pid).pose.xyz[0] + d, abs=1e-5)
    # a free first choice is kept as drawn
    def shifted(q: str, d: float) -> object:
        x, y, z = base.get(q).pose.xyz
        return base.get(q).model_copy(update={"pose": Pose(xyz=(x + d, y, z),
                                                          rpy=base.get(q).pose.rpy)})

    first = next(q for q in pallets if clear(q, shifted(q, 0.45)))
    assert put_down_pallet(base, first, 0.45, pallets)[:2] == (first, 0.45)


def test_set_folder_round_trip(tmp_path: Path) -> None:
    s = rack_protocol(0, n=2, views=6)
    d = s.save(tmp_path / "set")
    assert (d / "set.yaml").is_file()
    assert sorted(p.name for p in (d / "scenes").iterdir()) == [
        "scenario-0.yaml", "scenario-1.yaml",
    ]  # fmt: skip
    loaded = ScenarioSet.load(d)
    assert loaded.pairs == s.pairs and loaded.search_region == s.search_region
    assert loaded.scenes == s.scenes
    assert isinstance(loaded.scenes["scenario-0"], Scene)
    assert open_set(d).pairs == s.pairs
    with pytest.raises(FileNotFoundError):
        open_set(tmp_path / "nothing-here")
