"""The World Model's scene graph, in the seed's node schema (dissertation section 4.1, Table 3).

Every node has an ``id`` (unique), a ``name`` (the object type: ``rack``, ``box``, ``pallet``,
``aisle``, ``robot`` ...), a ``parent`` (``None`` for a root), ``children`` (ids),
``origin.xyz`` / ``origin.rpy`` (its frame relative to the parent's: metres, fixed-axis
roll / pitch / yaw in radians) and a ``boundingVolume``: a closed 2D polyline in the node's
x-y plane extruded by ``height`` along its z axis, centred at the node's origin (so it spans
z in [-height/2, height/2]). A node without a bounding volume is an assembly or a frame.

Beyond the seed's fields a node keeps what a live model needs: ``state`` (``present`` or
``removed``: a removed object stays in the graph, so "it is back" keeps its id), ``properties``
(small typed facts such as ``fill`` of a box, a catalogue ``type``), and the provenance of
its last change (``revision``, ``stamp``, ``source``).

JSON shape (``to_json`` / ``from_json``; the seed stored one document per node with these
keys)::

    {"frame": "world", "revision": 7,
     "nodes": [{"id": "rack-1", "name": "rack", "parent": null, "children": ["rack-1/L1"],
                "origin": {"xyz": [0, 0, 0.9], "rpy": [0, 0, 0]},
                "boundingVolume": {"polyline": [[-0.65, -0.6], [0.65, -0.6], ...],
                                   "height": 1.8}}, ...]}

``from_json`` also takes the nested form where ``children`` holds node objects, and a bare
list of nodes. :class:`SceneGraph` checks the tree (unique ids, parents exist, no cycles,
children consistent with parents) and answers world poses by chaining the transforms up to
the root, and world-frame boxes of the bounding volumes, vectorised over all nodes.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Iterator, Mapping
from pathlib import Path
from typing import Any, Literal

import numpy as np
import numpy.typing as npt
from pydantic import BaseModel, ConfigDict, Field, FiniteFloat, ValidationError, field_validator

from octodiff.common.codec import summarize_validation_error
from octodiff.common.frames import transform_from_xyz_rpy

__all__ = [
    "BoundingVolume",
    "NodeState",
    "Origin",
    "SceneGraph",
    "SceneGraphError",
    "SceneNode",
    "box_polyline",
]

FloatArray = npt.NDArray[np.float64]
Vec3 = tuple[FiniteFloat, FiniteFloat, FiniteFloat]
NodeState = Literal["present", "removed"]
PropertyValue = FiniteFloat | int | bool | str
#: limits that keep a hostile document from costing unbounded work
MAX_NODES = 200_000
MAX_POLYLINE = 1024
MAX_DEPTH = 64


class SceneGraphError(ValueError):
    """A World Model document or edit that does not form a valid scene graph."""


class Origin(BaseModel):
    """A node's frame relative to its parent's."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    xyz: Vec3 = (0.0, 0.0, 0.0)
    rpy: Vec3 = (0.0, 0.0, 0.0)


class BoundingVolume(BaseModel):
    """A closed 2D polyline (x, y in the node's frame; the closing edge is implied, a repeated
    first vertex at the end is dropped) extruded by ``height`` along z, centred at the
    origin."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    polyline: tuple[tuple[FiniteFloat, FiniteFloat], ...] = Field(
        min_length=3, max_length=MAX_POLYLINE + 1)
    height: FiniteFloat = Field(gt=0.0, le=1e4)

    @field_validator("polyline")
    @classmethod
    def _closed(cls, v: tuple[tuple[float, float], ...]) -> tuple[tuple[float, float], ...]:
        if len(v) > 3 and v[0] == v[-1]:
            v = v[:-1]
        if len(v) > MAX_POLYLINE:
            raise ValueError(f"more than {MAX_POLYLINE} vertices")
        if len(v) <= 64:  # numpy's per-call overhead is ~15 us, this loop ~1 us at 4 vertices
            twice = 0.0
            x0, y0 = v[-1]
            for x1, y1 in v:
                twice += x0 * y1 - x1 * y0
                x0, y0 = x1, y1
            area = 0.5 * twice
        else:
            p = np.asarray(v, np.float64)
            area = 0.5 * float(np.sum(p[:, 0] * np.roll(p[:, 1], -1)
                                      - np.roll(p[:, 0], -1) * p[:, 1]))
        if abs(area) < 1e-12:
            raise ValueError("polyline encloses no area (fewer than 3 distinct, non-collinear "
                             "vertices)")
        return v

    def corners(self) -> FloatArray:
        """The extruded prism's vertices, (2 * n, 3), in the node's frame."""
        p = np.asarray(self.polyline, np.float64)
        h = self.height / 2
        lo = np.column_stack([p, np.full(len(p), -h)])
        hi = np.column_stack([p, np.full(len(p), h)])
        return np.vstack([lo, hi])

    def area(self) -> float:
        p = np.asarray(self.polyline, np.float64)
        return abs(0.5 * float(np.sum(p[:, 0] * np.roll(p[:, 1], -1)
                                      - np.roll(p[:, 0], -1) * p[:, 1])))

    def volume(self) -> float:
        return self.area() * self.height

    def size(self) -> tuple[float, float, float]:
        """Extent of the prism along the node's axes."""
        p = np.asarray(self.polyline, np.float64)
        ext = p.max(axis=0) - p.min(axis=0)
        return float(ext[0]), float(ext[1]), float(self.height)


def box_polyline(length: float, width: float) -> tuple[tuple[float, float], ...]:
    """The rectangle ``length`` x ``width`` centred at the origin, counter-clockwise."""
    a, b = length / 2, width / 2
    return ((-a, -b), (a, -b), (a, b), (-a, b))


class SceneNode(BaseModel):
    """One node of the scene graph (see the module docstring)."""

    model_config = ConfigDict(frozen=True, extra="forbid", populate_by_name=True)

    id: str = Field(min_length=1, max_length=256)
    name: str = Field(min_length=1, max_length=64)
    parent: str | None = Field(None, min_length=1, max_length=256)
    children: tuple[str, ...] = Field(default=(), max_length=MAX_NODES)
    origin: Origin = Origin()
    bounding_volume: BoundingVolume | None = Field(None, alias="boundingVolume")
    state: NodeState = "present"
    properties: dict[str, PropertyValue] = Field(default_factory=dict, max_length=64)
    revision: int = Field(0, ge=0)  # World Model revision of the node's last change
    stamp: FiniteFloat = 0.0  # sensor time of the evidence of its last change
    source: str | None = Field(None, max_length=256)  # robot (or operator) behind it

    @field_validator("properties")
    @classmethod
    def _short_keys(cls, v: dict[str, Any]) -> dict[str, Any]:
        for k, x in v.items():
            if not 0 < len(k) <= 64:
                raise ValueError(f"property name {k[:20]!r}: 1-64 characters")
            if isinstance(x, str) and len(x) > 256:
                raise ValueError(f"property {k!r}: string longer than 256")
        return v

    def to_doc(self) -> dict[str, Any]:
        """The node as a JSON-ready dict in the seed's key names (defaults of the extra
        fields left out)."""
        d = self.model_dump(mode="json", by_alias=True)
        for k, default in (("state", "present"), ("properties", {}), ("revision", 0),
                           ("stamp", 0.0), ("source", None)):
            if d.get(k) == default:
                d.pop(k)
        return d


def _flatten(docs: Iterable[Any], parent: str | None, depth: int, out: list[dict[str, Any]]
             ) -> None:
    """Nested documents (children as node objects) -> flat documents (children as ids)."""
    if depth > MAX_DEPTH:
        raise SceneGraphError(f"nesting deeper than {MAX_DEPTH} levels")
    for d in docs:
        if not isinstance(d, Mapping):
            raise SceneGraphError(f"a node must be an object, got {type(d).__name__}")
        d = dict(d)
        kids = d.get("children", [])
        if not isinstance(kids, list | tuple):
            raise SceneGraphError(f"node {str(d.get('id'))[:40]!r}: children must be a list")
        if any(isinstance(k, Mapping) for k in kids):
            d["children"] = [k.get("id") if isinstance(k, Mapping) else k for k in kids]
            if parent is not None and d.get("parent") is None:
                d["parent"] = parent
            out.append(d)
            _flatten([k for k in kids if isinstance(k, Mapping)], d.get("id"), depth + 1, out)
        else:
            if parent is not None and d.get("parent") is None:
                d["parent"] = parent
            out.append(d)
        if len(out) > MAX_NODES:
            raise SceneGraphError(f"more than {MAX_NODES} nodes")


class SceneGraph:
    """A checked tree of :class:`SceneNode` s with world poses and world boxes.

    Mutations (:meth:`put`, :meth:`remove_subtree`) keep ``children`` consistent with
    ``parent`` and refuse edits that would break the tree; nothing changes when one is
    refused."""

    def __init__(self, nodes: Iterable[SceneNode] = (), *, frame: str = "world") -> None:
        self.frame = frame
        self._nodes: dict[str, SceneNode] = {}
        self._world: dict[str, FloatArray] = {}
        nodes = list(nodes)
        by_id: dict[str, SceneNode] = {}
        for n in nodes:
            if n.id in by_id:
                raise SceneGraphError(f"duplicate node id {n.id!r}")
            by_id[n.id] = n
        for n in nodes:
            if n.parent is not None and n.parent not in by_id:
                raise SceneGraphError(f"node {n.id!r}: parent {n.parent!r} is not in the graph")
            for c in n.children:
                if c not in by_id:
                    raise SceneGraphError(f"node {n.id!r}: child {c!r} is not in the graph")
                if by_id[c].parent != n.id:
                    raise SceneGraphError(f"node {n.id!r} lists child {c!r} whose parent is "
                                          f"{by_id[c].parent!r}")
        # children are derived from parents (documents may omit them)
        kids: dict[str, list[str]] = {i: [] for i in by_id}
        for n in nodes:
            if n.parent is not None:
                kids[n.parent].append(n.id)
        self._nodes = {n.id: n.model_copy(update={"children": tuple(kids[n.id])})
                       if tuple(kids[n.id]) != n.children else n for n in nodes}
        for i in self._nodes:
            self._depth(i)  # raises on a cycle

    # ---- access ---------------------------------------------------------------------------

    def __len__(self) -> int:
        return len(self._nodes)

    def __contains__(self, node_id: object) -> bool:
        return node_id in self._nodes

    def __iter__(self) -> Iterator[SceneNode]:
        return iter(self._nodes.values())

    def __getitem__(self, node_id: str) -> SceneNode:
        try:
            return self._nodes[node_id]
        except KeyError:
            raise KeyError(f"no node {node_id!r} in the World Model") from None

    def get(self, node_id: str) -> SceneNode | None:
        return self._nodes.get(node_id)

    def ids(self) -> list[str]:
        return list(self._nodes)

    def roots(self) -> list[SceneNode]:
        return [n for n in self._nodes.values() if n.parent is None]

    def of_name(self, *names: str, present: bool = True) -> list[SceneNode]:
        return [n for n in self._nodes.values()
                if n.name in names and (not present or n.state == "present")]

    def ancestors(self, node_id: str) -> list[str]:
        """Parent, grandparent, ... up to the root."""
        out: list[str] = []
        p = self[node_id].parent
        while p is not None:
            out.append(p)
            p = self._nodes[p].parent
        return out

    def subtree(self, node_id: str) -> list[str]:
        """``node_id`` and all its descendants, parents before children."""
        out, todo = [], [node_id]
        while todo:
            i = todo.pop()
            out.append(i)
            todo.extend(reversed(self._nodes[i].children))
        return out

    def _depth(self, node_id: str) -> int:
        seen: set[str] = set()
        d, p = 0, self._nodes[node_id].parent
        while p is not None:
            if p in seen or p == node_id:
                raise SceneGraphError(f"cycle through node {node_id!r}")
            seen.add(p)
            d += 1
            p = self._nodes[p].parent
        return d

    # ---- poses ----------------------------------------------------------------------------

    def world_matrix(self, node_id: str) -> FloatArray:
        """4x4 world-from-node transform (chained origins up to the root)."""
        m = self._world.get(node_id)
        if m is None:
            n = self[node_id]
            local = transform_from_xyz_rpy(n.origin.xyz, n.origin.rpy)
            m = local if n.parent is None else self.world_matrix(n.parent) @ local
            self._world[node_id] = m
        return m

    def world_position(self, node_id: str) -> FloatArray:
        return self.world_matrix(node_id)[:3, 3].copy()

    def world_yaw(self, node_id: str) -> float:
        r = self.world_matrix(node_id)
        return math.atan2(float(r[1, 0]), float(r[0, 0]))

    def world_box(self, node_id: str) -> tuple[FloatArray, FloatArray] | None:
        """Axis-aligned world box of the node's bounding volume (None without one)."""
        n = self[node_id]
        if n.bounding_volume is None:
            return None
        m = self.world_matrix(node_id)
        c = n.bounding_volume.corners() @ m[:3, :3].T + m[:3, 3]
        return c.min(axis=0), c.max(axis=0)

    def world_boxes(self, ids: Iterable[str]) -> tuple[list[str], FloatArray, FloatArray]:
        """(ids with a bounding volume, (N, 3) lows, (N, 3) highs)."""
        out_ids: list[str] = []
        lo: list[FloatArray] = []
        hi: list[FloatArray] = []
        for i in ids:
            b = self.world_box(i)
            if b is not None:
                out_ids.append(i)
                lo.append(b[0])
                hi.append(b[1])
        if not out_ids:
            return [], np.zeros((0, 3)), np.zeros((0, 3))
        return out_ids, np.asarray(lo), np.asarray(hi)

    def world_footprint(self, node_id: str) -> FloatArray | None:
        """The bounding volume's polyline in world x-y, (n, 2) (None without one)."""
        n = self[node_id]
        if n.bounding_volume is None:
            return None
        m = self.world_matrix(node_id)
        p = np.asarray(n.bounding_volume.polyline, np.float64)
        p3 = np.column_stack([p, np.zeros(len(p))]) @ m[:3, :3].T + m[:3, 3]
        return p3[:, :2]

    # ---- edits ----------------------------------------------------------------------------

    def _invalidate(self, node_id: str) -> None:
        for i in self.subtree(node_id):
            self._world.pop(i, None)

    def put(self, node: SceneNode) -> None:
        """Insert or replace ``node`` (its ``children`` are kept from the graph: they follow
        from the children's own ``parent``). Refused, with nothing changed, if the parent is
        unknown or the edit makes a cycle."""
        if node.parent is not None and node.parent not in self._nodes:
            raise SceneGraphError(f"node {node.id!r}: parent {node.parent!r} is not in the graph")
        old = self._nodes.get(node.id)
        if node.parent is not None and old is not None and (
                node.parent == node.id or node.parent in self.subtree(node.id)):
            raise SceneGraphError(f"node {node.id!r}: parent {node.parent!r} would make a cycle")
        kids = old.children if old is not None else ()
        node = node.model_copy(update={"children": kids}) if node.children != kids else node
        if old is not None:
            self._invalidate(node.id)
            if old.parent != node.parent and old.parent is not None:
                p = self._nodes[old.parent]
                self._nodes[p.id] = p.model_copy(
                    update={"children": tuple(c for c in p.children if c != node.id)})
        self._nodes[node.id] = node
        if node.parent is not None and (old is None or old.parent != node.parent):
            p = self._nodes[node.parent]
            self._nodes[p.id] = p.model_copy(update={"children": (*p.children, node.id)})

    def copy(self) -> SceneGraph:
        g = SceneGraph(frame=self.frame)
        g._nodes = dict(self._nodes)
        g._world = dict(self._world)
        return g

    # ---- files ----------------------------------------------------------------------------

    def to_doc(self, revision: int | None = None) -> dict[str, Any]:
        d: dict[str, Any] = {"frame": self.frame}
        if revision is not None:
            d["revision"] = revision
        d["nodes"] = [n.to_doc() for n in self._nodes.values()]
        return d

    def to_json(self, revision: int | None = None, indent: int | None = 1) -> str:
        return json.dumps(self.to_doc(revision), indent=indent)

    @classmethod
    def from_doc(cls, doc: Any) -> tuple[SceneGraph, int]:
        """(graph, revision) from a parsed document (see the module docstring)."""
        frame, revision = "world", 0
        if isinstance(doc, Mapping):
            frame = doc.get("frame", "world")
            if not isinstance(frame, str) or not 0 < len(frame) <= 64:
                raise SceneGraphError("'frame' must be a short string")
            revision = doc.get("revision", 0)
            if not isinstance(revision, int) or isinstance(revision, bool) or revision < 0:
                raise SceneGraphError("'revision' must be a non-negative integer")
            if "nodes" not in doc:
                raise SceneGraphError("a World Model document needs a 'nodes' list")
            doc = doc["nodes"]
        if not isinstance(doc, list):
            raise SceneGraphError(f"'nodes' must be a list, got {type(doc).__name__}")
        flat: list[dict[str, Any]] = []
        _flatten(doc, None, 0, flat)
        nodes = []
        for i, d in enumerate(flat):
            try:
                nodes.append(SceneNode.model_validate(d))
            except ValidationError as e:
                name = d.get("id")
                what = f"node {name[:40]!r}" if isinstance(name, str) else f"node #{i}"
                raise SceneGraphError(f"{what}: {summarize_validation_error(e)}") from None
        return cls(nodes, frame=frame), revision

    @classmethod
    def from_json(cls, text: str | bytes) -> tuple[SceneGraph, int]:
        try:
            doc = json.loads(text)
        except (json.JSONDecodeError, UnicodeDecodeError, RecursionError) as e:
            raise SceneGraphError(f"not a JSON document: {e}") from None
        return cls.from_doc(doc)

    @classmethod
    def load(cls, path: str | Path) -> tuple[SceneGraph, int]:
        p = Path(path)
        try:
            return cls.from_json(p.read_bytes())
        except SceneGraphError as e:
            raise SceneGraphError(f"{p}: {e}") from None

    def save(self, path: str | Path, revision: int | None = None) -> None:
        Path(path).write_text(self.to_json(revision) + "\n", encoding="utf-8")
