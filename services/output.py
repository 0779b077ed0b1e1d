"""How commands report: human-readable text on stderr/rich, and with --json one JSON object last."""

from __future__ import annotations

import functools
import json
import os
import platform
import subprocess
import sys
from importlib.metadata import version
from pathlib import Path
from typing import Any

from rich.console import Console

from common import numerics

console = Console(stderr=True)


def emit(result: dict[str, Any], as_json: bool, title: str = "") -> None:
    """Print ``result``: as exactly one JSON line on stdout with ``as_json``, else as a table."""
    if as_json:
        sys.stdout.write(json.dumps(result, sort_keys=False) + "\n")
        sys.stdout.flush()
        return
    from rich.table import Table

    table = Table(title=title or None, show_header=False)
    for key, value in result.items():
        table.add_row(key, _cell(value))
    Console().print(table)


def _cell(value: Any) -> str:
    """One table cell: floats rounded, a mapping one entry per line (nested ones as compact JSON)."""
    if isinstance(value, float):
        return f"{value:,.3f}"
    if isinstance(value, dict) and value:
        return "\n".join(f"{k}: {json.dumps(v, separators=(', ', ': ')) if isinstance(v, (dict, list)) else v}"
                         for k, v in value.items())
    return str(value)


def last_json(text: str | None) -> dict[str, Any]:
    """The JSON object on the last ``{``-line of a command's stdout (``--json``), or {} if none."""
    lines = [line for line in (text or "").splitlines() if line.startswith("{")]
    if not lines:
        return {}
    try:
        return json.loads(lines[-1])
    except json.JSONDecodeError:
        return {}


def error(message: str) -> None:
    """Print ``error: message`` on stderr, unwrapped and without markup (paths may hold brackets)."""
    from rich.text import Text

    console.print(Text("error: ", style="bold red") + Text(message), soft_wrap=True)


@functools.cache
def machine() -> str:
    """This machine in one line (CPU model, cores, Python, torch, kernel), as benches and grid cells
    record it; torch's version comes from its metadata, so no caller has to import torch for it."""
    cpu, fields = platform.processor() or platform.machine(), dict[str, str]()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            name, _, value = line.partition(":")
            fields.setdefault(name.strip(), value.strip())
    except OSError:
        pass
    cpu = fields.get("model name", cpu)
    if "cpu family" in fields:  # a virtual machine's model name hides the generation ("AMD EPYC")
        isa = "AVX-512" if "avx512f" in fields.get("flags", "").split() else "AVX2" if numerics.runs_level() else ""
        cpu += f" (family {fields['cpu family']} model {fields.get('model', '?')}{', ' + isa if isa else ''})"
    return (f"{cpu}, {os.cpu_count()} cores, Python {platform.python_version()}, torch {version('torch')}, "
            f"{platform.system()} {platform.release()}")


def commit() -> tuple[str, bool | None]:
    """The checkout's commit (short hash) and whether its tracked files are unchanged; ("unknown",
    None) outside a git checkout (an installed package, a container without .git)."""
    root = Path(__file__).resolve().parents[1]
    try:
        head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, cwd=root,
                              timeout=10).stdout.strip()
        if not head:
            return "unknown", None
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], capture_output=True,
                               text=True, cwd=root, timeout=10).stdout.strip()
        return head, not dirty
    except (OSError, subprocess.SubprocessError):
        return "unknown", None


PACKAGES = ("torch", "numpy", "pybullet", "mujoco", "casadi", "eclipse-zenoh")
"""The packages a result's figures depend on (the physics, the solver, the float kernels)."""


@functools.cache
def packages() -> dict[str, str | None]:
    """Installed versions of `PACKAGES` (None: not installed), read from their metadata."""
    from importlib.metadata import PackageNotFoundError

    out: dict[str, str | None] = {}
    for name in PACKAGES:
        try:
            out[name] = version(name)
        except PackageNotFoundError:
            out[name] = None
    return out


@functools.cache
def os_name() -> str:
    """The distribution (/etc/os-release's PRETTY_NAME) and kernel, e.g. "Debian GNU/Linux 12 (bookworm),
    Linux 6.1.0"; the platform's name where there is no os-release."""
    name = platform.system()
    try:
        for line in Path("/etc/os-release").read_text().splitlines():
            if line.startswith("PRETTY_NAME="):
                name = line.split("=", 1)[1].strip().strip('"')
                break
    except OSError:
        pass
    return f"{name}, {platform.system()} {platform.release()}"


def digest(value: Any) -> str:
    """A short content hash (16 hex digits of SHA-256) of JSON-like ``value``, keys sorted: the same
    settings give the same hash on every machine."""
    import hashlib

    text = json.dumps(value, sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def file_digest(path: Path) -> str:
    """SHA-256 of a file's bytes (a dataset's content, whatever its name or folder)."""
    import hashlib

    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def provenance() -> dict[str, Any]:
    """Where a result came from: commit, whether the tree was clean, the machine, the float code its
    networks ran (`common.numerics`: the same on every x86-64-v3 CPU), the OS and the versions of the
    packages its figures depend on."""
    head, clean = commit()
    return {"commit": head, "clean": clean, "machine": machine(), "numerics": numerics.describe(), "os": os_name(),
            "packages": packages()}
