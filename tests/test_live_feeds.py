"""Replay onto and record from real Zenoh sessions (peer mode on loopback): what comes off
the bus is the recording, key for key and byte for byte, in order."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import zenoh
from netutil import free_port

from octodiff.common.camera import Intrinsics
from octodiff.common.codec import decode, encode
from octodiff.common.keys import RobotKeys
from octodiff.common.messages import DepthImage
from octodiff.services.session import zenoh_config
from octodiff.sim_feeds.live import LiveRecorder, replay_to_zenoh
from octodiff.sim_feeds.recording import RecordingReader, RecordingWriter


def _peer(listen: str | None = None, connect: str | None = None) -> zenoh.Config:
    return zenoh_config(mode="peer", multicast_scouting=False,
                        listen=[listen] if listen else None,
                        connect=[connect] if connect else None)


def test_replay_then_record_round_trip(tmp_path: Path) -> None:
    keys = RobotKeys("lab", "r1")
    intr = Intrinsics.kinect_qvga()
    src = tmp_path / "src.mcap"
    rng = np.random.default_rng(3)
    sent = []
    with RecordingWriter(src) as w:
        for i in range(12):
            msg = DepthImage(stamp=10.0 + i / 30, frame_id="camera",
                             depth=rng.integers(0, 5000, (240, 320), dtype=np.uint16),
                             depth_scale=1000.0, intrinsics=intr)
            data = encode(msg)
            w.write(keys.depth, data, int(round(msg.stamp * 1e9)))
            sent.append(data)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    out = tmp_path / "out.mcap"
    with zenoh.open(_peer(listen=endpoint)) as rec_s, zenoh.open(_peer(connect=endpoint)) as pub_s:
        with LiveRecorder(rec_s, out, [keys.all]) as rec:
            stats = replay_to_zenoh(pub_s, src, rate=0.0, wait_for_subscribers=20.0)
            for _ in range(3):
                pub_s.put(keys.status, b"not a wire message")  # counted, not recorded
            deadline = time.monotonic() + 20  # a loaded CI machine can be slow
            while rec.written + rec.undecodable < 15 and time.monotonic() < deadline:
                time.sleep(0.02)
    assert stats.published == 12
    assert rec.written == 12 and rec.dropped == 0 and rec.undecodable == 3
    got = [(k, data) for k, _, data in RecordingReader(out)]
    assert [k for k, _ in got] == [keys.depth] * 12
    assert [d for _, d in got] == sent  # same bytes, same order
    # recorded with the messages' own (sensor) stamps
    stamps = [ns for k, ns, _ in RecordingReader(out) if k == keys.depth]
    assert stamps == [int(round((10.0 + i / 30) * 1e9)) for i in range(12)]
    assert decode(sent[0], DepthImage).depth.shape == (240, 320)


def test_replay_cli_publishes_to_a_listening_session(tmp_path: Path) -> None:
    """`octodiff replay FILE --rate 0 --connect ...` as its own process."""
    import subprocess
    import sys

    keys = RobotKeys("lab", "r2")
    src = tmp_path / "src.mcap"
    intr = Intrinsics.kinect_qvga()
    with RecordingWriter(src) as w:
        for i in range(5):
            m = DepthImage(stamp=float(i), frame_id="camera",
                           depth=np.full((240, 320), i, dtype=np.uint16), intrinsics=intr)
            w.write(keys.depth, m, i * 10**9)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    got: list[int] = []
    with zenoh.open(_peer(listen=endpoint)) as s:
        sub = s.declare_subscriber(keys.depth, lambda smp: got.append(
            int(decode(smp.payload.to_bytes(), DepthImage).depth[0, 0])))
        exe = Path(sys.executable).with_name("octodiff")
        r = subprocess.run([str(exe), "replay", str(src), "--rate", "0", "--mode", "peer",
                            "--connect", endpoint, "--wait-subscribers", "20"],
                           capture_output=True, text=True, timeout=60)
        deadline = time.monotonic() + 20
        while len(got) < 5 and time.monotonic() < deadline:
            time.sleep(0.02)
        sub.undeclare()
    assert r.returncode == 0, r.stderr
    assert '"published": 5' in r.stdout
    # a subscriber that joined before the replay sees every frame, in order
    assert got == [0, 1, 2, 3, 4], r.stderr[-2000:]
    bad = subprocess.run([str(exe), "replay", str(tmp_path / "nope.mcap")], capture_output=True,
                         text=True, timeout=60)
    assert bad.returncode == 2 and "no such recording" in bad.stderr
