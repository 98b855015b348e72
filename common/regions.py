"""The regions model of mode 2 (regions vs map) and its file, plus the searchable region.

A *region* is a box (centre, size, optional yaw about +z) that the World Model says should be
``free`` or ``occupied``. A `RegionModel` is a plain, mutable object holding a list of
regions and an optional *search region* (the axis-aligned box outside which no change is
looked for). It can be changed while a comparison service runs (`add`, `update`, `remove`, or
simply replace the whole object): `compare_regions` reads a snapshot on every call.

The file is YAML (``.yaml``/``.yml``) or JSON (``.json``)::

    search_region: [xmin, ymin, zmin, xmax, ymax, zmax]     # optional, metres
    regions:
      - id: slot_a1                  # string or integer, unique
        center: [1.20, 0.30, 0.85]   # metres, map frame
        size: [0.40, 0.30, 0.25]     # edge lengths, metres, all > 0
        expect: occupied             # free | occupied
        yaw: 0.0                     # optional, radians about +z

Validation is pydantic's; `RegionsFileError` turns its errors into one line that names each
bad field, e.g. ``regions.yaml: regions[0].size[2]: Input should be greater than 0``.
"""

from __future__ import annotations

import enum
import json
import math
import os
import tempfile
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import numpy.typing as npt
import yaml
from pydantic import (
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Field,
    FiniteFloat,
    ValidationError,
    field_serializer,
    field_validator,
    model_validator,
)

__all__ = [
    "Expect",
    "Region",
    "RegionArrays",
    "RegionModel",
    "RegionsFileError",
    "SearchRegion",
    "find_region_id",
    "format_validation_error",
    "load_regions",
    "parse_box",
    "region_from_box",
    "save_regions",
]



def _not_bool(value: Any) -> Any:
    # pydantic would take true as 1; YAML reads yes/no/on/off as booleans, so an id "no"
    # or a coordinate "on" would silently become 0 or 1
    if isinstance(value, bool):
        raise ValueError(f"{str(value).lower()} is a boolean, not a number or id (quote it "
                         "if it is a name)")
    return value


NotBool = BeforeValidator(_not_bool)
Number = Annotated[FiniteFloat, NotBool]
Vec3 = tuple[Number, Number, Number]
PositiveFloat = Annotated[float, Field(gt=0.0, allow_inf_nan=False), NotBool]
Size3 = tuple[PositiveFloat, PositiveFloat, PositiveFloat]
RegionId = str | int

REGION_SUFFIXES = (".yaml", ".yml", ".json")
#: Largest regions file read (a file of 100 000 regions is ~10 MB of YAML).
MAX_REGIONS_FILE_BYTES = 64 * 1024 * 1024
# libyaml when present: it caps nesting (1000 levels) where the pure-Python composer recurses
# into RecursionError, and it is fast on pathological input
_YAML_LOADER: Any = getattr(yaml, "CSafeLoader", yaml.SafeLoader)


class RegionsFileError(ValueError):
    """A regions file that cannot be read or does not validate (the message is one line)."""


def _loc(loc: Sequence[int | str]) -> str:
    out = ""
    for part in loc:
        if isinstance(part, int):
            out += f"[{part}]"
        else:
            text = _printable(str(part), 64)  # an unknown key is whatever the file says
            out += f".{text}" if out else text
    return out or "(top level)"


def _printable(text: str, limit: int) -> str:
    if not text.isprintable():
        text = text.encode("unicode_escape").decode("ascii")
    return text if len(text) <= limit else f"{text[:limit]}... ({len(text)} chars)"


def format_validation_error(e: ValidationError, limit: int = 10) -> str:
    """Pydantic's errors as one line: ``field.path: message; other.field: message`` (the
    first ``limit``, then how many more)."""
    parts = []
    errs = e.errors()
    for err in errs[:limit]:
        msg = _printable(str(err["msg"]).replace("\n", " "), 300)
        parts.append(f"{_loc(err['loc'])}: {msg}")
    more = f" (+{len(errs) - limit} more)" if len(errs) > limit else ""
    return "; ".join(parts) + more


class SearchRegion(BaseModel):
    """An axis-aligned box in metres. Written as ``[xmin, ymin, zmin, xmax, ymax, zmax]``; a
    box with ``max <= min`` on any axis is empty and rejected."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    min: Vec3
    max: Vec3

    @model_validator(mode="before")
    @classmethod
    def _from_six(cls, data: Any) -> Any:
        if isinstance(data, str):
            data = [p for p in data.replace(",", " ").split()]
        if isinstance(data, (list, tuple)):
            if len(data) != 6:
                raise ValueError(
                    f"needs 6 numbers [xmin, ymin, zmin, xmax, ymax, zmax], got {len(data)}"
                )
            return {"min": tuple(data[:3]), "max": tuple(data[3:])}
        return data

    @model_validator(mode="after")
    def _not_empty(self) -> SearchRegion:
        bad = [a for a, lo, hi in zip("xyz", self.min, self.max, strict=True) if not hi > lo]
        if bad:
            raise ValueError(
                f"empty search region: max must exceed min on every axis (not on {','.join(bad)}"
                f"), got min {list(self.min)} max {list(self.max)}"
            )
        return self

    def as_list(self) -> list[float]:
        return [*self.min, *self.max]

    def arrays(self) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
        return np.asarray(self.min, dtype=np.float64), np.asarray(self.max, dtype=np.float64)

    def contains(self, points: npt.ArrayLike) -> npt.NDArray[np.bool_]:
        p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        lo, hi = self.arrays()
        return np.asarray(((p >= lo) & (p <= hi)).all(axis=1))


class Expect(enum.StrEnum):
    FREE = "free"
    OCCUPIED = "occupied"


class Region(BaseModel):
    """One box of the model: ``expect`` says whether it should be free or occupied."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    id: Annotated[RegionId, NotBool]
    center: Vec3
    size: Size3
    expect: Expect
    yaw: Number = Field(0.0, description="rotation about +z, radians (0: axis-aligned)")

    @property
    def volume(self) -> float:
        return float(self.size[0] * self.size[1] * self.size[2])

    def aabb(self) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
        """The axis-aligned bounds of the (possibly yawed) box."""
        c = np.asarray(self.center, dtype=np.float64)
        h = 0.5 * np.asarray(self.size, dtype=np.float64)
        cy, sy = abs(math.cos(self.yaw)), abs(math.sin(self.yaw))
        ext = np.array([cy * h[0] + sy * h[1], sy * h[0] + cy * h[1], h[2]])
        return c - ext, c + ext

    def contains(self, points: npt.ArrayLike) -> npt.NDArray[np.bool_]:
        """Which points lie inside the box (boundary included)."""
        p = np.asarray(points, dtype=np.float64).reshape(-1, 3) - np.asarray(self.center)
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        lx = c * p[:, 0] + s * p[:, 1]
        ly = -s * p[:, 0] + c * p[:, 1]
        h = 0.5 * np.asarray(self.size)
        return np.asarray((np.abs(lx) <= h[0]) & (np.abs(ly) <= h[1]) & (np.abs(p[:, 2]) <= h[2]))


@dataclass(frozen=True)
class RegionArrays:
    """A snapshot of a region list as arrays, the form the compiled kernels take."""

    ids: tuple[RegionId, ...]
    center: npt.NDArray[np.float64]  # (R, 3)
    half: npt.NDArray[np.float64]  # (R, 3) half sizes
    yaw: npt.NDArray[np.float64]  # (R,)
    occupied: npt.NDArray[np.bool_]  # (R,) expect == occupied
    aabb_min: npt.NDArray[np.float64]  # (R, 3)
    aabb_max: npt.NDArray[np.float64]  # (R, 3)

    @property
    def volume(self) -> npt.NDArray[np.float64]:
        return np.asarray(8.0 * self.half.prod(axis=1))


class RegionModel(BaseModel):
    """The regions model (mode 2): a search region and a list of regions with unique ids.

    Mutate it with `add`, `update`, `remove` (each re-validates) or replace it; assigning
    ``regions`` or ``search_region`` is validated too."""

    model_config = ConfigDict(extra="forbid", validate_assignment=True)

    search_region: SearchRegion | None = None
    regions: list[Region]

    @field_validator("regions")
    @classmethod
    def _unique_ids(cls, regions: list[Region]) -> list[Region]:
        # a field validator (not a model one) so a bad assignment leaves the model unchanged
        seen: set[RegionId] = set()
        dup = []
        for r in regions:
            if r.id in seen:
                dup.append(r.id)
            seen.add(r.id)
        if dup:
            shown = sorted({_printable(str(d), 64) for d in dup})
            more = f" (+{len(shown) - 10} more)" if len(shown) > 10 else ""
            raise ValueError(f"region ids must be unique, repeated: {shown[:10]}{more}")
        return regions

    @field_serializer("search_region")
    def _ser_search(self, v: SearchRegion | None) -> list[float] | None:
        return None if v is None else v.as_list()

    # ------------------------------------------------------------------ runtime edits
    def ids(self) -> list[RegionId]:
        return [r.id for r in self.regions]

    def get(self, region_id: RegionId) -> Region:
        for r in self.regions:
            if r.id == region_id:
                return r
        raise KeyError(f"no region with id {region_id!r}")

    def add(self, region: Region | dict[str, Any]) -> Region:
        """Add a region (a `Region` or its fields); its id must be new."""
        r = region if isinstance(region, Region) else Region.model_validate(region)
        if r.id in self.ids():
            raise ValueError(f"region id {r.id!r} already exists")
        self.regions = [*self.regions, r]
        return r

    def update(self, region_id: RegionId, **changes: Any) -> Region:
        """Change some fields of one region (validated), e.g. ``update("a1", expect="free")``."""
        old = self.get(region_id)
        new = Region.model_validate({**old.model_dump(), **changes})
        self.regions = [new if r.id == region_id else r for r in self.regions]
        return new

    def remove(self, region_id: RegionId) -> Region:
        old = self.get(region_id)
        self.regions = [r for r in self.regions if r.id != region_id]
        return old

    def arrays(self, regions: Iterable[Region] | None = None) -> RegionArrays:
        rs = list(self.regions if regions is None else regions)
        n = len(rs)
        aabbs = [r.aabb() for r in rs]
        return RegionArrays(
            ids=tuple(r.id for r in rs),
            center=np.asarray([r.center for r in rs], dtype=np.float64).reshape(n, 3),
            half=0.5 * np.asarray([r.size for r in rs], dtype=np.float64).reshape(n, 3),
            yaw=np.asarray([r.yaw for r in rs], dtype=np.float64).reshape(n),
            occupied=np.asarray([r.expect is Expect.OCCUPIED for r in rs], dtype=bool).reshape(n),
            aabb_min=np.asarray([a[0] for a in aabbs], dtype=np.float64).reshape(n, 3),
            aabb_max=np.asarray([a[1] for a in aabbs], dtype=np.float64).reshape(n, 3),
        )

    # ------------------------------------------------------------------ files
    def to_text(self, fmt: str = "yaml") -> str:
        data = self.model_dump(mode="json", exclude_none=True)
        if fmt == "json":
            return json.dumps(data, indent=2) + "\n"
        if fmt == "yaml":
            return yaml.safe_dump(data, sort_keys=False, default_flow_style=None)
        raise ValueError(f"format must be yaml or json, got {fmt!r}")

    @classmethod
    def from_text(cls, text: str, fmt: str = "yaml", name: str = "regions") -> RegionModel:
        try:
            data = json.loads(text) if fmt == "json" else yaml.load(text, Loader=_YAML_LOADER)
        except (ValueError, yaml.YAMLError) as e:  # ValueError: JSON, or an int of 5000 digits
            raise RegionsFileError(f"{name}: not valid {fmt.upper()}: "
                                   f"{_printable(_one_line(e), 300)}") from None
        except RecursionError:
            raise RegionsFileError(f"{name}: not valid {fmt.upper()}: nested too deeply"
                                   ) from None
        if not isinstance(data, dict):
            raise RegionsFileError(
                f"{name}: expected a mapping with 'regions' (and optional 'search_region'), "
                f"got {type(data).__name__}"
            )
        try:
            return cls.model_validate(data)
        except ValidationError as e:
            raise RegionsFileError(f"{name}: {format_validation_error(e)}") from None

    def save(self, path: str | Path) -> None:
        """Write the file whole or not at all (a temporary file renamed over it), so a failed
        write never leaves a half-written regions file behind."""
        p = Path(path)
        text = self.to_text(_format_of(p))
        fd, tmp = tempfile.mkstemp(prefix=f".{p.name}.", dir=p.parent if str(p.parent) else ".")
        try:
            with os.fdopen(fd, "w", encoding="utf-8") as f:
                f.write(text)
            os.replace(tmp, p)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise

    @classmethod
    def load(cls, path: str | Path) -> RegionModel:
        p = Path(path)
        fmt = _format_of(p)
        try:
            size = p.stat().st_size
            if size > MAX_REGIONS_FILE_BYTES:
                raise RegionsFileError(f"{p}: {size} bytes, more than the limit "
                                       f"{MAX_REGIONS_FILE_BYTES} of a regions file")
            text = p.read_text()
        except (OSError, UnicodeDecodeError) as e:
            raise RegionsFileError(f"{p}: cannot read: {_one_line(e)}") from None
        return cls.from_text(text, fmt, str(p))


def _one_line(e: BaseException) -> str:
    return " ".join(str(e).split())


def _format_of(path: Path) -> str:
    suffix = path.suffix.lower()
    if suffix not in REGION_SUFFIXES:
        raise RegionsFileError(
            f"{path}: regions file must end in .yaml, .yml or .json, got {suffix or 'no suffix'!r}"
        )
    return "json" if suffix == ".json" else "yaml"


def parse_box(box: str | Sequence[float]) -> tuple[Vec3, Vec3]:
    """``"x0,y0,z0,x1,y1,z1"`` (or six numbers) as ``(min, max)``; ``ValueError`` naming what
    is wrong (count, a non-number, an axis where max does not exceed min)."""
    parts: list[str | float] = list(box.replace(",", " ").split() if isinstance(box, str)
                                     else box)
    if len(parts) != 6:
        raise ValueError(f"a box is 6 numbers x0,y0,z0,x1,y1,z1, got {len(parts)}")
    vals: list[float] = []
    for i, v in enumerate(parts):
        try:
            f = float(v)
        except (TypeError, ValueError):
            raise ValueError(f"box value {i + 1} ({v!r}) is not a number") from None
        if not math.isfinite(f):
            raise ValueError(f"box value {i + 1} ({v!r}) is not finite")
        vals.append(f)
    bad = [a for a, lo, hi in zip("xyz", vals[:3], vals[3:], strict=True) if not hi > lo]
    if bad:
        raise ValueError(f"box max must exceed min on every axis (not on {','.join(bad)}): "
                         f"min {vals[:3]} max {vals[3:]}")
    return (vals[0], vals[1], vals[2]), (vals[3], vals[4], vals[5])


def region_from_box(region_id: RegionId, box: str | Sequence[float], expect: Expect | str,
                    yaw: float = 0.0) -> Region:
    """The region whose (unrotated) bounds are ``box`` (see :func:`parse_box`)."""
    lo, hi = parse_box(box)
    center = tuple(0.5 * (a + b) for a, b in zip(lo, hi, strict=True))
    size = tuple(b - a for a, b in zip(lo, hi, strict=True))
    try:
        return Region(id=region_id, center=center, size=size, expect=Expect(expect), yaw=yaw)
    except ValidationError as e:
        raise ValueError(format_validation_error(e)) from None


def find_region_id(model: RegionModel, text: str) -> RegionId | None:
    """The id in ``model`` written ``text`` (ids may be ints in a file, always text on a
    command line), or ``None``."""
    for rid in model.ids():
        if str(rid) == text:
            return rid
    return None


def load_regions(path: str | Path) -> RegionModel:
    return RegionModel.load(path)


def save_regions(model: RegionModel, path: str | Path) -> None:
    model.save(path)
