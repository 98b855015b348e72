"""The World Model a robot-side service looks at: a file, or the fleet's live copy.

The comparator looks inside the World Model's objects (:mod:`octodiff.common.object_views`)
and registers its racks (:mod:`octodiff.common.object_shift`). It takes the objects from a
scene-graph file (``worldmodel_file``: fixed for the run) or follows the planner
(``worldmodel_live``: a :class:`~octodiff.services.worldmodel.WorldModelReplica` on the
service's session, so a box the planner has written missing or moved is looked at where the
model now says it is). :meth:`WorldModelSource.index` is rebuilt only when the revision
changed.
"""

from __future__ import annotations

from pathlib import Path

import zenoh

from octodiff.common.association import WorldIndex
from octodiff.common.scene_graph import SceneGraph
from octodiff.services.worldmodel import WorldModelReplica

__all__ = ["WorldModelSource"]


class WorldModelSource:
    """A scene graph to index, fixed or live (see the module docstring)."""

    def __init__(self, graph: SceneGraph | None = None,
                 replica: WorldModelReplica | None = None) -> None:
        if (graph is None) == (replica is None):
            raise ValueError("give exactly one of a scene graph and a replica")
        self.graph = graph
        self.replica = replica
        self._index: tuple[int, WorldIndex] | None = None

    @classmethod
    def from_file(cls, path: str | Path) -> WorldModelSource:
        graph, _revision = SceneGraph.load(path)
        return cls(graph=graph)

    @classmethod
    def live(cls, session: zenoh.Session, fleet: str, *, timeout: float = 3.0
             ) -> WorldModelSource:
        return cls(replica=WorldModelReplica(session, fleet, timeout=timeout).start())

    @property
    def revision(self) -> int:
        return self.replica.model.revision if self.replica is not None else 0

    def current(self) -> SceneGraph | None:
        """The scene graph now (None: a live copy that has not synced yet)."""
        if self.replica is None:
            return self.graph
        model = self.replica.model
        return model.graph if model.revision > 0 or len(model.graph) else None

    def index(self) -> WorldIndex | None:
        rev = self.revision
        if self._index is not None and self._index[0] == rev:
            return self._index[1]
        graph = self.current()
        if graph is None:
            return None
        self._index = (rev, WorldIndex.of(graph))
        return self._index[1]

    def close(self) -> None:
        if self.replica is not None:
            self.replica.close()
