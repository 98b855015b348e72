"""Wire messages of change detection: inconsistent cells (``cells``) and change reports
(``changes``).

:class:`InconsistentCellsMessage` is :class:`~octodiff.common.change_detection.InconsistentCells`
as arrays on the wire (``to_cells`` / ``from_cells``). :class:`ChangeReports` is one
comparison cycle's clusters: a list of :class:`~octodiff.common.change_report.ChangeReport`
(as :class:`WireChangeReport`, the same model with its enum decodable under the codec's strict
validation). Both carry the map state they were computed from (``map_seq``, ``scans``,
``stamp``) so a consumer can tell which frames a verdict covers, and, in mode 1 with fixed
objects to check, the registered shifts of those objects (``shifts``,
:class:`~octodiff.common.object_shift.ObjectShift`: a rack nudged by about a cell, which the
cells cannot show), and with a World Model the looks inside the objects the missing cells
touch (``views``, :class:`~octodiff.common.object_views.ObjectView`). Both are optional
(empty by default), so messages without them still decode.
"""

from __future__ import annotations

from typing import Annotated, ClassVar

import numpy as np
import numpy.typing as npt
from pydantic import BeforeValidator, Field

from octodiff.common.change_detection import InconsistentCells
from octodiff.common.change_report import ChangeKind, ChangeReport
from octodiff.common.codec import ArraySpec, Message
from octodiff.common.object_shift import ObjectShift
from octodiff.common.object_views import ObjectView
from octodiff.common.regions import RegionId

__all__ = ["ChangeReports", "InconsistentCellsMessage", "WireChangeReport"]


class InconsistentCellsMessage(Message):
    """The inconsistent cells of one comparison (see ``InconsistentCells``)."""

    SCHEMA: ClassVar[str] = "octodiff.InconsistentCells"
    VERSION: ClassVar[int] = 1

    stamp: float  # sensor time of the newest frame in the target map
    source: str = Field("", max_length=256)  # robot / map id of the target
    mode: str = Field("map", pattern="^(map|regions)$")
    map_seq: int = Field(0, ge=0)  # last MapDelta applied to the target
    scans: int = Field(0, ge=0)  # frames integrated into the target
    resolution: float = Field(gt=0)
    box_min: Annotated[npt.NDArray[np.float64], ArraySpec("<f8", ("N", 3), finite=True)]
    box_max: Annotated[npt.NDArray[np.float64], ArraySpec("<f8", ("N", 3), finite=True)]
    kind: Annotated[npt.NDArray[np.int8], ArraySpec("|i1", ("N",))]
    confidence: Annotated[npt.NDArray[np.float32], ArraySpec("<f4", ("N",), finite=True)]
    ratio: Annotated[npt.NDArray[np.float32], ArraySpec("<f4", ("N",), finite=True)]
    region: Annotated[npt.NDArray[np.int32], ArraySpec("<i4", ("N",))]
    volume: Annotated[npt.NDArray[np.float64], ArraySpec("<f8", ("N",), finite=True)]
    cells: Annotated[npt.NDArray[np.int64], ArraySpec("<i8", ("N",))]
    region_ids: tuple[RegionId, ...] = ()
    #: registered shifts of the fixed objects (mode 1 with a fixed-objects file)
    shifts: tuple[ObjectShift, ...] = Field(default=(), max_length=10_000)
    #: looks inside the World Model objects this cycle's missing cells touch (mode 1 with a
    #: World Model): the evidence a "missing" claim needs
    views: tuple[ObjectView, ...] = Field(default=(), max_length=10_000)

    @classmethod
    def from_cells(cls, c: InconsistentCells, *, stamp: float, source: str = "",
                   map_seq: int = 0, scans: int = 0,
                   shifts: tuple[ObjectShift, ...] = (),
                   views: tuple[ObjectView, ...] = ()) -> InconsistentCellsMessage:
        return cls(stamp=stamp, source=source, mode="regions" if c.region_ids else "map",
                   map_seq=map_seq, scans=scans, resolution=c.resolution,
                   box_min=np.asarray(c.box_min, np.float64),
                   box_max=np.asarray(c.box_max, np.float64),
                   kind=np.asarray(c.kind, np.int8),
                   confidence=np.asarray(c.confidence, np.float32),
                   ratio=np.asarray(c.ratio, np.float32),
                   region=np.asarray(c.region, np.int32),
                   volume=np.asarray(c.volume, np.float64),
                   cells=np.asarray(c.cells, np.int64), region_ids=tuple(c.region_ids),
                   shifts=tuple(shifts), views=tuple(views))

    def to_cells(self) -> InconsistentCells:
        if self.kind.size and (int(self.region.max()) >= len(self.region_ids)
                               or int(self.region.min()) < -1):
            raise ValueError("region index outside region_ids")
        return InconsistentCells(self.resolution, self.box_min, self.box_max, self.kind,
                                 self.confidence, self.ratio, self.region, self.volume,
                                 self.cells, tuple(self.region_ids))

    def __len__(self) -> int:
        return int(self.kind.shape[0])


class WireChangeReport(ChangeReport):
    """A :class:`ChangeReport` whose ``kind`` decodes from its string on the wire."""

    kind: Annotated[ChangeKind, BeforeValidator(ChangeKind)]

    @classmethod
    def of(cls, r: ChangeReport) -> WireChangeReport:
        return r if isinstance(r, WireChangeReport) else cls(**dict(r))


class ChangeReports(Message):
    """The clusters of one comparison cycle (all of them: a consumer replaces the previous
    list, it does not accumulate)."""

    SCHEMA: ClassVar[str] = "octodiff.ChangeReports"
    VERSION: ClassVar[int] = 1

    stamp: float
    source: str = Field("", max_length=256)
    map_seq: int = Field(0, ge=0)
    scans: int = Field(0, ge=0)
    cycle: int = Field(0, ge=0)  # clustering cycles of the publisher so far
    changes: tuple[WireChangeReport, ...] = Field(default=(), max_length=100_000)
    #: the cycle's registered shifts of fixed objects (passed on from the cells message)
    shifts: tuple[ObjectShift, ...] = Field(default=(), max_length=10_000)
    #: the cycle's looks inside objects (passed on from the cells message)
    views: tuple[ObjectView, ...] = Field(default=(), max_length=10_000)

    @classmethod
    def of(cls, reports: list[ChangeReport] | tuple[ChangeReport, ...], **kw: object
           ) -> ChangeReports:
        return cls.model_validate({"changes": tuple(WireChangeReport.of(r) for r in reports),
                                   **kw})
