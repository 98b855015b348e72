"""Recordings on the live bus: replay an MCAP recording onto Zenoh keys, and record Zenoh
keys into one. A replayed message is the recorded bytes, unchanged, on the recorded key with
the wire encoding, so downstream services cannot tell it from the live sensor."""

from __future__ import annotations

import queue
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import zenoh

from octodiff.common.codec import ZENOH_ENCODING, DecodeError, decode
from octodiff.services.session import CallbackThreads
from octodiff.sim_feeds.recording import RecordingReader, RecordingWriter, ReplayStats, replay


def replay_to_zenoh(
    session: zenoh.Session,
    path: str | Path,
    *,
    rate: float = 1.0,
    loop: bool = False,
    selector: str | None = None,
    should_stop: Callable[[], bool] | None = None,
    max_loops: int | None = None,
    wait_for_subscribers: float = 2.0,
) -> ReplayStats:
    """Publish a recording on its own keys, paced by the message stamps (`replay`).

    The publishers are declared first and the clock starts once some subscriber matches
    one of them (or after ``wait_for_subscribers`` seconds), so a consumer that is already
    running does not miss the first frames while Zenoh propagates its interest."""
    reader = RecordingReader(path)
    encoding = zenoh.Encoding(ZENOH_ENCODING)
    # BLOCK, not Zenoh's default DROP: a replay paces itself, and at --rate 0 dropping
    # would silently lose frames the consumer is meant to see.
    publishers = {
        k: session.declare_publisher(k, encoding=encoding,
                                     congestion_control=zenoh.CongestionControl.BLOCK)
        for k in reader.keys(selector)
    }
    deadline = time.monotonic() + wait_for_subscribers
    while time.monotonic() < deadline and not any(
        p.matching_status.matching for p in publishers.values()
    ):
        if should_stop is not None and should_stop():
            break
        time.sleep(0.01)

    def publish(key: str, data: bytes, _stamp_ns: int) -> None:
        publishers[key].put(data)

    try:
        return replay(reader, publish, rate, loop, selector=selector, should_stop=should_stop,
                      max_loops=max_loops)
    finally:
        for pub in publishers.values():
            pub.undeclare()


@dataclass
class LiveRecorder:
    """Subscribes to key selectors and writes every sample to an MCAP recording. The Zenoh
    callback only queues the sample (callbacks must not block); a writer thread decodes it,
    stamps it with the message's own ``stamp`` (sensor time; the receive time if it has
    none) and writes it. ``dropped`` counts samples lost to a full queue, ``undecodable``
    samples that are not wire messages (not recorded)."""

    session: zenoh.Session
    path: Path
    selectors: Sequence[str] = ("octodiff/**",)
    queue_size: int = 1024
    written: int = 0
    dropped: int = 0
    undecodable: int = 0
    _q: queue.Queue[tuple[str, bytes, int] | None] = field(init=False, repr=False)
    _thread: threading.Thread | None = field(default=None, init=False, repr=False)
    _subs: list[zenoh.Subscriber] = field(default_factory=list, init=False, repr=False)
    _cb: CallbackThreads = field(default_factory=CallbackThreads, init=False, repr=False)

    def __post_init__(self) -> None:
        self._q = queue.Queue(self.queue_size)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        try:
            self._q.put_nowait((str(sample.key_expr), sample.payload.to_bytes(),
                                time.time_ns()))
        except queue.Full:
            self.dropped += 1

    def _write_loop(self, writer: RecordingWriter) -> None:
        while (item := self._q.get()) is not None:
            key, data, recv_ns = item
            stamp_ns = recv_ns
            try:
                stamp = getattr(decode(data), "stamp", None)
            except DecodeError:
                self.undecodable += 1  # not a wire message: nothing a replay could use
                continue
            if isinstance(stamp, float):
                stamp_ns = int(round(stamp * 1e9))
            writer.write(key, data, stamp_ns, log_time_ns=recv_ns)
            self.written += 1

    def __enter__(self) -> LiveRecorder:
        writer = RecordingWriter(self.path)
        writer.__enter__()
        self._writer = writer
        self._thread = threading.Thread(target=self._write_loop, args=(writer,), daemon=True)
        self._thread.start()
        self._subs = [self._cb.declare(self.session.declare_subscriber, s, self._on_sample)
                      for s in self.selectors]
        return self

    def __exit__(self, *exc: object) -> None:
        for s in self._subs:
            s.undeclare()
        self._cb.join()  # Zenoh's callback threads end after undeclare: wait for them
        self._q.put(None)
        if self._thread is not None:
            self._thread.join()
        self._writer.__exit__(None, None, None)
