"""The deployment files say what they run, and what they run exists: systemd units (syntax via
``systemd-analyze verify`` where available), their ExecStart command lines parsed by the real
``octodiff`` CLI, the profiles and Zenoh configs they name, the env file's variables, and the
compose file's services, commands, environment and build inputs."""

from __future__ import annotations

import json
import re
import shlex
import shutil
import subprocess
from pathlib import Path
from typing import Any

import click
import pytest
import typer.main
import yaml
import zenoh

from octodiff.cli.main import app
from octodiff.services.base import ServiceSettings, service_class, service_names
from octodiff.services.runner import load_profile

REPO = Path(__file__).resolve().parents[1]
DEPLOY = REPO / "deploy"
UNITS = sorted((DEPLOY / "systemd").glob("*.service"))
OCTODIFF_BIN = "/opt/octodiff/.venv/bin/octodiff"
ETC = "/etc/octodiff/"  # deploy/profiles and deploy/zenoh are copied here (docs/deployment.md)
OPT = "/opt/octodiff/"  # the checkout
#: environment variables read outside the settings models
OTHER_ENV = {"OCTODIFF_LOG_LEVEL", "NUMBA_CACHE_DIR", "PYTHONUNBUFFERED"}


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
    its parsed parameters (``click.UsageError`` for an unknown command or option)."""
    group = typer.main.get_command(app)
    assert isinstance(group, click.Group)
    ctx = group.make_context("octodiff", list(args))
    name, cmd, rest = group.resolve_command(ctx, [*ctx.protected_args, *ctx.args])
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
    with pytest.raises(click.UsageError):
        cli_parse(["upp", "robot"])
    with pytest.raises(click.UsageError):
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
