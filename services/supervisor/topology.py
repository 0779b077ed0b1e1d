"""The topology of compose.yaml as local processes: which services, with what environment, how many, in
what order. `hgcr up` runs this plan against an embedded router, so compose and `hgcr up` cannot drift.

For each compose service with an ``hgcr`` command (the router is replaced by the embedded one):
- the environment is the service's, with ``ZENOH_CONNECT`` pointed at the embedded router, volume
  paths (``/data/...``) moved under the run's output folder, ``HGCR_RUN`` set to the run name, and
  ``HGCR_WORKER`` set to ``<service>-<i>`` per replica (compose derives ids from host names);
- the replica count is ``deploy.replicas`` (1 by default), or ``--scale SERVICE=N``;
- services of a profile run only when the profile is asked for, as with ``docker compose --profile``;
- start order follows ``depends_on``; stop order is its reverse;
- ``${VAR}``, ``${VAR:-default}``, ``${VAR-default}``, ``${VAR:?message}``, ``${VAR?message}`` and ``$$``
  in environment values and commands are interpolated from the caller's environment, as
  ``docker compose`` does, so compose.worker.yaml's ``HGCR_LEARNER_ROUTER=… hgcr up --compose …``
  means what the same line means to compose; the router service's ``--connect`` endpoints become the
  embedded router's links (`router_links`).
"""

from __future__ import annotations

import os
import re
import sys
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

ROUTER_IMAGE = "eclipse/zenoh"
VOLUME_ROOT = "/data/"


@dataclass
class Proc:
    """One planned process."""

    name: str
    """``<service>-<i>``, also its worker id on the bus."""
    service: str
    args: list[str]
    env: dict[str, str]
    depends_on: list[str] = field(default_factory=list)
    popen: Any = None
    log_path: Path | None = None
    result: dict[str, Any] = field(default_factory=dict)
    restart: str = "no"
    """compose's restart policy of its service: ``no``, ``on-failure``, ``always`` or ``unless-stopped``."""
    restarts: int = 0
    earlier: list[dict[str, Any]] = field(default_factory=list)
    """The results of the incarnations before a restart (a SIGKILLed one leaves none)."""


_VARIABLE = re.compile(r"\$(?:(?P<escaped>\$)|(?P<bare>[A-Za-z_][A-Za-z0-9_]*)|\{(?P<braced>[A-Za-z_][A-Za-z0-9_]*)"
                       r"(?:(?P<op>:?[-?])(?P<arg>[^}]*))?\})")


def interpolate(value: str, environ: Mapping[str, str], where: str = "") -> str:
    """``value`` with compose's variable substitution from ``environ``; a ``${VAR:?message}`` whose
    variable is unset (or empty) raises ValueError with the message, as compose refuses to start."""

    def substitute(m: re.Match[str]) -> str:
        if m["escaped"]:
            return "$"
        name = m["bare"] or m["braced"]
        op, arg = m["op"], m["arg"] or ""
        got = environ.get(name)
        missing = got is None or (got == "" and op is not None and op.startswith(":"))
        if op in (":?", "?") and missing:
            raise ValueError(f"{where}{name} is not set: {arg or 'required'}")
        if op in (":-", "-") and missing:
            return arg
        return got or ""

    return _VARIABLE.sub(substitute, value)


def _is_router(svc: dict[str, Any]) -> bool:
    return str(svc.get("image", "")).startswith(ROUTER_IMAGE)


def router_links(compose: dict[str, Any], environ: Mapping[str, str] | None = None) -> list[str]:
    """The ``--connect`` endpoints of the compose file's router service (a worker host's link to the
    learner's router), interpolated; none for compose.yaml."""
    environ = os.environ if environ is None else environ
    links: list[str] = []
    for name, svc in compose["services"].items():
        if not _is_router(svc):
            continue
        command = [interpolate(str(a), environ, f"service {name}: ") for a in svc.get("command") or []]
        links += [command[i + 1] for i, a in enumerate(command[:-1]) if a in ("--connect", "-e")]
    return links


def default_compose_file() -> Path:
    """compose.yaml next to the installed `services` package (the repository root)."""
    return Path(__file__).resolve().parents[2] / "compose.yaml"


def load(path: Path | None = None) -> dict[str, Any]:
    path = path or default_compose_file()
    if not path.is_file():
        raise FileNotFoundError(f"compose file {path} does not exist (pass --compose PATH)")
    data = yaml.safe_load(path.read_text())
    if not isinstance(data, dict) or not isinstance(data.get("services"), dict):
        raise ValueError(f"{path} has no `services` mapping")
    return data


def _depends(svc: dict[str, Any]) -> list[str]:
    dep = svc.get("depends_on") or []
    return list(dep) if isinstance(dep, (list, dict)) else []


def start_order(services: dict[str, dict[str, Any]]) -> list[str]:
    """Service names with every dependency before its dependents (ValueError on a cycle)."""
    order: list[str] = []
    state: dict[str, int] = {}

    def visit(name: str, path: tuple[str, ...]) -> None:
        if state.get(name) == 2:
            return
        if state.get(name) == 1:
            raise ValueError(f"depends_on cycle: {' → '.join(path + (name,))}")
        state[name] = 1
        for dep in _depends(services[name]):
            if dep in services:
                visit(dep, path + (name,))
        state[name] = 2
        order.append(name)

    for name in services:
        visit(name, ())
    return order


def plan(compose: dict[str, Any], *, endpoint: str, out: Path, run: str, scale: dict[str, int] | None = None,
         profiles: tuple[str, ...] = (), env: dict[str, dict[str, str]] | None = None,
         python: str = sys.executable, environ: Mapping[str, str] | None = None) -> list[Proc]:
    """The processes of ``compose`` in start order. ``env`` adds variables per service (key ``*``:
    every service), over the compose file's; ``environ`` (default: this process's) is what the compose
    file's ``${...}`` are interpolated from."""
    scale, env = dict(scale or {}), env or {}
    environ = os.environ if environ is None else environ
    services = {name: svc for name, svc in compose["services"].items()
                if not _is_router(svc)
                and (not svc.get("profiles") or set(svc["profiles"]) & set(profiles))}
    unknown = sorted(set(scale) - set(services))
    if unknown:
        raise ValueError(f"--scale names {', '.join(unknown)}, not a service of the plan "
                         f"({', '.join(services)}); a profile may be needed")
    base = {k: v for k, v in os.environ.items() if not k.startswith(("ZENOH_", "HGCR_"))}
    procs: list[Proc] = []
    for name in start_order(services):
        svc = services[name]
        command = svc.get("command")
        if not isinstance(command, list) or not command:
            raise ValueError(f"service {name}: `command` must be a list such as [\"actor\"]")
        where = f"service {name}: "
        command = [interpolate(str(a), environ, where) for a in command]
        replicas = scale.get(name, (svc.get("deploy") or {}).get("replicas", 1))
        variables = {str(k): interpolate(str(v), environ, where) for k, v in (svc.get("environment") or {}).items()}
        variables |= env.get("*", {}) | env.get(name, {})
        for i in range(int(replicas)):
            e = {k: v.replace(VOLUME_ROOT, f"{out}/") for k, v in variables.items()}
            e |= {"ZENOH_CONNECT": endpoint, "HGCR_RUN": run, "HGCR_WORKER": f"{name}-{i}",
                  "PYTHONUNBUFFERED": "1"}
            procs.append(Proc(f"{name}-{i}", name, [python, "-m", "services.cli", *map(str, command), "--json"],
                              base | e, [d for d in _depends(svc) if d in services],
                              restart=str(svc.get("restart", "no"))))
    return procs
