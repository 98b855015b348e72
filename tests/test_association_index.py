"""The association index carried over an update (``WorldIndex.patched``) is the index built
from scratch, or is refused when the update changed geometry or added a node."""

from __future__ import annotations

import numpy as np
import pytest

from octodiff.common.association import WorldIndex
from octodiff.common.worldmodel import WorldModel
from octodiff.common.worldmodel_messages import EventKind, ObjectEvent, WorldModelUpdate
from octodiff.sim_feeds.world_model import sample_world_model

BOX = "rack-1/L1/box-01"


def same(a: WorldIndex, b: WorldIndex) -> None:
    assert a.ids == b.ids and a.names == b.names and a.rack == b.rack
    np.testing.assert_array_equal(a.present, b.present)
    np.testing.assert_array_equal(a.fill, b.fill)
    np.testing.assert_array_equal(a.lo, b.lo)
    np.testing.assert_array_equal(a.hi, b.hi)
    np.testing.assert_array_equal(a.lane, b.lane)
    for names in (("box", "pallet", "obstacle"), ("rack",)):
        for present in (True, False, None):
            np.testing.assert_array_equal(a.select(names, present), b.select(names, present))


def step(wm: WorldModel, t: float, **kw: object) -> tuple[WorldIndex, WorldIndex | None]:
    """(index built after the event, index patched over its update)."""
    before, idx = wm.graph, WorldIndex.of(wm.graph)
    idx.select(("box", "pallet", "obstacle"))  # a cached answer must not leak into the patch
    e = ObjectEvent.model_validate({"center": (0, 0, 0), "sources": ("r1",),
                                    "first_seen": t - 1, "last_seen": t, **kw})
    u = wm.accept(e)
    assert isinstance(u, WorldModelUpdate), u
    return WorldIndex.of(wm.graph), idx.patched(before, wm.graph, u.nodes)


@pytest.mark.parametrize("kinds", [
    ("missing", "returned"),  # a box taken, then back
    ("emptied", "filled"),  # its content gone, then back
    ("missing",),  # a pallet with boxes on it: one update of several nodes
])
def test_state_and_fill_changes_are_patched_to_the_built_index(kinds: tuple[str, ...]
                                                               ) -> None:
    wm = WorldModel(sample_world_model())
    oid = "pallet-1" if kinds == ("missing",) else BOX
    for t, kind in enumerate(kinds, 10):
        built, patched = step(wm, float(t), kind=kind, object_id=oid)
        assert patched is not None
        same(patched, built)
    k = built.ids.index(oid)
    assert bool(built.present[k]) == (kinds[-1] != "missing")


def test_moves_and_new_nodes_are_not_patched() -> None:
    wm = WorldModel(sample_world_model())
    _, moved = step(wm, 10.0, kind=EventKind.MOVED, object_id="pallet-2", delta=(0.3, 0, 0))
    assert moved is None  # its box (and the boxes on it) moved: rebuild
    _, new = step(wm, 11.0, kind=EventKind.EXTRA, object_id=None, name="box",
                  parent="rack-2", center=(1.0, -1.0, 0.5), size=(0.4, 0.3, 0.2))
    assert new is None


def test_select_answers_are_read_only() -> None:
    idx = WorldIndex.of(sample_world_model())
    got = idx.select(("box",))
    assert idx.select(("box",)) is got and got.size > 0
    with pytest.raises(ValueError):
        got[0] = 0


def test_a_changed_lane_is_not_patched() -> None:
    g = sample_world_model()
    idx = WorldIndex.of(g)
    level = g["rack-1/L1"]
    turned = level.model_copy(update={"properties": {**level.properties, "lanes": "x"}})
    g2 = g.copy()
    g2.put(turned)
    assert idx.patched(g, g2, [turned]) is None  # the boxes' lanes changed: rebuild
    k = WorldIndex.of(g2).ids.index(BOX)
    assert abs(WorldIndex.of(g2).lane[k][0]) == 1.0 and abs(idx.lane[k][1]) == 1.0
