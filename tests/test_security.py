"""The secure deployment (deploy/secure): TLS with client certificates, passwords and the ACL,
on a real router-mode Zenoh session on loopback.

Every key, certificate and password here is a TEST FIXTURE made at test time in a temporary
directory by deploy/secure/make-certs.sh; nothing secret is in the repository.

The router runs the committed ``deploy/secure/router.json5`` (fleet ``site1``, robots ``r1``
and ``r2``) with only its file paths and listen endpoint replaced. "Never reaches" is shown
without sleeping on a guess: Zenoh keeps one session's messages in order, so a sender's
forbidden put followed by a round trip through the router, then a round trip of the
receiver, leaves the forbidden sample (had it been forwarded) in the receiver's FIFO queue.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest
import zenoh
from netutil import free_port

from octodiff.common.codec import ZENOH_ENCODING, decode, encode
from octodiff.common.keys import RobotKeys, WorldModelKeys, alive_selector
from octodiff.services import secure_config as S
from octodiff.services.base import ParamState, ParamUpdate, ServiceStatus, ServiceThread
from octodiff.services.echo import EchoService, EchoSettings, EchoText
from octodiff.services.session import CallbackThreads, zenoh_config

WATCHDOG_SECONDS = 60

REPO = Path(__file__).resolve().parents[1]
SECURE = REPO / "deploy" / "secure"
MAKE_CERTS = SECURE / "make-certs.sh"
FLEET = "site1"
ROBOTS = ("r1", "r2")
WM = WorldModelKeys(FLEET)
R1, R2 = RobotKeys(FLEET, "r1"), RobotKeys(FLEET, "r2")
# Refused opens give up after this (the committed configs retry for ever).
FAIL_MS = 500
WAIT = 5.0

pytestmark = pytest.mark.skipif(shutil.which("openssl") is None,
                                reason="openssl not installed: cannot make test certificates")


def make_certs(out: Path, *args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(["bash", str(MAKE_CERTS), "-o", str(out), *args],
                          capture_output=True, text=True, timeout=60)


def router_cfg(certs: Path, port: int) -> zenoh.Config:
    """The committed router config, its certificate paths pointed at ``certs``."""
    tls = "transport/link/tls/"
    return zenoh_config(SECURE / "router.json5", listen=[f"tls/127.0.0.1:{port}"], overrides={
        tls + "root_ca_certificate": str(certs / "ca.crt"),
        tls + "listen_private_key": str(certs / "router.key"),
        tls + "listen_certificate": str(certs / "router.crt"),
        "transport/auth/usrpwd/dictionary_file": str(certs / "passwords.txt"),
    })


def client_cfg(certs: Path, name: str, port: int, **overrides: Any) -> zenoh.Config:
    """The generated config of client ``name``, giving up after FAIL_MS when refused."""
    base = {"connect/timeout_ms": FAIL_MS, "connect/exit_on_failure": True}
    return zenoh_config(certs / f"{name}.json5", connect=[f"tls/localhost:{port}"],
                        overrides={**base, **overrides})


def drain(sub: Any) -> list[tuple[str, bytes]]:
    out = []
    while (s := sub.try_recv()) is not None:
        out.append((str(s.key_expr), s.payload.to_bytes()))
    return out


def wait_samples(sub: Any, n: int) -> list[tuple[str, bytes]]:
    """At least ``n`` samples from ``sub`` (fewer only if WAIT runs out)."""
    got: list[tuple[str, bytes]] = []
    deadline = time.monotonic() + WAIT
    while len(got) < n and time.monotonic() < deadline:
        got += drain(sub)
        if len(got) < n:
            time.sleep(0.01)
    return got


def replies(session: zenoh.Session, selector: str, timeout: float = 2.0) -> list[bytes]:
    return [r.ok.payload.to_bytes() for r in session.get(selector, timeout=timeout)
            if r.ok is not None]


def tokens(session: zenoh.Session, selector: str) -> list[str]:
    """The liveliness tokens ``session`` sees under ``selector``."""
    return [str(r.ok.key_expr) for r in session.liveliness().get(selector, timeout=1.0)
            if r.ok is not None]


@dataclass
class Fleet:
    certs: Path
    port: int
    router: zenoh.Session
    sessions: dict[str, zenoh.Session]
    cb: CallbackThreads = field(default_factory=CallbackThreads)

    def __getitem__(self, name: str) -> zenoh.Session:
        return self.sessions[name]

    def sync(self, sender: str, receiver: str) -> None:
        """Round trips through the router of ``sender`` then ``receiver``: everything the
        router forwarded from ``sender`` before is now in ``receiver``'s queues."""
        for name in (sender, receiver):
            # Robots and planner may all read the World Model state (the planner answers it);
            # the planner's own query goes to r1's map instead (its queryable is local).
            key = R1.map_full if name == S.PLANNER else WM.state
            assert replies(self.sessions[name], key), f"{name}: no reply on {key}"

    def zids(self) -> set[str]:
        return {str(t.zid) for t in self.router.info.transports()}


@pytest.fixture(scope="module")
def certs(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """TEST FIXTURE PKI: CA, router, planner, r1, r2 and r3 (r3 is not in the ACL)."""
    d = tmp_path_factory.mktemp("pki")
    done = make_certs(d, "r1", "r2", "r3")
    assert done.returncode == 0, done.stderr
    S.write_configs(FLEET, ["r1", "r2", "r3"], d)
    return d


@pytest.fixture(scope="module")
def fleet(certs: Path) -> Iterator[Fleet]:
    port = free_port()
    router = zenoh.open(router_cfg(certs, port))
    f = Fleet(certs, port, router, {})
    try:
        for name in (S.PLANNER, *ROBOTS):
            f.sessions[name] = zenoh.open(client_cfg(certs, name, port))
        ents = [
            f.cb.declare(f[S.PLANNER].declare_queryable, WM.state,
                         lambda q: q.reply(WM.state, b"state-from-planner")),
            f.cb.declare(f["r1"].declare_queryable, R1.map_full,
                         lambda q: q.reply(R1.map_full, b"map-of-r1")),
        ]
        yield f
        for e in ents:
            e.undeclare()
    finally:
        for s in f.sessions.values():
            s.close()
        router.close()
        f.cb.join()


# --------------------------------------------------------------------------------------------
# Who may connect
# --------------------------------------------------------------------------------------------

BAD_ZID = "5ec0"


@pytest.mark.parametrize("case", ["no password", "wrong password", "no client certificate",
                                  "certificate of another CA", "plain tcp"])
def test_client_without_valid_credentials_cannot_connect(fleet: Fleet, case: str,
                                                         tmp_path: Path) -> None:
    tls = "transport/link/tls/"
    over: dict[str, Any] = {"id": BAD_ZID}
    connect = None
    if case == "no password":
        over["transport/auth/usrpwd"] = {}
    elif case == "wrong password":
        over["transport/auth/usrpwd/password"] = "not-the-password"
    elif case == "no client certificate":
        over[tls + "enable_mtls"] = False
        over[tls + "connect_private_key"] = None
        over[tls + "connect_certificate"] = None
    elif case == "certificate of another CA":
        # Same name, same password, but signed by a CA the router does not trust.
        other = tmp_path / "other"
        assert make_certs(other, "r1").returncode == 0
        over[tls + "connect_private_key"] = str(other / "r1.key")
        over[tls + "connect_certificate"] = str(other / "r1.crt")
    else:
        connect = [f"tcp/127.0.0.1:{fleet.port}"]
        over["transport/link/protocols"] = ["tcp"]
    cfg = client_cfg(fleet.certs, "r1", fleet.port, **over)
    if connect:
        cfg.insert_json5("connect/endpoints", f'["{connect[0]}"]')
    with pytest.raises(zenoh.ZError, match="Unable to connect"):
        zenoh.open(cfg)
    assert BAD_ZID not in fleet.zids()
    # The legitimate r1 is still connected and still served.
    assert replies(fleet["r1"], WM.state) == [b"state-from-planner"]


def test_certificate_and_password_of_different_nodes_give_no_rights(fleet: Fleet) -> None:
    # r1's certificate with r2's user and password: both checks pass, no ACL subject matches.
    pw = S.read_passwords(fleet.certs / "passwords.txt")["r2"]
    mixed = client_cfg(fleet.certs, "r1", fleet.port, id=BAD_ZID + "1", **{
        "transport/auth/usrpwd/user": "r2", "transport/auth/usrpwd/password": pw})
    _assert_can_do_nothing(fleet, mixed, "r2")


def test_unknown_client_with_valid_credentials_can_do_nothing(fleet: Fleet) -> None:
    # r3 has a CA-signed certificate and a password, but the router's ACL does not name it.
    _assert_can_do_nothing(fleet, client_cfg(fleet.certs, "r3", fleet.port, id=BAD_ZID + "3"),
                           "r3")


def _assert_can_do_nothing(fleet: Fleet, cfg: zenoh.Config, scope: str) -> None:
    watch = fleet[S.PLANNER].declare_subscriber(f"octodiff/{FLEET}/**")
    with zenoh.open(cfg) as s:
        assert str(s.info.zid()) in fleet.zids()  # connected...
        wm_sub = s.declare_subscriber(WM.delta)
        s.put(f"octodiff/{FLEET}/{scope}/changes", b"from-outsider")
        s.put(WM.delta, b"from-outsider")
        # ...but its queries are dropped too, so this only waits out the timeout.
        assert replies(s, WM.state, timeout=0.5) == []
        assert replies(s, R1.map_full, timeout=0.5) == []
        fleet[S.PLANNER].put(WM.delta, b"real-delta")
        fleet.sync(S.PLANNER, "r1")
        # Reads nothing either (its own put comes back to it locally, inside its session).
        assert drain(wm_sub) == [(WM.delta, b"from-outsider")]
        wm_sub.undeclare()
    got = drain(watch)
    watch.undeclare()
    assert (WM.delta, b"real-delta") in got
    assert not [g for g in got if g[1] == b"from-outsider"]


# --------------------------------------------------------------------------------------------
# What a robot may do
# --------------------------------------------------------------------------------------------


def test_robot_publishes_under_its_prefix_and_planner_receives(fleet: Fleet) -> None:
    # The worldmodel service's subscription: every robot's changes.
    sub = fleet[S.PLANNER].declare_subscriber(f"octodiff/{FLEET}/*/changes")
    try:
        fleet.sync(S.PLANNER, "r1")
        fleet["r1"].put(R1.changes, b"r1-changes")
        assert wait_samples(sub, 1) == [(R1.changes, b"r1-changes")]
    finally:
        sub.undeclare()


def test_robot_cannot_publish_under_another_robots_prefix(fleet: Fleet) -> None:
    sub = fleet[S.PLANNER].declare_subscriber(f"octodiff/{FLEET}/**")
    r2_sub = fleet["r2"].declare_subscriber(R2.all)
    try:
        fleet.sync(S.PLANNER, "r2")
        for k in (R2.changes, R2.cloud, R2.params("mapper")):
            fleet["r1"].put(k, b"spoofed-by-r1")
        fleet["r1"].delete(R2.changes)
        fleet["r1"].put(R1.changes, b"r1-own")  # allowed: proves r1's link works
        fleet.sync("r1", S.PLANNER)
        fleet.sync("r1", "r2")
        assert drain(sub) == [(R1.changes, b"r1-own")]
        assert drain(r2_sub) == []
        # r2 itself publishes there fine.
        fleet["r2"].put(R2.changes, b"r2-own")
        assert wait_samples(sub, 1) == [(R2.changes, b"r2-own")]
    finally:
        sub.undeclare()
        r2_sub.undeclare()


def test_robot_cannot_write_worldmodel_keys(fleet: Fleet) -> None:
    watch = {n: fleet[n].declare_subscriber(WM.all) for n in (S.PLANNER, "r2")}
    # A forged World Model answer from r1 must not reach the robots querying the state.
    fake = fleet.cb.declare(fleet["r1"].declare_queryable, WM.state,
                            lambda q: q.reply(WM.state, b"forged-state"))
    token = fleet["r1"].liveliness().declare_token(WM.alive("worldmodel"))
    try:
        fleet.sync(S.PLANNER, "r2")
        for k in (WM.delta, WM.notify, WM.state, WM.params("worldmodel")):
            fleet["r1"].put(k, b"forged-by-r1")
        fleet["r1"].delete(WM.delta)
        fleet.sync("r1", S.PLANNER)
        fleet.sync("r1", "r2")
        assert drain(watch[S.PLANNER]) == []
        assert drain(watch["r2"]) == []
        assert replies(fleet["r2"], WM.state) == [b"state-from-planner"]
        assert tokens(fleet["r2"], alive_selector(FLEET, "worldmodel")) == []
    finally:
        token.undeclare()
        fake.undeclare()
        for sub in watch.values():
            sub.undeclare()


def test_planner_writes_worldmodel_and_robots_receive(fleet: Fleet) -> None:
    subs = {r: fleet[r].declare_subscriber(WM.delta) for r in ROBOTS}
    token = fleet[S.PLANNER].liveliness().declare_token(WM.alive("worldmodel"))
    try:
        fleet.sync("r1", "r2")
        fleet[S.PLANNER].put(WM.delta, b"delta-1")
        for r in ROBOTS:
            assert wait_samples(subs[r], 1) == [(WM.delta, b"delta-1")], r
            assert replies(fleet[r], WM.state) == [b"state-from-planner"]
        assert tokens(fleet["r2"], alive_selector(FLEET, "worldmodel")) == \
            [WM.alive("worldmodel")]
    finally:
        token.undeclare()
        for sub in subs.values():
            sub.undeclare()


def test_robot_cannot_read_another_robots_data(fleet: Fleet) -> None:
    sub = fleet["r2"].declare_subscriber(R1.changes)
    wide = fleet["r2"].declare_subscriber(f"octodiff/{FLEET}/**")  # refused as a whole
    token = fleet["r1"].liveliness().declare_token(R1.alive("mapper"))
    try:
        fleet.sync(S.PLANNER, "r2")
        fleet["r1"].put(R1.changes, b"r1-private")
        fleet.sync("r1", "r2")
        assert drain(sub) == [] and drain(wide) == []
        assert replies(fleet["r2"], R1.map_full, timeout=0.5) == []
        assert replies(fleet[S.PLANNER], R1.map_full) == [b"map-of-r1"]
        seen = {n: tokens(fleet[n], alive_selector(FLEET, "r1")) for n in (S.PLANNER, "r2")}
        assert seen == {S.PLANNER: [R1.alive("mapper")], "r2": []}
    finally:
        token.undeclare()
        sub.undeclare()
        wide.undeclare()


def test_planner_sets_robot_params_but_not_robot_data(fleet: Fleet) -> None:
    sub = fleet["r1"].declare_subscriber(R1.all)
    try:
        fleet.sync(S.PLANNER, "r1")
        fleet[S.PLANNER].put(R1.changes, b"planner-forged")
        fleet[S.PLANNER].put(R1.params("mapper"), b'{"max_range": 3.0}')
        assert wait_samples(sub, 1) == [(R1.params("mapper"), b'{"max_range": 3.0}')]
        fleet.sync(S.PLANNER, "r1")
        assert drain(sub) == []
    finally:
        sub.undeclare()


def test_a_robot_service_runs_under_the_acl(fleet: Fleet) -> None:
    # The service framework's keys (status, params, alive) all live under the robot's prefix,
    # so a real service with the robot's secure config works, and the planner can watch it
    # and set its live parameters.
    svc = EchoService(EchoSettings(fleet=FLEET, robot="r1",
                                   zenoh_config=fleet.certs / "r1.json5",
                                   connect=[f"tls/localhost:{fleet.port}"]))
    out = fleet[S.PLANNER].declare_subscriber(svc.resolve_key("echo/out"))
    planner = fleet[S.PLANNER]
    with ServiceThread(svc):
        deadline = time.monotonic() + WAIT
        while R1.alive("echo") not in tokens(planner, alive_selector(FLEET, "r1")):
            assert time.monotonic() < deadline, "the planner never saw the service's token"
            time.sleep(0.05)
        status = [decode(r.ok.payload.to_bytes(), ServiceStatus)
                  for r in planner.get(R1.status, timeout=2.0) if r.ok is not None]
        assert [st.service for st in status] == ["echo"]
        planner.put(R1.params("echo"), encode(ParamUpdate(values={"prefix": "> "},
                                                          request_id="p1")),
                    encoding=zenoh.Encoding(ZENOH_ENCODING))
        while True:
            st = [decode(r.ok.payload.to_bytes(), ParamState)
                  for r in planner.get(R1.params("echo"), timeout=2.0) if r.ok is not None]
            if st and st[0].last_request_id == "p1":
                break
            assert time.monotonic() < deadline, "the parameter update was not applied"
            time.sleep(0.05)
        fleet["r1"].put(svc.resolve_key("echo/in"), encode(EchoText(text="hi")),
                        encoding=zenoh.Encoding(ZENOH_ENCODING))
        got = wait_samples(out, 1)
        assert [decode(b, EchoText).text for _, b in got] == ["> hi"]
    out.undeclare()


# --------------------------------------------------------------------------------------------
# Rotation
# --------------------------------------------------------------------------------------------


def test_rotating_a_robot_refuses_its_old_password(certs: Path, tmp_path: Path) -> None:
    d = tmp_path / "pki"
    shutil.copytree(certs, d)
    S.write_configs(FLEET, ["r1", "r2"], d)
    stolen = (d / "r1.json5").read_text().replace("/r1.", "/old-r1.")
    for ext in ("crt", "key"):
        shutil.copy2(d / f"r1.{ext}", d / f"old-r1.{ext}")
    old = {n: (d / f"{n}.crt").read_bytes() for n in ("r1", "r2", "planner", "ca")}
    done = make_certs(d, "-r", "r1")
    assert done.returncode == 0, done.stderr
    new = {n: (d / f"{n}.crt").read_bytes() for n in old}
    assert [n for n in old if new[n] != old[n]] == ["r1"]  # only r1 was renewed
    S.write_configs(FLEET, ["r1", "r2"], d)
    (d / "old-r1.json5").write_text(stolen)  # old certificate, old password
    # Old certificate, new password: Zenoh checks no revocation list, so the certificate
    # alone cannot be revoked; the password (and the ACL) is what rotation takes away.
    (d / "old-cert-r1.json5").write_text((d / "r1.json5").read_text()
                                         .replace("/r1.", "/old-r1."))
    port = free_port()
    with zenoh.open(router_cfg(d, port)) as router:
        with pytest.raises(zenoh.ZError, match="Unable to connect"):
            zenoh.open(client_cfg(d, "old-r1", port))
        for name in ("r1", "old-cert-r1"):
            with zenoh.open(client_cfg(d, name, port)) as s:
                assert str(s.info.zid()) in {str(t.zid) for t in router.info.transports()}


# --------------------------------------------------------------------------------------------
# The files themselves
# --------------------------------------------------------------------------------------------


def test_committed_examples_are_what_the_generator_writes(tmp_path: Path) -> None:
    S.write_configs(FLEET, list(ROBOTS), "deploy/secure/certs", tmp_path, example=True)
    for name in ("router.json5", "robot.json5", "planner.json5"):
        assert (tmp_path / name).read_text() == (SECURE / name).read_text(), \
            f"deploy/secure/{name} is stale: python -m octodiff.services.secure_config " \
            "--fleet site1 --certs deploy/secure/certs --out deploy/secure --example r1 r2"
    for name in ("robot.json5", "planner.json5"):
        assert S.PASSWORD_PLACEHOLDER in (SECURE / name).read_text()


def test_no_secrets_committed() -> None:
    def git(*args: str) -> subprocess.CompletedProcess[str]:
        return subprocess.run(["git", *args], cwd=REPO, capture_output=True, text=True,
                              check=False)

    tracked = git("ls-files", "deploy")
    if tracked.returncode != 0:
        pytest.skip("not a git checkout")
    assert not [f for f in tracked.stdout.split()
                if f.endswith((".key", ".crt", ".srl", "passwords.txt"))]
    # make-certs.sh's default output is ignored, as are stray keys and password files.
    for path in ("deploy/secure/certs/ca.key", "deploy/secure/certs/r1.json5",
                 "deploy/secure/r1.key", "deploy/secure/passwords.txt"):
        assert git("check-ignore", "-q", path).returncode == 0, path
    assert git("check-ignore", "-q", "deploy/secure/router.json5").returncode == 1


def test_generated_client_configs_hold_the_passwords_privately(certs: Path) -> None:
    pw = S.read_passwords(certs / "passwords.txt")
    assert set(pw) == {"planner", "r1", "r2", "r3"} and len(set(pw.values())) == 4
    for name in pw:
        cfg = zenoh_config(certs / f"{name}.json5")
        assert json.loads(cfg.get_json("transport/auth/usrpwd/password")) == pw[name]
        assert json.loads(cfg.get_json("transport/auth/usrpwd/user")) == name
        assert (certs / f"{name}.json5").stat().st_mode & 0o077 == 0
        assert (certs / f"{name}.key").stat().st_mode & 0o077 == 0
    assert (certs / "passwords.txt").stat().st_mode & 0o077 == 0


def test_make_certs_keeps_existing_and_adds_new_robots(tmp_path: Path) -> None:
    assert make_certs(tmp_path, "r1").returncode == 0
    before = {p.name: p.read_bytes() for p in tmp_path.iterdir()}
    done = make_certs(tmp_path, "r1", "r9")
    assert done.returncode == 0, done.stderr
    after = {p.name: p.read_bytes() for p in tmp_path.iterdir()}
    for name in ("ca.crt", "ca.key", "r1.crt", "r1.key", "router.crt", "planner.key"):
        assert after[name] == before[name], name
    assert "r9.crt" in after and "r9.crt" not in before
    assert set(S.read_passwords(tmp_path / "passwords.txt")) == {"planner", "r1", "r9"}
    text = subprocess.run(["openssl", "x509", "-in", str(tmp_path / "r9.crt"), "-noout",
                           "-subject", "-ext", "extendedKeyUsage"], capture_output=True,
                          text=True, check=True).stdout
    assert "CN = r9" in text and "Client Authentication" in text


def test_make_certs_router_names_its_hosts(tmp_path: Path) -> None:
    done = make_certs(tmp_path, "-H", "router.site1.lan", "-H", "10.1.2.3", "r1")
    assert done.returncode == 0, done.stderr
    san = subprocess.run(["openssl", "x509", "-in", str(tmp_path / "router.crt"), "-noout",
                          "-ext", "subjectAltName"], capture_output=True, text=True,
                         check=True).stdout
    for want in ("DNS:localhost", "IP Address:127.0.0.1", "DNS:router.site1.lan",
                 "IP Address:10.1.2.3"):
        assert want in san


@pytest.mark.parametrize("args, message", [
    (["a/b"], "robot name 'a/b'"),
    (["worldmodel"], "'worldmodel' is reserved"),
    (["-d", "0", "r1"], "-d DAYS"),
    (["-H", "bad host", "r1"], "-H host 'bad host'"),
])
def test_make_certs_refuses_bad_input(tmp_path: Path, args: list[str], message: str) -> None:
    done = make_certs(tmp_path / "out", *args)
    assert done.returncode == 2 and message in done.stderr
    assert not (tmp_path / "out").exists()


# --------------------------------------------------------------------------------------------
# Bad input to the generator
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("call, message", [
    (lambda: S.access_control(FLEET, []), "no robots"),
    (lambda: S.access_control(FLEET, ["r1", "r1"]), "'r1' is listed twice"),
    (lambda: S.access_control(FLEET, ["planner"]), "'planner': the name is reserved"),
    (lambda: S.access_control(FLEET, ["router"]), "'router': the name is reserved"),
    (lambda: S.access_control(FLEET, ["worldmodel"]), "'worldmodel' is reserved"),
    (lambda: S.access_control(FLEET, ["r/1"]), "robot 'r/1'"),
    (lambda: S.access_control("site 1", ["r1"]), "fleet 'site 1'"),
    (lambda: S.router_config(FLEET, ["r1"], "/c", listen=["tcp/0.0.0.0:7447"]),
     "must be tls/"),
    (lambda: S.client_config("r1", "/c", "pw", connect=["tcp/h:7447"]), "must be tls/"),
])
def test_generator_refuses_bad_fleets(call: Callable[[], object], message: str) -> None:
    with pytest.raises(S.SecureConfigError, match=message):
        call()


def test_generator_writes_nothing_when_a_password_is_missing(certs: Path,
                                                            tmp_path: Path) -> None:
    with pytest.raises(S.SecureConfigError, match="no password for r7"):
        S.write_configs(FLEET, ["r1", "r7"], certs, tmp_path)
    assert list(tmp_path.iterdir()) == []
    (tmp_path / "passwords.txt").write_text("planner:x\nr1\n")
    with pytest.raises(S.SecureConfigError, match=r"passwords.txt:2: expected 'user:password'"):
        S.write_configs(FLEET, ["r1"], tmp_path)
    assert [p.name for p in tmp_path.iterdir()] == ["passwords.txt"]


def test_cli_writes_the_fleet_configs(certs: Path, tmp_path: Path) -> None:
    code = S.main(["--fleet", FLEET, "--certs", str(certs), "--out", str(tmp_path),
                   "--connect", "tls/router.site1.lan:7447", "r1", "r2"])
    assert code == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == \
        ["planner.json5", "r1.json5", "r2.json5", "router.json5"]
    cfg = zenoh_config(tmp_path / "r2.json5")
    assert json.loads(cfg.get_json("connect/endpoints")) == ["tls/router.site1.lan:7447"]
    assert S.main(["--fleet", FLEET, "--certs", str(certs), "--out", str(tmp_path / "x"),
                   "r1"]) == 2
    assert not (tmp_path / "x").exists()
