"""The pipeline services over real Zenoh sessions (peers on 127.0.0.1, no multicast):
ingest, mapper (deltas + map/full), comparator + clusterer on a known pair."""

from __future__ import annotations

import queue
import uuid
from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest
import zenoh
from netutil import free_port, wait_alive, wait_for

from octodiff.common.camera import Intrinsics
from octodiff.common.change_messages import ChangeReports, InconsistentCellsMessage
from octodiff.common.codec import ZENOH_ENCODING, decode, encode
from octodiff.common.keys import RobotKeys
from octodiff.common.map_delta import MapReplica, make_delta
from octodiff.common.map_messages import MapDelta, MapSnapshot, PosedDepth
from octodiff.common.messages import DepthImage, RobotPose, TFMessage
from octodiff.common.occupancy_map import OccupancyMap
from octodiff.common.octomap_io import read_octomap
from octodiff.services.base import ServiceThread
from octodiff.services.clusterer import ClustererService
from octodiff.services.comparator import ComparatorService, ComparatorSettings
from octodiff.services.ingest import IngestService, IngestSettings
from octodiff.services.mapper import MapperService, MapperSettings, snapshot_leaves
from octodiff.services.session import zenoh_config
from octodiff.sim_feeds.camera import NoiseConfig, PoseErrorConfig, render_sequence
from octodiff.sim_feeds.scenarios import object_box, rack_scenarios, rack_search_region
from octodiff.sim_feeds.scene import ObjectKind, lab_rack
from octodiff.sim_feeds.trajectory import ArmSweep

ENC = zenoh.Encoding(ZENOH_ENCODING)
QVGA = Intrinsics.kinect_qvga()


WATCHDOG_SECONDS = 60  # see conftest._watchdog



@pytest.fixture
def hub() -> Iterator[tuple[zenoh.Session, str]]:
    ep = f"tcp/127.0.0.1:{free_port()}"
    with zenoh.open(zenoh_config(mode="peer", multicast_scouting=False, listen=[ep])) as s:
        yield s, ep


@pytest.fixture
def common(hub: tuple[zenoh.Session, str]) -> dict[str, Any]:
    return dict(fleet="t" + uuid.uuid4().hex[:10], robot="r1", zenoh_mode="peer",
                connect=[hub[1]], multicast_scouting=False)


def collect(s: zenoh.Session, key: str) -> tuple[queue.Queue[bytes], Any]:
    q: queue.Queue[bytes] = queue.Queue()
    sub = s.declare_subscriber(key, lambda smp: q.put(smp.payload.to_bytes()))
    return q, sub


def frames(n: int, scene: Any = None, noise: NoiseConfig | None = None) -> tuple[Any, list[Any]]:
    sc = scene if scene is not None else lab_rack(0)
    traj = ArmSweep.for_rack(sc)
    fs = list(render_sequence(sc, traj, QVGA, noise or NoiseConfig.ideal(seed=1),
                              fps=n / traj.duration, pose_error=PoseErrorConfig.none(),
                              keep_render=False))
    return traj, fs


def publish_frames(s: zenoh.Session, rk: RobotKeys, traj: Any, fs: list[Any]) -> None:
    static = traj.static_transforms()
    block = zenoh.CongestionControl.BLOCK  # a test must not lose frames to a busy machine
    s.put(rk.tf, encode(TFMessage(transforms=tuple(static), static=True)), encoding=ENC,
          congestion_control=block)
    names = {(t.parent, t.child) for t in static}
    for f in fs:
        moving = tuple(t for t in f.transforms if (t.parent, t.child) not in names)
        s.put(rk.tf, encode(TFMessage(transforms=moving)), encoding=ENC, congestion_control=block)
        s.put(rk.depth, encode(DepthImage(stamp=f.stamp, frame_id="camera", depth=f.depth,
                                          intrinsics=f.intrinsics)), encoding=ENC,
              congestion_control=block)


def test_ingest_poses_frames_and_skips_unknown(hub: tuple[zenoh.Session, str],
                                               common: dict[str, Any]) -> None:
    s, _ = hub
    rk = RobotKeys(common["fleet"], "r1")
    scene = lab_rack(0)
    traj, fs = frames(3, scene)
    q, sub = collect(s, rk.scan_depth)
    qp, subp = collect(s, rk.pose)
    # frames here are seconds apart (a sparse sweep): keep the whole run of TF history
    svc = IngestService(IngestSettings(**common, pending_timeout=0.3, tf_cache=200.0))
    with ServiceThread(svc):
        wait_alive(s, svc, timeout=10)
        publish_frames(s, rk, traj, fs)
        got = [decode(q.get(timeout=10), PosedDepth) for _ in fs]
        # a frame from a sensor with no transform: parked, then counted and skipped
        s.put(rk.depth, encode(DepthImage(stamp=1.0, frame_id="nowhere", depth=fs[0].depth,
                                          intrinsics=QVGA)), encoding=ENC)
        wait_for(lambda: svc.status().metrics.get("skipped_no_pose") == 1.0, 5)
        assert q.empty()
        # the robot's base pose for the planner, rate-capped (frames are > 0.5 s apart)
        poses = [decode(qp.get(timeout=5), RobotPose) for _ in fs]
    sub.undeclare()
    subp.undeclare()
    base = next(t for t in traj.static_transforms() if (t.parent, t.child) == ("world", "base"))
    for p in poses:
        assert p.robot == "r1" and p.size == (0.9, 0.6, 1.2)
        np.testing.assert_allclose(p.xyz, base.translation, atol=1e-9)
    assert [p.stamp for p in poses] == sorted({p.stamp for p in poses})
    for f, pd in zip(fs, got, strict=True):
        assert pd.stamp == f.stamp
        np.testing.assert_allclose(pd.pose, f.true_pose, atol=1e-9)
        pts = pd.world_points()
        valid = f.depth.ravel() > 0
        assert pts.shape[0] == int(valid.sum()) > 1000
        ids = f.object_id_image().ravel()[valid]
        # every point lies in the (2 cm grown) box of the object its pixel hit
        inside = np.zeros(pts.shape[0], bool)
        for oid in set(ids.tolist()) - {""}:
            b = np.asarray(object_box(scene, oid))
            m = ids == oid
            inside[m] = np.all((pts[m] >= b[:3] - 0.02) & (pts[m] <= b[3:] + 0.02), axis=1)
        assert inside.mean() > 0.995, inside.mean()


def test_mapper_deltas_rebuild_the_map_and_full_snapshot(hub: tuple[zenoh.Session, str],
                                                         common: dict[str, Any]) -> None:
    s, _ = hub
    rk = RobotKeys(common["fleet"], "r1")
    traj, fs = frames(6)
    q, sub = collect(s, rk.map_delta)
    ingest = IngestService(IngestSettings(**common, tf_cache=200.0))
    mapper = MapperService(MapperSettings(**common, resolution=0.05, delta_period=0.1))
    replica = MapReplica()
    with ServiceThread(mapper), ServiceThread(ingest):
        wait_alive(s, mapper, ingest, timeout=10)

        def drained(n: int) -> bool:
            while not q.empty():
                replica.apply(decode(q.get(), MapDelta))
            return replica.scans == n

        # two batches, so the replica is built from at least two deltas
        publish_frames(s, rk, traj, fs[:3])
        wait_for(lambda: drained(3), 30)
        publish_frames(s, rk, traj, fs[3:])
        wait_for(lambda: drained(len(fs)), 30)
        replies = [r.ok for r in s.get(rk.map_full, timeout=5) if r.ok is not None]
        assert len(replies) == 1
        snap = decode(replies[0].payload.to_bytes(), MapSnapshot)
        box = [r.ok for r in s.get(rk.map_full + "?bbox=-0.5,1.2,0,0.5,2.5,1.0", timeout=5)
               if r.ok is not None]
    sub.undeclare()
    assert replica.gaps == 0 and replica.seq >= 2
    a, b = mapper.map.leaves(), replica.to_leaves()
    assert len(a) > 10_000
    np.testing.assert_array_equal(a.keys, b.keys)
    np.testing.assert_array_equal(a.depth, b.depth)
    np.testing.assert_array_equal(a.log_odds, b.log_odds)
    assert snap.scans == len(fs) and snap.resolution == 0.05
    got = read_octomap(snap.bt).leaves
    want = snapshot_leaves(mapper.map)
    np.testing.assert_array_equal(got.sorted().keys, want.keys)
    np.testing.assert_array_equal(got.sorted().depth, want.depth)
    np.testing.assert_array_equal(got.sorted().log_odds >= 0, want.log_odds >= 0)
    part = decode(box[0].payload.to_bytes(), MapSnapshot)
    assert part.bbox == (-0.5, 1.2, 0.0, 0.5, 2.5, 1.0) and 0 < part.leaves < snap.leaves


def test_comparator_and_clusterer_find_an_added_box(hub: tuple[zenoh.Session, str],
                                                    common: dict[str, Any],
                                                    tmp_path: Any) -> None:
    s, _ = hub
    rk = RobotKeys(common["fleet"], "r1")
    scenes, _ = rack_scenarios(0, 2, ((0, 1, 0),), views=4)
    base, target = scenes["scenario-0"], scenes["scenario-1"]
    added = sorted({o.id for o in target.of_kind(ObjectKind.BOX)}
                   - {o.id for o in base.of_kind(ObjectKind.BOX)})
    assert len(added) == 1
    maps = []
    for sc in (base, target):
        m = OccupancyMap(0.05)
        for f in frames(16, sc)[1]:
            m.insert_depth_image(f.depth, f.intrinsics, f.believed_pose, max_range=4.0,
                                 fast=True)
        maps.append(m)
    model_file = tmp_path / "model.bt"
    maps[0].save(model_file)
    tmap = maps[1]
    delta = make_delta(tmap, tmap.take_changed_blocks(), seq=1, stamp=5.0, scans=16)
    params = {"search_region": list(rack_search_region(base))}
    comp = ComparatorService(ComparatorSettings(**common, model_file=str(model_file),
                                                period=0.1, params=params))
    clus = ClustererService(ClustererService.Settings(**common, params=params))
    q, sub = collect(s, rk.changes)
    with ServiceThread(clus), ServiceThread(comp):
        wait_alive(s, clus, comp, timeout=10)
        s.put(rk.map_delta, b"\x93not a message", encoding=ENC)  # malformed: dropped
        s.put(rk.cells, b"\xc1", encoding=ENC)
        s.put(rk.map_delta, encode(delta), encoding=ENC)
        rep = decode(q.get(timeout=15), ChangeReports)
        wait_for(lambda: comp.status().decode_errors == 1 and clus.status().decode_errors == 1, 10)
        assert comp.status().handler_errors == 0 and clus.status().handler_errors == 0
    sub.undeclare()
    assert rep.scans == 16 and rep.map_seq == 1 and rep.source == "r1"
    exceeding = [c for c in rep.changes if c.kind.value == "exceeding"]
    assert len(exceeding) == 1, rep.changes
    b = np.asarray(object_box(target, added[0]))
    c = np.asarray(exceeding[0].center)
    assert np.all(c >= b[:3] - 0.05) and np.all(c <= b[3:] + 0.05), (c, b)


def test_mapper_and_comparator_work_on_each_update_within_their_rate_caps(
        hub: tuple[zenoh.Session, str], common: dict[str, Any], tmp_path: Any) -> None:
    """No timer paces them: with both rate caps at an hour, the first scan still gives a delta
    and the delta a comparison at once; what comes within the cap waits and coalesces (the
    next delta carries both later scans; the comparator runs no second cycle)."""
    s, _ = hub
    rk = RobotKeys(common["fleet"], "r1")
    _, fs = frames(3)
    scans = [PosedDepth(stamp=f.stamp, depth=f.depth, intrinsics=f.intrinsics, pose=f.true_pose)
             for f in fs]
    model = OccupancyMap(0.05)
    model.save(tmp_path / "empty.bt")
    mapper = MapperService(MapperSettings(**common, delta_period=3600.0))
    comp = ComparatorService(ComparatorSettings(**common, model_file=str(tmp_path / "empty.bt"),
                                                period=3600.0, sync_on_start=False))
    deltas, dsub = collect(s, rk.map_delta)
    cells, csub = collect(s, rk.cells)

    def put(p: PosedDepth) -> None:
        s.put(rk.scan_depth, encode(p), encoding=ENC,
              congestion_control=zenoh.CongestionControl.BLOCK)

    with ServiceThread(comp), ServiceThread(mapper):
        wait_alive(s, comp, mapper, timeout=10)
        put(scans[0])
        d1 = decode(deltas.get(timeout=20), MapDelta)
        c1 = decode(cells.get(timeout=20), InconsistentCellsMessage)
        put(scans[1])
        put(scans[2])
        wait_for(lambda: mapper.status().metrics.get("scans") == 3, 20)
        [r for r in s.get(rk.map_full, timeout=10)]  # flushes what the cap held back
        d2 = decode(deltas.get(timeout=20), MapDelta)
        wait_for(lambda: any(k.key == rk.map_delta and k.handled == 2
                             for k in comp.status().keys), 20)
        comp_cycles = comp.status().metrics["cycles"]
    dsub.undeclare()
    csub.undeclare()
    assert d1.scans == 1 and (c1.map_seq, c1.scans) == (d1.seq, 1)
    assert (d2.seq, d2.scans) == (d1.seq + 1, 3)  # one delta for the two scans the cap held
    assert comp_cycles == 1 and cells.empty()  # the second delta waits for the cap
