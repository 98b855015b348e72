"""`clusterer`: ``cells`` (:class:`InconsistentCellsMessage`) -> ``changes``
(:class:`ChangeReports`).

Each comparison cycle's cells are grouped by adjacency (:func:`cluster_changes`: exceeding
and missing apart, each region apart, necks split, thin sheets and clusters under
``min_volume`` dropped) and the surviving clusters published as one :class:`ChangeReports`
(the complete list of that cycle), with the cycle's registered shifts of fixed objects and
looks inside objects passed on as they came (``shifts``, ``views``). Live parameters: the
:class:`ComparisonParams` (the clustering filters ``min_volume``, ``neck_ratio``,
``min_thickness``, ``cluster_epsilon``).

While the planner (the fleet's ``worldmodel`` service) is unreachable -- its liveliness
token gone: router or planner restarting, Wi-Fi down -- the reports wait in an
:class:`~octodiff.services.outbox.Outbox` of ``outbox`` messages (oldest dropped first,
counted as ``outbox_dropped``) and are delivered in order when it is back.
"""

from __future__ import annotations

import time

from pydantic import Field

from octodiff.common.change_detection import cluster_changes
from octodiff.common.change_messages import ChangeReports, InconsistentCellsMessage
from octodiff.common.change_report import ComparisonParams
from octodiff.common.codec import encode
from octodiff.common.keys import RobotKeys, WorldModelKeys
from octodiff.services.base import Service, ServiceSettings
from octodiff.services.outbox import Outbox

__all__ = ["ClustererService", "ClustererSettings"]


class ClustererSettings(ServiceSettings):
    #: change reports kept while the planner is away (0: no outbox, publish regardless)
    outbox: int = Field(600, ge=0, le=1_000_000)
    #: the planner's service name (whose liveliness token means "reachable")
    planner: str = "worldmodel"


class ClustererService(Service[ClustererSettings, ComparisonParams]):
    name = "clusterer"
    Settings = ClustererSettings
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
        self.outbox: Outbox | None = None
        if self.settings.outbox > 0:
            alive = WorldModelKeys(self.settings.fleet).alive(self.settings.planner)
            self.outbox = Outbox(self.session, alive, self.settings.outbox, self.publish_bytes,
                                 self._cb_threads)
            self.every(0.1, self._flush)

    def _flush(self) -> None:
        assert self.outbox is not None
        self.outbox.flush()
        self.set_metric("outbox", len(self.outbox))
        self.set_metric("outbox_dropped", self.outbox.dropped)
        self.set_metric("outbox_late", self.outbox.delivered_late)

    def teardown(self) -> None:
        if self.outbox is not None:
            self.outbox.close()

    def on_cells(self, msg: InconsistentCellsMessage, key: str) -> None:
        t0 = time.perf_counter()
        cells = msg.to_cells()
        source = msg.source or self.scope
        reports = cluster_changes(cells, self.params, source=source, stamp=msg.stamp)
        self.cycles += 1
        out = ChangeReports.of(reports, stamp=msg.stamp, source=source, map_seq=msg.map_seq,
                               scans=msg.scans, cycle=self.cycles, shifts=msg.shifts,
                               views=msg.views)
        if self.outbox is None:
            self.publish(self.out_key, out)
        else:
            self.outbox.put(self.resolve_key(self.out_key),
                            encode(out, max_bytes=self.settings.max_message_bytes))
        self.set_metric("cycle_ms", 1e3 * (time.perf_counter() - t0))
        self.set_metric("changes", len(reports))
