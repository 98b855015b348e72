"""Regions for mode 2 (regions vs map) made from the World Model.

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

__all__ = ["OCCUPIED_NAMES", "regions_from_worldmodel"]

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
