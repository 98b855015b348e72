"""An emptied box keeps its walls, a box gone takes them along: the look inside a box counts
its sides too, so a report over an emptied box's rim is "emptied", not "missing", and a box
seen clearly emptied is emptied without a report on it (the clusterer keeps none when the
model map saw only a few cells of the content: docs/quality.md, rules 25-26).

The maps are made by casting rays at a small scene (a shelf with one open box in front of a
wall) from three eyes in front of it and above, as a robot's camera sees a box low in a
rack."""

from __future__ import annotations

import numpy as np
import pytest

from octodiff.common.association import WorldIndex, associate
from octodiff.common.change_report import ChangeKind, ChangeReport
from octodiff.common.object_views import ObjectView, view_objects
from octodiff.common.occupancy_map import OccupancyMap
from octodiff.common.planner import Planner, WorldModelParams
from octodiff.common.worldmodel import WorldModel
from octodiff.common.worldmodel_messages import EventKind
from octodiff.sim_feeds.scene import ObjectKind, Pose, Scene, SceneObject, SceneRaycaster
from octodiff.sim_feeds.world_model import sample_world_model

RES = 0.04
BOX_C, BOX_S = np.array([1.2, 0.0, 0.6]), np.array([0.4, 0.6, 0.32])
EYES = [(0.0, -0.4, 1.2), (0.0, 0.4, 1.2), (0.3, 0.0, 1.6)]


def _scene(fill: float | None) -> Scene:
    """The shelf and wall, with the open box filled to ``fill`` (None: no box)."""
    objs = [SceneObject(id="floor", kind=ObjectKind.FLOOR, size=(6, 6, 0.02),
                        pose=Pose(xyz=(1.5, 0, -0.01))),
            SceneObject(id="wall", kind=ObjectKind.WALL, size=(0.1, 6, 3),
                        pose=Pose(xyz=(3.0, 0, 1.5))),
            SceneObject(id="shelf", kind=ObjectKind.SHELF, size=(0.6, 1.6, 0.03),
                        pose=Pose(xyz=(1.2, 0, 0.425)))]
    if fill is not None:
        objs.append(SceneObject(id="box", kind=ObjectKind.BOX, size=tuple(BOX_S),
                                pose=Pose(xyz=tuple(BOX_C)), fill=fill))
    return Scene(objects=objs)


def _mapped(fill: float | None) -> OccupancyMap:
    rc = SceneRaycaster(_scene(fill))
    yaw, pitch = np.meshgrid(np.radians(np.arange(-45, 45, 0.3)),
                             np.radians(np.arange(-70, 10, 0.3)))
    d = np.stack([np.cos(pitch) * np.cos(yaw), np.cos(pitch) * np.sin(yaw), np.sin(pitch)],
                 axis=-1).reshape(-1, 3)
    m = OccupancyMap(RES)
    for eye in EYES:
        e = np.asarray(eye, np.float64)
        rays = np.concatenate([np.broadcast_to(e, d.shape), d], axis=1).astype(np.float32)
        t = rc.cast(rays).t_hit.reshape(-1)
        hit = np.isfinite(t) & (t < 4.0)
        for _ in range(3):
            m.insert_point_cloud(e + d[hit] * t[hit, None], e)
    return m


@pytest.fixture(scope="module")
def views() -> dict[str, ObjectView]:
    model = _mapped(1.0)
    box = {"box": (BOX_C - BOX_S / 2, BOX_C + BOX_S / 2)}
    return {name: view_objects(model, _mapped(fill), box)[0]
            for name, fill in (("full", 1.0), ("emptied", 0.0), ("gone", None))}


def test_an_emptied_box_keeps_its_walls_a_gone_box_takes_them(
        views: dict[str, ObjectView]) -> None:
    full, emptied, gone = views["full"], views["emptied"], views["gone"]
    assert full.seen_through == 0 and full.walls_kept_share == 1.0
    # both are seen through (the emptied one not all the way down: its front wall hides
    # the lower part of its inside from the lower eyes) ...
    assert emptied.seen_through_share > 0.6 and gone.seen_through_share > 0.9
    assert emptied.occupied == 0 and gone.occupied == 0
    # ... but only the emptied one still has its sides where the model had them
    assert emptied.wall_cells is not None and emptied.wall_cells > 50
    assert emptied.walls_kept_share is not None and emptied.walls_kept_share > 0.9
    assert gone.walls_kept_share is not None and gone.walls_kept_share < 0.1


G = sample_world_model()
IDX = WorldIndex.of(G)
BOX = "rack-1/L1/box-01"  # a full box of the sample World Model


def _on(v: ObjectView, oid: str = BOX) -> dict[str, ObjectView]:
    return {oid: v.model_copy(update={"id": oid})}


def _over_the_rim() -> ChangeReport:
    """A missing report as wide as the box (its content's top seen a cell wide of it)."""
    b = G.world_box(BOX)
    assert b is not None
    lo, hi = b
    return ChangeReport(kind=ChangeKind.MISSING, center=tuple((lo + hi) / 2), volume=0.01,
                        bbox_min=tuple(lo + 0.005), bbox_max=tuple(hi - 0.005), cells=40,
                        confidence=0.6)


def _said(reports: list[ChangeReport], views: dict[str, ObjectView]
          ) -> list[tuple[str, str | None]]:
    ev = associate(reports, IDX, source="r1", stamp=1.0, views=views).events
    return [(e.kind.value, e.object_id) for e in ev]


def test_a_report_over_an_emptied_box_is_emptied_not_missing(
        views: dict[str, ObjectView]) -> None:
    rep = _over_the_rim()
    assert _said([rep], _on(views["emptied"])) == [("emptied", BOX)]
    assert _said([rep], _on(views["gone"])) == [("missing", BOX)]
    # walls standing, the top layers seen through as over an unchanged box's content
    # (seed 7: 0.26-0.29): neither gone nor emptied
    over = views["emptied"].model_copy(update={"seen_through": int(0.35 * views["emptied"]
                                                                   .cells)})
    assert _said([rep], _on(over)) == []
    # a report inside the box's sides (its content) needs 0.30 seen through: an unchanged
    # box seen over its content at 0.25 (seed 13) is not emptied
    b = G.world_box(BOX)
    assert b is not None
    inner = rep.model_copy(update={"bbox_min": tuple(b[0] + 0.06),
                                   "bbox_max": tuple(b[1] - 0.06)})
    at = views["emptied"].cells

    def through(share: float) -> dict[str, ObjectView]:
        return _on(views["emptied"].model_copy(update={"seen_through": int(share * at)}))

    assert _said([inner], through(0.25)) == []
    assert _said([inner], through(0.32)) == [("emptied", BOX)]
    # no wall counts (an older sender): the report decides, as before
    old = views["emptied"].model_copy(update={"wall_cells": None, "walls_kept": None})
    assert old.walls_kept_share is None
    assert _said([rep], _on(old)) == [("missing", BOX)]


def test_a_box_seen_emptied_is_emptied_without_a_report(
        views: dict[str, ObjectView]) -> None:
    assert _said([], _on(views["emptied"])) == [("emptied", BOX)]
    ev = associate([], IDX, source="r1", stamp=1.0, views=_on(views["emptied"])).events[0]
    lo, hi = G.world_box(BOX)  # type: ignore[misc]
    np.testing.assert_allclose(ev.center, (lo + hi) / 2)  # on the box, its size
    np.testing.assert_allclose(ev.size, hi - lo)
    assert ev.confidence == pytest.approx(views["emptied"].seen_through_share)
    # a box gone is no emptied box, and nothing to say without a report on it
    assert _said([], _on(views["gone"])) == []
    # a box seen through a little (over its top from a grazing angle) is no emptied box
    weak = views["emptied"].model_copy(update={
        "seen_through": int(0.3 * views["emptied"].cells),
        "seen_through_low": 0})
    assert _said([], _on(weak)) == []
    # nor one with something inside, nor one the World Model knows to be empty already
    full = views["emptied"].model_copy(update={"occupied": views["emptied"].known // 3,
                                               "seen_through": views["emptied"].known // 2})
    assert _said([], _on(full)) == []
    emptied_before = G.copy()
    emptied_before.put(G[BOX].model_copy(update={
        "properties": {**G[BOX].properties, "fill": 0.0}}))
    ev2 = associate([], WorldIndex.of(emptied_before), source="r1", stamp=1.0,
                    views=_on(views["emptied"])).events
    assert ev2 == []


def test_a_box_a_report_is_about_is_told_once(views: dict[str, ObjectView]) -> None:
    # the report over the rim makes the event; the view alone adds no second one
    assert _said([_over_the_rim()], _on(views["emptied"])) == [("emptied", BOX)]
    # a report the view does not agree with (occupied inside) silences the box this cycle
    b = G.world_box(BOX)
    assert b is not None
    exc = ChangeReport(kind=ChangeKind.EXCEEDING, center=tuple((b[0] + b[1]) / 2),
                       volume=0.005, bbox_min=tuple(b[0] + 0.05), bbox_max=tuple(b[1] - 0.05),
                       cells=20, confidence=0.6)
    assert ("emptied", BOX) not in _said([exc], _on(views["emptied"]))


def test_an_emptied_box_seen_a_few_seconds_is_written_emptied(
        views: dict[str, ObjectView]) -> None:
    wm = WorldModel(sample_world_model())
    planner = Planner(wm, WorldModelParams())
    written = []
    for i in range(6):  # one cycle every 1.5 s, no report, the box seen emptied
        out = planner.cycle("r1", 1.5 * i, [], now=1.5 * i, views=list(_on(views["emptied"])
                                                                      .values()))
        written += [(u.event.kind, u.event.object_id) for u in out.updates if u.event]
    assert written == [(EventKind.EMPTIED, BOX)]
    assert wm.graph[BOX].properties.get("fill") == 0.0
    # a box gone seen the same way is not written at all (no report, walls gone)
    wm2 = WorldModel(sample_world_model())
    p2 = Planner(wm2, WorldModelParams())
    for i in range(6):
        assert p2.cycle("r1", 1.5 * i, [], now=1.5 * i,
                        views=list(_on(views["gone"]).values())).updates == []


def _inner() -> ChangeReport:
    """A missing report inside the box's sides: its content."""
    b = G.world_box(BOX)
    assert b is not None
    return _over_the_rim().model_copy(update={"bbox_min": tuple(b[0] + 0.06),
                                              "bbox_max": tuple(b[1] - 0.06)})


def test_a_report_on_a_box_whose_walls_went_is_the_box_gone(
        views: dict[str, ObjectView]) -> None:
    # a report inside the sides is the content only while the walls stand
    assert _said([_inner()], _on(views["emptied"])) == [("emptied", BOX)]
    assert _said([_inner()], _on(views["gone"])) == [("missing", BOX)]
    # a report on the content and a view that sees the box emptied: one event, not two
    clear = views["emptied"].model_copy(update={"seen_through": int(0.6 * views["emptied"]
                                                                    .cells)})
    assert _said([_inner()], _on(clear)) == [("emptied", BOX)]


def test_without_wall_counts_the_view_alone_says_nothing(
        views: dict[str, ObjectView]) -> None:
    # a box taken away looks like an emptied one from inside; only its walls tell them
    # apart, so a view without them (an older sender, sides the model never saw) is no
    # evidence on its own
    for walls in ((None, None), (0, 0)):
        v = views["emptied"].model_copy(update={"wall_cells": walls[0],
                                                "walls_kept": walls[1]})
        assert v.walls_kept_share is None
        assert _said([], _on(v)) == []


def test_an_emptied_box_stays_emptied(views: dict[str, ObjectView]) -> None:
    # the robot's model map still has the content: the report over the rim comes back
    # every cycle after the box was written emptied, and must not make it missing
    wm = WorldModel(sample_world_model())
    planner = Planner(wm, WorldModelParams())
    written = []
    for i in range(12):
        out = planner.cycle("r1", 1.5 * i, [_over_the_rim()], now=1.5 * i,
                            views=list(_on(views["emptied"]).values()))
        written += [(u.event.kind, u.event.object_id) for u in out.updates if u.event]
    assert written == [(EventKind.EMPTIED, BOX)]
    assert wm.graph[BOX].properties.get("fill") == 0.0 and wm.graph[BOX].state == "present"
