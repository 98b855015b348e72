"""The service framework end to end with real Zenoh sessions (peers on 127.0.0.1, no
multicast): EchoService in a thread, its counters, malformed input, live parameters,
liveliness, clean stop; settings and Zenoh config building."""

from __future__ import annotations

import json
import logging
import os
import queue
import threading
import time
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import msgpack
import pytest
import zenoh
from netutil import free_port, wait_for
from typer.testing import CliRunner

from octodiff.cli.main import app
from octodiff.common.codec import ZENOH_ENCODING, decode, encode
from octodiff.services.base import (
    ParamState,
    ParamUpdate,
    Service,
    ServiceSettings,
    ServiceStatus,
    ServiceThread,
    service_class,
    service_names,
)
from octodiff.services.echo import EchoParams, EchoService, EchoSettings, EchoText
from octodiff.services.runner import run_many
from octodiff.services.session import ZenohConfigError, zenoh_config

LIMIT = 4096  # max_message_bytes of the services under test


WATCHDOG_SECONDS = 30  # see conftest._watchdog



def peer_config(listen: str | None = None, connect: str | None = None) -> zenoh.Config:
    return zenoh_config(mode="peer", multicast_scouting=False,
                        listen=[listen] if listen else None,
                        connect=[connect] if connect else None)


@pytest.fixture
def hub() -> Iterator[tuple[zenoh.Session, str]]:
    """The test's own peer session, listening on a free loopback port."""
    ep = f"tcp/127.0.0.1:{free_port()}"
    with zenoh.open(peer_config(listen=ep)) as s:
        yield s, ep


@pytest.fixture
def fleet() -> str:
    return "t" + uuid.uuid4().hex[:10]


def settings(ep: str, fleet: str, **kw: Any) -> EchoSettings:
    base: dict[str, Any] = dict(fleet=fleet, robot="r1", zenoh_mode="peer", connect=[ep],
                                multicast_scouting=False, max_message_bytes=LIMIT)
    base.update(kw)
    return EchoSettings(**base)


def alive_keys(s: zenoh.Session, fleet: str) -> set[str]:
    return {str(r.ok.key_expr) for r in s.liveliness().get(f"octodiff/{fleet}/*/alive/*",
                                                           timeout=1.0) if r.ok is not None}


def statuses(s: zenoh.Session, selector: str) -> list[ServiceStatus]:
    out = []
    for r in s.get(selector, timeout=2.0, consolidation=zenoh.ConsolidationMode.NONE):
        if r.ok is not None:
            out.append(decode(r.ok.payload.to_bytes(), ServiceStatus))
    return out


def one_status(s: zenoh.Session, svc: Service[Any, Any]) -> ServiceStatus:
    got = [x for x in statuses(s, svc.keys.status) if x.service == svc.instance_name]
    assert len(got) == 1, got
    return got[0]


def param_state(s: zenoh.Session, key: str) -> ParamState:
    replies = [decode(r.ok.payload.to_bytes(), ParamState)
               for r in s.get(key, timeout=2.0) if r.ok is not None]
    assert len(replies) == 1
    return replies[0]


class Collector:
    """Decoded EchoText messages arriving on a key, via a queue (never blocks Zenoh)."""

    def __init__(self, s: zenoh.Session, key: str) -> None:
        self.q: queue.Queue[EchoText] = queue.Queue()
        self.sub = s.declare_subscriber(
            key, lambda sample: self.q.put(decode(sample.payload.to_bytes(), EchoText)))

    def take(self, n: int, timeout: float = 3.0) -> list[EchoText]:
        return [self.q.get(timeout=timeout) for _ in range(n)]

    def nothing(self, wait: float = 0.3) -> bool:
        try:
            self.q.get(timeout=wait)
        except queue.Empty:
            return True
        return False

    def close(self) -> None:
        self.sub.undeclare()


@pytest.fixture
def echo(hub: tuple[zenoh.Session, str], fleet: str
         ) -> Iterator[tuple[EchoService, zenoh.Session, Collector]]:
    """A running EchoService connected to the hub, with a collector on its output; the
    service is known to the hub (its token is visible) when the test starts."""
    s, ep = hub
    svc = EchoService(settings(ep, fleet))
    out = Collector(s, f"octodiff/{fleet}/r1/echo/out")
    t = ServiceThread(svc).start(ready_timeout=10)
    try:
        wait_for(lambda: svc.keys.alive("echo") in alive_keys(s, fleet), 5)
        yield svc, s, out
    finally:
        assert t.stop(timeout=5.0), "service thread did not end"
        out.close()


def put(s: zenoh.Session, key: str, data: bytes, encoding: str = ZENOH_ENCODING) -> None:
    s.put(key, data, encoding=zenoh.Encoding(encoding))


# --------------------------------------------------------------------------------------------


def test_registry() -> None:
    assert "echo" in service_names()
    assert service_class("echo") is EchoService
    with pytest.raises(KeyError, match="unknown service 'nope'.*echo"):
        service_class("nope")


def test_echo_round_trip_and_counters(echo: tuple[EchoService, zenoh.Session, Collector]
                                      ) -> None:
    svc, s, out = echo
    inp = svc.resolve_key("echo/in")
    sent = [EchoText(text=f"hello {i}", seq=i, stamp=100.0 + i) for i in range(5)]
    for m in sent:
        put(s, inp, encode(m))
    assert out.take(5) == sent  # decoded equal, in order
    st = wait_for(lambda: (x := one_status(s, svc)).keys[0].handled == 5 and x, 5)
    assert (st.fleet, st.scope, st.service, st.kind, st.state) == (
        svc.settings.fleet, "r1", "echo", "echo", "running")
    assert st.pid == os.getpid() and st.uptime >= 0
    assert (st.received, st.published, st.dropped, st.decode_errors, st.handler_errors) == (
        5, 5, 0, 0, 0)
    by_key = {k.key: k for k in st.keys}
    assert by_key[inp].direction == "in" and by_key[inp].received == 5
    assert by_key[inp].handled == 5 and by_key[inp].handler_ms_max >= 0
    o = by_key[svc.resolve_key("echo/out")]
    assert o.direction == "out" and o.published == 5
    # ?service=NAME selects; another name gets no reply
    assert len(statuses(s, svc.keys.status + "?service=echo")) == 1
    assert statuses(s, svc.keys.status + "?service=other") == []


def test_malformed_payloads_counted_and_dropped(
        echo: tuple[EchoService, zenoh.Session, Collector],
        caplog: pytest.LogCaptureFixture) -> None:
    svc, s, out = echo
    caplog.set_level(logging.WARNING, logger="octodiff.services")
    inp = svc.resolve_key("echo/in")
    bad = [
        os.urandom(200),  # random bytes
        encode(ParamUpdate(values={"x": 1})),  # a valid message of the wrong schema
        msgpack.packb({"schema": "octodiff.EchoText", "version": 1, "text": 5}),  # bad field
        msgpack.packb({"schema": "octodiff.EchoText", "version": 9, "text": "x"}),  # version
        encode(EchoText(text="x" * (LIMIT + 100))),  # oversize: refused before decoding
        b"",
    ]
    for b in bad:
        put(s, inp, b)
    put(s, inp, encode(EchoText(text="still alive", seq=7)))
    assert out.take(1) == [EchoText(text="still alive", seq=7)]
    st = wait_for(lambda: (x := one_status(s, svc)).keys[0].handled == 1 and x, 5)
    k = {c.key: c for c in st.keys}[inp]
    assert (k.received, k.decode_errors, k.handled, k.handler_errors) == (len(bad) + 1,
                                                                         len(bad), 1, 0)
    assert st.decode_errors == len(bad) and st.published == 1
    assert k.last_error is not None and inp in k.last_error
    assert out.nothing(0.2)
    logged = [r for r in caplog.records if inp in r.getMessage()]
    assert len(logged) == 1, [r.getMessage() for r in logged]  # once per key, with a reason
    msg = logged[0].getMessage()
    assert msg.startswith("dropped") and len(msg.split(f"{inp}: ", 1)[1]) > 10, msg


class _FlakyEcho(EchoService):
    def on_text(self, msg: EchoText, key: str) -> None:
        if msg.text == "boom":
            raise RuntimeError("boom")
        super().on_text(msg, key)


def test_handler_error_counted_and_service_keeps_going(
        hub: tuple[zenoh.Session, str], fleet: str) -> None:
    s, ep = hub
    svc = _FlakyEcho(settings(ep, fleet))
    out = Collector(s, f"octodiff/{fleet}/r1/echo/out")
    with ServiceThread(svc):
        wait_for(lambda: svc.keys.alive("echo") in alive_keys(s, fleet), 5)
        put(s, svc.resolve_key("echo/in"), encode(EchoText(text="boom")))
        put(s, svc.resolve_key("echo/in"), encode(EchoText(text="ok", seq=2)))
        assert out.take(1)[0].seq == 2
        st = wait_for(lambda: (x := one_status(s, svc)).keys[0].handled == 1 and x, 5)
        assert st.handler_errors == 1 and st.published == 1
        assert "RuntimeError: boom" in (st.keys[0].last_error or "")
    out.close()


class _SlowEcho(EchoService):
    gate = threading.Event()
    entered = threading.Event()

    def on_text(self, msg: EchoText, key: str) -> None:
        if msg.seq == 0:
            self.entered.set()
            assert self.gate.wait(5.0)
        super().on_text(msg, key)


def test_full_queue_drops_oldest_and_status_answers_while_busy(
        hub: tuple[zenoh.Session, str], fleet: str) -> None:
    s, ep = hub
    svc = _SlowEcho(settings(ep, fleet, queue_size=2))
    out = Collector(s, f"octodiff/{fleet}/r1/echo/out")
    with ServiceThread(svc):
        wait_for(lambda: svc.keys.alive("echo") in alive_keys(s, fleet), 5)
        inp = svc.resolve_key("echo/in")
        put(s, inp, encode(EchoText(text="first", seq=0)))
        assert svc.entered.wait(3.0)  # the handler is now blocked on message 0
        for i in range(1, 5):
            put(s, inp, encode(EchoText(text=f"m{i}", seq=i)))
        # the status queryable answers from the Zenoh thread while the handler blocks
        st = wait_for(lambda: (x := one_status(s, svc)).received == 5 and x, 5)
        assert st.dropped == 2 and st.keys[0].queued == 2
        svc.gate.set()
        assert [m.seq for m in out.take(3)] == [0, 3, 4]  # 1 and 2 were the oldest
        assert out.nothing(0.2)
    out.close()


def test_live_params_put_and_cli(echo: tuple[EchoService, zenoh.Session, Collector],
                                 hub: tuple[zenoh.Session, str]) -> None:
    svc, s, out = echo
    inp = svc.resolve_key("echo/in")
    pkey = svc.keys.params("echo")
    assert param_state(s, pkey).values == {"prefix": "", "enabled": True}

    # what `octodiff param set` does: a ParamUpdate put on params/<service>
    put(s, pkey, encode(ParamUpdate(values={"prefix": ">> "}, request_id="r1")))
    ps = wait_for(lambda: (x := param_state(s, pkey)).last_request_id == "r1" and x, 5)
    assert ps.last_ok and ps.revision == 1 and ps.values["prefix"] == ">> "
    put(s, inp, encode(EchoText(text="a")))
    assert out.take(1)[0].text == ">> a"

    # invalid values: rejected, counted, old values kept (all or nothing)
    put(s, pkey, encode(ParamUpdate(values={"prefix": "x", "enabled": "maybe"},
                                    request_id="r2")))
    ps = wait_for(lambda: (x := param_state(s, pkey)).last_request_id == "r2" and x, 5)
    assert ps.last_ok is False and "enabled" in (ps.last_error or "")
    assert ps.values == {"prefix": ">> ", "enabled": True} and ps.rejected == 1
    put(s, pkey, encode(ParamUpdate(values={"nope": 1}, request_id="r3")))
    ps = wait_for(lambda: (x := param_state(s, pkey)).last_request_id == "r3" and x, 5)
    assert ps.last_ok is False and "unknown parameter" in (ps.last_error or "")
    put(s, pkey, b"\xc1 not msgpack")
    wait_for(lambda: param_state(s, pkey).rejected == 3, 5)
    assert svc.params == EchoParams(prefix=">> ", enabled=True)
    put(s, inp, encode(EchoText(text="b")))
    assert out.take(1)[0].text == ">> b"

    # a JSON object works too
    put(s, pkey, json.dumps({"enabled": False}).encode(), "application/json")
    wait_for(lambda: param_state(s, pkey).revision == 2, 5)
    put(s, inp, encode(EchoText(text="c")))
    assert out.nothing(0.3)

    # the CLI, in-process, through its own session
    _, ep = hub
    zopts = ["--fleet", svc.settings.fleet, "--mode", "peer", "--connect", ep,
             "--no-multicast", "--discover", "0.2", "--timeout", "3"]
    runner = CliRunner()
    r = runner.invoke(app, ["param", "set", "r1", "echo", 'prefix="cli: "', "enabled=true",
                            *zopts])
    assert r.exit_code == 0, r.output
    assert json.loads(r.stdout.splitlines()[-1])["values"] == {"prefix": "cli: ",
                                                               "enabled": True}
    put(s, inp, encode(EchoText(text="d")))
    assert out.take(1)[0].text == "cli: d"
    r = runner.invoke(app, ["param", "set", "r1", "echo", "enabled=maybe", *zopts])
    assert r.exit_code == 1 and "rejected" in r.output
    r = runner.invoke(app, ["param", "get", "r1", *zopts])
    assert r.exit_code == 0, r.output
    assert json.loads(r.stdout.splitlines()[-1])["values"]["prefix"] == "cli: "
    r = runner.invoke(app, ["status", "--format", "json", *zopts])
    assert r.exit_code == 0, r.output
    rows = json.loads(r.stdout)["services"]
    assert [(x["scope"], x["service"], x["alive"]) for x in rows] == [("r1", "echo", True)]
    assert rows[0]["param_updates"] == 3 and rows[0]["param_rejected"] == 4


def test_liveliness_and_clean_stop(hub: tuple[zenoh.Session, str], fleet: str) -> None:
    s, ep = hub
    svc = EchoService(settings(ep, fleet))
    t = ServiceThread(svc).start()
    token = svc.keys.alive("echo")
    wait_for(lambda: token in alive_keys(s, fleet), 5)
    t0 = time.monotonic()
    assert t.stop(timeout=1.0), "the service thread must end within a second"
    assert time.monotonic() - t0 < 1.0
    assert svc.stopped.is_set() and t.error is None
    wait_for(lambda: token not in alive_keys(s, fleet), timeout=3.0)
    assert statuses(s, svc.keys.status) == []
    with pytest.raises(RuntimeError, match="runs once"):
        svc.run(threading.Event())


def test_two_instances_share_a_scope(hub: tuple[zenoh.Session, str], fleet: str) -> None:
    s, ep = hub
    a = EchoService(settings(ep, fleet))
    b = EchoService(settings(ep, fleet, name="echo2", input="echo/in2", output="echo/out2",
                             params={"prefix": "2:"}))
    out2 = Collector(s, f"octodiff/{fleet}/r1/echo/out2")
    with ServiceThread(a), ServiceThread(b):
        wait_for(lambda: {a.keys.alive("echo"), b.keys.alive("echo2")} <= alive_keys(s, fleet), 5)
        assert sorted(x.service for x in statuses(s, f"octodiff/{fleet}/*/status")) == [
            "echo", "echo2"]
        put(s, b.resolve_key("echo/in2"), encode(EchoText(text="x")))
        assert out2.take(1)[0].text == "2:x"
    out2.close()


def test_run_many_shares_one_session(hub: tuple[zenoh.Session, str], fleet: str) -> None:
    s, ep = hub
    a = EchoService(settings(ep, fleet, robot="r1"))
    b = EchoService(settings(ep, fleet, robot="r2"))
    stop = threading.Event()
    result: list[int] = []
    th = threading.Thread(target=lambda: result.append(run_many([a, b], stop=stop)),
                          daemon=True)
    th.start()
    try:
        wait_for(lambda: {a.keys.alive("echo"), b.keys.alive("echo")} <= alive_keys(s, fleet), 5)
        assert a.session is b.session
        out = Collector(s, f"octodiff/{fleet}/r2/echo/out")
        put(s, f"octodiff/{fleet}/r2/echo/in", encode(EchoText(text="two")))
        assert out.take(1)[0].text == "two"
        out.close()
    finally:
        stop.set()
        th.join(5.0)
    assert not th.is_alive() and result == [0]


# --------------------------------------------------------------------------------------------
# Settings and Zenoh config
# --------------------------------------------------------------------------------------------


def test_settings_sources_and_precedence(tmp_path: Path, monkeypatch: pytest.MonkeyPatch
                                         ) -> None:
    (tmp_path / "z.json5").write_text('{ mode: "client" }')
    f = tmp_path / "echo.yaml"
    f.write_text("fleet: filefleet\nrobot: r7\nzenoh_config: z.json5\nqueue_size: 3\n"
                 "output: out/x\nparams: {prefix: 'f:'}\n")
    monkeypatch.setenv("OCTODIFF_ROBOT", "envrobot")
    monkeypatch.setenv("OCTODIFF_CONNECT", "tcp/127.0.0.1:1,tcp/127.0.0.1:2")
    st = EchoSettings.load(f, queue_size=9, fleet=None)
    assert st.fleet == "filefleet"  # file (None overrides are ignored)
    assert st.robot == "envrobot"  # env beats file
    assert st.queue_size == 9  # keyword beats all
    assert st.connect == ["tcp/127.0.0.1:1", "tcp/127.0.0.1:2"]
    assert st.zenoh_config == (tmp_path / "z.json5").resolve()  # relative to the file
    assert st.output == "out/x" and st.params == {"prefix": "f:"}
    assert EchoSettings.load(f, params={"enabled": False}).params == {"prefix": "f:",
                                                                     "enabled": False}
    svc = EchoService(st)
    assert svc.scope == "envrobot" and svc.params.prefix == "f:"
    assert svc.resolve_key("out/x") == "octodiff/filefleet/envrobot/out/x"
    assert svc.resolve_key("octodiff/a/b/c") == "octodiff/a/b/c"

    monkeypatch.delenv("OCTODIFF_ROBOT")
    assert EchoService(EchoSettings.load(None, fleet="f")).scope == "worldmodel"
    bad = tmp_path / "bad.yaml"
    bad.write_text("fleet: f\nqueu_size: 3\n")
    with pytest.raises(ValueError, match="queu_size"):
        EchoSettings.load(bad)
    with pytest.raises(ValueError):
        EchoSettings.load(None, fleet="a/b")
    with pytest.raises(ValueError, match="bad initial params"):
        EchoService(EchoSettings.load(None, params={"enabled": "maybe"}))
    with pytest.raises(ValueError, match="bad initial params"):
        EchoService(EchoSettings.load(None, params={"nope": 1}))


def test_robot_scoped_service_needs_a_robot() -> None:
    class RobotOnly(Service[ServiceSettings, Any]):
        name = "robotonly"
        scope_kind = "robot"

    with pytest.raises(ValueError, match="runs per robot"):
        RobotOnly(ServiceSettings.load(None))
    r = RobotOnly(ServiceSettings.load(None, robot="r1", fleet="f"))
    assert r.keys.alive("x") == "octodiff/f/r1/alive/x" and r.robot_keys.tf == "octodiff/f/r1/tf"
    assert r.worldmodel_keys.delta == "octodiff/f/worldmodel/delta"
    with pytest.raises(RuntimeError, match="worldmodel scope"):
        _ = EchoService(EchoSettings.load(None, robot="worldmodel")).robot_keys


def test_zenoh_config_overrides(tmp_path: Path) -> None:
    repo = Path(__file__).resolve().parents[1]
    cfg = zenoh_config(repo / "deploy/zenoh/robot.json5", mode="peer",
                       connect=["tcp/127.0.0.1:7000"], listen=["tcp/127.0.0.1:7001"],
                       multicast_scouting=True,
                       overrides={"scouting/multicast/interface": "lo"})
    assert json.loads(cfg.get_json("mode")) == "peer"
    assert json.loads(cfg.get_json("connect/endpoints")) == ["tcp/127.0.0.1:7000"]
    assert json.loads(cfg.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7001"]
    assert json.loads(cfg.get_json("scouting/multicast/enabled")) is True
    # without overrides the file's values stay
    cfg = zenoh_config(repo / "deploy/zenoh/robot.json5")
    assert json.loads(cfg.get_json("mode")) == "client"
    for f in ("laptop", "robot", "router", "server"):
        zenoh_config(repo / f"deploy/zenoh/{f}.json5")
    with pytest.raises(ZenohConfigError, match="not found"):
        zenoh_config(tmp_path / "none.json5")
    with pytest.raises(ZenohConfigError, match="mode"):
        zenoh_config(mode="bogus")  # type: ignore[arg-type]
    with pytest.raises(ZenohConfigError, match="Endpoints must be"):
        zenoh_config(connect=["nonsense"])
    (tmp_path / "broken.json5").write_text("{ mode: ")
    with pytest.raises(ZenohConfigError, match="broken.json5"):
        zenoh_config(tmp_path / "broken.json5")
