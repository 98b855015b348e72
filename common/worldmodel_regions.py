"""Regions for mode 2 (regions vs map) made from the World Model, and the fixed objects whose
shift mode 1 registers (:func:`fixed_from_worldmodel`).

Every present box, pallet and obstacle is an ``occupied`` region; a rack is occupied where
its structure is (its uprights, shelves, slope and back panel: a rack's whole box is mostly
air, so it would read as "missing"); an ``aisle`` is ``free`` in a central band of
``aisle_band`` metres (its edges may hold known things) from ``floor_clearance`` above the
floor; a ``slot`` node (an empty place that must stay empty) is ``free``. Region ids are the
node ids, so a change report in regions mode names the object directly.

A region is the node's bounding volume as an oriented box (centre, size, yaw) when the node
is level (roll and pitch below ``level_tolerance``); otherwise its world axis-aligned box.
"""

from __future__ import annotations

import math

import numpy as np

from octodiff.common.regions import Expect, Region, RegionModel
from octodiff.common.scene_graph import SceneGraph

__all__ = ["OCCUPIED_NAMES", "fixed_from_worldmodel", "regions_from_worldmodel"]

OCCUPIED_NAMES = ("box", "pallet", "obstacle", "upright", "shelf", "slope", "back_panel")


def regions_from_worldmodel(graph: SceneGraph, *, aisle_band: float = 0.6,
                            floor_clearance: float = 0.1, level_tolerance: float = 0.02,
                            search_region: list[float] | None = None) -> RegionModel:
    regions: list[Region] = []
    for n in graph:
        if n.state != "present" or n.bounding_volume is None:
            continue
        if n.name in OCCUPIED_NAMES:
            expect = Expect.OCCUPIED
        elif n.name in ("aisle", "slot"):
            expect = Expect.FREE
        else:
            continue
        m = graph.world_matrix(n.id)
        r = m[:3, :3]
        level = abs(float(r[2, 0])) < level_tolerance and abs(float(r[2, 1])) < level_tolerance
        sx, sy, sz = n.bounding_volume.size()
        p = np.asarray(n.bounding_volume.polyline, np.float64)
        mid = (p.max(axis=0) + p.min(axis=0)) / 2
        centre = m[:3, :3] @ np.array([mid[0], mid[1], 0.0]) + m[:3, 3]
        if level:
            yaw = math.atan2(float(r[1, 0]), float(r[0, 0]))
            size = np.array([sx, sy, sz])
        else:
            box = graph.world_box(n.id)
            assert box is not None
            centre, size, yaw = (box[0] + box[1]) / 2, box[1] - box[0], 0.0
        if n.name == "aisle":
            # the band along the stretch's long side, above the floor
            if size[0] >= size[1]:
                size = np.array([size[0], min(aisle_band, size[1]), size[2]])
            else:
                size = np.array([min(aisle_band, size[0]), size[1], size[2]])
            lo_z = max(centre[2] - size[2] / 2, floor_clearance)
            hi_z = centre[2] + size[2] / 2
            centre = np.array([centre[0], centre[1], (lo_z + hi_z) / 2])
            size = np.array([size[0], size[1], hi_z - lo_z])
        regions.append(Region(id=n.id, center=tuple(float(v) for v in centre),
                              size=tuple(max(float(v), 1e-3) for v in size), expect=expect,
                              yaw=float(yaw)))
    data: dict[str, object] = {"regions": regions}
    if search_region is not None:
        data["search_region"] = search_region
    return RegionModel.model_validate(data)



def fixed_from_worldmodel(graph: SceneGraph, names: tuple[str, ...] = ("rack",), *,
                          row_tolerance: float = 0.25, row_gap: float = 1.0,
                          yaw_tolerance_deg: float = 5.0) -> dict[str, dict[str, object]]:
    """The fixed-objects document of the comparator's ``fixed_file`` (mode 1): for every
    present node named in ``names``, ``{id: {"box": [xmin, ymin, zmin, xmax, ymax, zmax],
    "group": row}}`` (its world box, as :func:`~octodiff.common.object_shift.parse_fixed`
    reads it). A *row* is a chain of racks facing the same way (world yaw within
    ``yaw_tolerance_deg``), side by side: centres within ``row_tolerance`` of each other's
    line along the rack's width, and at most ``row_gap`` apart beyond their half widths. A
    row is seen from one aisle, so a calibration error shifts its racks alike; the group is
    named after its first id (sorted)."""
    boxes: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    yaw: dict[str, float] = {}
    width: dict[str, float] = {}
    for n in graph.of_name(*names):
        wb = graph.world_box(n.id)
        if wb is None or n.bounding_volume is None:
            continue
        boxes[n.id], yaw[n.id] = wb, graph.world_yaw(n.id)
        width[n.id] = n.bounding_volume.size()[0]
    ids = sorted(boxes)
    parent = {i: i for i in ids}

    def root(i: str) -> str:
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    tol = math.radians(yaw_tolerance_deg)
    for a_i, a in enumerate(ids):
        ca = (boxes[a][0] + boxes[a][1]) / 2
        for b in ids[a_i + 1:]:
            bb = boxes[b]
            dyaw = (yaw[a] - yaw[b] + math.pi) % (2 * math.pi) - math.pi
            if abs(dyaw) > tol:
                continue
            d = (bb[0] + bb[1]) / 2 - ca
            c, s = math.cos(yaw[a]), math.sin(yaw[a])
            along, across = c * d[0] + s * d[1], -s * d[0] + c * d[1]
            if abs(across) <= row_tolerance and \
                    abs(along) <= (width[a] + width[b]) / 2 + row_gap:
                parent[root(b)] = root(a)
    out: dict[str, dict[str, object]] = {}
    for i in ids:
        lo, hi = boxes[i]
        members = sorted(j for j in ids if root(j) == root(i))
        out[i] = {"box": [float(v) for v in (*lo, *hi)], "group": f"row:{members[0]}"}
    return out
