"""Scene model, seeded generators and ray casting of scenes."""

from __future__ import annotations

import math
import re

import numpy as np
import pytest

from octodiff.sim_feeds.scene import (
    CONTAINERS,
    PALLETS,
    ObjectKind,
    ObjectPath,
    Pose,
    Scene,
    SceneObject,
    SceneRaycaster,
    Waypoint,
    build_raycasting_scene,
    lab_rack,
    scene_mesh,
    supermarket,
)

GENERATORS = [lab_rack, supermarket]


@pytest.mark.parametrize("gen", GENERATORS)
def test_yaml_and_json_round_trip(gen, tmp_path) -> None:  # type: ignore[no-untyped-def]
    s = gen(4)
    assert Scene.from_yaml(s.to_yaml()) == s
    assert Scene.from_json(s.to_json()) == s
    for name in ("scene.yaml", "scene.json"):
        s.save(tmp_path / name)
        assert Scene.load(tmp_path / name) == s
    # the YAML is readable: one line per vector
    assert "size: [" in s.to_yaml()


@pytest.mark.parametrize("gen", GENERATORS)
def test_same_seed_same_scene_other_seed_other_scene(gen) -> None:  # type: ignore[no-untyped-def]
    assert gen(7) == gen(7)
    assert gen(7).to_json() == gen(7).to_json()
    a, b = gen(7), gen(8)
    assert a.model_dump(exclude={"seed"}) != b.model_dump(exclude={"seed"})


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_box_and_pallet_sizes_come_from_the_seed_catalogue(seed: int) -> None:
    allowed_boxes = {c.size for c in CONTAINERS.values()}
    assert (0.594, 0.396, 0.314) in allowed_boxes and (0.4, 0.3, 0.2) in allowed_boxes
    allowed_pallets = {c.size for c in PALLETS.values()}
    for s in (lab_rack(seed), supermarket(seed)):
        boxes = s.of_kind(ObjectKind.BOX)
        assert boxes
        for b in boxes:
            assert b.size in allowed_boxes
            assert b.ref in CONTAINERS and CONTAINERS[b.ref].size == b.size
        for p in s.of_kind(ObjectKind.PALLET):
            assert p.size in allowed_pallets
    assert supermarket(seed).of_kind(ObjectKind.PALLET)


@pytest.mark.parametrize("gen", GENERATORS)
def test_ids_unique_and_follow_the_scheme(gen) -> None:  # type: ignore[no-untyped-def]
    s = gen(3)
    ids = s.ids()
    assert len(ids) == len(set(ids))
    pat = re.compile(
        r"^(floor|wall-\d+|pallet-\d+|person-\d+|robot-\d+|obstacle-\d+|rack-\d+"
        r"(/(upright-\d|back|L\d|evac)(/(stop|box-\d\d))?)?)$"
    )
    for o in s.objects:
        assert pat.match(o.id), o.id
        if "/" in o.id:
            assert o.parent == o.id.rsplit("/", 1)[0]
    for o in s.of_kind(ObjectKind.BOX):
        assert re.match(r"^rack-\d+/(L1|L2|evac)/box-\d\d$", o.id)


def test_scene_validation_rejects_bad_ids() -> None:
    obj = SceneObject(id="a", kind=ObjectKind.OBSTACLE, size=(1, 1, 1))
    with pytest.raises(ValueError, match="duplicate"):
        Scene(objects=[obj, obj])
    with pytest.raises(ValueError, match="unknown parent"):
        Scene(objects=[SceneObject(id="b", kind=ObjectKind.BOX, size=(1, 1, 1), parent="x")])
    with pytest.raises(ValueError):
        SceneObject(id="c", kind=ObjectKind.BOX, size=(1, 0, 1))
    # yaw shorthand
    assert Pose.model_validate({"xyz": [1, 2, 3], "yaw": 0.5}).rpy == (0.0, 0.0, 0.5)


def test_lab_rack_structure_inclined_layers_and_gravity() -> None:
    s = lab_rack(0)
    rack = s.get("rack-1")
    assert rack.kind == ObjectKind.RACK and rack.shape == "none"
    for name in ("L1", "L2", "evac", "back", "upright-1", "upright-4"):
        s.get(f"rack-1/{name}")
    # feed layers: front (y small) lower than back; evacuation slope the other way
    for layer, sign in (("L1", 1), ("L2", 1), ("evac", -1)):
        m = s.world_matrix(f"rack-1/{layer}")
        along = m[:3, 1]  # the board's length axis in the world
        assert sign * along[2] > math.sin(math.radians(3)), layer
    # full boxes queue at the front of the feed layers, empty ones at the back of the evac
    front_y = s.meta["rack_front_y"]
    depth = rack.size[1]
    for b in s.of_kind(ObjectKind.BOX):
        c = s.world_matrix(b.id)[:3, 3]
        layer = b.id.split("/")[1]
        # bottom of the box rests on its (inclined) board, inside the rack footprint
        assert front_y < c[1] < front_y + depth
        if layer == "evac":
            assert b.fill == 0.0
        else:
            assert b.fill > 0.0
    l1 = [b for b in s.of_kind(ObjectKind.BOX) if b.parent == "rack-1/L1"]
    first = min(l1, key=lambda b: b.pose.xyz[1])
    assert s.world_matrix(first.id)[1, 3] < front_y + 0.05 + first.size[0] / 2 + 0.05
    # boxes lie tilted like their board, their length (local x) along the lane
    m = s.world_matrix(first.id)
    assert m[:3, 0][2] > math.sin(math.radians(3))
    assert abs(m[:3, 0][1]) > 0.99


def test_moving_objects_follow_their_paths() -> None:
    s = supermarket(1)
    people = s.of_kind(ObjectKind.PERSON)
    assert people and s.of_kind(ObjectKind.ROBOT) and s.of_kind(ObjectKind.OBSTACLE)
    p = people[0]
    assert s.is_dynamic(p.id) and not s.is_dynamic("rack-1/L1")
    assert p.path is not None
    x0 = s.world_matrix(p.id, 0.0)[:3, 3]
    x1 = s.world_matrix(p.id, 2.0)[:3, 3]
    assert 1.0 < np.linalg.norm(x1 - x0) < 3.5  # walking speed 0.9-1.4 m/s
    path = ObjectPath(
        waypoints=[Waypoint(t=0, xyz=(0, 0, 0)), Waypoint(t=2, xyz=(2, 0, 0), yaw=1.0)]
    )
    pos, yaw = path.at(1.0)
    np.testing.assert_allclose(pos, (1, 0, 0))
    assert yaw == pytest.approx(0.5)
    np.testing.assert_allclose(path.at(5.0)[0], (2, 0, 0))  # holds after the end
    loop = ObjectPath(waypoints=path.waypoints, loop=True)
    np.testing.assert_allclose(loop.at(3.0)[0], (1, 0, 0))


def test_raycasting_scene_maps_triangles_to_object_ids() -> None:
    s = lab_rack(0)
    rc = SceneRaycaster(s)
    box = next(b for b in s.of_kind(ObjectKind.BOX) if b.parent == "rack-1/L1")
    m = s.world_matrix(box.id)
    centre = m[:3, 3]
    # ray from 1 m in front of the box, straight at it along the world +y
    origin = centre - np.array([0.0, 1.0, 0.0])
    rays = np.array([[*origin, 0.0, 1.0, 0.0]], dtype=np.float32)
    hit = rc.cast(rays)
    assert hit.object_ids[int(hit.object_index[0])] == box.id
    # front wall of the box: about half its length before the centre
    assert hit.t_hit[0] == pytest.approx(1.0 - box.size[0] / 2, abs=0.02)
    # a ray into the sky hits nothing
    up = np.array([[0, 0, 5, 0, 0, 1]], dtype=np.float32)
    miss = rc.cast(up)
    assert not np.isfinite(miss.t_hit[0]) and miss.object_index[0] == -1
    # the single-scene builder gives the same answer via its triangle map
    sc, mesh = build_raycasting_scene(s)
    import open3d as o3d

    res = sc.cast_rays(o3d.core.Tensor(rays))
    prim = int(res["primitive_ids"].numpy()[0])
    assert mesh.object_ids[int(mesh.tri_object[prim])] == box.id
    # open boxes: bottom, 4 walls and content = 6 cuboids
    sm = scene_mesh(s, include=[box.id])
    assert len(sm.triangles) == 12 * (6 if box.fill > 0 else 5)


def test_dynamic_objects_are_cast_at_their_time() -> None:
    s = Scene(
        objects=[
            SceneObject(
                id="person-1",
                kind=ObjectKind.PERSON,
                size=(0.3, 0.5, 1.75),
                path=ObjectPath(
                    waypoints=[
                        Waypoint(t=0.0, xyz=(2.0, -1.0, 0.875)),
                        Waypoint(t=2.0, xyz=(2.0, 1.0, 0.875)),
                    ]
                ),
            ),
            SceneObject(
                id="wall-1", kind=ObjectKind.WALL, size=(0.1, 10, 3), pose=Pose(xyz=(4, 0, 1.5))
            ),
        ]
    )
    rc = SceneRaycaster(s)
    assert rc.dynamic_ids == ["person-1"]
    ray = np.array([[0, 0, 1, 1, 0, 0]], dtype=np.float32)
    ids = s.ids()
    assert ids[int(rc.cast(ray, 0.0).object_index[0])] == "wall-1"
    h = rc.cast(ray, 1.0)
    assert ids[int(h.object_index[0])] == "person-1"
    assert h.t_hit[0] == pytest.approx(2.0 - 0.15, abs=1e-4)
    assert ids[int(rc.cast(ray, 2.0).object_index[0])] == "wall-1"
