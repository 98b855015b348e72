"""Services as processes: `octodiff run echo` through a router, `octodiff router`, the
supervisor's restarts and its stop (`octodiff up`). Every wait is bounded."""

from __future__ import annotations

import json
import os
import queue
import signal
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path
from typing import Any

import pytest
import yaml
import zenoh
from netutil import free_port, wait_for
from typer.testing import CliRunner

from octodiff.cli.main import app
from octodiff.common.codec import ZENOH_ENCODING, decode, encode
from octodiff.services.base import ServiceStatus
from octodiff.services.echo import EchoText
from octodiff.services.runner import (
    Child,
    Profile,
    RestartPolicy,
    Supervisor,
    load_profile,
    parse_assignments,
)
from octodiff.services.session import zenoh_config

OCTODIFF = Path(sys.executable).parent / "octodiff"
REPO = Path(__file__).resolve().parents[1]


WATCHDOG_SECONDS = 40  # see conftest._watchdog


# ---- netutil.wait_for, which every test on real sessions and processes waits with ----------


def test_wait_for_returns_the_first_truthy_value() -> None:
    answers = iter([None, 0, "", {"revision": 3}])
    assert wait_for(lambda: next(answers), 5, "a state") == {"revision": 3}


def test_wait_for_names_what_it_waited_for() -> None:
    calls = [0]

    def never() -> bool:
        calls[0] += 1
        return False

    with pytest.raises(AssertionError, match=r"^the planner up not met within 0.1 s$"):
        wait_for(never, 0.1, "the planner up")
    assert calls[0] >= 2  # tried again at the deadline, not only once at the start
    with pytest.raises(ValueError, match="timeout must be > 0 s, got 0"):
        wait_for(never, 0, "anything")


def test_wait_for_stops_at_once_when_a_watched_process_ended() -> None:
    p = subprocess.Popen([sys.executable, "-c", "raise SystemExit(3)"])
    p.wait(10)
    # a wait that ignored the ended process would sit out the 20 s and fail on "not met"
    with pytest.raises(AssertionError, match=r"ended with 3"):
        wait_for(lambda: False, 20, "a service", procs=[p])
    assert wait_for(lambda: "up", 20, "a service", procs=[p]) == "up"  # its answer first


def client_config(ep: str) -> zenoh.Config:
    return zenoh_config(mode="client", connect=[ep], multicast_scouting=False)


def echo_status(s: zenoh.Session, fleet: str) -> ServiceStatus | None:
    for r in s.get(f"octodiff/{fleet}/r1/status?service=echo", timeout=1.0,
                   consolidation=zenoh.ConsolidationMode.NONE):
        if r.ok is not None:
            return decode(r.ok.payload.to_bytes(), ServiceStatus)
    return None


def is_alive(s: zenoh.Session, fleet: str) -> bool:
    return any(r.ok is not None for r in
               s.liveliness().get(f"octodiff/{fleet}/r1/alive/echo", timeout=1.0))


def echo_round_trip(s: zenoh.Session, fleet: str, text: str) -> EchoText:
    q: queue.Queue[EchoText] = queue.Queue()
    sub = s.declare_subscriber(f"octodiff/{fleet}/r1/echo/out",
                               lambda x: q.put(decode(x.payload.to_bytes(), EchoText)))
    try:
        time.sleep(0.1)  # let the subscription reach the echo service
        s.put(f"octodiff/{fleet}/r1/echo/in", encode(EchoText(text=text)),
              encoding=zenoh.Encoding(ZENOH_ENCODING))
        return q.get(timeout=5.0)
    finally:
        sub.undeclare()


def stop_process(p: subprocess.Popen[Any], timeout: float = 5.0) -> int:
    p.send_signal(signal.SIGTERM)
    try:
        return p.wait(timeout)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait(5)


def gone(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    return False


# --------------------------------------------------------------------------------------------


def test_octodiff_run_echo_through_a_router() -> None:
    fleet = "t" + uuid.uuid4().hex[:10]
    ep = f"tcp/127.0.0.1:{free_port()}"
    router_cfg = zenoh_config(mode="router", listen=[ep], multicast_scouting=False)
    with zenoh.open(router_cfg) as router:
        p = subprocess.Popen(
            [str(OCTODIFF), "run", "echo", "--fleet", fleet, "--robot", "r1", "--mode",
             "client", "--connect", ep, "--no-multicast", "--param", 'prefix="via router: "'],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE)
        try:
            with zenoh.open(client_config(ep)) as c:  # client -> router -> echo client
                wait_for(lambda: is_alive(router, fleet) or p.poll() is not None, 10)
                assert p.poll() is None, p.communicate(timeout=5)
                got = echo_round_trip(c, fleet, "hi")
                assert got.text == "via router: hi"
                st = echo_status(c, fleet)
                assert st is not None and st.pid == p.pid and st.received == 1 and \
                    st.published == 1
                # `octodiff status` through the router, in-process
                r = CliRunner().invoke(app, [
                    "status", "--fleet", fleet, "--format", "json", "--mode", "client",
                    "--connect", ep, "--no-multicast", "--discover", "0.1"])
                assert r.exit_code == 0, r.output
                rows = json.loads(r.stdout)["services"]
                assert [(x["service"], x["pid"], x["alive"]) for x in rows] == [
                    ("echo", p.pid, True)]
                t0 = time.monotonic()
                assert stop_process(p) == 0
                assert time.monotonic() - t0 < 5.0
                wait_for(lambda: not is_alive(router, fleet), timeout=3.0)
        finally:
            if p.poll() is None:
                p.kill()
                p.wait(5)
        _, err = p.communicate(timeout=5)
        assert b"echo running" in err and b"echo stopped" in err


def test_octodiff_router_reports_clients() -> None:
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    p = subprocess.Popen([str(OCTODIFF), "router", "--config",
                          str(REPO / "deploy/zenoh/router.json5"), "--listen", ep],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    lines: queue.Queue[str] = queue.Queue()
    assert p.stdout is not None
    out = p.stdout
    threading.Thread(target=lambda: [lines.put(x) for x in out], daemon=True).start()

    def expect(word: str) -> str:
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline:
            try:
                line = lines.get(timeout=0.2)
            except queue.Empty:
                assert p.poll() is None, p.stderr.read() if p.stderr else ""
                continue
            if word in line:
                return line
        raise AssertionError(f"no {word!r} line")

    try:
        assert str(port) in expect("listening")
        with zenoh.open(client_config(ep)) as c:
            zid = str(c.zid())
            line = expect("connected")
            assert "client" in line and zid in line
        assert zid in expect("disconnected")
        assert stop_process(p) == 0
        expect("router stopped")
    finally:
        if p.poll() is None:
            p.kill()
            p.wait(5)


def test_up_restarts_a_killed_service_and_stops_all(tmp_path: Path) -> None:
    fleet = "t" + uuid.uuid4().hex[:10]
    ep = f"tcp/127.0.0.1:{free_port()}"
    prof = tmp_path / "p.yaml"
    prof.write_text(yaml.safe_dump({
        "fleet": fleet, "robot": "r1", "zenoh_mode": "client", "connect": [ep],
        "multicast_scouting": False,
        "router": {"config": str(REPO / "deploy/zenoh/router.json5"), "listen": [ep]},
        "restart": {"initial_backoff": 0.2, "max_backoff": 1.0, "stop_timeout": 5.0},
        "services": [{"name": "echo", "settings": {"params": {"prefix": "up:"}}}],
    }))
    p = subprocess.Popen([str(OCTODIFF), "up", str(prof)], stdout=subprocess.DEVNULL,
                         stderr=subprocess.PIPE)
    try:
        with zenoh.open(zenoh_config(mode="client", connect=[ep], multicast_scouting=False,
                                     overrides={"connect/timeout_ms": 10000})) as c:
            st1 = wait_for(lambda: echo_status(c, fleet) or p.poll() is not None, 10)
            assert p.poll() is None
            assert echo_round_trip(c, fleet, "a").text == "up:a"
            os.kill(st1.pid, signal.SIGKILL)
            st2 = wait_for(lambda: (x := echo_status(c, fleet)) is not None and
                           x.pid != st1.pid and x, 10)
            assert st2.received == 0  # a new process
            assert echo_round_trip(c, fleet, "b").text == "up:b"
            assert stop_process(p, timeout=10.0) == 0
        assert gone(st2.pid) and gone(st1.pid)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait(5)
    _, err = p.communicate(timeout=5)
    text = err.decode()
    assert "restart #1" in text and "signal 9" in text, text
    assert "stopped echo (code 0)" in text and "stopped router (code 0)" in text, text


def test_supervisor_backoff_and_policy(tmp_path: Path) -> None:
    prof = Profile(restart=RestartPolicy(initial_backoff=0.05, max_backoff=0.2,
                                         stable_after=5.0, stop_timeout=2.0))
    lines: list[str] = []
    sup = Supervisor(prof, report=lines.append)
    crash = Child("crash", [sys.executable, "-c", "import sys; sys.exit(3)"])
    ok = Child("ok", [sys.executable, "-c", "pass"])
    sleeper = Child("sleeper", [sys.executable, "-c", "import time; time.sleep(60)"])
    sup.children = [crash, ok, sleeper]
    stop = threading.Event()
    result: list[int] = []
    th = threading.Thread(target=lambda: result.append(sup.run(stop)), daemon=True)
    th.start()
    try:
        wait_for(lambda: crash.restarts >= 4, timeout=10)
        assert crash.last_code == 3 and crash.backoff == 0.2  # doubled up to the cap
        assert ok.done and ok.restarts == 0 and ok.last_code == 0  # on-failure: exit 0 ends
        assert sleeper.proc is not None and sleeper.restarts == 0
        pid = sleeper.pid
    finally:
        stop.set()
        th.join(10)
    assert result == [0] and pid is not None and gone(pid)


def test_profiles_load() -> None:
    for name in ("laptop", "robot", "server"):
        prof = load_profile(name)
        assert prof.services  # what each lists: tests/test_profiles.py
    server = load_profile("server")
    assert server.router is not None and server.router.listen == ["tcp/0.0.0.0:7447"]
    assert server.common["robot"] == "worldmodel"
    assert Path(server.common["zenoh_config"]).is_file()
    with pytest.raises(FileNotFoundError, match="laptop"):
        load_profile("no-such-profile")


def test_bad_profile_and_run_errors(tmp_path: Path) -> None:
    p = tmp_path / "bad.yaml"
    p.write_text("fleet: f\nservices: [nope]\n")
    with pytest.raises(KeyError, match="unknown service"):
        load_profile(p)
    p.write_text("fleet: f\nservices: [{name: echo, settings: {queue_size: 0}}]\n")
    with pytest.raises(ValueError, match="queue_size"):
        load_profile(p)
    r = CliRunner().invoke(app, ["run", "nope"])
    assert r.exit_code == 2 and "unknown service" in r.output
    assert parse_assignments(["a=1", "b=x", "c=[1,2]", 'd="7"', "e=true"]) == {
        "a": 1, "b": "x", "c": [1, 2], "d": "7", "e": True}
    with pytest.raises(ValueError):
        parse_assignments(["novalue"])
