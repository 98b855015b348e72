"""`clusterer`: ``cells`` (:class:`InconsistentCellsMessage`) -> ``changes``
(:class:`ChangeReports`).

Each comparison cycle's cells are grouped by adjacency (:func:`cluster_changes`: exceeding
and missing apart, each region apart, necks split, thin sheets and clusters under
``min_volume`` dropped) and the surviving clusters published as one :class:`ChangeReports`
(the complete list of that cycle). Live parameters: the :class:`ComparisonParams` (the
clustering filters ``min_volume``, ``neck_ratio``, ``min_thickness``, ``cluster_epsilon``).
"""

from __future__ import annotations

import time

from octodiff.common.change_detection import cluster_changes
from octodiff.common.change_messages import ChangeReports, InconsistentCellsMessage
from octodiff.common.change_report import ComparisonParams
from octodiff.common.keys import RobotKeys
from octodiff.services.base import Service, ServiceSettings

__all__ = ["ClustererService"]


class ClustererService(Service[ServiceSettings, ComparisonParams]):
    name = "clusterer"
    Settings = ServiceSettings
    Params = ComparisonParams
    scope_kind = "robot"

    def setup(self) -> None:
        rk = self.keys
        assert isinstance(rk, RobotKeys)
        self.cycles = 0
        self.out_key = rk.changes
        self.declare_publisher(self.out_key)
        # only the newest cycle matters: older ones are superseded
        self.subscribe(rk.cells, InconsistentCellsMessage, self.on_cells, queue_size=4)

    def on_cells(self, msg: InconsistentCellsMessage, key: str) -> None:
        t0 = time.perf_counter()
        cells = msg.to_cells()
        source = msg.source or self.scope
        reports = cluster_changes(cells, self.params, source=source, stamp=msg.stamp)
        self.cycles += 1
        self.publish(self.out_key, ChangeReports.of(
            reports, stamp=msg.stamp, source=source, map_seq=msg.map_seq, scans=msg.scans,
            cycle=self.cycles))
        self.set_metric("cycle_ms", 1e3 * (time.perf_counter() - t0))
        self.set_metric("changes", len(reports))
