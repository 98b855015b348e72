"""The data contracts of change detection: `ComparisonParams` in, `ChangeReport` out.

`ComparisonParams` holds every threshold of both comparison modes with documented defaults. It
is frozen and rejects unknown fields, and new filters add new fields with defaults that keep
today's behaviour, so a params file or message written today still validates later.

`ChangeReport` is one cluster of inconsistent cells. ``confidence`` is in [0, 1]: the
volume-weighted mean of the cluster's cell confidences (see `change_detection` for the cell
confidence of each mode). `ComparisonResult.contract` gives the stable JSON of
``octodiff compare --format json``.
"""

from __future__ import annotations

import enum
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, FiniteFloat

from octodiff.common.regions import RegionId, SearchRegion

__all__ = [
    "CONTRACT_FIELDS",
    "ChangeKind",
    "ChangeReport",
    "ComparisonParams",
    "ComparisonResult",
    "Mode",
]

Vec3 = tuple[FiniteFloat, FiniteFloat, FiniteFloat]
Mode = Literal["map", "regions"]

# Defaults of the occupation-ratio thresholds per mode (see ComparisonParams).
MAP_EXCEEDING_RATIO = 0.1
MAP_MISSING_RATIO = 0.1
REGION_EXCEEDING_RATIO = 0.0
REGION_MISSING_RATIO = 0.1


class ChangeKind(enum.StrEnum):
    """``exceeding``: something is there that should not be (new object); ``missing``: something
    that should be there is not (removed object)."""

    EXCEEDING = "exceeding"
    MISSING = "missing"

    @property
    def code(self) -> int:
        return 0 if self is ChangeKind.EXCEEDING else 1

    @staticmethod
    def from_code(code: int) -> ChangeKind:
        return ChangeKind.EXCEEDING if int(code) == 0 else ChangeKind.MISSING


# Map-mode defaults of the false-alarm filters (docs/quality.md: chosen on the rack protocol).
MAP_MIN_VOLUME = 0.001
MAP_NECK_RATIO = 0.25
MAP_MIN_THICKNESS = 1.2


class ComparisonParams(BaseModel):
    """Thresholds of both comparison modes.

    Occupation ratio = occupied known volume / known volume, always weighted by volume.

    - Mode 1 (map vs map), per finest cell of the map being checked: the ratio is taken over the
      *other* map in the cell's neighbourhood of ``ratio_window`` cells (0: the cell itself, so
      the ratio is 0 or 1). A target-occupied cell is *exceeding* if the model's ratio is
      ``< exceeding_ratio``; a model-occupied cell is *missing* if the target's ratio is
      ``< missing_ratio``. Defaults 0.1 / 0.1.
    - Mode 2 (regions vs map), per region, over the target's known volume inside the box: a
      ``free`` region is *exceeding* if the ratio is ``> exceeding_ratio`` (default 0.0: any
      occupied cell; small noise is left to ``min_volume``), an ``occupied`` region is *missing*
      if the ratio is ``< missing_ratio`` (default 0.1).

    ``None`` for a ratio or a filter means the mode's default (see each field).
    """

    model_config = ConfigDict(frozen=True, extra="forbid")

    exceeding_ratio: float | None = Field(
        None, ge=0.0, le=1.0, description="None: 0.1 in map mode, 0.0 in regions mode"
    )
    missing_ratio: float | None = Field(
        None, ge=0.0, le=1.0, description="None: 0.1 in both modes"
    )
    min_volume: float | None = Field(
        None, ge=0.0, allow_inf_nan=False,
        description="clusters with less volume (m^3) are dropped; 0 keeps all. None: 0.001 "
        "m^3 in map mode (the seed's best ROC point, 125 cells of 2 cm; see "
        "docs/quality.md), 0 in regions mode (a region states what should be there)",
    )  # fmt: skip
    search_region: SearchRegion | None = Field(
        None, description="only cells whose centre lies in this box are checked; None: the "
        "overlap of the two maps' known bounds (map mode), the regions file's (regions mode)",
    )  # fmt: skip
    ratio_window: int = Field(
        1, ge=0, le=3,
        description="map mode: half-width in cells of the neighbourhood the other map's "
        "occupation ratio is taken over (0: the cell itself). 1 tolerates one-cell "
        "misregistration but also excuses the layer of a new object touching old ones",
    )  # fmt: skip
    occupancy_threshold: float = Field(
        0.5, gt=0.0, lt=1.0,
        description="occupied when P >= this, for LeafSet inputs (an OccupancyMap uses its own "
        "sensor model's threshold)",
    )  # fmt: skip
    min_known_fraction: float = Field(
        0.0, ge=0.0, le=1.0,
        description="regions mode: a region whose known volume is less than this fraction of "
        "its volume is inconclusive and ignored",
    )  # fmt: skip
    align: bool = Field(
        False,
        description="map mode: register the target to the model first (point-to-plane ICP on "
        "the occupied cells around the search region, see `registration`) and compare in the "
        "model's frame; removes calibration / odometry offsets of a few cells. Off by default: "
        "~80 ms per rack comparison, and the window + thickness filters already absorb the "
        "offsets of the rack protocol (see docs/quality.md)",
    )  # fmt: skip
    align_margin: float = Field(
        0.1, ge=0.0, allow_inf_nan=False,
        description="map mode: how far (m) around the search region occupied cells are used "
        "for the registration (the floor and structure just outside help)",
    )  # fmt: skip
    align_max_distance: float = Field(
        3.0, gt=0.0, le=20.0,
        description="map mode: ICP correspondence distance in cells (fine pass; the coarse "
        "pass uses twice this); farther points (changed objects) are outliers",
    )  # fmt: skip
    neck_ratio: float | None = Field(
        None, ge=0.0, lt=1.0,
        description="split a cluster where a one-cell slice of it (along x, y or z) holds at "
        "most this fraction of the fullest slices on both sides (a thin neck: two objects "
        "touching through a few noisy cells), each part holding min_volume; 0: no splitting. "
        "None: 0.25 in map mode, 0 "
        "in regions mode",
    )  # fmt: skip
    min_thickness: float | None = Field(
        None, ge=0.0, le=10.0,
        description="drop clusters thinner than this many cells (sqrt(12 * smallest variance "
        "of their cell centres)): one-layer sheets are a surface seen in both maps one cell "
        "apart (grazing boards, residual misalignment, a board uncovered), not an object; 0: "
        "keep all. None: 1.2 in map mode, 0 in regions mode",
    )  # fmt: skip
    cluster_epsilon: float = Field(
        1e-3, gt=0.0, lt=0.5,
        description="adjacency tolerance of clustering, as a fraction of the finest cell size",
    )  # fmt: skip

    def exceeding_ratio_for(self, mode: Mode) -> float:
        if self.exceeding_ratio is not None:
            return self.exceeding_ratio
        return MAP_EXCEEDING_RATIO if mode == "map" else REGION_EXCEEDING_RATIO

    def missing_ratio_for(self, mode: Mode) -> float:
        if self.missing_ratio is not None:
            return self.missing_ratio
        return MAP_MISSING_RATIO if mode == "map" else REGION_MISSING_RATIO

    def min_volume_for(self, mode: Mode) -> float:
        if self.min_volume is not None:
            return self.min_volume
        return MAP_MIN_VOLUME if mode == "map" else 0.0

    def neck_ratio_for(self, mode: Mode) -> float:
        if self.neck_ratio is not None:
            return self.neck_ratio
        return MAP_NECK_RATIO if mode == "map" else 0.0

    def min_thickness_for(self, mode: Mode) -> float:
        if self.min_thickness is not None:
            return self.min_thickness
        return MAP_MIN_THICKNESS if mode == "map" else 0.0


CONTRACT_FIELDS = (
    "kind", "center", "volume", "bbox_min", "bbox_max", "cells", "confidence", "region",
)  # fmt: skip


class ChangeReport(BaseModel):
    """One detected change: a cluster of inconsistent cells."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    kind: ChangeKind
    center: Vec3 = Field(description="volume-weighted centre of the cluster's cells, m")
    volume: float = Field(ge=0.0, description="sum of the cells' volumes, m^3")
    bbox_min: Vec3
    bbox_max: Vec3
    cells: int = Field(
        ge=0, description="finest map cells in the cluster (regions-mode missing: the region's "
        "known cells, the evidence)",
    )  # fmt: skip
    confidence: float = Field(ge=0.0, le=1.0)
    region: RegionId | None = Field(None, description="region id (regions mode) or None")
    source: str | None = Field(None, description="id of the map / robot the target came from")
    stamp: float | None = Field(None, description="time of the target map, s since the epoch")

    def contract(self) -> dict[str, Any]:
        """The fields of the CLI's JSON contract, in contract order; coordinates rounded to
        1e-6 m, volume to 1e-9 m^3, confidence to 1e-4."""
        d = self.model_dump(mode="json")
        out = {k: d[k] for k in CONTRACT_FIELDS}
        for k in ("center", "bbox_min", "bbox_max"):
            out[k] = [round(v, 6) + 0.0 for v in out[k]]
        out["volume"] = round(out["volume"], 9)
        out["confidence"] = round(out["confidence"], 4)
        return out


class ComparisonResult(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")

    changes: list[ChangeReport]
    elapsed_ms: float = Field(ge=0.0, description="comparison + clustering wall time")

    def contract(self) -> dict[str, Any]:
        """``{"changes": [...], "elapsed_ms": t}``, as ``octodiff compare --format json``."""
        return {
            "changes": [c.contract() for c in self.changes],
            "elapsed_ms": round(self.elapsed_ms, 3),
        }
