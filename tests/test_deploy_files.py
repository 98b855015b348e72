"""The deployment files say what they run, and what they run exists: systemd units (syntax via
``systemd-analyze verify`` where available), their ExecStart command lines parsed by the real
``octodiff`` CLI, the profiles and Zenoh configs they name, the env file's variables, and the
compose file's services, commands, environment and build inputs."""

from __future__ import annotations

import contextlib
import json
import re
import shlex
import shutil
import socket
import subprocess
import threading
import time
import uuid
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import typer
import typer.main
import yaml
import zenoh
from netutil import free_port

from octodiff.cli.main import app
from octodiff.common.keys import RobotKeys
from octodiff.services.base import ServiceSettings, service_class, service_names
from octodiff.services.runner import load_profile
from octodiff.services.session import CallbackThreads, open_session, zenoh_config

WATCHDOG_SECONDS = 120  # see conftest._watchdog
REPO = Path(__file__).resolve().parents[1]
DEPLOY = REPO / "deploy"
UNITS = sorted((DEPLOY / "systemd").glob("*.service"))
OCTODIFF_BIN = "/opt/octodiff/.venv/bin/octodiff"
ETC = "/etc/octodiff/"  # deploy/profiles and deploy/zenoh are copied here (docs/deployment.md)
OPT = "/opt/octodiff/"  # the checkout
# the CLI's usage error (typer vendors its own click; BadParameter derives from it)
UsageError: type[Exception] = typer.BadParameter.__bases__[0]
#: environment variables read outside the settings models
OTHER_ENV = {"OCTODIFF_LOG_LEVEL", "NUMBA_CACHE_DIR", "PYTHONUNBUFFERED", "OMP_WAIT_POLICY"}


def parse_unit(path: Path) -> dict[str, list[tuple[str, str]]]:
    """A systemd unit file: section -> [(key, value)] in order (keys may repeat)."""
    out: dict[str, list[tuple[str, str]]] = {}
    section = None
    for n, raw in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
        line = raw.strip()
        if not line or line[0] in "#;":
            continue
        if line.startswith("[") and line.endswith("]"):
            section = line[1:-1]
            out.setdefault(section, [])
            continue
        assert section is not None, f"{path.name}:{n}: a setting before any [Section]"
        key, sep, value = line.partition("=")
        assert sep and key.strip() and " " not in key.strip(), f"{path.name}:{n}: {raw!r}"
        out[section].append((key.strip(), value.strip()))
    return out


def values(unit: dict[str, list[tuple[str, str]]], section: str, key: str) -> list[str]:
    return [v for k, v in unit.get(section, []) if k == key]


def local_path(p: str) -> Path:
    """The repo file an installed path stands for."""
    if p.startswith(ETC):
        return DEPLOY / p.removeprefix(ETC)
    if p.startswith(OPT):
        return REPO / p.removeprefix(OPT)
    raise AssertionError(f"{p}: not under {ETC} or {OPT}")


def profile_instances() -> list[str]:
    return sorted(p.stem for p in (DEPLOY / "profiles").glob("*.yaml"))


def cli_parse(args: list[str]) -> tuple[str, dict[str, Any]]:
    """Parse ``octodiff ARGS`` with the real CLI, without running it: the subcommand name and
    its parsed parameters (:data:`UsageError` for an unknown command or option)."""
    group: Any = typer.main.get_command(app)
    ctx = group.make_context("octodiff", list(args))
    name, cmd, rest = group.resolve_command(ctx, list(args))  # the group takes no options
    assert name is not None and cmd is not None
    sub = cmd.make_context(name, rest, parent=ctx)
    return name, sub.params


def check_octodiff_command(args: list[str], instance: str | None = None) -> str:
    """Parse a command line and check the profile / config it names; returns the command."""
    if instance is not None:
        args = [a.replace("%i", instance) for a in args]
    name, params = cli_parse(args)
    if name == "up":
        prof = params["profile"]
        load_profile(local_path(prof) if prof.startswith("/") else prof)  # validates all
    elif name == "router":
        cfg = params["config"]
        assert cfg is not None, "the router names its config"
        check_router_config(local_path(str(cfg)))
    elif name == "run":
        assert params["service"] in service_names()
    else:
        raise AssertionError(f"unexpected command {name!r} in {args}")
    return name


def check_router_config(path: Path) -> None:
    assert path.is_file(), path
    cfg = zenoh.Config.from_file(str(path))
    assert cfg.get_json("mode") == '"router"'


def test_cli_parse_rejects_what_does_not_exist() -> None:
    # the checks below could fail: a wrong subcommand or option is caught
    with pytest.raises(UsageError):
        cli_parse(["upp", "robot"])
    with pytest.raises(UsageError):
        cli_parse(["up", "robot", "--thread"])
    with pytest.raises(FileNotFoundError):
        check_octodiff_command(["up", "no-such-profile"])


@pytest.mark.parametrize("unit_path", UNITS, ids=lambda p: p.name)
def test_unit_file(unit_path: Path) -> None:
    unit = parse_unit(unit_path)
    assert {"Unit", "Service", "Install"} <= set(unit)
    assert values(unit, "Service", "Restart") == ["on-failure"]
    assert values(unit, "Install", "WantedBy") == ["multi-user.target"]
    assert "network-online.target" in " ".join(values(unit, "Unit", "After"))
    service = dict(unit["Service"])
    # hardening that would cut Zenoh off is absent
    for bad in ("PrivateNetwork", "IPAddressDeny", "IPAddressAllow", "NetworkNamespacePath",
                "PrivateIPC"):
        assert bad not in service, bad
    families = service.get("RestrictAddressFamilies", "AF_INET AF_INET6").split()
    assert {"AF_INET", "AF_INET6", "AF_NETLINK"} <= set(families) or "RestrictAddressFamilies" \
        not in service
    exec_start = values(unit, "Service", "ExecStart")
    assert len(exec_start) == 1
    argv = shlex.split(exec_start[0])
    if argv[0] == OCTODIFF_BIN:
        template = "@" in unit_path.name
        instances = profile_instances() if template else [None]
        cmds = {check_octodiff_command(argv[1:], i) for i in instances}
        if "up" in cmds:  # the map kernels are JIT-compiled: W^X memory would kill them
            assert "MemoryDenyWriteExecute" not in service
            assert values(unit, "Service", "KillMode") == ["mixed"]  # the supervisor stops
    else:
        assert argv[0] == "/usr/bin/zenohd" and argv[1] == "-c", argv
        check_router_config(local_path(argv[2]))
    for env_file in values(unit, "Service", "EnvironmentFile"):
        assert env_file.lstrip("-").startswith(ETC)


def test_template_serves_every_profile_and_router_units_conflict() -> None:
    units = {p.name: parse_unit(p) for p in UNITS}
    assert {"octodiff@.service", "octodiff-router.service", "zenohd.service"} <= set(units)
    assert values(units["zenohd.service"], "Unit", "Conflicts") == ["octodiff-router.service"]
    assert values(units["octodiff-router.service"], "Unit", "Conflicts") == ["zenohd.service"]
    # both routers read the same file, the one `octodiff router` defaults to
    routers = [shlex.split(values(units[n], "Service", "ExecStart")[0])[-1]
               for n in ("zenohd.service", "octodiff-router.service")]
    assert routers[0] == routers[1] and local_path(routers[0]) == DEPLOY / "zenoh/router.json5"
    assert {"robot", "planner", "server"} <= set(profile_instances())


def _setting_fields() -> set[str]:
    fields = set(ServiceSettings.model_fields)
    for name in service_names():
        fields |= set(service_class(name).Settings.model_fields)
    return fields


def test_env_file_names_real_settings() -> None:
    fields = _setting_fields()
    text = (DEPLOY / "systemd" / "octodiff.env").read_text(encoding="utf-8")
    names = re.findall(r"^#?\s*([A-Z][A-Z0-9_]*)=", text, re.MULTILINE)
    assert len(names) >= 8
    for n in names:
        assert n in OTHER_ENV or n.removeprefix("OCTODIFF_").lower() in fields, n
    live = dict(re.findall(r"^([A-Z][A-Z0-9_]*)=(.*)$", text, re.MULTILINE))
    assert live  # the uncommented values validate as settings
    ServiceSettings(**{k.removeprefix("OCTODIFF_").lower(): v for k, v in live.items()
                       if k.startswith("OCTODIFF_") and k not in OTHER_ENV})


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="no systemd-analyze")
def test_systemd_analyze_verify(tmp_path: Path) -> None:
    """``systemd-analyze verify`` on copies whose binaries exist here (the real octodiff
    script; /bin/true for zenohd), the template instantiated as octodiff@robot."""
    exe = REPO / ".venv" / "bin" / "octodiff"
    if not exe.exists():
        pytest.skip("no .venv/bin/octodiff")
    names = []
    for p in UNITS:
        text = p.read_text(encoding="utf-8").replace(OCTODIFF_BIN, str(exe)).replace(
            "/usr/bin/zenohd", "/bin/true")
        name = p.name.replace("@.", "@robot.")
        (tmp_path / name).write_text(text, encoding="utf-8")
        names.append(str(tmp_path / name))
    r = subprocess.run(["systemd-analyze", "verify", "--man=no", *names], capture_output=True,
                       text=True, timeout=60)
    problems = [ln for ln in (r.stdout + r.stderr).splitlines()
                if re.search(r"Unknown|Invalid|not executable|Failed|bad-setting|Missing", ln)]
    assert not problems, problems


def test_compose_file() -> None:
    doc = yaml.safe_load((DEPLOY / "compose.yaml").read_text(encoding="utf-8"))
    services = doc["services"]
    assert {"router", "planner"} <= set(services)
    robots = [n for n in services if n.startswith("robot-")]
    assert robots
    fields = _setting_fields()
    router_cfg = None
    for name, svc in services.items():
        cmd = svc["command"]
        assert cmd[0] == "octodiff", name
        what = check_octodiff_command(cmd[1:])
        if name == "router":
            assert what == "router"
            router_cfg = cmd[cmd.index("--config") + 1]
        env = svc["environment"]
        for k in env:
            assert k in OTHER_ENV or k.removeprefix("OCTODIFF_").lower() in fields, (name, k)
        assert env["OCTODIFF_CONNECT"] == "tcp/router:7447", name
        assert svc["build"]["context"] == ".."
    for r in robots:
        assert services[r]["command"][1:] == ["up", "robot", "--threads"]
        assert services[r]["environment"]["OCTODIFF_ROBOT"] == r.removeprefix("robot-")
    assert len({services[r]["environment"]["OCTODIFF_ROBOT"] for r in robots}) == len(robots)
    # the router listens where the others connect
    assert router_cfg is not None
    cfg = zenoh.Config.from_file(str(local_path(router_cfg)))
    assert any(ep.endswith(":7447") for ep in json.loads(cfg.get_json("listen/endpoints")))
    # the image's build copies files that exist (paths relative to the build context)
    dockerfile = services["router"]["build"]["dockerfile_inline"]
    context = (DEPLOY / services["router"]["build"]["context"]).resolve()
    copies = [ln.split()[1:-1] for ln in dockerfile.splitlines() if ln.startswith("COPY ")]
    assert copies
    for srcs in copies:
        for src in srcs:
            assert (context / src).exists(), src
    assert any("install.sh" in ln for ln in dockerfile.splitlines() if ln.startswith("RUN "))


# --------------------------------------------------------------------------------------------
# robot-threads: the sensor streams stay off the router
# --------------------------------------------------------------------------------------------


class CountingProxy:
    """A TCP relay 127.0.0.1:port -> 127.0.0.1:target counting the bytes it carries (both
    directions), to see what a session sends its router."""

    def __init__(self, target: int) -> None:
        self.port = free_port()
        self.target = target
        self.bytes = 0
        self._lock = threading.Lock()
        self._srv = socket.create_server(("127.0.0.1", self.port))
        self._socks: list[socket.socket] = [self._srv]
        self._threads = [threading.Thread(target=self._accept, daemon=True)]
        self._threads[0].start()

    def _accept(self) -> None:
        while True:
            try:
                a, _ = self._srv.accept()
                b = socket.create_connection(("127.0.0.1", self.target))
            except OSError:
                return
            self._socks += [a, b]
            for src, dst in ((a, b), (b, a)):
                t = threading.Thread(target=self._pump, args=(src, dst), daemon=True)
                t.start()
                self._threads.append(t)

    def _pump(self, src: socket.socket, dst: socket.socket) -> None:
        try:
            while data := src.recv(1 << 16):
                with self._lock:
                    self.bytes += len(data)
                dst.sendall(data)
        except OSError:
            pass

    def take(self) -> int:
        with self._lock:
            n, self.bytes = self.bytes, 0
        return n

    def close(self) -> None:
        for s in self._socks:
            with contextlib.suppress(OSError):
                s.shutdown(socket.SHUT_RDWR)
            s.close()
        for t in self._threads:
            t.join(2)


def test_robot_threads_profile_keeps_sensor_streams_off_the_router() -> None:
    """The profile's own session settings (peer, listening for the camera driver, connected to
    the router through a byte-counting relay): a camera frame from the driver and the
    ingest -> mapper scan reach their local subscribers and put nothing on the router link,
    until something behind the router subscribes. Shared memory is off in this test: between
    processes of one host Zenoh would otherwise move large samples outside the TCP link."""
    prof = load_profile("robot-threads")
    assert prof.threads and prof.common["zenoh_mode"] == "peer"
    no_shm = {"transport/shared_memory/enabled": False}
    router_port, camera_port = free_port(), free_port()
    fleet = "t" + uuid.uuid4().hex[:10]
    rk = RobotKeys(fleet, "r1")
    cb = CallbackThreads()
    got: dict[str, int] = {"camera": 0, "scan": 0, "remote": 0}
    lock = threading.Lock()

    def count(what: str) -> Any:
        def on_sample(sample: zenoh.Sample) -> None:
            with lock:
                got[what] += 1
        return on_sample

    router = zenoh.open(zenoh_config(DEPLOY / "zenoh" / "router.json5",
                                     listen=[f"tcp/127.0.0.1:{router_port}"],
                                     overrides=no_shm))
    relay = CountingProxy(router_port)
    common = {k: v for k, v in prof.common.items() if k in ServiceSettings.model_fields}
    common.update(fleet=fleet, connect=[f"tcp/127.0.0.1:{relay.port}"],
                  listen=[f"tcp/127.0.0.1:{camera_port}"],
                  zenoh_overrides={**common["zenoh_overrides"], **no_shm})
    robot = open_session(ServiceSettings(**common))
    driver = zenoh.open(zenoh_config(mode="client", connect=[f"tcp/127.0.0.1:{camera_port}"],
                                     overrides=no_shm))
    frame = np.random.default_rng(5).integers(0, 255, 600_000, dtype=np.uint8).tobytes()
    block = zenoh.CongestionControl.BLOCK
    entities: list[Any] = []
    try:
        entities += [cb.declare(robot.declare_subscriber, rk.depth, count("camera")),
                     cb.declare(robot.declare_subscriber, rk.scan_depth, count("scan"))]
        camera = driver.declare_publisher(rk.depth, congestion_control=block)
        scan = robot.declare_publisher(rk.scan_depth, congestion_control=block)
        entities += [camera, scan]

        def burst(n: int) -> None:
            for _ in range(n):
                camera.put(frame)
                scan.put(frame)

        time.sleep(1.0)  # declarations settle
        relay.take()
        burst(10)
        wait_until(lambda: got["camera"] == 10 and got["scan"] == 10)
        time.sleep(0.3)
        local_only = relay.take()
        server = zenoh.open(zenoh_config(mode="client", connect=[
            f"tcp/127.0.0.1:{router_port}"], overrides=no_shm))
        try:
            remote = cb.declare(server.declare_subscriber, rk.scan_depth, count("remote"))
            time.sleep(1.0)
            relay.take()
            burst(10)
            wait_until(lambda: got["remote"] == 10)
            pulled = relay.take()
            remote.undeclare()
        finally:
            server.close()
    finally:
        for e in reversed(entities):
            e.undeclare()
        driver.close()
        robot.close()
        router.close()
        relay.close()
        cb.join(5)
    assert local_only < 100_000, local_only  # control traffic only
    assert 10 * len(frame) <= pulled < 12 * len(frame), pulled  # scan/depth, not the camera


def wait_until(pred: Any, timeout: float = 20.0) -> None:
    deadline = time.monotonic() + timeout
    while not pred():
        assert time.monotonic() < deadline, "condition not met in time"
        time.sleep(0.02)
