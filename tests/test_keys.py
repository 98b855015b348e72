"""Key-expression scheme: build/parse, wildcards under Zenoh's own semantics, names, docs."""

from __future__ import annotations

from pathlib import Path

import pytest
import zenoh
from hypothesis import given, settings
from hypothesis import strategies as st

import octodiff.common.change_messages  # noqa: F401  (registers ChangeReports, ...)
import octodiff.common.map_messages  # noqa: F401  (registers MapDelta, ...)
import octodiff.common.messages  # noqa: F401  (registers the sensor message types)
import octodiff.common.worldmodel_messages  # noqa: F401  (registers WorldModelState, ...)
import octodiff.services.base  # noqa: F401  (registers ServiceStatus, ParamUpdate)
from octodiff.common import keys as K
from octodiff.common.codec import message_types

DOCS = Path(__file__).resolve().parents[1] / "docs" / "keys.md"

names = st.from_regex(r"\A[A-Za-z0-9_][A-Za-z0-9_.\-]{0,20}\Z").filter(
    lambda s: s != K.WORLDMODEL)


def all_keys(fleet: str, scope: str, service: str = "mapping") -> list[str]:
    out = []
    for t in K.TOPICS:
        if (t.scope == "robot" and scope == K.WORLDMODEL) or (
            t.scope == "worldmodel" and scope != K.WORLDMODEL
        ):
            continue
        out.append(K.key(fleet, scope, t.name, service if t.has_service else None))
    return out


def test_robot_keys() -> None:
    r = K.RobotKeys("lab", "ur5")
    assert r.depth == "octodiff/lab/ur5/camera/depth"
    assert r.color == "octodiff/lab/ur5/camera/color"
    assert r.cloud == "octodiff/lab/ur5/cloud"
    assert r.tf == "octodiff/lab/ur5/tf"
    assert r.map_delta == "octodiff/lab/ur5/map/delta"
    assert r.map_full == "octodiff/lab/ur5/map/full"
    assert r.changes == "octodiff/lab/ur5/changes"
    assert r.cells == "octodiff/lab/ur5/cells"
    assert r.status == "octodiff/lab/ur5/status"
    assert r.params("mapping") == "octodiff/lab/ur5/params/mapping"
    assert r.alive("ingest") == "octodiff/lab/ur5/alive/ingest"
    assert r.all == "octodiff/lab/ur5/**"
    w = K.WorldModelKeys("lab")
    assert (w.state, w.delta, w.notify) == (
        "octodiff/lab/worldmodel/state", "octodiff/lab/worldmodel/delta",
        "octodiff/lab/worldmodel/notify")
    assert w.alive("planner") == "octodiff/lab/worldmodel/alive/planner"


@settings(max_examples=60, deadline=None, derandomize=True)
@given(fleet=names, robot=names, service=names)
def test_build_parse_round_trip(fleet: str, robot: str, service: str) -> None:
    for scope in (robot, K.WORLDMODEL):
        for k in all_keys(fleet, scope, service):
            ke = zenoh.KeyExpr(k)  # valid, and already canonical
            assert str(ke) == k == str(zenoh.KeyExpr.autocanonize(k))
            p = K.parse_key(k)
            assert p.fleet == fleet
            assert p.robot == (None if scope == K.WORLDMODEL else robot)
            assert p.scope == scope
            assert p.key() == k
            assert (p.service is not None) == K.topic(p.topic).has_service
            if p.service is not None:
                assert p.service == service


def test_one_robot_selector() -> None:
    sel = K.robot_selector("f1", "r1")
    assert sel == "octodiff/f1/r1/**"
    mine = all_keys("f1", "r1")
    others = all_keys("f1", "r2") + all_keys("f2", "r1") + all_keys("f1", K.WORLDMODEL)
    for k in mine:
        assert zenoh.KeyExpr(sel).intersects(zenoh.KeyExpr(k)) and K.includes(sel, k)
    for k in others:
        assert not zenoh.KeyExpr(sel).intersects(zenoh.KeyExpr(k)), k


def test_fleet_changes_selector() -> None:
    sel = K.fleet_selector("f1", "changes")
    assert sel == "octodiff/f1/*/changes"
    ke = zenoh.KeyExpr(sel)
    for robot in ("r1", "r2", "mir-100.b"):
        assert ke.intersects(zenoh.KeyExpr(K.RobotKeys("f1", robot).changes))
    for k in [K.RobotKeys("f1", "r1").tf, K.RobotKeys("f2", "r1").changes,
              K.RobotKeys("f1", "r1").map_delta, *all_keys("f1", K.WORLDMODEL)]:
        assert not ke.intersects(zenoh.KeyExpr(k)), k
    # a wildcard over topics still intersects the selector, a different one does not
    assert K.intersects(sel, "octodiff/f1/r9/**")
    assert not K.intersects(sel, "octodiff/f1/r9/camera/*")


def test_other_selectors() -> None:
    assert K.fleet_selector("f1") == "octodiff/f1/**"
    assert K.fleet_selector(None, "tf") == "octodiff/*/*/tf"
    assert K.fleet_selector("f1", "worldmodel/delta") == "octodiff/f1/worldmodel/delta"
    assert K.fleet_selector("f1", "params", "mapping") == "octodiff/f1/*/params/mapping"
    alive = K.alive_selector("f1")
    assert alive == "octodiff/f1/*/alive/*"
    assert K.intersects(alive, K.RobotKeys("f1", "r1").alive("ingest"))
    assert K.intersects(alive, K.WorldModelKeys("f1").alive("planner"))
    assert not K.intersects(alive, K.RobotKeys("f1", "r1").status)
    assert K.alive_selector("f1", "r1", "ingest") == "octodiff/f1/r1/alive/ingest"
    assert K.includes(K.WorldModelKeys("f1").all, K.WorldModelKeys("f1").state)
    for s in (K.fleet_selector("f1", "changes"), alive, K.robot_selector("a", "b")):
        assert K.validate_selector(s) == str(zenoh.KeyExpr.autocanonize(s))


@pytest.mark.parametrize(
    "bad", ["", "a/b", "*", "**", "a*", "$x", "a$*", "#", "a?", "@admin", "-x", ".", "é",
            "a b", "x" * 65, "a\nb"],
)
def test_invalid_names_rejected(bad: str) -> None:
    with pytest.raises(K.KeyNameError):
        K.validate_name(bad)
    with pytest.raises(K.KeyNameError):
        K.RobotKeys(bad, "r1")
    with pytest.raises(K.KeyNameError):
        K.RobotKeys("f1", bad)
    with pytest.raises(K.KeyNameError):
        K.key("f1", "r1", "params", bad)


def test_reserved_and_misplaced() -> None:
    with pytest.raises(K.KeyNameError, match="reserved"):
        K.RobotKeys("f1", K.WORLDMODEL)
    with pytest.raises(K.KeyNameError, match="belongs to a robot"):
        K.key("f1", K.WORLDMODEL, "camera/depth")
    with pytest.raises(K.KeyNameError, match="world model scope"):
        K.key("f1", "r1", "worldmodel/state")
    with pytest.raises(K.KeyNameError, match="needs a service"):
        K.key("f1", "r1", "alive")
    with pytest.raises(K.KeyNameError, match="takes no service"):
        K.key("f1", "r1", "tf", "x")
    with pytest.raises(K.KeyNameError, match="unknown topic"):
        K.key("f1", "r1", "nope")


@pytest.mark.parametrize(
    "bad",
    ["octodiff/f1/*/changes", "octodiff/f1/r1/**", "other/f1/r1/tf", "octodiff/f1/r1",
     "octodiff/f1/r1/camera", "octodiff/f1/r1/camera/depth/x", "octodiff/f1/r1/state",
     "octodiff/f1/worldmodel/tf", "octodiff//r1/tf", "/octodiff/f1/r1/tf",
     "octodiff/f1/r1/alive/*", "octodiff/f1/r1/params"],
)
def test_parse_rejects(bad: str) -> None:
    with pytest.raises(K.KeyNameError):
        K.parse_key(bad)


@settings(max_examples=200, deadline=None, derandomize=True)
@given(st.text(max_size=12))
def test_accepted_names_are_plain_zenoh_chunks(name: str) -> None:
    try:
        K.validate_name(name)
    except K.KeyNameError:
        assert (not name or any(c in name for c in "/*$#?@ ") or not name.isascii()
                or not K._NAME_RE.match(name))
        return
    k = f"octodiff/{name}/r/tf"
    ke = zenoh.KeyExpr(k)
    assert str(ke) == k
    # a plain chunk: a one-chunk wildcard matches it, and it matches only itself
    assert K.intersects("octodiff/*/r/tf", k)
    assert not K.intersects(k, "octodiff/other-fleet-x/r/tf") or name == "other-fleet-x"


def test_invalid_selector() -> None:
    for bad in ("/a", "a//b", "a/**/**", "a/b*"):
        with pytest.raises(K.KeyNameError):
            K.validate_selector(bad)


def test_topic_messages_are_registered_or_planned() -> None:
    registered = message_types()
    names = {t.name for t in K.TOPICS}
    assert len(names) == len(K.TOPICS)
    for t in K.TOPICS:
        assert t.message == "-" or t.message in registered or t.message in K.PLANNED, t
        if t.message in K.PLANNED:
            assert t.message not in registered, f"{t.message} exists now: drop it from PLANNED"
    sensor = {t.name: t.message for t in K.TOPICS if t.message in registered}
    assert sensor == {"camera/depth": "octodiff.DepthImage", "camera/color":
                      "octodiff.ColorImage", "cloud": "octodiff.PointCloud",
                      "tf": "octodiff.TFMessage", "pose": "octodiff.RobotPose",
                      "status": "octodiff.ServiceStatus",
                      "params": "octodiff.ParamUpdate", "scan/depth": "octodiff.PosedDepth",
                      "scan/cloud": "octodiff.PointCloud", "map/delta": "octodiff.MapDelta",
                      "map/full": "octodiff.MapSnapshot", "cells": "octodiff.InconsistentCells",
                      "changes": "octodiff.ChangeReports",
                      "worldmodel/state": "octodiff.WorldModelState",
                      "worldmodel/delta": "octodiff.WorldModelDelta",
                      "worldmodel/notify": "octodiff.Notification"}


def test_docs_in_sync() -> None:
    text = DOCS.read_text(encoding="utf-8")
    assert K.docs_section(text) == K.render_table(), (
        "docs/keys.md is stale: run `python -m octodiff.common.keys docs/keys.md`")
    for t in K.TOPICS:
        assert f"`{t.pattern()}`" in text


def test_sensor_streams_drop_state_topics_block() -> None:
    from octodiff.common.keys import SENSOR_STREAMS, drops_under_congestion

    rk = K.RobotKeys("f", "r1")
    assert drops_under_congestion(rk.depth) and drops_under_congestion(rk.cloud)
    for k in (rk.changes, rk.map_delta, rk.cells, K.WorldModelKeys("f").delta, "not/ours"):
        assert not drops_under_congestion(k)
    assert SENSOR_STREAMS <= {t.name for t in K.TOPICS}
