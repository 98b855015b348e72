"""`octodiff record` and `octodiff replay`: MCAP recordings to and from the live Zenoh bus."""

from __future__ import annotations

import json
import signal
import threading
import time
from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console

err = Console(stderr=True)

ZenohFile = Annotated[Path | None, typer.Option("--zenoh-config",
                                                help="Zenoh json5 config (deploy/zenoh/)")]
Connect = Annotated[list[str] | None, typer.Option("--connect",
                                                   help="endpoint to connect to, e.g. "
                                                        "tcp/127.0.0.1:7447 (repeatable)")]
Listen = Annotated[list[str] | None, typer.Option("--listen", help="endpoint to listen on")]
Mode = Annotated[str | None, typer.Option("--mode", help="peer, client or router")]


def _session(config: Path | None, connect: list[str] | None, listen: list[str] | None,
             mode: str | None):  # type: ignore[no-untyped-def]
    import zenoh

    from octodiff.services.session import ZenohConfigError, zenoh_config

    try:
        return zenoh.open(zenoh_config(config, mode=mode, connect=connect, listen=listen))  # type: ignore[arg-type]
    except (ZenohConfigError, zenoh.ZError) as e:
        err.print(f"[bold red]error:[/] {e}")
        raise typer.Exit(2) from None


def _stop_event() -> threading.Event:
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    return stop


def replay(
    path: Annotated[Path, typer.Argument(help="recording (.mcap)")],
    rate: Annotated[float, typer.Option(help="speed: 2.0 = twice real time, 0 = as fast as "
                                             "possible")] = 1.0,
    loop: Annotated[bool, typer.Option(help="start again at the end")] = False,
    selector: Annotated[str | None, typer.Option(help="only keys matching this selector")]
    = None,
    wait_subscribers: Annotated[float, typer.Option(help="wait up to this many seconds for a "
                                                         "subscriber before starting")] = 2.0,
    zenoh_config: ZenohFile = None, connect: Connect = None, listen: Listen = None,
    mode: Mode = None,
) -> None:
    """Publish a recording on its recorded keys, paced by the message stamps (simulated
    clock), so services downstream cannot tell it from a live camera."""
    from octodiff.sim_feeds.live import replay_to_zenoh

    if not path.is_file():
        err.print(f"[bold red]error:[/] {path}: no such recording")
        raise typer.Exit(2)
    stop = _stop_event()
    with _session(zenoh_config, connect, listen, mode) as s:
        try:
            stats = replay_to_zenoh(s, path, rate=rate, loop=loop, selector=selector,
                                    should_stop=stop.is_set,
                                    wait_for_subscribers=wait_subscribers)
        except ValueError as e:
            err.print(f"[bold red]error:[/] {e}")
            raise typer.Exit(2) from None
    typer.echo(json.dumps({"published": stats.published, "loops": stats.loops,
                           "max_late_s": round(stats.max_late, 4), "per_key": stats.per_key}))


def record(
    selectors: Annotated[list[str], typer.Argument(help="key selectors, e.g. "
                                                        "'octodiff/lab/robot1/**'")],
    output: Annotated[Path, typer.Option("-o", "--output", help="recording to write (.mcap)")],
    duration: Annotated[float | None, typer.Option(help="stop after this many seconds "
                                                        "(default: until Ctrl-C)")] = None,
    zenoh_config: ZenohFile = None, connect: Connect = None, listen: Listen = None,
    mode: Mode = None,
) -> None:
    """Record live Zenoh keys into an MCAP recording (the wire bytes, one channel per key)."""
    from octodiff.common.keys import KeyNameError, validate_selector
    from octodiff.sim_feeds.live import LiveRecorder

    try:
        for sel in selectors:
            validate_selector(sel)
    except KeyNameError as e:
        err.print(f"[bold red]error:[/] {e}")
        raise typer.Exit(2) from None
    stop = _stop_event()
    t_end = time.monotonic() + duration if duration else None
    with _session(zenoh_config, connect, listen, mode) as s:
        with LiveRecorder(s, output, selectors) as rec:
            while not stop.is_set() and (t_end is None or time.monotonic() < t_end):
                stop.wait(0.05)
    typer.echo(json.dumps({"output": str(output), "written": rec.written,
                           "dropped": rec.dropped, "undecodable": rec.undecodable}))
