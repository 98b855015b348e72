"""Running services: one in this process, several in threads, or a supervised profile.

* :func:`run_service` -- one service in this process until SIGINT/SIGTERM (exit code 0 on a
  clean stop). ``python -m octodiff.services.runner NAME --config FILE`` and ``octodiff run``
  use it.
* :func:`run_many` -- several services in threads of one process sharing one Zenoh session.
* :func:`run_router` -- a Zenoh session in router mode (what ``zenohd`` does for octodiff),
  reporting the nodes that connect. ``python -m octodiff.services.runner router``.
* :class:`Supervisor` -- ``octodiff up PROFILE``: the router and services a profile names, each
  as its own process (``python -m octodiff.services.runner NAME --config <generated file>``),
  restarted with exponential backoff when one ends unasked, all stopped on SIGINT/SIGTERM.

Profiles (``deploy/profiles/*.yaml``)::

    fleet: site1
    robot: r1                      # default robot of the services (omit: worldmodel scope)
    zenoh_config: ../zenoh/robot.json5   # relative to the profile file
    connect: [tcp/10.0.0.2:7447]   # any ServiceSettings field applies to every service
    router:                        # optional: run a router process too
      config: ../zenoh/router.json5
      listen: [tcp/0.0.0.0:7447]
    threads: false                 # true: all services in one process (run_many)
    restart: {policy: on-failure, initial_backoff: 0.5, max_backoff: 30, stable_after: 10}
    services:
      - echo                       # a name, or
      - name: echo                 # a name with its own settings (these win)
        settings: {name: echo2, input: echo/in2, params: {prefix: "> "}}
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import queue
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from types import FrameType
from typing import Any, Literal, cast

import yaml
import zenoh
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from octodiff.common import keys as K
from octodiff.services.base import (
    RESERVED_NAMES,
    Service,
    ServiceSettings,
    ServiceThread,
    service_class,
)
from octodiff.services.session import (
    CallbackThreads,
    ZenohMode,
    close,
    open_session,
    undeclare,
    zenoh_config,
)

__all__ = [
    "Profile",
    "RestartPolicy",
    "RouterSpec",
    "ServiceSpec",
    "Supervisor",
    "find_profile",
    "load_profile",
    "main",
    "make_service",
    "run_many",
    "run_router",
    "run_service",
]

log = logging.getLogger("octodiff.runner")
REPO = Path(__file__).resolve().parents[1]
PROFILES_DIR = REPO / "deploy" / "profiles"
ROUTER_CONFIG = REPO / "deploy" / "zenoh" / "router.json5"
STOP_GRACE_S = 10.0


# --------------------------------------------------------------------------------------------
# Signals
# --------------------------------------------------------------------------------------------


@contextmanager
def stop_on_signals(stop: threading.Event) -> Iterator[threading.Event]:
    """Set ``stop`` on SIGINT / SIGTERM while inside (main thread only; elsewhere a no-op).
    A second signal while stopping exits at once (code 130 / 143)."""
    if threading.current_thread() is not threading.main_thread():
        yield stop
        return

    def handler(signum: int, frame: FrameType | None) -> None:
        if stop.is_set():
            os._exit(128 + signum)
        log.info("%s: stopping", signal.Signals(signum).name)
        stop.set()

    old = {s: signal.signal(s, handler) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield stop
    finally:
        for s, h in old.items():
            signal.signal(s, h)


def _watch_parent(stop: threading.Event) -> None:
    """Set ``stop`` when the parent process goes away (supervised children)."""
    parent = os.getppid()

    def watch() -> None:
        while not stop.wait(0.5):
            if os.getppid() != parent:
                log.warning("parent process %d is gone: stopping", parent)
                stop.set()

    threading.Thread(target=watch, daemon=True, name="parent-watch").start()


# --------------------------------------------------------------------------------------------
# One service, many services
# --------------------------------------------------------------------------------------------


def make_service(name: str, config_file: str | Path | None = None,
                 overrides: Mapping[str, Any] | None = None, *,
                 session: zenoh.Session | None = None) -> Service[Any, Any]:
    """An instance of service ``name`` with settings from ``config_file``, the environment
    and ``overrides`` (see :meth:`ServiceSettings.load`)."""
    cls = service_class(name)
    settings = cls.Settings.load(config_file, **dict(overrides or {}))
    return cls(settings, session=session)


def run_service(service: Service[Any, Any], *, stop: threading.Event | None = None,
                grace: float = STOP_GRACE_S) -> int:
    """Run ``service`` until ``stop`` is set or SIGINT/SIGTERM arrives; 0 on a clean stop, 1
    if the service failed. The service runs in a worker thread so a signal is seen even
    while Zenoh is blocked (a client waiting for its router); if it does not end within
    ``grace`` seconds of the stop, the process exits hard (``os._exit(1)``)."""
    stop = stop if stop is not None else threading.Event()
    t = ServiceThread(service, stop)
    with stop_on_signals(stop):
        t.thread.start()
        while t.thread.is_alive() and not stop.wait(0.2):
            pass
        t.thread.join(grace)
    if t.thread.is_alive():
        log.error("%s did not stop within %.0f s: exiting", service.instance_name, grace)
        logging.shutdown()
        os._exit(1)
    if t.error is not None:
        return 1
    return 0


def run_many(services: Sequence[Service[Any, Any]] | Sequence[str], *,
             settings: ServiceSettings | None = None,
             stop: threading.Event | None = None,
             session: zenoh.Session | None = None) -> int:
    """Run several services in threads of this process until ``stop`` / a signal. They
    share one Zenoh session: ``session``, or one opened from ``settings`` (default: the
    first service's settings) and closed at the end. Names are made with default settings
    plus the environment. If one service fails, the others are stopped too; returns 0 if
    all stopped cleanly, else 1."""
    stop = stop if stop is not None else threading.Event()
    with stop_on_signals(stop):
        own = session is None
        if own:
            if settings is None:
                first = services[0] if services else None
                if isinstance(first, str):
                    settings = service_class(first).Settings.load()
                elif first is not None:
                    settings = first.settings
                else:
                    settings = ServiceSettings.load()
            session = open_session(settings)
        try:
            svcs = [make_service(s, session=session) if isinstance(s, str) else s
                    for s in services]
            for s in svcs:
                if s._shared_session is None:
                    s._shared_session = s._session = session
            threads = [ServiceThread(s, threading.Event()) for s in svcs]
            for t in threads:
                t.thread.start()
            failed = False
            while not stop.is_set():
                if any(not t.thread.is_alive() for t in threads):
                    failed = True
                    log.error("a service ended: stopping the others")
                    break
                stop.wait(0.2)
            for t in threads:
                t.stop_event.set()
            for t in threads:
                t.thread.join(STOP_GRACE_S)
            failed = failed or any(t.error is not None or t.thread.is_alive() for t in threads)
            return 1 if failed else 0
        finally:
            if own and session is not None:
                close(session)


# --------------------------------------------------------------------------------------------
# The router
# --------------------------------------------------------------------------------------------


def run_router(config_file: str | Path | None = None, *, listen: Sequence[str] = (),
               stop: threading.Event | None = None,
               report: Callable[[str], None] | None = None) -> int:
    """A Zenoh router (a session in router mode) until ``stop`` / a signal, reporting the
    nodes that connect and disconnect (``report``: default prints). ``config_file``: a json5
    router config (default ``deploy/zenoh/router.json5`` when present)."""
    stop = stop if stop is not None else threading.Event()
    say = report or (lambda line: print(line, flush=True))
    if config_file is None and ROUTER_CONFIG.is_file():
        config_file = ROUTER_CONFIG
    cfg = zenoh_config(config_file, mode="router", listen=listen)
    events: queue.SimpleQueue[tuple[bool, str, str]] = queue.SimpleQueue()

    def on_event(ev: Any) -> None:  # Zenoh thread: hand over, never print here
        events.put((ev.kind == zenoh.SampleKind.PUT, str(ev.transport.zid),
                    str(ev.transport.whatami).lower()))

    cb = CallbackThreads()
    with stop_on_signals(stop):
        session = zenoh.open(cfg)
        try:
            endpoints = cfg.get_json("listen/endpoints")
            say(f"router {session.zid()} listening on {endpoints}")
            listener = cb.declare(session.info.declare_transport_events_listener, on_event,
                                  history=True)
            peers: dict[str, str] = {}
            try:
                while not stop.is_set():
                    try:
                        up, zid, what = events.get(timeout=0.2)
                    except queue.Empty:
                        continue
                    if up:
                        peers[zid] = what
                        say(f"connected    {what:<6} {zid}  ({len(peers)} connected)")
                    else:
                        peers.pop(zid, None)
                        say(f"disconnected {what:<6} {zid}  ({len(peers)} connected)")
            finally:
                undeclare(listener)
        finally:
            close(session)
        cb.join(2.0)
    say("router stopped")
    return 0


# --------------------------------------------------------------------------------------------
# Profiles
# --------------------------------------------------------------------------------------------


class ServiceSpec(BaseModel):
    model_config = ConfigDict(extra="forbid")

    name: str
    settings: dict[str, Any] = Field(default_factory=dict)

    @property
    def label(self) -> str:
        n = self.settings.get("name")
        return str(n) if isinstance(n, str) and n else self.name


class RouterSpec(BaseModel):
    model_config = ConfigDict(extra="forbid")

    config: Path | None = None
    listen: list[str] = Field(default_factory=list)


class RestartPolicy(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    #: ``on-failure``: restart a process that ended with a non-zero code or a signal;
    #: ``always``: also after exit code 0; ``never``.
    policy: Literal["on-failure", "always", "never"] = "on-failure"
    initial_backoff: float = Field(0.5, ge=0.0)
    max_backoff: float = Field(30.0, ge=0.0)
    #: A process that ran this long before ending restarts after ``initial_backoff`` again.
    stable_after: float = Field(10.0, ge=0.0)
    #: How long a stopping process gets before SIGKILL.
    stop_timeout: float = Field(10.0, gt=0.0)


#: Profile keys that are not service settings.
_PROFILE_OWN = {"services", "router", "restart", "threads", "description"}


class Profile(BaseModel):
    """A deployment: which services run where, with which settings. Every key besides
    ``services``, ``router``, ``restart``, ``threads`` and ``description`` is a
    :class:`ServiceSettings` value applied to every service (a service's own ``settings``
    win)."""

    model_config = ConfigDict(extra="allow")

    description: str = ""
    services: list[ServiceSpec] = Field(default_factory=list)
    router: RouterSpec | None = None
    restart: RestartPolicy = RestartPolicy.model_validate({})
    threads: bool = False
    path: Path | None = Field(None, exclude=True)

    @field_validator("services", mode="before")
    @classmethod
    def _short_names(cls, v: Any) -> Any:
        if isinstance(v, list):
            return [{"name": s} if isinstance(s, str) else s for s in v]
        return v

    @property
    def common(self) -> dict[str, Any]:
        """The settings every service gets."""
        return dict(self.model_extra or {})

    def service_settings(self, spec: ServiceSpec) -> dict[str, Any]:
        """The profile's common settings with the service's own on top (``params`` and
        ``zenoh_overrides`` merged key by key)."""
        out = {**self.common, **spec.settings}
        for k in ("params", "zenoh_overrides"):
            a, b = self.common.get(k), spec.settings.get(k)
            if isinstance(a, dict) and isinstance(b, dict):
                out[k] = {**a, **b}
        return out


def _resolve_paths(data: dict[str, Any], base: Path) -> None:
    zc = data.get("zenoh_config")
    if isinstance(zc, str) and zc and not Path(zc).is_absolute():
        data["zenoh_config"] = str((base / zc).resolve())


def find_profile(name_or_path: str | Path) -> Path:
    """A profile file: a path, or a name in ``deploy/profiles`` (``laptop``)."""
    p = Path(name_or_path)
    if p.is_file():
        return p
    for cand in (PROFILES_DIR / f"{name_or_path}.yaml", PROFILES_DIR / f"{name_or_path}.yml"):
        if cand.is_file():
            return cand
    known = sorted(x.stem for x in PROFILES_DIR.glob("*.yaml")) if PROFILES_DIR.is_dir() else []
    raise FileNotFoundError(f"no profile {str(name_or_path)!r} (a file, or one of: "
                            f"{', '.join(known) or 'none'})")


def load_profile(name_or_path: str | Path) -> Profile:
    """Read and check a profile: its services exist and their settings validate (paths
    relative to the profile file are resolved)."""
    path = find_profile(name_or_path).resolve()
    try:
        data = yaml.safe_load(path.read_text(encoding="utf-8")) or {}
    except yaml.YAMLError as e:
        raise ValueError(f"profile {str(path)!r} is not YAML: {e}") from None
    if not isinstance(data, dict):
        raise ValueError(f"profile {str(path)!r} must hold a mapping")
    _resolve_paths(data, path.parent)
    for s in data.get("services") or []:
        if isinstance(s, dict) and isinstance(s.get("settings"), dict):
            _resolve_paths(s["settings"], path.parent)
    r = data.get("router")
    if isinstance(r, dict) and isinstance(r.get("config"), str) and \
            not Path(r["config"]).is_absolute():
        r["config"] = str((path.parent / r["config"]).resolve())
    try:
        prof = Profile.model_validate({**data, "path": path})
    except ValidationError as e:
        raise ValueError(f"profile {str(path)!r}: {e}") from None
    labels = [s.label for s in prof.services]
    dup = sorted({x for x in labels if labels.count(x) > 1})
    if dup:
        raise ValueError(f"profile {str(path)!r}: services {dup} appear twice (give one a "
                         "settings.name)")
    for spec in prof.services:
        if spec.name in RESERVED_NAMES:
            raise ValueError(f"profile {str(path)!r}: {spec.name!r} is not a service (use "
                             "the `router:` section)")
        cls = service_class(spec.name)
        try:
            cls(cls.Settings.load(None, **prof.service_settings(spec)))
        except (ValidationError, ValueError, TypeError) as e:
            raise ValueError(f"profile {str(path)!r}, service {spec.label!r}: {e}") from None
    return prof


# --------------------------------------------------------------------------------------------
# The supervisor
# --------------------------------------------------------------------------------------------


@dataclass(eq=False)
class Child:
    """One supervised process."""

    label: str
    argv: list[str]
    proc: subprocess.Popen[bytes] | None = None
    started_at: float = 0.0
    next_start: float = 0.0
    backoff: float = 0.0
    restarts: int = 0
    done: bool = False  # ended and not to be restarted
    last_code: int | None = None

    @property
    def pid(self) -> int | None:
        return None if self.proc is None else self.proc.pid


class Supervisor:
    """Runs a :class:`Profile` as processes: the router (if any) first, then one process per
    service; restarts one that ends unasked (with backoff); stops all on :meth:`run`'s stop
    event (services first, the router last: SIGTERM, then SIGKILL after ``stop_timeout``)."""

    def __init__(self, profile: Profile, *, python: str = sys.executable,
                 env: Mapping[str, str] | None = None,
                 report: Callable[[str], None] | None = None) -> None:
        self.profile = profile
        self.python = python
        self.env = dict(os.environ if env is None else env)
        self.say = report or (lambda line: log.info("%s", line))
        self._tmp = tempfile.TemporaryDirectory(prefix="octodiff-up-")
        self.children: list[Child] = []
        runner = [python, "-m", "octodiff.services.runner"]
        if profile.router is not None:
            argv = [*runner, "router", "--exit-with-parent"]
            if profile.router.config is not None:
                argv += ["--zenoh-config", str(profile.router.config)]
            for ep in profile.router.listen:
                argv += ["--listen", ep]
            self.children.append(Child("router", argv))
        for spec in profile.services:
            cfg = Path(self._tmp.name) / f"{spec.label}.json"
            cfg.write_text(json.dumps(profile.service_settings(spec), default=str),
                           encoding="utf-8")
            self.children.append(Child(spec.label, [*runner, spec.name, "--config", str(cfg),
                                                    "--exit-with-parent"]))

    def child(self, label: str) -> Child:
        for c in self.children:
            if c.label == label:
                return c
        raise KeyError(label)

    def _spawn(self, c: Child) -> None:
        c.proc = subprocess.Popen(c.argv, env=self.env, start_new_session=True)
        c.started_at = time.monotonic()
        self.say(f"started {c.label} (pid {c.proc.pid})")

    def _check(self, c: Child, now: float, stopping: bool) -> None:
        if c.done:
            return
        if c.proc is None:
            if not stopping and now >= c.next_start:
                self._spawn(c)
            return
        code = c.proc.poll()
        if code is None:
            return
        c.last_code = code
        ran = now - c.started_at
        c.proc = None
        pol = self.profile.restart
        how = f"signal {-code}" if code < 0 else f"code {code}"
        if stopping or pol.policy == "never" or (pol.policy == "on-failure" and code == 0):
            c.done = True
            self.say(f"{c.label} ended ({how})")
            return
        c.backoff = pol.initial_backoff if ran >= pol.stable_after or c.backoff == 0 else \
            min(max(c.backoff * 2, pol.initial_backoff), pol.max_backoff)
        c.next_start = now + c.backoff
        c.restarts += 1
        self.say(f"{c.label} ended ({how}) after {ran:.1f} s: restart #{c.restarts} in "
                 f"{c.backoff:.1f} s")

    def run(self, stop: threading.Event) -> int:
        """Supervise until ``stop`` is set; returns 0 (1 if a process had to be killed)."""
        try:
            router = [c for c in self.children if c.label == "router"]
            for c in router:
                self._spawn(c)
            if router:
                time.sleep(0.3)  # let the router listen; clients retry anyway
            while not stop.is_set():
                now = time.monotonic()
                for c in self.children:
                    self._check(c, now, stopping=False)
                stop.wait(0.1)
            return self._stop_all()
        finally:
            self._tmp.cleanup()

    def _stop_all(self) -> int:
        killed = False
        services = [c for c in self.children if c.label != "router"]
        routers = [c for c in self.children if c.label == "router"]
        for group in (services, routers):
            live = [c for c in group if c.proc is not None and c.proc.poll() is None]
            for c in live:
                assert c.proc is not None
                try:
                    c.proc.send_signal(signal.SIGTERM)
                except ProcessLookupError:
                    pass
            deadline = time.monotonic() + self.profile.restart.stop_timeout
            for c in live:
                assert c.proc is not None
                try:
                    c.proc.wait(max(0.0, deadline - time.monotonic()))
                except subprocess.TimeoutExpired:
                    self.say(f"{c.label} did not stop: SIGKILL")
                    c.proc.kill()
                    c.proc.wait(5)
                    killed = True
                self.say(f"stopped {c.label} (code {c.proc.returncode})")
            for c in group:
                c.proc = None
                c.done = True
        return 1 if killed else 0


def run_profile(profile: Profile, *, stop: threading.Event | None = None,
                report: Callable[[str], None] | None = None) -> int:
    """``octodiff up``: supervise the profile's processes (or, with ``threads: true``, run
    its services in this process) until ``stop`` / SIGINT / SIGTERM."""
    stop = stop if stop is not None else threading.Event()
    if profile.threads:
        common = profile.common
        settings = ServiceSettings.load(None, **{k: v for k, v in common.items()
                                                 if k in ServiceSettings.model_fields})
        if profile.router is not None:  # the shared session is the router
            settings = settings.model_copy(update={
                "zenoh_config": profile.router.config, "zenoh_mode": "router",
                "listen": profile.router.listen or settings.listen, "connect": []})
        with stop_on_signals(stop):
            session = open_session(settings)
            try:
                svcs = []
                for spec in profile.services:
                    cls = service_class(spec.name)
                    svcs.append(cls(cls.Settings.load(None, **profile.service_settings(spec)),
                                    session=session))
                return run_many(svcs, session=session, stop=stop)
            finally:
                close(session)
    sup = Supervisor(profile, report=report)
    with stop_on_signals(stop):
        return sup.run(stop)


# --------------------------------------------------------------------------------------------
# python -m octodiff.services.runner
# --------------------------------------------------------------------------------------------


def parse_assignments(items: Sequence[str], what: str = "setting") -> dict[str, Any]:
    """``["a=1", "b=x"]`` -> ``{"a": 1, "b": "x"}``: values are JSON when they parse as JSON
    (numbers, true/false, null, lists, quoted strings), else the text itself."""
    out: dict[str, Any] = {}
    for item in items:
        name, sep, value = item.partition("=")
        name = name.strip()
        if not sep or not name:
            raise ValueError(f"{what} {item!r}: expected NAME=VALUE")
        try:
            out[name] = json.loads(value)
        except ValueError:
            out[name] = value
    return out


def cli_overrides(*, fleet: str | None = None, robot: str | None = None,
                  name: str | None = None, zenoh_config: str | Path | None = None,
                  mode: ZenohMode | None = None, connect: Sequence[str] = (),
                  listen: Sequence[str] = (), multicast: bool | None = None,
                  sets: Sequence[str] = (), params: Sequence[str] = ()) -> dict[str, Any]:
    """Settings overrides from command-line options (only those given)."""
    o: dict[str, Any] = parse_assignments(sets)
    o.update({k: v for k, v in {
        "fleet": fleet, "robot": robot, "name": name,
        "zenoh_config": str(zenoh_config) if zenoh_config is not None else None,
        "zenoh_mode": mode, "multicast_scouting": multicast,
        "connect": list(connect) or None, "listen": list(listen) or None,
    }.items() if v is not None})
    if params:
        o["params"] = {**o.get("params", {}), **parse_assignments(params, "param")}
    return o


def _setup_logging(level: str) -> None:
    logging.basicConfig(level=getattr(logging, level.upper(), logging.INFO), stream=sys.stderr,
                        format="%(asctime)s %(levelname)-7s %(name)s: %(message)s")
    cast(Any, zenoh).try_init_log_from_env()


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m octodiff.services.runner NAME [options]`` (``router`` runs the router)."""
    ap = argparse.ArgumentParser(prog="python -m octodiff.services.runner",
                                 description="Run one octodiff service (or the Zenoh router).")
    ap.add_argument("name", help="service name, or `router`")
    ap.add_argument("--config", help="settings file (YAML/JSON)")
    ap.add_argument("--fleet")
    ap.add_argument("--robot")
    ap.add_argument("--instance-name", dest="instance_name")
    ap.add_argument("--zenoh-config")
    ap.add_argument("--mode", choices=["peer", "client", "router"])
    ap.add_argument("--connect", action="append", default=[])
    ap.add_argument("--listen", action="append", default=[])
    mc = ap.add_mutually_exclusive_group()
    mc.add_argument("--multicast", dest="multicast", action="store_true", default=None)
    mc.add_argument("--no-multicast", dest="multicast", action="store_false")
    ap.add_argument("--set", dest="sets", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--param", dest="params", action="append", default=[],
                    metavar="NAME=VALUE")
    ap.add_argument("--exit-with-parent", action="store_true",
                    help="stop when the parent process ends (set by the supervisor)")
    ap.add_argument("--log-level", default=os.environ.get("OCTODIFF_LOG_LEVEL", "INFO"))
    a = ap.parse_args(argv)
    _setup_logging(a.log_level)
    stop = threading.Event()
    if a.exit_with_parent:
        _watch_parent(stop)
    try:
        if a.name == "router":
            return run_router(a.zenoh_config, listen=a.listen, stop=stop,
                              report=lambda line: log.info("%s", line))
        svc = make_service(a.name, a.config, cli_overrides(
            fleet=a.fleet, robot=a.robot, name=a.instance_name, zenoh_config=a.zenoh_config,
            mode=a.mode, connect=a.connect, listen=a.listen, multicast=a.multicast,
            sets=a.sets, params=a.params))
    except (KeyError, ValueError, TypeError, K.KeyNameError) as e:
        msg = e.args[0] if isinstance(e, KeyError) and e.args else e
        print(f"error: {msg}", file=sys.stderr)
        return 2
    return run_service(svc, stop=stop)


if __name__ == "__main__":
    sys.exit(main())
