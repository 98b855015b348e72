"""Wire messages of the mapping stage: posed depth frames in, map deltas and snapshots out.

* :class:`PosedDepth` (``scan/depth``): what ``ingest`` makes of a depth frame once the camera
  pose at its stamp is known -- the depth image, its intrinsics and the world-from-camera
  pose. The mapper integrates it with the fast organised-cloud mode; anyone else gets the
  world points with :meth:`PosedDepth.world_points`.
* :class:`MapDelta` (``map/delta``): the leaves of the 8^3-cell blocks that changed since
  the previous delta (see :mod:`octodiff.common.map_delta` for the exact semantics and the
  replica that applies them).
* :class:`MapSnapshot` (``map/full`` reply): the whole map, or the part inside a box, as the
  bytes of an OctoMap ``.bt`` file.
"""

from __future__ import annotations

from typing import Annotated, ClassVar

import numpy as np
import numpy.typing as npt
from pydantic import Field, model_validator

from octodiff.common.camera import Intrinsics, depth_to_points, transform_points
from octodiff.common.codec import ArraySpec, Message

__all__ = ["MapDelta", "MapSnapshot", "PosedDepth"]

Box = tuple[float, float, float, float, float, float]


class PosedDepth(Message):
    """A depth frame with the world-from-camera pose (optical frame) at its stamp."""

    SCHEMA: ClassVar[str] = "octodiff.PosedDepth"
    VERSION: ClassVar[int] = 1

    stamp: float
    frame_id: str = Field("world", min_length=1, max_length=256)  # the pose's parent frame
    camera_frame: str = Field("camera", min_length=1, max_length=256)
    depth: Annotated[npt.NDArray[np.uint16], ArraySpec("<u2", ("H", "W"))]
    depth_scale: float = Field(default=1000.0, gt=0)
    intrinsics: Intrinsics
    pose: Annotated[npt.NDArray[np.float64], ArraySpec("<f8", (4, 4), finite=True)]
    seq: int = Field(0, ge=0)  # frames ingest has published before this one

    @model_validator(mode="after")
    def _check(self) -> PosedDepth:
        if self.depth.shape != (self.intrinsics.height, self.intrinsics.width):
            raise ValueError(f"depth is {self.depth.shape[0]}x{self.depth.shape[1]} but the "
                             f"intrinsics say {self.intrinsics.height}x{self.intrinsics.width}")
        if not np.allclose(self.pose[3], [0.0, 0.0, 0.0, 1.0]):
            raise ValueError("pose must be a rigid 4x4 transform (last row 0 0 0 1)")
        return self

    @property
    def origin(self) -> tuple[float, float, float]:
        """The camera centre in ``frame_id``."""
        p = self.pose[:3, 3]
        return (float(p[0]), float(p[1]), float(p[2]))

    def world_points(self) -> npt.NDArray[np.float32]:
        """``(N, 3)`` points of the pixels with a return, in ``frame_id``."""
        cam = depth_to_points(self.depth, self.intrinsics, self.depth_scale)
        cam = cam[np.isfinite(cam).all(axis=1)]
        return transform_points(cam, self.pose)


class MapDelta(Message):
    """Changed blocks of a robot's occupancy map since the previous delta.

    ``blocks``: ids of the changed 8^3-cell blocks (``bx | by << 13 | bz << 26`` with
    ``b = cell key >> 3``). ``keys`` / ``depth`` / ``log_odds``: every leaf of the map inside
    those blocks (depth 13..16; a coarser pruned leaf covering a block is sent as that block's
    depth-13 leaf). A replica replaces the content of each listed block with these leaves.
    ``seq`` increases by one per delta of one mapper run (a gap means a lost delta: query
    ``map/full``); a restarted mapper starts at its start time in Unix milliseconds, so its
    first delta is a gap for every consumer, which re-syncs."""

    SCHEMA: ClassVar[str] = "octodiff.MapDelta"
    VERSION: ClassVar[int] = 1

    seq: int = Field(ge=1)
    stamp: float  # sensor time of the newest integrated frame
    resolution: float = Field(gt=0)
    scans: int = Field(0, ge=0)  # frames integrated since the mapper started
    blocks: Annotated[npt.NDArray[np.uint64], ArraySpec("<u8", ("B",))]
    keys: Annotated[npt.NDArray[np.uint16], ArraySpec("<u2", ("N", 3))]
    depth: Annotated[npt.NDArray[np.uint8], ArraySpec("|u1", ("N",))]
    log_odds: Annotated[npt.NDArray[np.float32], ArraySpec("<f4", ("N",), finite=True)]

    @model_validator(mode="after")
    def _check(self) -> MapDelta:
        if self.depth.size and (int(self.depth.min()) < 13 or int(self.depth.max()) > 16):
            raise ValueError("delta leaves must have depth 13..16 (inside one block)")
        return self


class MapSnapshot(Message):
    """The map (or the part intersecting ``bbox``) as OctoMap ``.bt`` bytes. ``seq``: the
    last :class:`MapDelta` published before the snapshot (apply later ones on top)."""

    SCHEMA: ClassVar[str] = "octodiff.MapSnapshot"
    VERSION: ClassVar[int] = 1

    stamp: float
    resolution: float = Field(gt=0)
    seq: int = Field(0, ge=0)
    scans: int = Field(0, ge=0)
    leaves: int = Field(0, ge=0)
    bbox: Box | None = None  # [xmin, ymin, zmin, xmax, ymax, zmax] if a region was asked
    bt: bytes
