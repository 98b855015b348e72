"""A robot's World Model replica started before the planner is reachable syncs as soon as it
is, not a whole ``poll_period`` later."""

from __future__ import annotations

import time
import uuid
from pathlib import Path

import zenoh
from netutil import free_port

from octodiff.services.base import ServiceThread
from octodiff.services.session import zenoh_config
from octodiff.services.worldmodel import (
    WorldModelReplica,
    WorldModelService,
    WorldModelSettings,
)
from octodiff.sim_feeds.world_model import sample_world_model

WATCHDOG_SECONDS = 60  # see conftest._watchdog


def test_replica_started_before_the_planner_syncs_when_it_comes(tmp_path: Path) -> None:
    fleet = "f" + uuid.uuid4().hex[:8]
    ep = f"tcp/127.0.0.1:{free_port()}"
    graph = sample_world_model()
    graph.save(tmp_path / "wm.json")
    with zenoh.open(zenoh_config(mode="peer", multicast_scouting=False, listen=[ep])) as hub:
        rep = WorldModelReplica(hub, fleet, timeout=0.3, poll_period=60.0,
                                retry_period=0.2).start()
        try:
            assert not rep.synced and rep.full_syncs == 0  # nobody answers yet
            time.sleep(0.5)
            assert not rep.synced
            planner = WorldModelService(WorldModelSettings(
                fleet=fleet, zenoh_mode="peer", multicast_scouting=False, connect=[ep],
                worldmodel_file=str(tmp_path / "wm.json")))
            with ServiceThread(planner):
                # well inside the 60 s poll period: the retries found the planner
                assert rep.wait_synced(timeout=15)
                assert rep.full_syncs == 1
                assert set(rep.model.graph.ids()) == set(graph.ids())
        finally:
            rep.close()
