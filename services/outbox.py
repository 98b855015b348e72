"""An outbox: messages for a peer that is away wait (bounded) until it is back.

Zenoh delivers to whoever is subscribed *now*: while the router restarts, or the planner
does, a robot's change reports would go nowhere. :class:`Outbox` watches the receiver's
liveliness token (``alive/<service>``, which every service declares and which vanishes
when its session is cut off). Every message is sent at once (live viewers see it); while
no token is present a copy also waits in a bounded queue (the oldest dropped first,
counted), and when a token appears again the service thread sends the waiting copies, in
order, before anything new. Receiving twice is harmless: the planner skips a robot's
messages that are not newer than the last one it took, so only what it missed counts.

The liveliness callback only flips a flag; :meth:`flush` runs in the service's thread
(a framework timer), so nothing blocks a Zenoh thread.
"""

from __future__ import annotations

import threading
from collections import deque
from collections.abc import Callable
from typing import Any

import zenoh

from octodiff.services.session import CallbackThreads

__all__ = ["Outbox"]


class Outbox:
    """Bounded store-and-forward towards the holders of ``alive_selector``'s tokens."""

    def __init__(self, session: zenoh.Session, alive_selector: str, capacity: int,
                 send: Callable[[str, bytes], None], callbacks: CallbackThreads) -> None:
        if capacity < 1:
            raise ValueError("outbox capacity must be at least 1")
        self.capacity = capacity
        self._send = send
        self._queue: deque[tuple[str, bytes]] = deque()
        self._lock = threading.Lock()
        self._present: set[str] = set()
        self.dropped = 0  # oldest messages given up because the outbox was full
        self.buffered = 0  # messages that had to wait
        self.delivered_late = 0
        self._sub: Any = callbacks.declare(session.liveliness().declare_subscriber,
                                           alive_selector, self._on_token, history=True)

    def _on_token(self, sample: zenoh.Sample) -> None:  # Zenoh thread: flag only
        k = str(sample.key_expr)
        with self._lock:
            if sample.kind == zenoh.SampleKind.PUT:
                self._present.add(k)
            else:
                self._present.discard(k)

    @property
    def reachable(self) -> bool:
        with self._lock:
            return bool(self._present)

    def __len__(self) -> int:
        with self._lock:
            return len(self._queue)

    def put(self, key: str, data: bytes) -> bool:
        """Send ``data`` now (live subscribers get it either way); while the receiver is away
        also keep a copy for it. What waited goes first, so the receiver sees the order
        they were made in. True if the receiver was there."""
        if self.reachable:
            self.flush()
        with self._lock:
            away = not self._present
            if away:
                if len(self._queue) >= self.capacity:
                    self._queue.popleft()
                    self.dropped += 1
                self._queue.append((key, data))
                self.buffered += 1
        self._send(key, data)
        return not away

    def flush(self) -> int:
        """Deliver what waits, oldest first, while the receiver is there (service thread)."""
        n = 0
        while True:
            with self._lock:
                if not self._present or not self._queue:
                    return n
                key, data = self._queue.popleft()
            self._send(key, data)
            n += 1
            with self._lock:
                self.delivered_late += 1

    def close(self) -> None:
        if self._sub is not None:
            self._sub.undeclare()
            self._sub = None
