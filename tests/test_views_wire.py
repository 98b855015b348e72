"""Looks inside objects on the wire: the comparator (with a World Model) sends them with the
cells, the clusterer passes them on, the planner uses them; old messages still decode."""

from __future__ import annotations

import queue
import uuid
from collections.abc import Iterator
from pathlib import Path

import msgpack
import numpy as np
import pytest
import zenoh
from netutil import free_port, wait_alive
from test_object_views import BOX_HI, BOX_LO, MODEL, _scene

from octodiff.common.change_detection import InconsistentCells
from octodiff.common.change_messages import ChangeReports, InconsistentCellsMessage
from octodiff.common.codec import ZENOH_ENCODING, decode, encode
from octodiff.common.keys import RobotKeys
from octodiff.common.map_delta import block_ids, make_delta
from octodiff.common.object_views import ObjectView
from octodiff.common.scene_graph import BoundingVolume, SceneGraph, SceneNode, box_polyline
from octodiff.services.base import ServiceThread
from octodiff.services.clusterer import ClustererService
from octodiff.services.comparator import ComparatorService, ComparatorSettings
from octodiff.services.session import zenoh_config
from octodiff.services.worldmodel import WorldModelService, WorldModelSettings

ENC = zenoh.Encoding(ZENOH_ENCODING)
VIEW = ObjectView(id="rack-1/L1/box-01", cells=120, known=100, occupied=3, seen_through=80)


def test_views_round_trip_and_old_messages_decode() -> None:
    cells = InconsistentCellsMessage.from_cells(InconsistentCells.empty(0.05), stamp=1.0,
                                                views=(VIEW,))
    back = decode(encode(cells), InconsistentCellsMessage)
    assert back.views == (VIEW,)
    rep = decode(encode(ChangeReports.of([], stamp=1.0, views=back.views)), ChangeReports)
    assert rep.views == (VIEW,)
    # a message from before views existed (no such key) decodes with none
    raw = msgpack.unpackb(encode(rep), raw=False)
    raw["body"].pop("views") if "body" in raw else raw.pop("views")
    assert decode(msgpack.packb(raw), ChangeReports).views == ()


def test_a_bad_view_is_refused() -> None:
    with pytest.raises(ValueError, match="occupied <= known <= cells"):
        ChangeReports.of([], stamp=1.0, views=(
            {"id": "x", "cells": 5, "known": 9, "occupied": 0, "seen_through": 0},))


@pytest.fixture()
def hub() -> Iterator[tuple[zenoh.Session, str]]:
    ep = f"tcp/127.0.0.1:{free_port()}"
    with zenoh.open(zenoh_config(mode="peer", multicast_scouting=False, listen=[ep])) as s:
        yield s, ep


def _graph() -> SceneGraph:
    node = SceneNode(id="b1", name="box", origin={"xyz": (1.25, 0.0, 0.0), "rpy": (0, 0, 0)},
                     bounding_volume=BoundingVolume(polyline=box_polyline(0.5, 0.6),
                                                    height=0.6))
    return SceneGraph([node])


def test_comparator_looks_inside_the_world_model_s_objects(
        hub: tuple[zenoh.Session, str], tmp_path: Path) -> None:
    """The box of the model map is gone from the live map: the comparator, given the World
    Model, sends a view of it seen through; the clusterer passes it on."""
    s, ep = hub
    graph = _graph()
    lo, hi = graph.world_box("b1")  # type: ignore[misc]
    np.testing.assert_allclose(lo, BOX_LO)
    np.testing.assert_allclose(hi, BOX_HI)
    graph.save(tmp_path / "wm.json")
    MODEL.save(tmp_path / "model.bt")
    live = _scene(False)
    delta = make_delta(live, block_ids(live.leaves().keys), seq=1, stamp=5.0, scans=3)
    common = dict(fleet="t" + uuid.uuid4().hex[:10], robot="r1", zenoh_mode="peer",
                  connect=[ep], multicast_scouting=False)
    rk = RobotKeys(str(common["fleet"]), "r1")
    comp = ComparatorService(ComparatorSettings(
        **common, model_file=str(tmp_path / "model.bt"),
        worldmodel_file=str(tmp_path / "wm.json"), period=0.1, sync_on_start=False))
    clus = ClustererService(ClustererService.Settings(**common, outbox=0))
    got: dict[str, queue.Queue[bytes]] = {k: queue.Queue() for k in (rk.cells, rk.changes)}
    subs = [s.declare_subscriber(k, lambda smp, k=k: got[k].put(smp.payload.to_bytes()))
            for k in got]
    with ServiceThread(clus), ServiceThread(comp):
        wait_alive(s, clus, comp, timeout=10)
        s.put(rk.map_delta, encode(delta), encoding=ENC)
        cells = decode(got[rk.cells].get(timeout=15), InconsistentCellsMessage)
        rep = decode(got[rk.changes].get(timeout=15), ChangeReports)
        assert comp.status().handler_errors == 0 and clus.status().handler_errors == 0
    for sub in subs:
        sub.undeclare()
    assert [v.id for v in cells.views] == ["b1"] and rep.views == cells.views
    v = cells.views[0]
    assert v.seen_through_share > 0.6 and v.occupied == 0


def test_worldmodel_settings_are_for_mode_1(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="for mode 1"):
        ComparatorSettings(regions_file="r.yaml", worldmodel_file="wm.json")
    with pytest.raises(ValueError, match="at most one"):
        ComparatorSettings(model_file="m.bt", worldmodel_file="wm.json", worldmodel_live=True)


def test_comparator_follows_the_planner_s_world_model(
        hub: tuple[zenoh.Session, str], tmp_path: Path) -> None:
    """``worldmodel_live``: the comparator's replica of the planner's model gives the boxes."""
    s, ep = hub
    _graph().save(tmp_path / "wm.json")
    MODEL.save(tmp_path / "model.bt")
    live = _scene(False)
    delta = make_delta(live, block_ids(live.leaves().keys), seq=1, stamp=5.0, scans=3)
    fleet = "t" + uuid.uuid4().hex[:10]
    common = dict(fleet=fleet, zenoh_mode="peer", connect=[ep], multicast_scouting=False)
    rk = RobotKeys(fleet, "r1")
    planner = WorldModelService(WorldModelSettings(**common,
                                                   worldmodel_file=str(tmp_path / "wm.json")))
    got: queue.Queue[bytes] = queue.Queue()
    sub = s.declare_subscriber(rk.cells, lambda smp: got.put(smp.payload.to_bytes()))
    with ServiceThread(planner):
        wait_alive(s, planner, timeout=10)
        comp = ComparatorService(ComparatorSettings(
            **common, robot="r1", model_file=str(tmp_path / "model.bt"),
            worldmodel_live=True, period=0.1, sync_on_start=False))
        with ServiceThread(comp):
            wait_alive(s, comp, timeout=10)
            assert comp.objects is not None and comp.objects.replica is not None
            # a peer that just joined may not see the planner's queryable at once: the
            # replica retries until its first sync came
            assert comp.objects.replica.wait_synced(timeout=10)
            s.put(rk.map_delta, encode(delta), encoding=ENC)
            cells = decode(got.get(timeout=15), InconsistentCellsMessage)
            assert comp.objects.replica.full_syncs == 1
    sub.undeclare()
    assert [v.id for v in cells.views] == ["b1"]
