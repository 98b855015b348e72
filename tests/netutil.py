"""Small helpers for the tests that open real Zenoh sessions on loopback."""

from __future__ import annotations

import signal
import socket
import subprocess
import time
from collections.abc import Callable, Sequence
from functools import partial
from typing import Any

import zenoh

from octodiff.services.base import Service

#: How often ``wait_for`` asks again: short enough not to slow a test, long enough that a
#: predicate which queries Zenoh does not load a busy 2-core machine.
POLL_SECONDS = 0.05


def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def stop(proc: subprocess.Popen[bytes], timeout: float = 10.0) -> None:
    """SIGTERM ``proc`` if it still runs and wait ``timeout`` s for a clean exit; a process
    that does not exit by then is killed (its return code then tells the test so)."""
    if proc.poll() is not None:
        return
    proc.send_signal(signal.SIGTERM)
    try:
        proc.wait(timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(5)


def wait_for(pred: Callable[[], Any], timeout: float, what: str = "condition", *,
             procs: Sequence[subprocess.Popen[Any]] = ()) -> Any:
    """Call ``pred`` until it returns something truthy, and return that (typed Any: the
    type checker cannot drop the falsy part, None or False, from what ``pred`` returns).

    ``pred`` is tried once more after ``timeout`` s (a slow predicate still gets its last
    look) before an AssertionError says ``what`` was not met. A process in ``procs`` that has
    ended fails the wait at once, naming its command and return code, instead of letting the
    test sit out the timeout for a service that is gone.
    """
    if timeout <= 0:
        raise ValueError(f"wait_for timeout must be > 0 s, got {timeout!r}")
    deadline = time.monotonic() + timeout
    while True:
        v = pred()
        if v:
            return v
        for p in procs:
            assert p.poll() is None, f"{p.args!r} ended with {p.returncode}"
        if time.monotonic() > deadline:
            raise AssertionError(f"{what} not met within {timeout} s")
        time.sleep(POLL_SECONDS)


def alive(s: zenoh.Session, key: str) -> bool:
    """Whether ``s`` sees a liveliness token on ``key`` now."""
    return any(r.ok is not None for r in s.liveliness().get(key, timeout=0.5))


def wait_alive(s: zenoh.Session, *services: Service[Any, Any], timeout: float = 15.0) -> None:
    """Until ``s`` sees each service's liveliness token (declared after its subscribers, so
    those have reached ``s`` too)."""
    for svc in services:
        key = svc.keys.alive(svc.instance_name)
        wait_for(partial(alive, s, key), timeout, f"{key} alive")
