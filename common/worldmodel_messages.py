"""Wire messages of the (minimal) World Model: its objects, its full state, its updates.

* :class:`WorldObject`: one object: id, kind, axis-aligned box (centre + size), state.
* :class:`WorldModelUpdate`: one object added, removed or moved, with the revision it made.
* :class:`WorldModelDelta` (``worldmodel/delta``): the updates that took the model from
  ``from_revision`` to ``to_revision`` (a replica at ``from_revision`` applies them; at any
  other revision it has missed one and re-queries the state).
* :class:`WorldModelState` (``worldmodel/state`` reply): every object and the revision.

These carry :mod:`octodiff.common.worldmodel_min`, a stand-in until the scene-graph World Model
(MISSION row 8) arrives; its messages will get new versions then.
"""

from __future__ import annotations

from typing import ClassVar, Literal

from pydantic import BaseModel, ConfigDict, Field, FiniteFloat

from octodiff.common.change_messages import WireChangeReport
from octodiff.common.codec import Message

__all__ = ["ObjectState", "UpdateOp", "WorldModelDelta", "WorldModelState", "WorldModelUpdate",
           "WorldObject"]

Vec3 = tuple[FiniteFloat, FiniteFloat, FiniteFloat]
ObjectState = Literal["present", "removed"]
UpdateOp = Literal["added", "removed", "moved"]


class WorldObject(BaseModel):
    """An object of the World Model: an axis-aligned box ``size`` around ``center`` (world
    frame, metres)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    id: str = Field(min_length=1, max_length=256)
    kind: str = Field("object", min_length=1, max_length=64)
    center: Vec3
    size: Vec3
    state: ObjectState = "present"
    source: str | None = Field(None, max_length=256)  # robot that last changed it
    stamp: float = 0.0  # sensor time of the last change
    confidence: float = Field(1.0, ge=0.0, le=1.0)

    def box(self) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
        lo = tuple(c - s / 2 for c, s in zip(self.center, self.size, strict=True))
        hi = tuple(c + s / 2 for c, s in zip(self.center, self.size, strict=True))
        return (lo[0], lo[1], lo[2]), (hi[0], hi[1], hi[2])


class WorldModelUpdate(Message):
    """One change of the World Model (revision ``revision`` is the model after it)."""

    SCHEMA: ClassVar[str] = "octodiff.WorldModelUpdate"
    VERSION: ClassVar[int] = 1

    revision: int = Field(ge=1)
    op: UpdateOp
    object: WorldObject
    change: WireChangeReport | None = None  # the report that caused it
    stamp: float = 0.0


class WorldModelDelta(Message):
    """Updates from ``from_revision`` to ``to_revision`` (``to = from + len(updates)``)."""

    SCHEMA: ClassVar[str] = "octodiff.WorldModelDelta"
    VERSION: ClassVar[int] = 1

    fleet: str = Field("", max_length=64)
    from_revision: int = Field(ge=0)
    to_revision: int = Field(ge=0)
    updates: tuple[WorldModelUpdate, ...] = Field(default=(), max_length=100_000)
    stamp: float = 0.0


class WorldModelState(Message):
    """The whole World Model at ``revision``."""

    SCHEMA: ClassVar[str] = "octodiff.WorldModelState"
    VERSION: ClassVar[int] = 1

    fleet: str = Field("", max_length=64)
    revision: int = Field(ge=0)
    objects: tuple[WorldObject, ...] = Field(default=(), max_length=100_000)
    stamp: float = 0.0
