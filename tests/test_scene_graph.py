"""The World Model's scene graph: seed schema, JSON round trip, world poses, the sample."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from octodiff.common.scene_graph import (
    BoundingVolume,
    SceneGraph,
    SceneGraphError,
    SceneNode,
    box_polyline,
)
from octodiff.common.worldmodel_regions import regions_from_worldmodel
from octodiff.sim_feeds.scenarios import object_box
from octodiff.sim_feeds.scene import supermarket
from octodiff.sim_feeds.world_model import SAMPLE, sample_world_model, world_model_of

#: a document in the seed's shape: nested children, origin.xyz / origin.rpy, boundingVolume
SEED_DOC = {
    "nodes": [{
        "id": "supermarket", "name": "supermarket", "parent": None,
        "origin": {"xyz": [0, 0, 0], "rpy": [0, 0, 0]},
        "children": [{
            "id": "rack-1", "name": "rack",
            "origin": {"xyz": [2.0, 1.0, 0.9], "rpy": [0, 0, math.pi / 2]},
            "boundingVolume": {"polyline": [[-0.65, -0.6], [0.65, -0.6], [0.65, 0.6],
                                            [-0.65, 0.6], [-0.65, -0.6]], "height": 1.8},
            "children": [{
                "id": "rack-1/box-1", "name": "box",
                "origin": {"xyz": [0.5, 0.0, -0.4], "rpy": [0, 0, 0]},
                "boundingVolume": {"polyline": [[-0.3, -0.2], [0.3, -0.2], [0.3, 0.2],
                                                [-0.3, 0.2]], "height": 0.2},
                "children": []}]}]}]}


def test_seed_json_round_trips_and_chains_poses() -> None:
    g, rev = SceneGraph.from_doc(SEED_DOC)
    assert rev == 0 and len(g) == 3
    assert g["supermarket"].children == ("rack-1",)
    assert g["rack-1"].children == ("rack-1/box-1",) and g["rack-1/box-1"].parent == "rack-1"
    # rack yawed 90 deg: the box's local +x (0.5 m) is world +y
    np.testing.assert_allclose(g.world_position("rack-1/box-1"), [2.0, 1.5, 0.5], atol=1e-9)
    lo, hi = g.world_box("rack-1/box-1")  # type: ignore[misc]
    np.testing.assert_allclose(lo, [1.8, 1.2, 0.4], atol=1e-9)
    np.testing.assert_allclose(hi, [2.2, 1.8, 0.6], atol=1e-9)
    # the closing vertex is implied: the repeated first point is dropped
    assert len(g["rack-1"].bounding_volume.polyline) == 4  # type: ignore[union-attr]
    text = g.to_json(revision=5)
    doc = json.loads(text)
    assert {"id", "name", "parent", "children", "origin", "boundingVolume"} <= set(doc["nodes"][1])
    assert doc["nodes"][1]["origin"]["rpy"][2] == pytest.approx(math.pi / 2)
    g2, rev2 = SceneGraph.from_json(text)
    assert rev2 == 5 and list(g2) == list(g)


@pytest.mark.parametrize("doc, needle", [
    ({"nodes": [{"id": "a", "name": "x"}, {"id": "a", "name": "y"}]}, "duplicate node id 'a'"),
    ({"nodes": [{"id": "a", "name": "x", "parent": "ghost"}]}, "parent 'ghost'"),
    ({"nodes": [{"id": "a", "name": "x", "parent": "b"}, {"id": "b", "name": "x",
                                                         "parent": "a"}]}, "cycle"),
    ({"nodes": [{"id": "a", "name": "x", "boundingVolume": {
        "polyline": [[0, 0], [1, 1], [2, 2]], "height": 1}}]}, "no area"),
    ({"nodes": [{"id": "a", "name": "x", "origin": {"xyz": [0, "one", 0]}}]}, "node 'a'"),
    ({"nodes": [{"id": "a", "name": "x", "boundingVolume": {
        "polyline": [[0, 0], [1, 0], [1, 1]], "height": -1}}]}, "height"),
    ({"nodes": {"id": "a"}}, "'nodes' must be a list"),
    ({"revision": -3, "nodes": []}, "revision"),
    ({"nodes": [{"id": "a", "name": "x", "children": ["b"]}, {"id": "b", "name": "y"}]},
     "lists child 'b'"),
    ({"nodes": [{"id": "a", "name": "x", "colour": "red"}]}, "colour"),
])
def test_bad_documents_are_refused_with_the_reason(doc: object, needle: str) -> None:
    with pytest.raises(SceneGraphError, match=needle):
        SceneGraph.from_doc(doc)


def test_not_json_and_deep_nesting_are_clear_errors() -> None:
    with pytest.raises(SceneGraphError, match="not a JSON document"):
        SceneGraph.from_json(b"\xff{")
    deep: dict[str, object] = {"id": "n0", "name": "x", "children": []}
    cur = deep
    for i in range(1, 100):
        nxt: dict[str, object] = {"id": f"n{i}", "name": "x", "children": []}
        cur["children"] = [nxt]
        cur = nxt
    with pytest.raises(SceneGraphError, match="nesting deeper"):
        SceneGraph.from_doc({"nodes": [deep]})


def test_put_keeps_children_consistent_and_refuses_cycles() -> None:
    g, _ = SceneGraph.from_doc(SEED_DOC)
    box = g["rack-1/box-1"]
    # move the box to the root: rack-1 loses it, supermarket gains it, its world pose changes
    g.put(box.model_copy(update={"parent": "supermarket"}))
    assert g["rack-1"].children == () and "rack-1/box-1" in g["supermarket"].children
    np.testing.assert_allclose(g.world_position("rack-1/box-1"), [0.5, 0.0, -0.4])
    before = list(g)
    with pytest.raises(SceneGraphError, match="cycle"):
        g.put(g["supermarket"].model_copy(update={"parent": "rack-1"}))
    with pytest.raises(SceneGraphError, match="parent 'nope'"):
        g.put(SceneNode(id="n", name="x", parent="nope"))
    assert list(g) == before  # refused edits change nothing


def test_a_moved_parent_moves_its_children() -> None:
    g, _ = SceneGraph.from_doc(SEED_DOC)
    before = g.world_position("rack-1/box-1")
    rack = g["rack-1"]
    g.put(rack.model_copy(update={"origin": rack.origin.model_copy(
        update={"xyz": (2.04, 1.0, 0.9)})}))
    np.testing.assert_allclose(g.world_position("rack-1/box-1") - before, [0.04, 0, 0],
                               atol=1e-12)


def test_sample_world_model_matches_the_supermarket_scene() -> None:
    scene = supermarket(0)
    g = sample_world_model()
    assert list(g) == list(world_model_of(scene)), f"regenerate {SAMPLE}"
    static = {o.id for o in scene.objects if not scene.is_dynamic(o.id)}
    assert static <= set(g.ids())
    assert not any(n.name in ("person", "robot") for n in g)
    for oid in ("rack-1", "rack-1/L1/box-01", "pallet-1"):
        lo, hi = g.world_box(oid)  # type: ignore[misc]
        np.testing.assert_allclose(np.r_[lo, hi], object_box(scene, oid), atol=1e-4)
    assert len(g.of_name("aisle")) == 4
    assert g["rack-1/L1/box-01"].properties["type"] == scene.get("rack-1/L1/box-01").ref


def test_regions_from_worldmodel() -> None:
    g = sample_world_model()
    m = regions_from_worldmodel(g)
    by = {r.id: r for r in m.regions}
    assert by["rack-1/L1/box-01"].expect == "occupied"
    assert by["pallet-1"].expect == "occupied"
    assert by["aisle-south"].expect == "free" and by["aisle-south"].center[2] > 0.1
    assert "rack-1" not in by  # a rack is its structure, not its whole box of air
    assert by["rack-1/upright-1"].expect == "occupied"
    # a removed box is no longer expected
    box = g["rack-1/L1/box-01"]
    g.put(box.model_copy(update={"state": "removed"}))
    assert "rack-1/L1/box-01" not in {r.id for r in regions_from_worldmodel(g).regions}


def test_bounding_volume_measures() -> None:
    bv = BoundingVolume(polyline=box_polyline(0.6, 0.4), height=0.2)
    assert bv.area() == pytest.approx(0.24) and bv.volume() == pytest.approx(0.048)
    assert bv.size() == pytest.approx((0.6, 0.4, 0.2))
    assert bv.corners().shape == (8, 3)


# ---- hostile documents -------------------------------------------------------------------

_json = st.recursive(
    st.none() | st.booleans() | st.integers(-2**70, 2**70)
    | st.floats(allow_nan=True, allow_infinity=True) | st.text(max_size=300),
    lambda kids: st.lists(kids, max_size=6) | st.dictionaries(
        st.sampled_from(["id", "name", "parent", "children", "origin", "boundingVolume",
                         "xyz", "rpy", "polyline", "height", "nodes", "revision", "frame",
                         "state", "properties", "x"]), kids, max_size=6),
    max_leaves=40)
_node = st.fixed_dictionaries(
    {"id": st.text(max_size=5) | st.integers(), "name": st.text(max_size=5)},
    optional={"parent": st.none() | st.text(max_size=3), "children": _json,
              "origin": _json, "boundingVolume": _json, "properties": _json, "state": _json})


@settings(max_examples=120, deadline=None, derandomize=True)
@given(st.one_of(_json, st.fixed_dictionaries({"nodes": st.lists(_node, max_size=8)},
                                              optional={"revision": _json, "frame": _json})))
def test_any_document_is_a_graph_or_a_scene_graph_error(doc: object) -> None:
    try:
        g, rev = SceneGraph.from_doc(doc)
    except SceneGraphError as e:
        assert str(e)  # says what was wrong
        return
    # what was accepted is a consistent tree that round-trips
    assert isinstance(rev, int) and rev >= 0
    g2, _ = SceneGraph.from_json(g.to_json())
    assert list(g2) == list(g)
    for n in g:
        assert all(g[c].parent == n.id for c in n.children)


@settings(max_examples=100, deadline=None, derandomize=True)
@given(st.binary(max_size=400))
def test_random_bytes_are_refused_cleanly(data: bytes) -> None:
    try:
        SceneGraph.from_json(data)
    except SceneGraphError:
        pass


def test_huge_and_absurd_values_are_refused() -> None:
    for doc, needle in (
        ({"nodes": [{"id": "a" * 10_000, "name": "x"}]}, "id"),
        ({"nodes": [{"id": "a", "name": "x", "boundingVolume": {
            "polyline": [[0, 0], [1, 0], [1, 1]] * 1000, "height": 1}}]}, "polyline"),
        ({"nodes": [{"id": "a", "name": "x", "origin": {"xyz": [float("nan"), 0, 0]}}]},
         "xyz"),
        ({"nodes": [{"id": "a", "name": "x", "properties": {"k": "v" * 1000}}]}, "256"),
    ):
        with pytest.raises(SceneGraphError, match=needle):
            SceneGraph.from_doc(doc)
    with pytest.raises(SceneGraphError, match="not a JSON document"):
        SceneGraph.from_json("[" * 100_000)
