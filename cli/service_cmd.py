"""`octodiff run | up | router | status | param`: running services and talking to them.

    octodiff run SERVICE [--config FILE] [--fleet F] [--robot R] [--zenoh-config FILE]
                 [--mode peer|client|router] [--connect EP]... [--listen EP]...
                 [--multicast/--no-multicast] [--set KEY=VALUE]... [--param NAME=VALUE]...
    octodiff up PROFILE            # deploy/profiles/PROFILE.yaml or a path
    octodiff router [--config deploy/zenoh/router.json5] [--listen tcp/127.0.0.1:7447]
    octodiff status [--fleet F] [--robot R] [--format json|table]
    octodiff param set SCOPE SERVICE NAME=VALUE ...    # SCOPE: a robot or `worldmodel`
    octodiff param get SCOPE [SERVICE] [--format json|table]

`run`, `up` and `router` run until SIGINT/SIGTERM and exit 0 on a clean stop. `status`,
`param` open a short-lived Zenoh session with the same Zenoh options as `run` (default:
Zenoh's, a peer with multicast scouting; `--connect tcp/HOST:7447` to go through a router),
wait `--discover` seconds for the network, ask, print. `param set` values are JSON when they
parse as JSON (`0.2`, `true`, `[1,2]`, `'"text"'`), else text. Exit status: 0 done, 1 no
answer / rejected, 2 bad input.
"""

from __future__ import annotations

import getpass
import json
import socket
import sys
import time
import uuid
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import typer

if TYPE_CHECKING:
    import zenoh

    from octodiff.services.base import ParamState, ServiceStatus

param_app = typer.Typer(help="Read and change live parameters of running services.",
                        no_args_is_help=True)

_Fleet = Annotated[str | None, typer.Option("--fleet", help="fleet name (env OCTODIFF_FLEET)")]
_ZConfig = Annotated[Path | None, typer.Option("--zenoh-config", help="Zenoh json5 config")]
_Mode = Annotated[str | None, typer.Option("--mode", help="Zenoh mode: peer, client, router")]
_Connect = Annotated[list[str] | None, typer.Option("--connect", help="endpoint to connect to "
                                                    "(repeatable), e.g. tcp/127.0.0.1:7447")]
_Listen = Annotated[list[str] | None, typer.Option("--listen", help="endpoint to listen on "
                                                   "(repeatable)")]
_Multicast = Annotated[bool | None, typer.Option("--multicast/--no-multicast",
                                                 help="multicast scouting on/off")]
_Format = Annotated[str, typer.Option("--format", help="json or table")]
_Timeout = Annotated[float, typer.Option("--timeout", help="seconds to wait for answers")]
_Discover = Annotated[float, typer.Option("--discover", help="seconds to wait for the "
                                          "network after opening the session")]


def _fail(msg: str, code: int = 2) -> typer.Exit:
    typer.echo("error: " + " ".join(str(msg).split()), err=True)
    return typer.Exit(code)


def _close(session: Any) -> None:
    session.close()


def _mode(mode: str | None) -> Any:
    if mode is not None and mode not in ("peer", "client", "router"):
        raise _fail(f"--mode {mode!r}: expected peer, client or router")
    return mode


# --------------------------------------------------------------------------------------------
# run / up / router
# --------------------------------------------------------------------------------------------


def run(
    service: Annotated[str, typer.Argument(help="service name (e.g. echo)")],
    config: Annotated[Path | None, typer.Option("--config", help="settings file YAML/JSON")]
    = None,
    fleet: _Fleet = None,
    robot: Annotated[str | None, typer.Option("--robot", help="robot (omit: worldmodel)")]
    = None,
    name: Annotated[str | None, typer.Option("--name", help="instance name in the keys")]
    = None,
    zenoh_config: _ZConfig = None,
    mode: _Mode = None,
    connect: _Connect = None,
    listen: _Listen = None,
    multicast: _Multicast = None,
    set_: Annotated[list[str] | None, typer.Option("--set", help="any setting KEY=VALUE "
                                                   "(repeatable)")] = None,
    param: Annotated[list[str] | None, typer.Option("--param", help="initial live parameter "
                                                    "NAME=VALUE (repeatable)")] = None,
    log_level: Annotated[str, typer.Option("--log-level")] = "INFO",
) -> None:
    """Run one service in this process until SIGINT/SIGTERM."""
    from octodiff.common.keys import KeyNameError
    from octodiff.services import runner as R

    R._setup_logging(log_level)
    try:
        svc = R.make_service(service, config, R.cli_overrides(
            fleet=fleet, robot=robot, name=name, zenoh_config=zenoh_config, mode=_mode(mode),
            connect=connect or (), listen=listen or (), multicast=multicast,
            sets=set_ or (), params=param or ()))
    except KeyError as e:
        raise _fail(e.args[0] if e.args else str(e)) from None
    except (ValueError, TypeError, KeyNameError) as e:
        raise _fail(str(e)) from None
    raise typer.Exit(R.run_service(svc))


def up(
    profile: Annotated[str, typer.Argument(help="profile name in deploy/profiles (laptop, "
                                           "robot, server) or a YAML file")],
    threads: Annotated[bool | None, typer.Option(
        "--threads/--processes", help="all services in this process, or one process each "
        "(default: the profile's `threads`)")] = None,
    log_level: Annotated[str, typer.Option("--log-level")] = "INFO",
) -> None:
    """Start the router and services a profile names; restart crashed ones; stop all on
    SIGINT/SIGTERM."""
    from octodiff.services import runner as R

    R._setup_logging(log_level)
    try:
        prof = R.load_profile(profile)
    except (FileNotFoundError, ValueError, KeyError) as e:
        raise _fail(e.args[0] if isinstance(e, KeyError) and e.args else str(e)) from None
    if threads is not None:
        prof = prof.model_copy(update={"threads": threads})
    names = ", ".join(s.label for s in prof.services) or "no services"
    typer.echo(f"profile {prof.path}: {names}" + (" + router" if prof.router else "")
               + (" (threads)" if prof.threads else ""), err=True)
    raise typer.Exit(R.run_profile(prof, report=lambda line: typer.echo(line, err=True)))


def router(
    config: Annotated[Path | None, typer.Option(
        "--config", help="router json5 config (default deploy/zenoh/router.json5)")] = None,
    listen: _Listen = None,
) -> None:
    """A Zenoh router (a session in router mode) until SIGINT/SIGTERM, printing the nodes
    that connect."""
    from octodiff.services import runner as R
    from octodiff.services.session import ZenohConfigError

    try:
        code = R.run_router(config, listen=listen or ())
    except ZenohConfigError as e:
        raise _fail(str(e)) from None
    raise typer.Exit(code)


# --------------------------------------------------------------------------------------------
# Client tools
# --------------------------------------------------------------------------------------------


def _open(fleet: str | None, zenoh_config: Path | None, mode: str | None,
          connect: list[str] | None, listen: list[str] | None, multicast: bool | None,
          discover: float) -> tuple[zenoh.Session, str]:
    from octodiff.common.keys import KeyNameError
    from octodiff.services.base import ServiceSettings
    from octodiff.services.runner import cli_overrides
    from octodiff.services.session import ZenohConfigError, open_session

    try:
        st = ServiceSettings.load(None, **cli_overrides(
            fleet=fleet, zenoh_config=zenoh_config, mode=_mode(mode), connect=connect or (),
            listen=listen or (), multicast=multicast))
        session = open_session(st)
    except (ValueError, KeyNameError, ZenohConfigError) as e:
        raise _fail(str(e)) from None
    except Exception as e:  # zenoh.ZError: cannot open (no router reachable)
        raise _fail(f"cannot open a Zenoh session: {e}", 1) from None
    if discover > 0:
        time.sleep(discover)
    return session, st.fleet


def _replies(session: zenoh.Session, selector: str, timeout: float) -> list[tuple[str, bytes]]:
    import zenoh

    out = []
    for r in session.get(selector, timeout=timeout,
                         consolidation=zenoh.ConsolidationMode.NONE):
        if r.ok is not None:
            out.append((str(r.ok.key_expr), r.ok.payload.to_bytes()))
    return out


def status(
    fleet: _Fleet = None,
    robot: Annotated[str | None, typer.Option("--robot", help="one robot (or worldmodel)")]
    = None,
    format: _Format = "table",
    timeout: _Timeout = 2.0,
    discover: _Discover = 0.5,
    zenoh_config: _ZConfig = None,
    mode: _Mode = None,
    connect: _Connect = None,
    listen: _Listen = None,
    multicast: _Multicast = None,
) -> None:
    """List the live services of a fleet (liveliness tokens) with their status counters."""
    from octodiff.common import keys as K
    from octodiff.common.codec import DecodeError, decode
    from octodiff.services.base import ServiceStatus

    if format not in ("json", "table"):
        raise _fail(f"--format {format!r}: expected json or table")
    session, fleet_name = _open(fleet, zenoh_config, mode, connect, listen, multicast,
                                discover)
    try:
        try:
            alive_sel = K.alive_selector(fleet_name, robot)
            status_sel = (K.key(fleet_name, robot, "status") if robot is not None
                          else K.fleet_selector(fleet_name, "status"))
        except K.KeyNameError as e:
            raise _fail(str(e)) from None
        alive: set[tuple[str, str]] = set()
        for r in session.liveliness().get(alive_sel, timeout=timeout):
            if r.ok is None:
                continue
            try:
                p = K.parse_key(str(r.ok.key_expr))
            except K.KeyNameError:
                continue
            if p.service is not None:
                alive.add((p.scope, p.service))
        statuses: list[ServiceStatus] = []
        for _key, data in _replies(session, status_sel, timeout):
            try:
                statuses.append(decode(data, ServiceStatus))
            except DecodeError as e:
                typer.echo(f"warning: undecodable status on {_key}: {e}", err=True)
    finally:
        _close(session)
    rows: list[dict[str, Any]] = []
    seen: set[tuple[str, str]] = set()
    for st in sorted(statuses, key=lambda s: (s.scope, s.service, s.instance)):
        d = st.model_dump(mode="json")
        d["alive"] = (st.scope, st.service) in alive
        rows.append(d)
        seen.add((st.scope, st.service))
    for scope, svc in sorted(alive - seen):
        rows.append({"fleet": fleet_name, "scope": scope, "service": svc, "alive": True,
                     "state": "no status reply"})
    if format == "json":
        typer.echo(json.dumps({"fleet": fleet_name, "services": rows}))
        return
    from rich.console import Console
    from rich.table import Table

    t = Table(title=f"fleet {fleet_name}: {len(rows)} service(s)")
    for col in ("scope", "service", "state", "pid", "up s", "recv", "pub", "drop", "bad",
                "errors", "rev"):
        t.add_column(col, justify="left" if col in ("scope", "service", "state") else "right",
                     no_wrap=True)
    for d in rows:
        if "received" not in d:
            t.add_row(d["scope"], d["service"], d["state"], *([""] * 8))
            continue
        t.add_row(d["scope"], d["service"], d["state"], str(d["pid"]), f"{d['uptime']:.0f}",
                  str(d["received"]), str(d["published"]), str(d["dropped"]),
                  str(d["decode_errors"]), str(d["handler_errors"]),
                  str(d["param_revision"]))
    Console(width=None if sys.stdout.isatty() else 160).print(t)
    typer.echo("recv/pub: messages in/out; drop: evicted from a full queue; bad: refused "
               "(oversize, undecodable); errors: handler exceptions; rev: params revision",
               err=True)


def _param_states(session: zenoh.Session, selector: str, timeout: float
                  ) -> list[ParamState]:
    from octodiff.common.codec import DecodeError, decode
    from octodiff.services.base import ParamState

    out = []
    for _key, data in _replies(session, selector, timeout):
        try:
            out.append(decode(data, ParamState))
        except DecodeError:
            continue
    return out


def _who() -> str:
    """user@host for a ParamUpdate's ``source`` (the host alone where there is no user name,
    e.g. a container without a passwd entry)."""
    try:
        return f"{getpass.getuser()}@{socket.gethostname()}"
    except Exception:
        return socket.gethostname()


def _put_params(session: zenoh.Session, key: str, values: dict[str, Any], source: str,
                timeout: float, settled: Callable[[list[ParamState], str], bool]
                ) -> tuple[str, list[ParamState]]:
    """Put a ParamUpdate of ``values`` on ``key``, then ask for the services' ParamStates
    until ``settled(states, request_id)`` or ``timeout`` s; the request id and the last
    states (empty: no service answered)."""
    import zenoh

    from octodiff.common.codec import ZENOH_ENCODING, encode
    from octodiff.services.base import ParamUpdate

    rid = uuid.uuid4().hex
    upd = ParamUpdate(values=values, request_id=rid, source=source)
    session.put(key, encode(upd), encoding=zenoh.Encoding(ZENOH_ENCODING))
    deadline = time.monotonic() + timeout
    states: list[ParamState] = []
    while time.monotonic() < deadline:
        states = _param_states(session, key, max(0.1, deadline - time.monotonic()))
        if settled(states, rid):
            break
        time.sleep(0.1)
    return rid, states


@param_app.command("set")
def param_set(
    scope: Annotated[str, typer.Argument(help="robot name, or worldmodel")],
    service: Annotated[str, typer.Argument(help="service (instance) name")],
    assignments: Annotated[list[str], typer.Argument(help="NAME=VALUE ...")],
    fleet: _Fleet = None,
    timeout: _Timeout = 3.0,
    discover: _Discover = 0.5,
    zenoh_config: _ZConfig = None,
    mode: _Mode = None,
    connect: _Connect = None,
    listen: _Listen = None,
    multicast: _Multicast = None,
) -> None:
    """Change live parameters (all or nothing) and wait for the service to confirm."""
    from octodiff.common import keys as K
    from octodiff.services.runner import parse_assignments

    try:
        values = parse_assignments(assignments, "parameter")
    except ValueError as e:
        raise _fail(str(e)) from None
    session, fleet_name = _open(fleet, zenoh_config, mode, connect, listen, multicast,
                                discover)
    try:
        try:
            key = K.key(fleet_name, scope, "params", service)
        except K.KeyNameError as e:
            raise _fail(str(e)) from None
        # every service that answers on the key (a scope may run several) must confirm
        rid, states = _put_params(session, key, values, _who(), timeout,
                                  lambda got, r: bool(got) and all(
                                      s.last_request_id == r for s in got))
    finally:
        _close(session)
    if not states:
        raise _fail(f"no service answers on {key}", 1)
    done = [s for s in states if s.last_request_id == rid]
    if not done:
        raise _fail(f"{service} on {scope} did not confirm the update within {timeout} s", 1)
    bad = [s for s in done if not s.last_ok]
    for s in done:
        if s.last_ok:
            typer.echo(json.dumps({"service": s.service, "scope": s.scope, "ok": True,
                                   "revision": s.revision, "values": s.values}))
        else:
            typer.echo(json.dumps({"service": s.service, "scope": s.scope, "ok": False,
                                   "error": s.last_error, "values": s.values}))
    if bad:
        raise _fail(f"rejected: {bad[0].last_error} (old values kept)", 1)


@param_app.command("get")
def param_get(
    scope: Annotated[str, typer.Argument(help="robot name, or worldmodel")],
    service: Annotated[str | None, typer.Argument(help="service name (default: all)")] = None,
    fleet: _Fleet = None,
    format: _Format = "json",
    timeout: _Timeout = 2.0,
    discover: _Discover = 0.5,
    zenoh_config: _ZConfig = None,
    mode: _Mode = None,
    connect: _Connect = None,
    listen: _Listen = None,
    multicast: _Multicast = None,
) -> None:
    """Print the current live parameters of one service (or of all in a scope)."""
    from octodiff.common import keys as K

    if format not in ("json", "table"):
        raise _fail(f"--format {format!r}: expected json or table")
    session, fleet_name = _open(fleet, zenoh_config, mode, connect, listen, multicast,
                                discover)
    try:
        try:
            sel = K.key(fleet_name, scope, "params", service if service is not None else "x")
            if service is None:
                sel = sel.rsplit("/", 1)[0] + "/*"
        except K.KeyNameError as e:
            raise _fail(str(e)) from None
        states = _param_states(session, sel, timeout)
    finally:
        _close(session)
    if not states:
        raise _fail(f"no service answers on {sel}", 1)
    states.sort(key=lambda s: s.service)
    if format == "json":
        for s in states:
            typer.echo(json.dumps({"service": s.service, "scope": s.scope,
                                   "revision": s.revision, "values": s.values}))
        return
    from rich.console import Console
    from rich.table import Table

    t = Table(title=f"{fleet_name}/{scope} live parameters")
    for col in ("service", "name", "value"):
        t.add_column(col)
    for s in states:
        for k, v in s.values.items():
            t.add_row(s.service, k, json.dumps(v))
    Console(width=None if sys.stdout.isatty() else 160).print(t)


def register(app: typer.Typer) -> None:
    """Add these commands to the `octodiff` app."""
    app.command("run", short_help="Run one service until SIGINT/SIGTERM.")(run)
    app.command("up", short_help="Start the router and services of a profile; supervise "
                "them.")(up)
    app.command("router", short_help="A Zenoh router (a router-mode session).")(router)
    app.command("status", short_help="Live services of a fleet and their counters.")(status)
    app.add_typer(param_app, name="param")


if __name__ == "__main__":  # pragma: no cover
    _app = typer.Typer()
    register(_app)
    sys.exit(_app())
