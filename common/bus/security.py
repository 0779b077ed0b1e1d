"""Who may drive the robot: the router configuration of a real cell (TLS, user/password, access control).

A real robot on a shared network must not move for anyone who reaches the router. The router of a real
run listens on TLS only, admits only users of its credentials dictionary, and denies by default:

- everyone authenticated may subscribe, query and declare the liveliness tokens of workers under
  ``hgcr/**`` (not a commander's), receive every
  put, and put what workers and the recorder put (transitions, episodes, evaluations, metrics, config,
  camera frames, and the robot stop: anyone allowed on the bus may halt the robot);
- only the learner's user may put ``weights`` and ``acks/**`` and answer ``weights/latest`` and
  ``weights/pretrained``;
- only the robot actor's and the operator's users may put ``robot/*/command`` and ``robot/*/move``, and
  declare a commander's liveliness token (``workers/robot/*``), which the gateway's lease needs;
- only the gateway's user may put ``robot/*/result`` and ``robot/*/state`` and answer
  ``robot/*/{lease,resume,reset}``;
- only perception's user may put ``perception/**`` and answer ``perception/*/detect``.

`router_config` writes that policy; `make_cell` makes a throwaway CA, a router certificate, a password
per service user, the router's credentials dictionary, and what each service needs on its side
(``ZENOH_USER``, ``ZENOH_PASSWORD_FILE``, ``ZENOH_TLS_ROOT_CA``; see `common.bus.config`).
"""

from __future__ import annotations

import datetime
import ipaddress
import json
import secrets
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

SERVICE_USERS = ("learner", "robot-actor", "actor", "demo", "evaluator", "recorder", "gateway", "perception",
                 "operator")
"""One user per kind of process; `learner` and `robot-actor` hold the protected rights."""

EVERYONE_PUTS = ("transitions/**", "episodes/**", "evaluations/**", "metrics/**", "config/**", "camera/**",
                 "robot/*/stop")
"""What every authenticated user may put. `robot/*/command` and `robot/*/move` (calibration poses) are
the robot actor's and the operator's only; `weights` and `acks/**` the learner's only; robot results
and states, and the lease, resume and reset answers, the gateway's only; perceived states and the
detect answer perception's only (a forged result or state would move the arm on a lie)."""


PRESENCE_KINDS = ("learner", "actor", "demo", "evaluator", "recorder", "gateway", "perception")
"""Liveliness kinds (``workers/<kind>/…``) every user may declare; ``robot`` (the commander) is the robot
actor's and the operator's only."""


def acl(users: list[str], learner: str = "learner", robot_actor: str = "robot-actor") -> dict:
    """The access-control section of the module docstring for these users."""
    run = "hgcr/*/"
    run = "hgcr/*/"
    everyone_puts = [f"{run}{k}" for k in EVERYONE_PUTS]
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": [
            {"id": "subscribe", "permission": "allow", "flows": ["ingress", "egress"],
             "messages": ["declare_subscriber", "declare_liveliness_subscriber", "liveliness_query", "query"],
             "key_exprs": ["hgcr/**"]},
            # a liveliness token says "a process of this kind is here": everyone's kinds but the
            # commander's, whose token the gateway's lease is given to
            {"id": "presence", "permission": "allow", "flows": ["ingress"], "messages": ["liveliness_token"],
             "key_exprs": [f"{run}workers/{kind}/**" for kind in PRESENCE_KINDS]},
            {"id": "presence-seen", "permission": "allow", "flows": ["egress"], "messages": ["liveliness_token"],
             "key_exprs": ["hgcr/**"]},
            {"id": "commander-presence", "permission": "allow", "flows": ["ingress"],
             "messages": ["liveliness_token"], "key_exprs": [f"{run}workers/robot/**"]},
            {"id": "deliver", "permission": "allow", "flows": ["egress"],
             "messages": ["put", "delete", "reply", "declare_queryable"], "key_exprs": ["hgcr/**"]},
            {"id": "worker-puts", "permission": "allow", "flows": ["ingress"], "messages": ["put", "delete"],
             "key_exprs": everyone_puts},
            {"id": "serve-config", "permission": "allow", "flows": ["ingress"],
             "messages": ["declare_queryable", "reply"], "key_exprs": [f"{run}config/**"]},
            {"id": "learner", "permission": "allow", "flows": ["ingress"],
             "messages": ["put", "declare_queryable", "reply"],
             "key_exprs": [f"{run}weights", f"{run}weights/latest", f"{run}weights/pretrained", f"{run}acks/**"]},
            {"id": "robot-command", "permission": "allow", "flows": ["ingress"], "messages": ["put"],
             "key_exprs": [f"{run}robot/*/command", f"{run}robot/*/move"]},
            {"id": "gateway", "permission": "allow", "flows": ["ingress"],
             "messages": ["put", "declare_queryable", "reply"],
             "key_exprs": [f"{run}robot/*/result", f"{run}robot/*/state", f"{run}robot/*/lease",
                           f"{run}robot/*/resume", f"{run}robot/*/reset"]},
            {"id": "perception", "permission": "allow", "flows": ["ingress"],
             "messages": ["put", "declare_queryable", "reply"], "key_exprs": [f"{run}perception/**"]},
        ],
        "subjects": [{"id": "everyone", "usernames": list(users)},
                     {"id": "learner", "usernames": [learner]},
                     {"id": "robot-actor", "usernames": [u for u in (robot_actor, "operator") if u in users]},
                     {"id": "gateway", "usernames": [u for u in ("gateway",) if u in users]},
                     {"id": "perception", "usernames": [u for u in ("perception",) if u in users]}],
        "policies": [{"rules": ["subscribe", "presence", "presence-seen", "deliver", "worker-puts", "serve-config"],
                      "subjects": ["everyone"]},
                     {"rules": ["learner"], "subjects": ["learner"]},
                     {"rules": ["robot-command", "commander-presence"], "subjects": ["robot-actor"]},
                     {"rules": ["gateway"], "subjects": ["gateway"]},
                     {"rules": ["perception"], "subjects": ["perception"]}],
    }


def router_config(listen: list[str], certificate: Path, private_key: Path, dictionary: Path,
                  users: list[str]) -> dict:
    """A zenohd / embedded-router configuration: TLS listeners, user/password, the ACL."""
    for ep in listen:
        if not ep.startswith("tls/"):
            raise ValueError(f"a real cell's router listens on TLS only; {ep!r} is not a tls/ endpoint")
    return {
        "mode": "router",
        "listen": {"endpoints": list(listen)},
        "scouting": {"multicast": {"enabled": False}},
        "transport": {
            "link": {"tls": {"listen_certificate": str(certificate), "listen_private_key": str(private_key)}},
            "auth": {"usrpwd": {"user": "router", "password": secrets.token_urlsafe(16),
                                "dictionary_file": str(dictionary)}},
        },
        "access_control": acl(users),
    }


@dataclass
class Cell:
    folder: Path
    ca: Path
    """The CA certificate clients verify the router with (``ZENOH_TLS_ROOT_CA``)."""
    router_config: Path
    passwords: dict[str, Path]
    """Per user, the file holding its password (``ZENOH_PASSWORD_FILE``)."""


def _write_private(path: Path, data: bytes) -> None:
    path.write_bytes(data)
    path.chmod(0o600)


def make_cell(folder: str | Path, hosts: Sequence[str] = ("localhost", "127.0.0.1"), port: int = 7448,
              users: tuple[str, ...] = SERVICE_USERS, days: int = 365) -> Cell:
    """Certificates, passwords and the router configuration of a real cell, in ``folder`` (kept 0600)."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import NameOID

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    now = datetime.datetime.now(datetime.UTC)

    def cert(subject: str, key, issuer_name, issuer_key, ca: bool, sans=()):
        b = (x509.CertificateBuilder().subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, subject)]))
             .issuer_name(issuer_name).public_key(key.public_key()).serial_number(x509.random_serial_number())
             .not_valid_before(now - datetime.timedelta(minutes=5)).not_valid_after(now + datetime.timedelta(days=days))
             .add_extension(x509.BasicConstraints(ca=ca, path_length=None), critical=True))
        if sans:
            names: list[x509.GeneralName] = []
            for h in sans:
                try:
                    names.append(x509.IPAddress(ipaddress.ip_address(h)))
                except ValueError:
                    names.append(x509.DNSName(h))
            b = b.add_extension(x509.SubjectAlternativeName(names), critical=False)
        return b.sign(issuer_key, hashes.SHA256())

    pem = serialization.Encoding.PEM
    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca_name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "hgcr cell CA")])
    ca_cert = cert("hgcr cell CA", ca_key, ca_name, ca_key, True)
    router_key = ec.generate_private_key(ec.SECP256R1())
    router_cert = cert(hosts[0], router_key, ca_name, ca_key, False, hosts)
    (folder / "ca.pem").write_bytes(ca_cert.public_bytes(pem))
    (folder / "router.pem").write_bytes(router_cert.public_bytes(pem))
    _write_private(folder / "router.key", router_key.private_bytes(
        pem, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()))
    passwords: dict[str, Path] = {}
    lines = []
    for user in users:
        pw = secrets.token_urlsafe(24)
        passwords[user] = folder / f"{user}.password"
        _write_private(passwords[user], pw.encode())
        lines.append(f"{user}:{pw}")
    _write_private(folder / "credentials.txt", ("\n".join(lines) + "\n").encode())
    config = router_config([f"tls/{hosts[0]}:{port}"], folder / "router.pem", folder / "router.key",
                           folder / "credentials.txt", list(users))
    _write_private(folder / "router.json5", json.dumps(config, indent=1).encode())
    return Cell(folder, folder / "ca.pem", folder / "router.json5", passwords)


SERVICE_OF_USER = {"learner": "learner", "robot_actor": "robot-actor", "actor": "actor", "nmpc_demo": "demo",
                   "oracle_demo": "demo", "evaluator": "evaluator", "validator": "evaluator", "recorder": "recorder",
                   "robot_gateway": "gateway", "perception": "perception", "dashboard": "operator",
                   "demo_ui": "operator"}
"""The user each compose service connects as on a secured cell (`hgcr up --cell`)."""


def cell_endpoints(folder: str | Path) -> list[str]:
    """Where a cell's router listens (its router.json5's listeners)."""
    return list(json.loads(Path(folder, "router.json5").read_text())["listen"]["endpoints"])


def cell_env(folder: str | Path, user: str) -> dict[str, str]:
    """The ZENOH_* variables a process of ``user`` connects to the cell's router with (`common.bus.config`)."""
    folder = Path(folder).resolve()
    password = folder / f"{user}.password"
    if not password.is_file():
        raise FileNotFoundError(f"{folder} has no password for user {user!r} ({password}): is it a folder of "
                                "`hgcr secure init`?")
    return {"ZENOH_CONNECT": cell_endpoints(folder)[0], "ZENOH_USER": user, "ZENOH_PASSWORD_FILE": str(password),
            "ZENOH_TLS_ROOT_CA": str(folder / "ca.pem")}
