"""MCAP recordings of wire bytes and their replay on a simulated clock."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from octodiff.common.codec import DecodeError, decode, encode
from octodiff.common.frames import FrameTree, Transform
from octodiff.common.keys import RobotKeys
from octodiff.common.messages import DepthImage, PointCloud, TFMessage
from octodiff.sim_feeds.camera import render_sequence
from octodiff.sim_feeds.recording import (
    RecordingReader,
    RecordingWriter,
    SimClock,
    record_frames,
    replay,
)
from octodiff.sim_feeds.scene import lab_rack
from octodiff.sim_feeds.trajectory import ArmSweep

R1, R2 = RobotKeys("f1", "r1"), RobotKeys("f1", "r2")


def cloud(i: int) -> PointCloud:
    pts = np.full((i + 1, 3), float(i), np.float32)
    return PointCloud(stamp=i * 0.1, frame_id="c", points=pts)


def tf(i: int) -> TFMessage:
    return TFMessage(transforms=(Transform.from_xyz_rpy("world", "base", i * 0.1, (i, 0, 0)),))


def write_mixed(path: Path, n: int = 30) -> list[tuple[str, int, bytes]]:
    """n messages on 3 keys, stamps 100 ms apart, some written as bytes, some as models."""
    out = []
    with RecordingWriter(path) as w:
        for i in range(n):
            key, msg = [(R1.cloud, cloud(i)), (R1.tf, tf(i)), (R2.cloud, cloud(i))][i % 3]
            stamp = 1_000_000_000 + i * 100_000_000
            data = encode(msg)
            w.write(key, data if i % 2 else msg, stamp)
            out.append((key, stamp, data))
    return out


def test_write_read_back(tmp_path: Path) -> None:
    p = tmp_path / "run.mcap"
    written = write_mixed(p)
    with RecordingReader(p) as r:
        assert list(r) == written  # order, keys, stamps and bytes
        assert r.keys() == sorted({R1.cloud, R1.tf, R2.cloud})
        assert r.counts() == {R1.cloud: 10, R1.tf: 10, R2.cloud: 10}
        assert r.count() == 30 and r.count(R1.tf) == 10
        assert r.duration == pytest.approx(2.9) and r.start_ns == 1_000_000_000
        assert r.schema(R1.tf) == "octodiff.TFMessage"
        st = r.stats()
        assert st[R1.cloud].count == 10 and st[R1.cloud].rate_hz == pytest.approx(10 / 3)
        decoded = list(r.decoded())
        assert [d[2] for d in decoded][:3] == [cloud(0), tf(1), cloud(2)]
        assert all(isinstance(m, TFMessage) for _, _, m in r.decoded(R1.tf, TFMessage))
        with pytest.raises(DecodeError, match="octodiff/f1/r1/cloud"):
            list(r.decoded(R1.cloud, TFMessage))
    # the MCAP itself: one channel per key, msgpack, schema records named by the schema
    with open(p, "rb") as f:
        s = make_reader(f).get_summary()
    assert s is not None
    assert sorted(c.topic for c in s.channels.values()) == sorted({R1.cloud, R1.tf, R2.cloud})
    assert {c.message_encoding for c in s.channels.values()} == {"msgpack"}
    assert {c.metadata["zenoh_encoding"] for c in s.channels.values()} == {"application/msgpack"}
    schemas = {x.name: x for x in s.schemas.values()}
    assert set(schemas) == {"octodiff.PointCloud", "octodiff.TFMessage"}
    assert schemas["octodiff.PointCloud"].encoding == "jsonschema"
    assert "points" in json.loads(schemas["octodiff.PointCloud"].data)["properties"]


def test_log_time_order_and_ties(tmp_path: Path) -> None:
    p = tmp_path / "t.mcap"
    with RecordingWriter(p, chunk_size=200) as w:  # tiny chunks: ordering across chunks
        w.write(R1.tf, tf(2), stamp_ns=5, log_time_ns=300)
        w.write(R1.tf, tf(0), stamp_ns=9, log_time_ns=100)
        for i in range(5):  # equal log times keep write order
            w.write(R1.cloud, cloud(i), stamp_ns=i, log_time_ns=200)
    with RecordingReader(p) as r:
        got = [(m.key, m.stamp_ns, m.log_time_ns) for m in r.messages()]
    assert got == [(R1.tf, 9, 100)] + [(R1.cloud, i, 200) for i in range(5)] + [(R1.tf, 5, 300)]


def test_key_filter(tmp_path: Path) -> None:
    p = tmp_path / "run.mcap"
    written = write_mixed(p)
    with RecordingReader(p) as r:
        assert [m.data for m in r.messages(R1.all)] == [d for k, _, d in written
                                                        if k.startswith("octodiff/f1/r1/")]
        assert {m.key for m in r.messages("octodiff/f1/*/cloud")} == {R1.cloud, R2.cloud}
        assert r.keys("octodiff/f1/*/tf") == [R1.tf]
        assert list(r.messages("octodiff/f9/**")) == []
        mid = list(r.messages(start_ns=2_000_000_000, end_ns=2_300_000_000))
        assert [m.stamp_ns for m in mid] == [2_000_000_000, 2_100_000_000, 2_200_000_000]


def test_writer_rules(tmp_path: Path) -> None:
    with RecordingWriter(tmp_path / "w.mcap") as w:
        w.write(R1.tf, tf(0), 0)
        with pytest.raises(ValueError, match="already carries"):
            w.write(R1.tf, cloud(0), 1)
        with pytest.raises(ValueError, match="wildcard"):
            w.write("octodiff/f1/*/tf", tf(0), 1)
        with pytest.raises(DecodeError):
            w.write(R1.cloud, b"\x00garbage", 1)
        with pytest.raises(ValueError, match=">= 0"):
            w.write(R1.tf, tf(0), -1)
    with pytest.raises(ValueError, match="closed"):
        w.write(R1.tf, tf(0), 2)


class FakeClock:
    """Wall time that moves only when slept on (oversleeping 1.5 ms each time, like an OS)
    or when publish does work (4 ms each)."""

    def __init__(self) -> None:
        self.t = 1000.0
        self.sleeps = 0

    def __call__(self) -> float:
        return self.t

    def sleep(self, d: float) -> None:
        assert d > 0
        self.sleeps += 1
        self.t += d + 0.0015


def test_replay_rate_two_no_drift(tmp_path: Path) -> None:
    p = tmp_path / "run.mcap"
    with RecordingWriter(p) as w:
        for i in range(100):  # 100 messages, 100 ms apart (10 s of data)
            w.write(R1.tf, tf(i), 5_000_000_000 + i * 100_000_000)
    clk = FakeClock()
    calls: list[tuple[float, str, int]] = []

    def publish(key: str, data: bytes, stamp_ns: int) -> None:
        calls.append((clk.t, key, stamp_ns))
        clk.t += 0.004  # publishing takes time

    with RecordingReader(p) as r:
        stats = replay(r, publish, rate=2.0, clock=clk, sleep=clk.sleep)
    assert stats.published == 100 and stats.loops == 1
    stamps = [s for _, _, s in calls]
    assert stamps == [5_000_000_000 + i * 100_000_000 for i in range(100)]
    for i, (t, _, _) in enumerate(calls):
        due = 1000.0 + i * 0.05  # 100 ms of recording = 50 ms at rate 2
        assert due <= t < due + 0.002, (i, t - due)  # never early; late by one oversleep
    # sleeping the gaps instead would be 99 * 5.5 ms late by the end
    assert calls[-1][0] - 1000.0 == pytest.approx(4.95, abs=0.002)
    assert stats.max_late < 0.002


def test_replay_as_fast_as_possible_and_stop(tmp_path: Path) -> None:
    p = tmp_path / "run.mcap"
    written = write_mixed(p)
    clk = FakeClock()
    got: list[tuple[str, bytes, int]] = []
    with RecordingReader(p) as r:
        replay(r, lambda k, d, s: got.append((k, d, s)), rate=0, clock=clk, sleep=clk.sleep)
        assert clk.sleeps == 0
        assert [(k, s, d) for k, d, s in got] == written
        n = 0

        def stop() -> bool:
            return n >= 7

        def pub(k: str, d: bytes, s: int) -> None:
            nonlocal n
            n += 1

        stats = replay(r, pub, rate=1.0, loop=True, clock=clk, sleep=clk.sleep,
                       should_stop=stop)
        assert stats.published == 7
        with pytest.raises(ValueError):
            replay(r, pub, rate=-1)


def test_replay_loop(tmp_path: Path) -> None:
    p = tmp_path / "run.mcap"
    with RecordingWriter(p) as w:
        for i in range(5):  # 5 fps on two keys
            w.write(R1.tf, tf(i), i * 200_000_000)
            w.write(R1.cloud, cloud(i), i * 200_000_000)
    clk = FakeClock()
    calls: list[tuple[float, str, int]] = []
    clocks: list[SimClock] = []
    with RecordingReader(p) as r:
        stats = replay(r, lambda k, d, s: calls.append((clk.t, k, s)), rate=1.0, loop=True,
                       max_loops=3, clock=clk, sleep=clk.sleep, on_clock=clocks.append)
    assert stats.published == 30 and stats.loops == 3
    sim = [s for _, _, s in calls]
    # each pass continues one frame period (200 ms) after the previous one's last stamp
    expect = [k * 1_000_000_000 + i * 200_000_000 for k in range(3) for i in range(5)
              for _ in range(2)]
    assert sim == expect
    for t, _, s in calls:
        assert 0 <= t - (1000.0 + s / 1e9) < 0.002
    assert [k for _, k, _ in calls[:4]] == [R1.tf, R1.cloud, R1.tf, R1.cloud]
    assert len(clocks) == 1 and clocks[0].now_ns() == pytest.approx(2.8e9, abs=3e6)


def test_sim_clock() -> None:
    t = [10.0]
    c = SimClock(rate=0.5, sim0_ns=1_000, wall0=10.0, wall=lambda: t[0])
    assert c.wall_at(1_000 + 1_000_000_000) == pytest.approx(12.0)
    t[0] = 14.0
    assert c.now_ns() == 1_000 + 2_000_000_000
    with pytest.raises(ValueError):
        SimClock(rate=float("nan"), sim0_ns=0, wall0=0)


def test_record_sim_frames(tmp_path: Path) -> None:
    scene = lab_rack(1)
    frames = list(render_sequence(scene, ArmSweep.for_rack(scene), fps=10, duration=1.0))
    assert len(frames) == 10
    p = tmp_path / "sim.mcap"
    with RecordingWriter(p) as w:
        assert record_frames(frames, w, "lab", "ur5") == 10
    rk = RobotKeys("lab", "ur5")
    with RecordingReader(p) as r:
        assert r.counts() == {rk.depth: 10, rk.color: 10, rk.tf: 10}
        assert r.stats()[rk.depth].rate_hz == pytest.approx(10.0)
        depth = list(r.decoded(rk.depth, DepthImage))
        assert len(depth) == 10
        for (_, stamp_ns, msg), fr in zip(depth, frames, strict=True):
            assert stamp_ns == round(fr.stamp * 1e9)
            assert msg.stamp == fr.stamp and msg.frame_id == "camera"
            assert msg.depth.dtype == np.uint16
            np.testing.assert_array_equal(msg.depth, fr.depth)
            assert msg.intrinsics == fr.intrinsics
        colors = [m for _, _, m in r.decoded(rk.color)]
        np.testing.assert_array_equal(colors[4].image, frames[4].colour)  # type: ignore[attr-defined]
        # the recorded tf rebuilds the believed camera pose of each frame
        tree = FrameTree()
        for _, _, m in r.decoded(rk.tf, TFMessage):
            tree.set_transforms(m.transforms)
        for fr in frames:
            np.testing.assert_allclose(tree.lookup("world", "camera", fr.stamp),
                                       fr.believed_pose, atol=1e-9)
        # per frame: tf first, then depth, then colour (ingest has the pose before the image)
        assert [m.key for m in r.messages()][:3] == [rk.tf, rk.depth, rk.color]
        # the replayed bytes are the wire bytes
        out: list[bytes] = []
        replay(r, lambda k, d, s: out.append(d), rate=0, selector=rk.depth)
        assert decode(out[3], DepthImage) == depth[3][2]
