"""`octodiff watch [--robot R] [--once | --duration S]`: a live terminal view of a fleet.

It shows, refreshed every ``--refresh`` s (rich ``Live``):

* the services: every liveliness token (``alive/*``) with the counters of its status reply
  (received, published, dropped, refused, handler errors, a few metrics);
* the changes: each robot's latest :class:`ChangeReports` (the complete list of its last
  clustering cycle), as they arrive on ``changes``;
* the World Model: its revision (``worldmodel/state`` at start, then every
  ``worldmodel/delta``) and the last updates (op, object id, revision);
* operator notifications on ``worldmodel/notify``, once a message type
  ``octodiff.Notification`` is registered (skipped until then).

Zenoh callbacks only queue the raw payloads; decoding and drawing happen on the main thread.
The World Model enters through two small adapters (:func:`wm_updates`,
:func:`wm_revision`), so a change of its messages is a one-line fix there.
"""

from __future__ import annotations

import importlib
import pkgutil
import queue
import signal
import sys
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import typer

if TYPE_CHECKING:
    from rich.console import Group

    from octodiff.common.change_messages import ChangeReports
    from octodiff.common.codec import Message
    from octodiff.common.worldmodel_messages import WorldModelDelta, WorldModelState
    from octodiff.services.base import ServiceStatus

__all__ = ["NOTIFICATION_SCHEMA", "WatchState", "WmUpdate", "notification_type", "watch",
           "wm_revision", "wm_updates"]

NOTIFICATION_SCHEMA = "octodiff.Notification"
#: Metrics worth a column (the first ones a service reports, in this order).
METRICS = ("cycles", "cells", "changes", "regions", "revision", "worldmodel_revision",
           "occupied_leaves", "cycle_ms")


# ---- World Model adapters: the only code that reads World Model messages -------------------


@dataclass(frozen=True)
class WmUpdate:
    op: str
    object_id: str
    revision: int


def wm_updates(delta: WorldModelDelta) -> list[WmUpdate]:
    """The updates of one ``worldmodel/delta`` message: the event's kind and object (an
    operator's edit: ``edit`` and its first node)."""
    return [WmUpdate(u.event.kind.value if u.event is not None else "edit",
                     (u.event.object_id if u.event is not None else None)
                     or (u.nodes[0].id if u.nodes else "-"), int(u.revision))
            for u in delta.updates]


def wm_revision(state: WorldModelState) -> int:
    """The revision of a ``worldmodel/state`` reply."""
    return int(state.revision)


def notification_type() -> type[Message] | None:
    """The registered ``octodiff.Notification`` message type, if any World Model module
    defines one yet."""
    import octodiff.common as pkg
    from octodiff.common.codec import message_types

    for m in pkgutil.iter_modules(pkg.__path__):
        if m.name.startswith("worldmodel"):
            try:
                importlib.import_module(f"octodiff.common.{m.name}")
            except Exception:  # a module being rewritten must not stop the view
                continue
    found: type[Message] | None = message_types().get(NOTIFICATION_SCHEMA)
    return found


def notification_text(msg: Any) -> str:
    """One line for an operator notification: its text field if it has one, else its
    fields."""
    for name in ("text", "message", "summary"):
        v = getattr(msg, name, None)
        if isinstance(v, str) and v:
            return v
    return " ".join(f"{k}={v}" for k, v in msg.model_dump(mode="json").items())[:200]


# ---- the view's state -----------------------------------------------------------------------


@dataclass
class _Changes:
    stamp: float
    cycle: int
    scans: int
    reports: ChangeReports
    arrived: float


@dataclass
class WatchState:
    """What the view shows, updated from decoded messages (one thread)."""

    fleet: str
    robot: str | None = None
    keep: int = 8
    alive: set[tuple[str, str]] = field(default_factory=set)
    status: dict[tuple[str, str], ServiceStatus] = field(default_factory=dict)
    changes: dict[str, _Changes] = field(default_factory=dict)
    wm_revision: int | None = None
    wm_log: deque[WmUpdate] = field(default_factory=deque)
    notes: deque[str] = field(default_factory=deque)
    errors: int = 0

    def on_alive(self, key: str, present: bool) -> None:
        from octodiff.common import keys as K

        try:
            p = K.parse_key(key)
        except K.KeyNameError:
            return
        if p.service is None:
            return
        scope = p.scope if p.scope is not None else K.WORLDMODEL
        if present:
            self.alive.add((scope, p.service))
        else:
            self.alive.discard((scope, p.service))
            self.status.pop((scope, p.service), None)

    def on_status(self, st: ServiceStatus) -> None:
        self.status[(st.scope, st.service)] = st

    def on_changes(self, key: str, msg: ChangeReports) -> None:
        from octodiff.common import keys as K

        robot = msg.source or K.parse_key(key).scope or "?"
        self.changes[robot] = _Changes(msg.stamp, msg.cycle, msg.scans, msg, time.time())

    def on_wm_delta(self, ups: list[WmUpdate]) -> None:
        for u in ups:
            self.wm_log.append(u)
            self.wm_revision = max(self.wm_revision or 0, u.revision)
        while len(self.wm_log) > self.keep:
            self.wm_log.popleft()

    def on_note(self, text: str) -> None:
        self.notes.append(text)
        while len(self.notes) > self.keep:
            self.notes.popleft()

    @property
    def robots(self) -> list[str]:
        from octodiff.common import keys as K

        names = {s for s, _ in self.alive} | set(self.changes) | {s for s, _ in self.status}
        return sorted(n for n in names if n != K.WORLDMODEL)

    def render(self) -> Group:
        from rich.console import Group
        from rich.table import Table
        from rich.text import Text

        now = time.time()
        head = Text.assemble(
            ("fleet ", "bold"), self.fleet,
            ("  robot ", "bold") if self.robot else "", self.robot or "",
            ("  robots ", "bold"), ", ".join(self.robots) or "none",
            ("  World Model revision ", "bold"),
            "-" if self.wm_revision is None else str(self.wm_revision))
        svc = Table(title="services", title_justify="left", expand=False)
        for col in ("robot", "service", "state", "up s", "recv", "pub", "drop", "bad",
                    "errors", "metrics"):
            svc.add_column(col, justify="left" if col in ("robot", "service", "state",
                                                          "metrics") else "right",
                           no_wrap=col != "metrics")
        for key in sorted(self.alive | set(self.status)):
            st = self.status.get(key)
            state = "alive, no status" if st is None else st.state
            if key not in self.alive:
                state += " (no token)"
            if st is None:
                svc.add_row(key[0], key[1], state, *([""] * 7))
                continue
            shown = [f"{m}={st.metrics[m]:.4g}" for m in METRICS if m in st.metrics][:4]
            svc.add_row(key[0], key[1], state, f"{st.uptime:.0f}", str(st.received),
                        str(st.published), str(st.dropped), str(st.decode_errors),
                        str(st.handler_errors), " ".join(shown))
        ch = Table(title="changes (each robot's last cycle)", title_justify="left")
        for col in ("robot", "cycle", "scans", "kind", "centre m", "volume L", "region",
                    "conf", "age s"):
            ch.add_column(col, justify="left" if col in ("robot", "kind", "region")
                          else "right", no_wrap=True)
        for robot in sorted(self.changes):
            c = self.changes[robot]
            age = f"{now - c.arrived:.0f}"
            if not c.reports.changes:
                ch.add_row(robot, str(c.cycle), str(c.scans), "none", "", "", "", "", age)
            for r in c.reports.changes[: self.keep]:
                colour = "red" if r.kind.value == "exceeding" else "cyan"
                ch.add_row(robot, str(c.cycle), str(c.scans), f"[{colour}]{r.kind.value}[/]",
                           ", ".join(f"{v:+.2f}" for v in r.center), f"{r.volume * 1e3:.1f}",
                           "" if r.region is None else str(r.region), f"{r.confidence:.2f}",
                           age)
            if len(c.reports.changes) > self.keep:
                ch.add_row(robot, "", "", f"... {len(c.reports.changes) - self.keep} more",
                           "", "", "", "", "")
        wm = Table(title="World Model updates", title_justify="left")
        for col in ("revision", "op", "object"):
            wm.add_column(col, justify="right" if col == "revision" else "left")
        for u in reversed(self.wm_log):
            wm.add_row(str(u.revision), u.op, u.object_id)
        parts: list[Any] = [head, svc, ch, wm]
        if self.notes:
            parts.append(Text("notifications: " + " | ".join(self.notes)))
        if self.errors:
            parts.append(Text(f"{self.errors} undecodable message(s) skipped", style="dim"))
        return Group(*parts)


# ---- the command ----------------------------------------------------------------------------


def watch(
    robot: Annotated[str | None, typer.Option("--robot", help="only this robot (and the "
                                              "World Model)")] = None,
    once: Annotated[bool, typer.Option("--once", help="collect for --discover s, print one "
                                       "view, exit")] = False,
    duration: Annotated[float | None, typer.Option("--duration", help="stop after this many "
                                                   "seconds (default: until Ctrl-C)", min=0)]
    = None,
    refresh: Annotated[float, typer.Option("--refresh", help="seconds between status "
                                           "queries and redraws", min=0.1)] = 1.0,
    fleet: Annotated[str | None, typer.Option("--fleet", help="fleet (env OCTODIFF_FLEET)")]
    = None,
    discover: Annotated[float, typer.Option("--discover", help="seconds to wait for the "
                                            "network before the first status query")] = 1.0,
    zenoh_config: Annotated[Path | None, typer.Option("--zenoh-config")] = None,
    mode: Annotated[str | None, typer.Option("--mode", help="peer, client or router")] = None,
    connect: Annotated[list[str] | None, typer.Option("--connect", help="Zenoh endpoint "
                                                      "(repeatable)")] = None,
    multicast: Annotated[bool | None, typer.Option("--multicast/--no-multicast")] = None,
) -> None:
    """A live view of a fleet's robots, services, changes and World Model updates."""
    import zenoh
    from rich.console import Console
    from rich.live import Live

    from octodiff.cli.service_cmd import _open, _replies
    from octodiff.common import keys as K
    from octodiff.common.change_messages import ChangeReports
    from octodiff.common.codec import DecodeError, decode
    from octodiff.common.worldmodel_messages import WorldModelDelta, WorldModelState
    from octodiff.services.base import ServiceStatus
    from octodiff.services.session import CallbackThreads, close

    if once and duration is not None:
        typer.echo("error: give --once or --duration, not both", err=True)
        raise typer.Exit(2)
    session, fleet_name = _open(fleet, zenoh_config, mode, connect, None, multicast, 0.0)
    try:
        wk = K.WorldModelKeys(fleet_name)
        alive_sel = K.alive_selector(fleet_name, robot)
        status_sel = (K.key(fleet_name, robot, "status") if robot is not None
                      else K.fleet_selector(fleet_name, "status"))
        changes_sel = (K.key(fleet_name, robot, "changes") if robot is not None
                       else K.fleet_selector(fleet_name, "changes"))
    except K.KeyNameError as e:
        close(session)
        typer.echo(f"error: {e}", err=True)
        raise typer.Exit(2) from None
    state = WatchState(fleet_name, robot)
    inbox: queue.SimpleQueue[tuple[str, str, bytes | bool]] = queue.SimpleQueue()
    threads = CallbackThreads()
    entities: list[Any] = []
    note_type = notification_type()

    def on_token(s: zenoh.Sample) -> None:  # Zenoh threads: queue only
        inbox.put(("alive", str(s.key_expr), s.kind == zenoh.SampleKind.PUT))

    def queue_as(tag: str) -> Any:
        def cb(s: zenoh.Sample) -> None:
            if s.kind == zenoh.SampleKind.PUT:
                inbox.put((tag, str(s.key_expr), s.payload.to_bytes()))
        return cb

    def drain() -> None:
        while True:
            try:
                tag, key, data = inbox.get_nowait()
            except queue.Empty:
                return
            try:
                if tag == "alive":
                    state.on_alive(key, bool(data))
                elif tag == "changes":
                    state.on_changes(key, decode(bytes(data), ChangeReports))
                elif tag == "delta":
                    state.on_wm_delta(wm_updates(decode(bytes(data), WorldModelDelta)))
                elif tag == "notify" and note_type is not None:
                    state.on_note(notification_text(decode(bytes(data), note_type)))
            except (DecodeError, K.KeyNameError):
                state.errors += 1

    def poll() -> None:
        for _key, data in _replies(session, status_sel, min(1.0, refresh)):
            try:
                state.on_status(decode(data, ServiceStatus))
            except DecodeError:
                state.errors += 1

    console = Console(width=None if sys.stdout.isatty() else 160)
    # Ctrl-C / SIGTERM end the view cleanly: a last drawing with what has arrived, then the
    # Zenoh entities go in order (an exception in the middle of a Zenoh call would not)
    stop = threading.Event()
    previous = {sig: signal.signal(sig, lambda *_: stop.set())
                for sig in (signal.SIGINT, signal.SIGTERM)
                if threading.current_thread() is threading.main_thread()}
    try:
        entities.append(threads.declare(session.liveliness().declare_subscriber, alive_sel,
                                        on_token, history=True))
        entities.append(threads.declare(session.declare_subscriber, changes_sel,
                                        queue_as("changes")))
        entities.append(threads.declare(session.declare_subscriber, wk.delta,
                                        queue_as("delta")))
        if note_type is not None:
            entities.append(threads.declare(session.declare_subscriber, wk.notify,
                                            queue_as("notify")))
        typer.echo(f"watching fleet {fleet_name}" + (f" robot {robot}" if robot else "")
                   + ("" if note_type is not None else
                      f" (no {NOTIFICATION_SCHEMA} type yet: notifications not shown)"),
                   err=True)
        for r in session.get(wk.state, timeout=min(2.0, max(0.5, discover))):
            if r.ok is not None:
                try:
                    rev = wm_revision(decode(r.ok.payload.to_bytes(), WorldModelState))
                    state.wm_revision = max(state.wm_revision or 0, rev)
                except DecodeError:
                    state.errors += 1
        stop.wait(discover)
        drain()
        poll()
        drain()
        if once:
            console.print(state.render())
            return
        end = None if duration is None else time.monotonic() + duration
        with Live(state.render(), console=console, auto_refresh=False) as live:
            while not stop.is_set() and (end is None or time.monotonic() < end):
                step = refresh if end is None else min(refresh, end - time.monotonic())
                stop.wait(max(0.0, step))
                drain()
                if not stop.is_set():
                    poll()
                    drain()
                live.update(state.render(), refresh=True)
    finally:
        for ent in entities:
            try:
                ent.undeclare()
            except Exception:
                pass
        threads.join(2.0)
        close(session)
        for sig, handler in previous.items():
            signal.signal(sig, handler)
