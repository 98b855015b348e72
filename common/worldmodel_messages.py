"""Wire messages of the World Model (scene graph, :mod:`octodiff.common.scene_graph`).

* :class:`ObjectEvent`: an object-level answer made from change reports ("box B-17 moved
  12 cm along x", "pallet-3 missing", "obstacle 0.4 m^3 in the aisle"), with its evidence
  (robots, observations, first / last sensor time).
* :class:`WorldModelUpdate`: one accepted change: the revision it made, the event behind it
  and the nodes it wrote (their state after it; a removed object is a node with
  ``state="removed"``). Partial by design: only the nodes that changed.
* :class:`WorldModelDelta` (``worldmodel/delta``, and the reply to a ``since=`` query): the
  updates taking the model from ``from_revision`` to ``to_revision``.
* :class:`WorldModelState` (reply to ``worldmodel/state``): every node and the revision.
* :class:`Notification` (``worldmodel/notify``): what needs a human (a pallet outside its
  area, an obstacle in the aisle, a person seen near the racks).

Version 2: version 1 carried the minimal box-list model this replaced.
"""

from __future__ import annotations

from enum import StrEnum
from typing import Annotated, ClassVar, Literal

from pydantic import BaseModel, BeforeValidator, ConfigDict, Field, FiniteFloat

from octodiff.common.codec import Message
from octodiff.common.scene_graph import MAX_NODES, SceneNode

__all__ = ["EventKind", "Notification", "ObjectEvent", "Severity", "WorldModelDelta",
           "WorldModelState", "WorldModelUpdate", "WRITING_EVENTS"]

Vec3 = tuple[FiniteFloat, FiniteFloat, FiniteFloat]


class EventKind(StrEnum):
    MISSING = "missing"  # a known object is not there
    EXTRA = "extra"  # a new object of a known type (a box in a rack lane, a pallet)
    MOVED = "moved"  # a known object is somewhere else nearby (shifted, nudged)
    EMPTIED = "emptied"  # a box's content is gone
    FILLED = "filled"  # an empty box holds something again
    RETURNED = "returned"  # a removed object is back at its place
    OBSTACLE = "obstacle"  # an unexplained cluster that stays put
    PERSON = "person"  # appears and moves: notified, never written
    ROBOT = "robot"  # another robot at its known pose: not a change


#: events that become World Model updates (the others are only counted or notified)
WRITING_EVENTS = frozenset({EventKind.MISSING, EventKind.EXTRA, EventKind.MOVED,
                            EventKind.EMPTIED, EventKind.FILLED, EventKind.RETURNED,
                            EventKind.OBSTACLE})

Severity = Literal["info", "warning", "alert"]


class ObjectEvent(BaseModel):
    """One object-level change and its evidence."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    kind: Annotated[EventKind, BeforeValidator(EventKind)]
    object_id: str | None = Field(None, min_length=1, max_length=256)  # None: a new object
    name: str = Field("object", min_length=1, max_length=64)  # the object's type
    parent: str | None = Field(None, max_length=256)  # container of a new object
    center: Vec3  # world position of the evidence (new place for a move)
    size: Vec3 = (0.0, 0.0, 0.0)  # world box extent of the evidence
    delta: Vec3 | None = None  # displacement of a moved object, m
    volume: FiniteFloat = Field(0.0, ge=0.0)  # m^3 of changed cells
    confidence: FiniteFloat = Field(1.0, ge=0.0, le=1.0)
    sources: tuple[str, ...] = Field(default=(), max_length=1024)  # robots that saw it
    observations: int = Field(1, ge=0)  # comparison cycles that reported it
    first_seen: FiniteFloat = 0.0  # sensor time
    last_seen: FiniteFloat = 0.0
    #: an obstacle candidate's evidence stands on the floor (or on other evidence that
    #: does); one that hangs in the air is followed but not written until it is seen
    #: standing. Only the planner's own association makes it false, and only confirmed
    #: (standing) events are sent, so it stays off the wire
    grounded: bool = Field(True, exclude=True)

    def describe(self) -> str:
        """One line for people: ``box rack-1/L1/box-03 moved 12 cm along +x``."""
        who = f"{self.name} {self.object_id}" if self.object_id else f"new {self.name}"
        if self.kind is EventKind.MOVED and self.delta is not None:
            dx, dy, dz = self.delta
            dist = (dx * dx + dy * dy + dz * dz) ** 0.5
            axis = max(range(3), key=lambda i: abs((dx, dy, dz)[i]))
            sign = "+" if (dx, dy, dz)[axis] >= 0 else "-"
            return (f"{who} moved {dist * 100:.0f} cm (dx {dx * 100:+.0f}, dy {dy * 100:+.0f} "
                    f"cm, mostly along {sign}{'xyz'[axis]})")
        if self.kind in (EventKind.EXTRA, EventKind.OBSTACLE):
            sx, sy, sz = self.size
            return (f"{who if self.kind is EventKind.EXTRA else 'obstacle'} "
                    f"{sx:.2f} x {sy:.2f} x {sz:.2f} m ({self.volume:.3f} m^3 seen) at "
                    f"({self.center[0]:.2f}, {self.center[1]:.2f})")
        return f"{who} {self.kind.value}"


class WorldModelUpdate(Message):
    """One accepted change (revision ``revision`` is the model after it)."""

    SCHEMA: ClassVar[str] = "octodiff.WorldModelUpdate"
    VERSION: ClassVar[int] = 2

    revision: int = Field(ge=1)
    event: ObjectEvent | None = None  # None: an operator's edit
    nodes: tuple[SceneNode, ...] = Field(default=(), max_length=MAX_NODES)
    stamp: FiniteFloat = 0.0  # planner wall time of acceptance


class WorldModelDelta(Message):
    """Updates from ``from_revision`` (exclusive) to ``to_revision`` (inclusive), in
    order."""

    SCHEMA: ClassVar[str] = "octodiff.WorldModelDelta"
    VERSION: ClassVar[int] = 2

    fleet: str = Field("", max_length=64)
    from_revision: int = Field(ge=0)
    to_revision: int = Field(ge=0)
    updates: tuple[WorldModelUpdate, ...] = Field(default=(), max_length=100_000)
    stamp: FiniteFloat = 0.0


class WorldModelState(Message):
    """The whole World Model at ``revision``."""

    SCHEMA: ClassVar[str] = "octodiff.WorldModelState"
    VERSION: ClassVar[int] = 2

    fleet: str = Field("", max_length=64)
    frame: str = Field("world", min_length=1, max_length=64)
    revision: int = Field(ge=0)
    nodes: tuple[SceneNode, ...] = Field(default=(), max_length=MAX_NODES)
    stamp: FiniteFloat = 0.0


class Notification(Message):
    """Something an operator should look at."""

    SCHEMA: ClassVar[str] = "octodiff.Notification"
    VERSION: ClassVar[int] = 1

    stamp: FiniteFloat  # sensor time of the evidence
    severity: Severity = "info"
    kind: str = Field(min_length=1, max_length=64)  # e.g. pallet_out_of_area, obstacle_in_aisle
    text: str = Field(min_length=1, max_length=1024)
    object_id: str | None = Field(None, max_length=256)
    position: Vec3 | None = None
    sources: tuple[str, ...] = Field(default=(), max_length=1024)
    revision: int | None = Field(None, ge=0)  # the update it came with, if any
