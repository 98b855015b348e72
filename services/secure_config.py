"""Secure Zenoh configs for one fleet: TLS with client certificates, passwords, access control.

The router's access control names every robot, so its config is built from the fleet's robot
list rather than written by hand. Who is who (see ``docs/operations.md``, Secure deployment):

* Each client is identified twice, and a subject of the ACL needs both: the common name of its
  client certificate (mTLS, from ``deploy/secure/make-certs.sh``) and its user name (Zenoh's
  user/password authentication). Both are the node's name: ``planner`` or the robot's name.
* A robot may do anything under its own prefix ``octodiff/<fleet>/<robot>/**`` (its services
  talk to each other through the router) and may *read* the World Model
  ``octodiff/<fleet>/worldmodel/**`` (subscribe, query, see liveliness); nothing else.
* The planner reads the whole fleet, is the only writer of ``worldmodel/**``, and may set
  robots' live parameters (``<robot>/params/*``).
* Anyone else, including a client with a valid certificate and password whose name is not in
  the list, matches no subject and gets the default: deny everything.

Only ``tls/`` links are accepted. Zenoh matches an ACL rule when the rule's key expression
*includes* the message's, so a robot that subscribes to ``octodiff/<fleet>/**`` is refused
outright; it must subscribe to the World Model keys themselves.

    python -m octodiff.services.secure_config --fleet site1 --certs /etc/octodiff/secure \\
        --connect tls/router.site1.lan:7447 r1 r2 r3

writes ``router.json5``, ``planner.json5`` and one ``<robot>.json5`` into the certificates
directory (the client files hold passwords: mode 0600). ``--example`` writes the
password-free files committed in ``deploy/secure/``. The same files work with ``zenohd -c``.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

from octodiff.common import keys as K

__all__ = [
    "DEFAULT_CONNECT",
    "DEFAULT_LISTEN",
    "PASSWORD_PLACEHOLDER",
    "PLANNER",
    "SecureConfigError",
    "access_control",
    "client_config",
    "main",
    "read_passwords",
    "render_json5",
    "router_config",
    "write_configs",
]

#: The planner's node name: its certificate's common name and its user name.
PLANNER = "planner"
#: The router's certificate name (make-certs.sh); not a client, so no ACL subject.
ROUTER = "router"
DEFAULT_LISTEN = ("tls/0.0.0.0:7447",)
DEFAULT_CONNECT = ("tls/localhost:7447",)
#: What the committed example client configs carry instead of a password (it fails to log
#: in, so a forgotten replacement is refused rather than half-working).
PASSWORD_PLACEHOLDER = "REPLACE-ME-with-the-password-in-passwords.txt"
PASSWORDS_FILE = "passwords.txt"

# Every message kind Zenoh's ACL knows (zenoh_config::AclMessage).
_ALL = ("put", "delete", "declare_subscriber", "query", "reply", "declare_queryable",
        "liveliness_token", "liveliness_query", "declare_liveliness_subscriber")
# Reading, split by direction: what a reader sends to the router (ingress) and what the
# router sends it (egress). Declarations flow out so publishers and queriers see matches.
_READ_IN = ("declare_subscriber", "query", "liveliness_query", "declare_liveliness_subscriber")
_READ_OUT = ("put", "delete", "reply", "declare_subscriber", "declare_queryable",
             "liveliness_token")


class SecureConfigError(ValueError):
    """A fleet description that cannot become a secure config (a bad or reserved name, a
    duplicate robot, a missing password)."""


def _robots(robots: Iterable[str]) -> list[str]:
    out: list[str] = []
    for r in robots:
        try:
            K.RobotKeys("fleet", r)  # the key scheme's own rules for a robot name
        except K.KeyNameError as e:
            raise SecureConfigError(str(e)) from None
        if r in (PLANNER, ROUTER):
            raise SecureConfigError(f"robot {r!r}: the name is reserved for the {r}'s "
                                    "certificate")
        if r in out:
            raise SecureConfigError(f"robot {r!r} is listed twice")
        out.append(r)
    if not out:
        raise SecureConfigError("no robots given")
    return out


def _fleet(fleet: str) -> str:
    try:
        return K.validate_name(fleet, "fleet")
    except K.KeyNameError as e:
        raise SecureConfigError(str(e)) from None


def _rule(rule_id: str, messages: Sequence[str], flows: Sequence[str],
          key_exprs: Sequence[str]) -> dict[str, Any]:
    return {"id": rule_id, "messages": list(messages), "flows": list(flows),
            "permission": "allow", "key_exprs": list(key_exprs)}


def access_control(fleet: str, robots: Iterable[str]) -> dict[str, Any]:
    """The router's ``access_control`` section (default deny) for ``fleet`` and ``robots``."""
    fleet = _fleet(fleet)
    names = _robots(robots)
    wm = K.WorldModelKeys(fleet)
    fleet_all = K.fleet_selector(fleet)
    rules = [
        _rule("worldmodel-read-in", _READ_IN, ["ingress"], [wm.all]),
        _rule("worldmodel-read-out", _READ_OUT, ["egress"], [wm.all]),
        _rule("planner-worldmodel", _ALL, ["ingress", "egress"], [wm.all]),
        _rule("planner-read-in", _READ_IN, ["ingress"], [fleet_all]),
        _rule("planner-read-out", _READ_OUT, ["egress"], [fleet_all]),
        _rule("planner-params", ["put"], ["ingress"], [K.fleet_selector(fleet, "params")]),
    ]
    robot_rules = ["worldmodel-read-in", "worldmodel-read-out"]
    subjects = [{"id": PLANNER, "cert_common_names": [PLANNER], "usernames": [PLANNER]}]
    policies: list[dict[str, Any]] = [{
        "id": PLANNER,
        "rules": ["planner-worldmodel", "planner-read-in", "planner-read-out",
                  "planner-params"],
        "subjects": [PLANNER],
    }]
    for r in names:
        rules.append(_rule(f"robot-{r}", _ALL, ["ingress", "egress"],
                           [K.robot_selector(fleet, r)]))
        subjects.append({"id": f"robot-{r}", "cert_common_names": [r], "usernames": [r]})
        policies.append({"id": f"robot-{r}", "rules": [f"robot-{r}", *robot_rules],
                         "subjects": [f"robot-{r}"]})
    return {"enabled": True, "default_permission": "deny", "rules": rules,
            "subjects": subjects, "policies": policies}


def _tls_only() -> dict[str, Any]:
    return {"protocols": ["tls"]}


def router_config(fleet: str, robots: Iterable[str], certs: str | Path, *,
                  listen: Sequence[str] = DEFAULT_LISTEN) -> dict[str, Any]:
    """The router's config: TLS listeners only, client certificates required (mTLS), the
    ``passwords.txt`` dictionary of ``certs``, and :func:`access_control`. Paths are written
    as given (a relative ``certs`` is resolved from the router's working directory)."""
    if not listen or any(not ep.startswith("tls/") for ep in listen):
        raise SecureConfigError(f"listen endpoints {list(listen)}: all must be tls/HOST:PORT")
    c = Path(certs)
    return {
        "mode": "router",
        "listen": {"endpoints": list(listen)},
        "scouting": {"multicast": {"enabled": False}},
        "transport": {
            "link": {**_tls_only(), "tls": {
                "root_ca_certificate": str(c / "ca.crt"),
                "listen_private_key": str(c / f"{ROUTER}.key"),
                "listen_certificate": str(c / f"{ROUTER}.crt"),
                "enable_mtls": True,
            }},
            "auth": {"usrpwd": {"dictionary_file": str(c / PASSWORDS_FILE)}},
        },
        "access_control": access_control(fleet, robots),
    }


def client_config(name: str, certs: str | Path, password: str | None, *,
                  connect: Sequence[str] = DEFAULT_CONNECT) -> dict[str, Any]:
    """The config of client ``name`` (``planner`` or a robot): its certificate and key in
    ``certs``, its ``password`` (``None``: :data:`PASSWORD_PLACEHOLDER`), retrying the
    router for ever like ``deploy/zenoh/robot.json5``."""
    if name != PLANNER:
        _robots([name])
    if not connect or any(not ep.startswith("tls/") for ep in connect):
        raise SecureConfigError(f"connect endpoints {list(connect)}: all must be "
                                "tls/HOST:PORT (HOST as in the router's certificate)")
    c = Path(certs)
    return {
        "mode": "client",
        "connect": {"endpoints": list(connect), "timeout_ms": -1, "exit_on_failure": False},
        "scouting": {"multicast": {"enabled": False}},
        "transport": {
            "link": {**_tls_only(), "tls": {
                "root_ca_certificate": str(c / "ca.crt"),
                "enable_mtls": True,
                "connect_private_key": str(c / f"{name}.key"),
                "connect_certificate": str(c / f"{name}.crt"),
            }},
            "auth": {"usrpwd": {"user": name,
                                "password": PASSWORD_PLACEHOLDER if password is None
                                else password}},
        },
    }


def _dump(value: Any, indent: int) -> str:
    # JSON, one key per line, but a list of plain values on one line: a rule stays readable.
    pad = "  " * (indent + 1)
    if isinstance(value, Mapping):
        if not value:
            return "{}"
        items = [f"{pad}{json.dumps(str(k))}: {_dump(v, indent + 1)}" for k, v in value.items()]
        return "{\n" + ",\n".join(items) + "\n" + "  " * indent + "}"
    if isinstance(value, list | tuple):
        if all(not isinstance(v, Mapping | list | tuple) for v in value):
            return json.dumps(list(value))
        return "[\n" + ",\n".join(pad + _dump(v, indent + 1) for v in value) + "\n" \
            + "  " * indent + "]"
    return json.dumps(value)


def render_json5(config: Mapping[str, Any], header: str) -> str:
    """``config`` as a json5 file (JSON is json5) under ``//`` comment lines of ``header``."""
    lines = [f"// {line}".rstrip() for line in header.strip().splitlines()]
    return "\n".join(lines) + "\n" + _dump(config, 0) + "\n"


def read_passwords(path: str | Path) -> dict[str, str]:
    """The ``user:password`` lines of a Zenoh usrpwd dictionary (``passwords.txt``)."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as e:
        raise SecureConfigError(f"password file {str(p)!r}: {e.strerror}") from None
    out: dict[str, str] = {}
    for n, line in enumerate(text.splitlines(), 1):
        if not line.strip():
            continue
        user, sep, pw = line.partition(":")
        if not sep or not user.strip() or not pw.strip():
            raise SecureConfigError(f"{p}:{n}: expected 'user:password'")
        out[user.strip()] = pw.strip()
    return out


def _header(what: str, fleet: str, robots: Sequence[str], extra: str = "") -> str:
    return (f"{what} of fleet {fleet!r} (robots: {', '.join(robots)}).\n"
            "Generated by `python -m octodiff.services.secure_config`; regenerate it rather "
            "than edit it.\n" + extra)


def _write(path: Path, text: str, secret: bool) -> None:
    # A secret file is created 0600 before anything is written into it.
    tmp = path.with_name(path.name + ".tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600 if secret else 0o644)
    with os.fdopen(fd, "w", encoding="utf-8") as f:
        f.write(text)
    os.replace(tmp, path)


def write_configs(fleet: str, robots: Sequence[str], certs: str | Path,
                  out: str | Path | None = None, *,
                  listen: Sequence[str] = DEFAULT_LISTEN,
                  connect: Sequence[str] = DEFAULT_CONNECT,
                  example: bool = False) -> list[Path]:
    """Write ``router.json5``, ``planner.json5`` and one ``<robot>.json5`` per robot into
    ``out`` (default: ``certs``), the clients' passwords read from ``certs/passwords.txt``.
    ``example``: ``robot.json5`` (the first robot) and ``planner.json5`` with
    :data:`PASSWORD_PLACEHOLDER` instead, no password file needed. Everything is checked
    before the first file is written; the paths written are returned."""
    names = _robots(robots)
    dest = Path(certs if out is None else out)
    router = router_config(fleet, names, certs, listen=listen)
    pw: dict[str, str | None]
    if example:
        pw = {PLANNER: None, names[0]: None}
    else:
        found = read_passwords(Path(certs) / PASSWORDS_FILE)
        missing = [n for n in (PLANNER, *names) if n not in found]
        if missing:
            raise SecureConfigError(f"{Path(certs) / PASSWORDS_FILE}: no password for "
                                    f"{', '.join(missing)} (run make-certs.sh with those "
                                    "names)")
        pw = {n: found[n] for n in (PLANNER, *names)}
    clients = {n: client_config(n, certs, p, connect=connect) for n, p in pw.items()}
    if not dest.is_dir():
        raise SecureConfigError(f"output directory {str(dest)!r} does not exist")
    files = [(dest / "router.json5", render_json5(router, _header(
        "Zenoh router (TLS + mTLS, user/password, access control)", fleet, names,
        "Run: zenohd -c router.json5   or   octodiff router --config router.json5")), False)]
    for n, cfg in clients.items():
        fname = "robot.json5" if example and n != PLANNER else f"{n}.json5"
        role = "the planner" if n == PLANNER else f"robot {n}"
        extra = "Example: put this node's password from passwords.txt in place of the " \
                "placeholder." if example else "Holds a password: keep it secret (0600)."
        files.append((dest / fname, render_json5(cfg, _header(
            f"Zenoh client config of {role}", fleet, names, extra)), not example))
    for path, text, secret in files:
        _write(path, text, secret)
    return [p for p, _, _ in files]


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m octodiff.services.secure_config",
        description="Write the secure Zenoh configs (router with ACL, planner, robots) of a "
                    "fleet whose certificates make-certs.sh made.")
    ap.add_argument("robots", nargs="+", metavar="ROBOT")
    ap.add_argument("--fleet", required=True)
    ap.add_argument("--certs", required=True,
                    help="directory of make-certs.sh's output, as the nodes will see it")
    ap.add_argument("--out", help="where to write (default: the --certs directory)")
    ap.add_argument("--listen", action="append",
                    help=f"router endpoint (repeatable; default {DEFAULT_LISTEN[0]})")
    ap.add_argument("--connect", action="append",
                    help=f"clients' router endpoint (repeatable; default {DEFAULT_CONNECT[0]})")
    ap.add_argument("--example", action="store_true",
                    help="password-free example files (robot.json5 for the first robot)")
    a = ap.parse_args(argv)
    try:
        paths = write_configs(a.fleet, a.robots, a.certs, a.out,
                              listen=a.listen or DEFAULT_LISTEN,
                              connect=a.connect or DEFAULT_CONNECT, example=a.example)
    except SecureConfigError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    for p in paths:
        print(p)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
