"""compose.yaml in real containers (podman, podman-compose), as `make test-deploy` runs it.

The stack is compose.yaml unchanged plus deploy/podman/compose.override.yaml (what a machine without
a registry forces: the project's router), under its own project name so that a user's `hgcr` stack
on the same machine is left alone. Everything is read from outside, as a user would: container
states, `podman logs` (each service prints its summary as one JSON line at its exit, HGCR_JSON),
and the recorder's volume through `hgcr log verify` in a container.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[2]
CONF = REPO / "deploy" / "podman" / "containers.conf"
OVERRIDE = REPO / "deploy" / "podman" / "compose.override.yaml"
IMAGE = "hgcr:latest"
ENV = {**os.environ, "CONTAINERS_CONF": str(CONF)}


def compose_cmd() -> list[str]:
    exe = shutil.which("podman-compose") or str(Path(sys.executable).with_name("podman-compose"))
    return [exe]


class Stack:
    """One compose project: ``up``, ``stop``, ``kill``, what its containers said, its volume's log."""

    def __init__(self, project: str, files: tuple[Path, ...] = (REPO / "compose.yaml", OVERRIDE),
                 env: dict[str, str] | None = None) -> None:
        self.project, self.files = project, files
        self.env = {**ENV, **(env or {})}

    def compose(self, *args: str, timeout: float = 600, check: bool = True) -> subprocess.CompletedProcess:
        cmd = [*compose_cmd(), "-p", self.project]
        for f in self.files:
            cmd += ["-f", str(f)]
        proc = subprocess.run([*cmd, *args], cwd=REPO, env=self.env, capture_output=True, text=True, timeout=timeout)
        if check and proc.returncode != 0:
            raise RuntimeError(f"podman-compose {' '.join(args)} exited {proc.returncode}: {proc.stderr[-2000:]}")
        return proc

    def podman(self, *args: str, timeout: float = 300, check: bool = True) -> subprocess.CompletedProcess:
        proc = subprocess.run(["podman", *args], env=self.env, capture_output=True, text=True, timeout=timeout)
        if check and proc.returncode != 0:
            raise RuntimeError(f"podman {' '.join(args)} exited {proc.returncode}: {proc.stderr[-2000:]}")
        return proc

    def containers(self, service: str | None = None) -> list[dict[str, Any]]:
        """This project's containers (every state), each with its name, service, state and exit code."""
        out = self.podman("ps", "-a", "--filter", f"label=io.podman.compose.project={self.project}",
                          "--format", "json").stdout
        found = []
        for c in json.loads(out or "[]"):
            labels = c.get("Labels") or {}
            svc = labels.get("com.docker.compose.service") or labels.get("io.podman.compose.service", "")
            if service is None or svc == service:
                found.append({"name": c["Names"][0], "service": svc, "state": c["State"], "exit": c.get("ExitCode"),
                              "id": c["Id"][:12]})
        for c in found:  # (`ps --format json` leaves the restart count out)
            c["restarts"] = int(self.podman("inspect", c["name"], "--format", "{{.RestartCount}}",
                                            check=False).stdout.strip() or 0)
        return sorted(found, key=lambda c: c["name"])

    def logs(self, name: str) -> str:
        p = self.podman("logs", name, check=False)
        return p.stdout + p.stderr

    def results(self, service: str) -> list[dict[str, Any]]:
        """The JSON summary each container of ``service`` printed at its (last) exit."""
        found = []
        for c in self.containers(service):
            out = self.podman("logs", c["name"], check=False).stdout
            lines = [line for line in out.splitlines() if line.startswith("{")]
            if lines:
                found.append({"container": c["name"], **json.loads(lines[-1])})
        return found

    def volume(self, name: str) -> str:
        return f"{self.project}_{name}"

    def verify_logs(self) -> dict[str, Any]:
        """`hgcr log verify --json` over every MCAP file on the logs volume, in a container."""
        p = self.podman("run", "--rm", "-v", f"{self.volume('logs')}:/data/logs:ro", "--entrypoint", "sh", IMAGE,
                        "-c", "hgcr log verify --json /data/logs/*.mcap")
        return json.loads(p.stdout.strip().splitlines()[-1])

    def log_files(self) -> list[str]:
        p = self.podman("run", "--rm", "-v", f"{self.volume('logs')}:/data/logs:ro", "--entrypoint", "sh", IMAGE,
                        "-c", "ls /data/logs")
        return sorted(p.stdout.split())

    def down(self) -> None:
        self.compose("down", "-v", "-t", "30", check=False, timeout=300)
        for c in self.containers():  # podman-compose's down leaves replicas beyond the file's count (--scale)
            self.podman("rm", "-f", "-t", "10", c["name"], check=False)
        for v in ("logs", "checkpoints"):
            self.podman("volume", "rm", "-f", self.volume(v), check=False)
