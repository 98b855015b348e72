"""Zenoh sessions for octodiff services: one config builder, one opener.

A service's Zenoh configuration is a json5 file (``deploy/zenoh/*.json5``: the same format
``zenohd -c`` reads) plus a few overrides that an operator sets per run (mode, listen and
connect endpoints, multicast scouting) and, for anything else, raw ``path -> value`` pairs
(``{"scouting/multicast/interface": "lo"}``). Without a file, Zenoh's defaults apply: a peer
that finds other peers by multicast scouting, which is the embedded one-laptop setup.

    cfg = zenoh_config("deploy/zenoh/robot.json5", connect=["tcp/10.0.0.2:7447"])
    with open_session(settings) as session: ...
"""

from __future__ import annotations

import json
import re
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any, Literal, Protocol, TypeVar

import zenoh

__all__ = [
    "CallbackThreads",
    "ZenohConfigError",
    "ZenohMode",
    "ZenohOptions",
    "close",
    "open_session",
    "undeclare",
    "zenoh_config",
]

ZenohMode = Literal["peer", "client", "router"]
_MODES = ("peer", "client", "router")


class ZenohConfigError(ValueError):
    """A Zenoh configuration that cannot be built (unreadable file, bad mode or endpoint)."""


class ZenohOptions(Protocol):
    """What :func:`open_session` reads from a settings object (``ServiceSettings`` has it)."""

    @property
    def zenoh_config(self) -> Path | None: ...

    @property
    def zenoh_mode(self) -> ZenohMode | None: ...

    @property
    def connect(self) -> Sequence[str]: ...

    @property
    def listen(self) -> Sequence[str]: ...

    @property
    def multicast_scouting(self) -> bool | None: ...

    @property
    def zenoh_overrides(self) -> Mapping[str, Any]: ...


def _zmsg(e: Exception) -> str:
    """The human part of a ZError (they carry Rust source locations and debug structs)."""
    s = str(e)
    m = re.search(r'msg: "(.*?)"(, location|\s*\})', s)
    if m:
        s = m.group(1)
    return s.split(" at /")[0].strip()


def _insert(cfg: zenoh.Config, path: str, value: Any) -> None:
    try:
        cfg.insert_json5(path, json.dumps(value))
    except zenoh.ZError as e:
        raise ZenohConfigError(f"zenoh config {path} = {json.dumps(value)}: {_zmsg(e)}") from None


def zenoh_config(
    config_file: str | Path | None = None,
    *,
    mode: ZenohMode | None = None,
    listen: Sequence[str] | None = None,
    connect: Sequence[str] | None = None,
    multicast_scouting: bool | None = None,
    overrides: Mapping[str, Any] | None = None,
) -> zenoh.Config:
    """A ``zenoh.Config``: ``config_file`` (json5; ``None``: Zenoh's defaults) with overrides.

    ``mode``: ``peer``, ``client`` or ``router``. ``listen`` / ``connect``: endpoints
    (``tcp/127.0.0.1:7447``) that *replace* the file's lists; ``None`` or empty leaves them
    as they are. ``multicast_scouting``: turn multicast discovery on or off. ``overrides``:
    any other ``"a/b/c": value`` pairs (values as JSON). Raises :class:`ZenohConfigError`."""
    if config_file is not None:
        p = Path(config_file)
        if not p.is_file():
            raise ZenohConfigError(f"zenoh config file {str(p)!r} not found")
        try:
            cfg = zenoh.Config.from_file(str(p))
        except zenoh.ZError as e:
            raise ZenohConfigError(f"zenoh config file {str(p)!r}: {_zmsg(e)}") from None
    else:
        cfg = zenoh.Config()
    if mode is not None:
        if mode not in _MODES:
            raise ZenohConfigError(f"zenoh mode {mode!r}: expected one of {', '.join(_MODES)}")
        _insert(cfg, "mode", mode)
    if listen:
        _insert(cfg, "listen/endpoints", list(listen))
    if connect:
        _insert(cfg, "connect/endpoints", list(connect))
    if multicast_scouting is not None:
        _insert(cfg, "scouting/multicast/enabled", bool(multicast_scouting))
    for path, value in (overrides or {}).items():
        _insert(cfg, path, value)
    return cfg


def config_from(options: ZenohOptions) -> zenoh.Config:
    """The ``zenoh.Config`` that ``options`` (a ``ServiceSettings``) describe."""
    return zenoh_config(
        options.zenoh_config,
        mode=options.zenoh_mode,
        listen=options.listen,
        connect=options.connect,
        multicast_scouting=options.multicast_scouting,
        overrides=options.zenoh_overrides,
    )


def open_session(options: ZenohOptions) -> zenoh.Session:
    """Open a Zenoh session as ``options`` (a ``ServiceSettings``) say. Close it (or use it
    as a context manager) after undeclaring what was declared on it. Raises
    :class:`ZenohConfigError` for a bad configuration, ``zenoh.ZError`` if it cannot open
    (a client that cannot reach its router with a finite ``connect/timeout_ms``)."""
    return zenoh.open(config_from(options))


def undeclare(entity: Any) -> None:
    """``entity.undeclare()`` (a subscriber, queryable, publisher, token, listener)."""
    entity.undeclare()


def close(session: Any) -> None:
    """``session.close()`` (the Zenoh stubs leave these untyped; these wrappers keep
    ``mypy --strict`` quiet about it)."""
    session.close()


T = TypeVar("T")
_DECLARE_LOCK = threading.Lock()


class CallbackThreads:
    """The Python threads Zenoh runs callbacks on, so a clean stop can wait for them.

    zenoh-python runs each Python callback (subscriber, queryable, listener) on a Python
    thread of its own (named ``...(pyo3-closure)``) that ends a moment *after* the entity is
    undeclared. If the interpreter finalises while one is still ending, the process aborts
    (``FATAL: exception not rethrown``, SIGABRT: measured here, about one exit in ten when the
    session lived in a worker thread). :meth:`declare` records the threads a declaration
    starts; :meth:`join` waits for them after the undeclares."""

    def __init__(self) -> None:
        self._threads: list[threading.Thread] = []

    def declare(self, fn: Callable[..., T], *args: Any, **kwargs: Any) -> T:
        """``fn(*args, **kwargs)`` (a ``declare_*`` call), remembering the callback threads
        it started (declarations in this process are serialised so none is mistaken)."""
        with _DECLARE_LOCK:
            before = {id(t) for t in threading.enumerate()}
            out = fn(*args, **kwargs)
            self._threads += [t for t in threading.enumerate()
                              if id(t) not in before and "pyo3-closure" in t.name]
        return out

    def join(self, timeout: float = 2.0) -> bool:
        """Wait (at most ``timeout`` s in all) for the recorded threads; True if all ended."""
        deadline = time.monotonic() + timeout
        me = threading.current_thread()
        for t in self._threads:
            if t is not me:
                t.join(max(0.0, deadline - time.monotonic()))
        self._threads = [t for t in self._threads if t.is_alive()]
        return not self._threads
