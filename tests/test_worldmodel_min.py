"""The minimal World Model: reports -> updates with revisions; the worldmodel service and a
replica that converges by query + deltas (real Zenoh peers on 127.0.0.1)."""

from __future__ import annotations

import time
import uuid

import zenoh
from netutil import free_port

from octodiff.common.change_messages import ChangeReports
from octodiff.common.change_report import ChangeKind, ChangeReport
from octodiff.common.codec import ZENOH_ENCODING, decode, encode
from octodiff.common.keys import RobotKeys, WorldModelKeys
from octodiff.common.worldmodel_messages import WorldModelDelta, WorldObject
from octodiff.common.worldmodel_min import MinimalWorldModel
from octodiff.services.base import ServiceThread
from octodiff.services.session import zenoh_config
from octodiff.services.worldmodel import (
    WorldModelReplica,
    WorldModelService,
    WorldModelSettings,
)

BOX = WorldObject(id="box-1", kind="box", center=(0.0, 1.0, 0.5), size=(0.4, 0.6, 0.3))


def report(kind: ChangeKind, lo: tuple[float, float, float], hi: tuple[float, float, float]
           ) -> ChangeReport:
    c = tuple((a + b) / 2 for a, b in zip(lo, hi, strict=True))
    return ChangeReport(kind=kind, center=(c[0], c[1], c[2]), volume=0.01, bbox_min=lo,
                        bbox_max=hi, cells=10, confidence=0.8, source="r1")


MISSING = report(ChangeKind.MISSING, (-0.15, 0.8, 0.4), (0.15, 1.2, 0.6))
EXTRA = report(ChangeKind.EXCEEDING, (1.0, 1.0, 1.0), (1.3, 1.4, 1.2))


def test_reports_become_updates() -> None:
    wm = MinimalWorldModel([BOX])
    ups = wm.apply_reports([MISSING])
    assert [(u.revision, u.op, u.object.id, u.object.state) for u in ups] == [
        (1, "removed", "box-1", "removed")]
    assert wm.apply_reports([MISSING]) == []  # already removed: no new revision
    ups = wm.apply_reports([EXTRA], source="r1")
    assert [(u.revision, u.op, u.object.kind) for u in ups] == [(2, "added", "unknown")]
    new_id = ups[0].object.id
    assert wm.apply_reports([EXTRA]) == []  # the same object again
    grown = report(ChangeKind.EXCEEDING, (1.0, 1.0, 1.0), (1.3, 1.4, 1.4))
    ups = wm.apply_reports([grown])
    assert [(u.revision, u.op, u.object.id) for u in ups] == [(3, "moved", new_id)]
    back = report(ChangeKind.EXCEEDING, (-0.15, 0.8, 0.4), (0.15, 1.2, 0.6))
    ups = wm.apply_reports([back])
    assert [(u.op, u.object.id, u.object.state) for u in ups] == [("added", "box-1", "present")]
    # a replica by state + deltas, with gap detection
    rep = MinimalWorldModel()
    rep.load_state(MinimalWorldModel([BOX]).state())
    d1 = WorldModelDelta(from_revision=0, to_revision=1, updates=(
        MinimalWorldModel([BOX]).apply_reports([MISSING])[0],))
    gap = WorldModelDelta(from_revision=5, to_revision=6, updates=())
    assert rep.apply_delta(gap) is False and rep.revision == 0
    assert rep.apply_delta(d1) and rep.revision == 1
    assert rep.objects["box-1"].state == "removed"
    assert rep.apply_delta(d1)  # old: ignored
    assert decode(encode(d1), WorldModelDelta) == d1


WATCHDOG_SECONDS = 30  # see conftest._watchdog


def test_worldmodel_service_and_replica(tmp_path: object) -> None:
    ep = f"tcp/127.0.0.1:{free_port()}"
    fleet = "t" + uuid.uuid4().hex[:10]
    objects = tmp_path / "objects.yaml"  # type: ignore[operator]
    objects.write_text("objects:\n  - {id: box-1, kind: box, center: [0, 1, 0.5], "
                       "size: [0.4, 0.6, 0.3]}\n")
    with zenoh.open(zenoh_config(mode="peer", multicast_scouting=False, listen=[ep])) as s:
        svc = WorldModelService(WorldModelSettings(
            fleet=fleet, zenoh_mode="peer", connect=[ep], multicast_scouting=False,
            objects_file=str(objects)))
        with ServiceThread(svc):
            key = svc.keys.alive(svc.instance_name)
            deadline = time.monotonic() + 10
            while not any(r.ok is not None for r in s.liveliness().get(key, timeout=0.5)):
                assert time.monotonic() < deadline, "service not seen"
                time.sleep(0.02)
            early = WorldModelReplica(s, fleet).start()
            assert early.revision == 0 and set(early.model.objects) == {"box-1"}
            s.put(RobotKeys(fleet, "r1").changes, b"garbage",
                  encoding=zenoh.Encoding(ZENOH_ENCODING))
            s.put(RobotKeys(fleet, "r1").changes,
                  encode(ChangeReports.of([MISSING], stamp=3.0, source="r1")),
                  encoding=zenoh.Encoding(ZENOH_ENCODING))
            assert early.wait_revision(1, 5.0)
            assert early.model.objects["box-1"].state == "removed"
            s.put(RobotKeys(fleet, "r2").changes,
                  encode(ChangeReports.of([EXTRA], stamp=4.0, source="r2")),
                  encoding=zenoh.Encoding(ZENOH_ENCODING))
            assert early.wait_revision(2, 5.0)
            late = WorldModelReplica(s, fleet).start()  # joins after: state by query
            assert late.revision == 2
            assert late.model.objects == early.model.objects
            assert {o.id for o in late.model.present()} == {"r2-obj-1"}
            assert svc.status().decode_errors == 1
            assert early.resyncs == 0 and early.deltas == 2
            st = [r.ok for r in s.get(WorldModelKeys(fleet).state, timeout=2) if r.ok]
            assert len(st) == 1
            early.close()
            late.close()
