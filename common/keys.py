"""The Zenoh key-expression scheme: the one place that says where every message lives.

Layout (hierarchical, robot-scoped)::

    octodiff/<fleet>/<robot>/<topic>           data of one robot (camera/depth, tf, changes, ...)
    octodiff/<fleet>/worldmodel/<topic>        the fleet's World Model (state, delta, ...)
    octodiff/<fleet>/<scope>/status            per-service status, under a robot or worldmodel
    octodiff/<fleet>/<scope>/params/<service>  live parameters of one service
    octodiff/<fleet>/<scope>/alive/<service>   liveliness token of one service

``<scope>`` is a robot name or the reserved ``worldmodel`` (services that run for the whole
fleet: the planner / World Model sync). Selectors use ``*`` for one chunk (``octodiff/f/*/
changes``: every robot's changes) and ``**`` only at the end (``octodiff/f/r1/**``: all of one
robot), the canonical Zenoh forms. :data:`TOPICS` is the table of every topic (kind, message,
publisher, subscribers); ``docs/keys.md`` is generated from it (:func:`render_table`) and a test
keeps the two in sync.

Names (fleet, robot, service) are 1-64 ASCII characters ``[A-Za-z0-9_.-]`` starting with a
letter, digit or ``_`` -- strictly inside Zenoh's chunk rules (no ``/``, ``*``, ``$``, ``#``,
``?``, no empty chunk, no leading ``@`` verbatim chunk) -- and a robot may not be called
``worldmodel``.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Literal, NamedTuple

import zenoh

__all__ = [
    "PREFIX",
    "SENSOR_STREAMS",
    "TOPICS",
    "WORLDMODEL",
    "KeyNameError",
    "ParsedKey",
    "RobotKeys",
    "TopicSpec",
    "WorldModelKeys",
    "alive_selector",
    "drops_under_congestion",
    "fleet_selector",
    "includes",
    "intersects",
    "key",
    "parse_key",
    "render_table",
    "robot_selector",
    "topic",
    "validate_name",
    "validate_selector",
]

PREFIX = "octodiff"
#: The reserved scope of fleet-wide services (cannot be a robot name).
WORLDMODEL = "worldmodel"
MAX_NAME_LEN = 64
_NAME_RE = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9_.-]*$")
_RESERVED = frozenset({WORLDMODEL})

Scope = Literal["robot", "worldmodel", "any"]
Kind = Literal["pub/sub", "queryable", "put + queryable", "liveliness"]


class KeyNameError(ValueError):
    """A name or key that does not fit the scheme."""


@dataclass(frozen=True)
class TopicSpec:
    """One row of the scheme. ``path`` is the part after the scope (``{service}`` marks the
    service chunk). ``message`` is a registered schema name, or ``"-"`` for liveliness
    tokens; a name in ``PLANNED`` is not defined yet."""

    name: str
    scope: Scope
    path: str
    kind: Kind
    message: str
    publisher: str
    subscribers: str
    description: str

    @property
    def has_service(self) -> bool:
        return "{service}" in self.path

    def pattern(self) -> str:
        """The documented form, e.g. ``octodiff/<fleet>/<robot>/camera/depth``."""
        scope = {"robot": "<robot>", "worldmodel": WORLDMODEL, "any": "<scope>"}[self.scope]
        return f"{PREFIX}/<fleet>/{scope}/" + self.path.replace("{service}", "<service>")


#: Raw sensor streams, where a fresh sample beats a late one: their publishers drop under
#: congestion (Zenoh's default). Every other topic blocks instead, so nothing is lost
#: silently in transport: derived streams (``scan/*``) push back to the ingest service,
#: whose bounded inbox drops the oldest frame *and counts it*; state topics (map deltas,
#: changes, the World Model) must not lose anything.
SENSOR_STREAMS = frozenset({"camera/depth", "camera/color", "cloud"})


#: Message types that later work will add (named here so the table says what goes where).
PLANNED: frozenset[str] = frozenset()

TOPICS: tuple[TopicSpec, ...] = (
    TopicSpec("camera/depth", "robot", "camera/depth", "pub/sub", "octodiff.DepthImage",
              "camera driver, sim / replay", "ingest",
              "depth image with intrinsics, optical frame"),
    TopicSpec("camera/color", "robot", "camera/color", "pub/sub", "octodiff.ColorImage",
              "camera driver, sim / replay", "ingest, viewer",
              "colour image registered to the depth image"),
    TopicSpec("cloud", "robot", "cloud", "pub/sub", "octodiff.PointCloud",
              "point-cloud sensor driver, replay", "ingest",
              "XYZ / XYZRGB cloud in a sensor frame (NaN rows allowed)"),
    TopicSpec("tf", "robot", "tf", "pub/sub", "octodiff.TFMessage",
              "robot state (arm, odometry), sim / replay", "ingest",
              "time-stamped transforms world -> base -> mount -> camera"),
    TopicSpec("pose", "robot", "pose", "pub/sub", "octodiff.RobotPose",
              "ingest (from tf, every `pose_period` s)", "worldmodel (planner), viewer",
              "the robot's base pose and size: its own body is no change for the others"),
    TopicSpec("scan/depth", "robot", "scan/depth", "pub/sub", "octodiff.PosedDepth",
              "ingest", "mapper, viewer",
              "depth frame with its world-from-camera pose at its stamp (for the mapper)"),
    TopicSpec("scan/cloud", "robot", "scan/cloud", "pub/sub", "octodiff.PointCloud",
              "ingest", "mapper, viewer",
              "posed cloud for the mapper: world frame, finite points, sensor origin set"),
    TopicSpec("map/delta", "robot", "map/delta", "pub/sub", "octodiff.MapDelta",
              "mapper", "comparator, viewer",
              "leaves of the 8^3 blocks changed since the previous delta"),
    TopicSpec("map/full", "robot", "map/full", "queryable", "octodiff.MapSnapshot",
              "mapper", "comparator, tools, viewer",
              "the whole occupancy map as `.bt` bytes on request (`?bbox=x0,y0,z0,x1,y1,z1`: "
              "the leaves in a box)"),
    TopicSpec("cells", "robot", "cells", "pub/sub", "octodiff.InconsistentCells",
              "comparator", "clusterer, viewer", "exceeding / missing cells of one cycle"),
    TopicSpec("changes", "robot", "changes", "pub/sub", "octodiff.ChangeReports",
              "clusterer", "worldmodel (planner), viewer",
              "clusters of one cycle: kind, centre, volume, bounding box"),
    TopicSpec("status", "any", "status", "queryable", "octodiff.ServiceStatus",
              "every service (also put every `status_interval` s if set)",
              "monitors, CLI (`octodiff status`)",
              "counters, latencies of each service of the scope: one reply per service "
              "(get with consolidation NONE; `?service=NAME` selects one)"),
    TopicSpec("params", "any", "params/{service}", "put + queryable", "octodiff.ParamUpdate",
              "operator, CLI (put); the service (queryable: current values)", "the service",
              "live parameters (thresholds) of one service; the queryable answers a "
              "`ParamState`"),
    TopicSpec("alive", "any", "alive/{service}", "liveliness", "-",
              "every service (liveliness token)", "supervisors, planner",
              "present while the service runs"),
    TopicSpec("worldmodel/state", "worldmodel", "state", "queryable",
              "octodiff.WorldModelState", "planner", "robots (at mission start), tools",
              "the whole scene graph at its revision; `?since=N`: the `WorldModelDelta` of "
              "what came after revision N (the state if N is too old)"),
    TopicSpec("worldmodel/delta", "worldmodel", "delta", "pub/sub", "octodiff.WorldModelDelta",
              "planner (worldmodel service)", "robots (replicas), viewer",
              "accepted partial updates, revision after revision, each durable before it is "
              "sent (a gap: query `state?since=<own revision>`)"),
    TopicSpec("worldmodel/notify", "worldmodel", "notify", "pub/sub",
              "octodiff.Notification", "planner (worldmodel service)",
              "operators (`octodiff watch`), viewer",
              "what needs a human: pallet out of its area, obstacle in the aisle, person "
              "seen"),
)

_BY_NAME = {t.name: t for t in TOPICS}


def topic(name: str) -> TopicSpec:
    """The :class:`TopicSpec` called ``name`` (``KeyError`` if none)."""
    return _BY_NAME[name]


# --------------------------------------------------------------------------------------------
# Names
# --------------------------------------------------------------------------------------------


def validate_name(name: str, what: str = "name") -> str:
    """``name`` if it can be one chunk of an octodiff key, else :class:`KeyNameError`."""
    if not isinstance(name, str):
        raise KeyNameError(f"{what} must be a string, got {type(name).__name__}")
    if not name:
        raise KeyNameError(f"{what} is empty")
    if len(name) > MAX_NAME_LEN:
        raise KeyNameError(f"{what} {name[:20]!r}... is longer than {MAX_NAME_LEN} characters")
    if not _NAME_RE.match(name):
        bad = sorted({c for c in name if not (c.isascii() and (c.isalnum() or c in "_.-"))})
        detail = f"characters {''.join(bad)!r} not allowed" if bad else "must start with a " \
            "letter, digit or '_'"
        raise KeyNameError(f"{what} {name!r}: {detail} (use [A-Za-z0-9_.-])")
    return name


def _robot(robot: str) -> str:
    validate_name(robot, "robot")
    if robot in _RESERVED:
        raise KeyNameError(f"robot {robot!r} is reserved")
    return robot


def validate_selector(selector: str) -> str:
    """``selector`` in canonical Zenoh form, else :class:`KeyNameError`."""
    try:
        zenoh.KeyExpr(selector)
    except Exception as e:  # zenoh.ZError
        raise KeyNameError(f"invalid key expression {selector!r}: "
                           f"{str(e).split(' at ')[0]}") from None
    return selector


def intersects(a: str, b: str) -> bool:
    """Do key expressions ``a`` and ``b`` share a key (Zenoh semantics)?"""
    return bool(zenoh.KeyExpr(a).intersects(zenoh.KeyExpr(b)))


def includes(a: str, b: str) -> bool:
    """Does ``a`` include every key of ``b``?"""
    return bool(zenoh.KeyExpr(a).includes(zenoh.KeyExpr(b)))


# --------------------------------------------------------------------------------------------
# Building keys
# --------------------------------------------------------------------------------------------


def key(fleet: str, scope: str, topic_name: str, service: str | None = None) -> str:
    """The key of ``topic_name`` for ``scope`` (a robot, or :data:`WORLDMODEL`). ``service``
    is required by ``params`` and ``alive`` and refused elsewhere."""
    t = _BY_NAME.get(topic_name)
    if t is None:
        raise KeyNameError(f"unknown topic {topic_name!r} (known: {', '.join(_BY_NAME)})")
    validate_name(fleet, "fleet")
    if scope == WORLDMODEL:
        if t.scope == "robot":
            raise KeyNameError(f"topic {topic_name!r} belongs to a robot, not the world model")
    else:
        _robot(scope)
        if t.scope == "worldmodel":
            raise KeyNameError(f"topic {topic_name!r} belongs to the world model scope")
    path = t.path
    if t.has_service:
        if service is None:
            raise KeyNameError(f"topic {topic_name!r} needs a service name")
        path = path.replace("{service}", validate_name(service, "service"))
    elif service is not None:
        raise KeyNameError(f"topic {topic_name!r} takes no service name")
    return f"{PREFIX}/{fleet}/{scope}/{path}"


@dataclass(frozen=True)
class RobotKeys:
    """The keys of one robot: ``RobotKeys("f1", "r1").depth == "octodiff/f1/r1/camera/depth"``."""

    fleet: str
    robot: str

    def __post_init__(self) -> None:
        validate_name(self.fleet, "fleet")
        _robot(self.robot)

    def _k(self, name: str, service: str | None = None) -> str:
        return key(self.fleet, self.robot, name, service)

    @property
    def depth(self) -> str:
        return self._k("camera/depth")

    @property
    def color(self) -> str:
        return self._k("camera/color")

    @property
    def cloud(self) -> str:
        return self._k("cloud")

    @property
    def tf(self) -> str:
        return self._k("tf")

    @property
    def pose(self) -> str:
        return self._k("pose")

    @property
    def scan_depth(self) -> str:
        return self._k("scan/depth")

    @property
    def scan_cloud(self) -> str:
        return self._k("scan/cloud")

    @property
    def map_delta(self) -> str:
        return self._k("map/delta")

    @property
    def map_full(self) -> str:
        return self._k("map/full")

    @property
    def cells(self) -> str:
        return self._k("cells")

    @property
    def changes(self) -> str:
        return self._k("changes")

    @property
    def status(self) -> str:
        return self._k("status")

    def params(self, service: str) -> str:
        return self._k("params", service)

    def alive(self, service: str) -> str:
        return self._k("alive", service)

    @property
    def all(self) -> str:
        """Selector of everything of this robot."""
        return robot_selector(self.fleet, self.robot)


@dataclass(frozen=True)
class WorldModelKeys:
    """The World Model keys of one fleet."""

    fleet: str

    def __post_init__(self) -> None:
        validate_name(self.fleet, "fleet")

    def _k(self, name: str, service: str | None = None) -> str:
        return key(self.fleet, WORLDMODEL, name, service)

    @property
    def state(self) -> str:
        return self._k("worldmodel/state")

    @property
    def delta(self) -> str:
        return self._k("worldmodel/delta")

    @property
    def notify(self) -> str:
        return self._k("worldmodel/notify")

    @property
    def status(self) -> str:
        return self._k("status")

    def params(self, service: str) -> str:
        return self._k("params", service)

    def alive(self, service: str) -> str:
        return self._k("alive", service)

    @property
    def all(self) -> str:
        return f"{PREFIX}/{self.fleet}/{WORLDMODEL}/**"


# --------------------------------------------------------------------------------------------
# Selectors
# --------------------------------------------------------------------------------------------


def robot_selector(fleet: str, robot: str) -> str:
    """Everything of one robot: ``octodiff/<fleet>/<robot>/**``."""
    return f"{PREFIX}/{validate_name(fleet, 'fleet')}/{_robot(robot)}/**"


def fleet_selector(fleet: str | None, topic_name: str | None = None,
                   service: str | None = None) -> str:
    """One topic of every robot (and of the worldmodel scope where the topic exists there):
    ``fleet_selector("f1", "changes") == "octodiff/f1/*/changes"``. No topic: the whole fleet
    (``octodiff/f1/**``). ``fleet=None``: every fleet. For ``params`` / ``alive`` the
    service defaults to ``*``."""
    f = "*" if fleet is None else validate_name(fleet, "fleet")
    if topic_name is None:
        return f"{PREFIX}/{f}/**"
    t = _BY_NAME.get(topic_name)
    if t is None:
        raise KeyNameError(f"unknown topic {topic_name!r}")
    scope = WORLDMODEL if t.scope == "worldmodel" else "*"
    path = t.path
    if t.has_service:
        path = path.replace("{service}", "*" if service is None
                            else validate_name(service, "service"))
    elif service is not None:
        raise KeyNameError(f"topic {topic_name!r} takes no service name")
    return f"{PREFIX}/{f}/{scope}/{path}"


def alive_selector(fleet: str, scope: str | None = None, service: str | None = None) -> str:
    """Liveliness tokens: of the fleet, of one robot (or ``worldmodel``), of one service."""
    s = "*" if scope is None else (scope if scope == WORLDMODEL else _robot(scope))
    v = "*" if service is None else validate_name(service, "service")
    return f"{PREFIX}/{validate_name(fleet, 'fleet')}/{s}/alive/{v}"


# --------------------------------------------------------------------------------------------
# Parsing
# --------------------------------------------------------------------------------------------


class ParsedKey(NamedTuple):
    """A key taken apart. ``robot`` is ``None`` for the worldmodel scope; ``topic`` is a
    :data:`TOPICS` name; ``service`` is set for ``params`` and ``alive``."""

    fleet: str
    robot: str | None
    topic: str
    service: str | None = None

    @property
    def scope(self) -> str:
        return WORLDMODEL if self.robot is None else self.robot

    def key(self) -> str:
        return key(self.fleet, self.scope, self.topic, self.service)


def drops_under_congestion(k: str) -> bool:
    """True for keys of `SENSOR_STREAMS` (publish with congestion control DROP), False for
    state topics (BLOCK) and for keys outside the scheme."""
    try:
        return parse_key(k).topic in SENSOR_STREAMS
    except KeyNameError:
        return False


def parse_key(k: str) -> ParsedKey:
    """Take a concrete key of the scheme apart; :class:`KeyNameError` if it is not one
    (wildcards, another prefix, an unknown topic, a bad name)."""
    if not isinstance(k, str):
        raise KeyNameError(f"key must be a string, got {type(k).__name__}")
    parts = k.split("/")
    if len(parts) < 4 or parts[0] != PREFIX:
        raise KeyNameError(f"{k!r} is not an octodiff key ({PREFIX}/<fleet>/<scope>/...)")
    fleet, scope, rest = parts[1], parts[2], parts[3:]
    validate_name(fleet, "fleet")
    is_wm = scope == WORLDMODEL
    if not is_wm:
        _robot(scope)
    for t in TOPICS:
        if t.scope == ("robot" if is_wm else "worldmodel"):
            continue
        tp = t.path.split("/")
        if len(tp) != len(rest):
            continue
        service = None
        for want, got in zip(tp, rest, strict=True):
            if want == "{service}":
                service = validate_name(got, "service")
            elif want != got:
                break
        else:
            return ParsedKey(fleet, None if is_wm else scope, t.name, service)
    raise KeyNameError(f"{k!r}: unknown topic {'/'.join(rest)!r} for "
                       f"{'the world model' if is_wm else 'a robot'}")


# --------------------------------------------------------------------------------------------
# Documentation
# --------------------------------------------------------------------------------------------

TABLE_BEGIN = "<!-- BEGIN KEY TABLE (generated by octodiff.common.keys.render_table) -->"
TABLE_END = "<!-- END KEY TABLE -->"


def render_table() -> str:
    """The markdown table of :data:`TOPICS` that ``docs/keys.md`` embeds."""
    rows = [
        "| Key | Kind | Message | Publisher | Subscribers | What |",
        "|---|---|---|---|---|---|",
    ]
    for t in TOPICS:
        msg = "-" if t.message == "-" else f"`{t.message.removeprefix('octodiff.')}`"
        if t.message in PLANNED:
            msg += " (planned)"
        rows.append(f"| `{t.pattern()}` | {t.kind} | {msg} | {t.publisher} | "
                    f"{t.subscribers} | {t.description} |")
    return "\n".join(rows)


def docs_section(text: str) -> str:
    """The generated table inside a document (between the markers)."""
    try:
        a = text.index(TABLE_BEGIN) + len(TABLE_BEGIN)
        b = text.index(TABLE_END, a)
    except ValueError:
        raise ValueError("key table markers not found") from None
    return text[a:b].strip()


def update_docs(path: str) -> bool:
    """Rewrite the generated table in ``path``; True if it changed."""
    with open(path, encoding="utf-8") as f:
        text = f.read()
    a = text.index(TABLE_BEGIN) + len(TABLE_BEGIN)
    b = text.index(TABLE_END, a)
    new = text[:a] + "\n" + render_table() + "\n" + text[b:]
    if new != text:
        with open(path, "w", encoding="utf-8") as f:
            f.write(new)
    return new != text


if __name__ == "__main__":  # python -m octodiff.common.keys docs/keys.md
    import sys

    for p in sys.argv[1:]:
        print(f"{p}: {'updated' if update_docs(p) else 'up to date'}")
    if len(sys.argv) == 1:
        print(render_table())
