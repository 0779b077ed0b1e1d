"""compose.yaml in real containers, as `make test-deploy` runs it: Docker Engine with Docker Compose v2
(``HGCR_DEPLOY_ENGINE=docker``, the default: what users run) or podman with podman-compose
(``HGCR_DEPLOY_ENGINE=podman``).

The stack is compose.yaml unchanged plus deploy/podman/compose.override.yaml (what a machine without
a registry forces: the project's router), under its own project name so that a user's `hgcr` stack
on the same machine is left alone. Everything is read from outside, as a user would: container
states (`inspect`, the same fields in both engines), the containers' logs (each service prints its
summary as one JSON line at its exit, HGCR_JSON), and the recorder's volume through `hgcr log
verify` in a container.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[2]
CONF = REPO / "deploy" / "podman" / "containers.conf"
OVERRIDE = REPO / "deploy" / "podman" / "compose.override.yaml"
IMAGE = "hgcr:latest"


@dataclass(frozen=True)
class Engine:
    """A container engine and its compose: the commands, and the label its compose puts the project in."""

    name: str
    cli: str
    compose: tuple[str, ...]
    project_label: str
    env: dict[str, str]


def engine(name: str | None = None) -> Engine:
    name = name or os.environ.get("HGCR_DEPLOY_ENGINE", "docker")
    if name == "docker":
        return Engine("docker", "docker", ("docker", "compose"), "com.docker.compose.project", dict(os.environ))
    if name == "podman":
        exe = shutil.which("podman-compose") or str(Path(sys.executable).with_name("podman-compose"))
        return Engine("podman", "podman", (exe,), "io.podman.compose.project",
                      {**os.environ, "CONTAINERS_CONF": str(CONF)})
    raise ValueError(f"HGCR_DEPLOY_ENGINE must be docker or podman, not {name!r}")


class Stack:
    """One compose project: ``up``, ``stop``, ``kill``, what its containers said, its volume's log."""

    def __init__(self, project: str, files: tuple[Path, ...] = (REPO / "compose.yaml", OVERRIDE),
                 env: dict[str, str] | None = None, using: Engine | None = None) -> None:
        self.project, self.files = project, files
        self.engine = using or engine()
        self.env = {**self.engine.env, **(env or {})}

    def compose(self, *args: str, timeout: float = 600, check: bool = True) -> subprocess.CompletedProcess:
        cmd = [*self.engine.compose, "-p", self.project]
        for f in self.files:
            cmd += ["-f", str(f)]
        proc = subprocess.run([*cmd, *args], cwd=REPO, env=self.env, capture_output=True, text=True, timeout=timeout)
        if check and proc.returncode != 0:
            raise RuntimeError(f"{' '.join(self.engine.compose)} {' '.join(args)} exited {proc.returncode}: "
                               f"{proc.stderr[-2000:]}")
        return proc

    def cli(self, *args: str, timeout: float = 300, check: bool = True) -> subprocess.CompletedProcess:
        """The engine's own command (``docker …`` / ``podman …``)."""
        proc = subprocess.run([self.engine.cli, *args], env=self.env, capture_output=True, text=True, timeout=timeout)
        if check and proc.returncode != 0:
            raise RuntimeError(f"{self.engine.cli} {' '.join(args)} exited {proc.returncode}: {proc.stderr[-2000:]}")
        return proc

    def containers(self, service: str | None = None) -> list[dict[str, Any]]:
        """This project's containers (every state), each with its name, service, state, exit code and
        restart count, from `inspect` (the same fields in both engines)."""
        ids = self.cli("ps", "-a", "-q", "--filter", f"label={self.engine.project_label}={self.project}").stdout.split()
        if not ids:
            return []
        found = []
        for c in json.loads(self.cli("inspect", *ids, check=False).stdout or "[]"):
            labels = (c.get("Config") or {}).get("Labels") or {}
            svc = labels.get("com.docker.compose.service") or labels.get("io.podman.compose.service", "")
            if service is None or svc == service:
                found.append({"name": c["Name"].lstrip("/"), "service": svc, "state": c["State"]["Status"],
                              "exit": c["State"]["ExitCode"], "id": c["Id"][:12],
                              "restarts": int(c.get("RestartCount") or 0), "pid": int(c["State"].get("Pid") or 0)})
        return sorted(found, key=lambda c: c["name"])

    def healthy(self, name: str) -> bool:
        """The container's healthcheck passes: run now (podman) or as the engine last ran it (docker)."""
        if self.engine.name == "podman":
            return self.cli("healthcheck", "run", name, check=False).returncode == 0
        return self.cli("inspect", name, "--format", "{{.State.Health.Status}}", check=False).stdout.strip() == "healthy"

    def logs(self, name: str) -> str:
        p = self.cli("logs", name, check=False)
        return p.stdout + p.stderr

    def results(self, service: str) -> list[dict[str, Any]]:
        """The JSON summary each container of ``service`` printed at its (last) exit."""
        found = []
        for c in self.containers(service):
            out = self.cli("logs", c["name"], check=False).stdout
            lines = [line for line in out.splitlines() if line.startswith("{")]
            if lines:
                found.append({"container": c["name"], **json.loads(lines[-1])})
        return found

    def volume(self, name: str) -> str:
        return f"{self.project}_{name}"

    def verify_logs(self) -> dict[str, Any]:
        """`hgcr log verify --json` over every MCAP file on the logs volume, in a container."""
        p = self.cli("run", "--rm", "-v", f"{self.volume('logs')}:/data/logs:ro", "--entrypoint", "sh", IMAGE,
                     "-c", "hgcr log verify --json /data/logs/*.mcap")
        return json.loads(p.stdout.strip().splitlines()[-1])

    def log_files(self) -> list[str]:
        p = self.cli("run", "--rm", "-v", f"{self.volume('logs')}:/data/logs:ro", "--entrypoint", "sh", IMAGE,
                     "-c", "ls /data/logs")
        return sorted(p.stdout.split())

    def down(self) -> None:
        self.compose("down", "-v", "-t", "30", check=False, timeout=300)
        for c in self.containers():  # podman-compose's down leaves replicas beyond the file's count (--scale)
            self.cli("rm", "-f", c["name"], check=False)
        for v in ("logs", "checkpoints"):
            self.cli("volume", "rm", "-f", self.volume(v), check=False)
