"""Worker ids and per-worker seed streams: how a process names itself on the bus and seeds its episodes."""

from __future__ import annotations

import hashlib
import os
import re
import socket
import tempfile
from pathlib import Path

from pydantic import Field

from common.settings import Settings
from common.tasks.starts import WORKER_SEEDS_FROM


def default_worker() -> str:
    """Unique per process and per container (compose replicas differ in host name)."""
    host = re.sub(r"[^A-Za-z0-9_.-]", "-", socket.gethostname())[:40] or "host"
    return f"{host}-{os.getpid()}"


def episode_seed(root: int, worker: str, episode: int) -> int:
    """A seed per (root seed, worker id, episode), stable across runs and machines; at or above
    `common.tasks.starts.WORKER_SEEDS_FROM`, so no worker's episode starts from a test, validation or
    held-out start."""
    digest = hashlib.blake2b(f"{root}/{worker}/{episode}".encode(), digest_size=4).digest()
    return WORKER_SEEDS_FROM + int.from_bytes(digest, "little") % ((1 << 32) - WORKER_SEEDS_FROM)


def episode_stem(worker: str, incarnation: int) -> str:
    """What a worker's episode ids and seeds derive from: its id, and after its ``incarnation``-th
    restart ``<id>.r<incarnation>``, so a restarted worker neither reuses an episode id (the learner
    groups an episode's steps by it) nor replays the starts it already played."""
    if incarnation < 0:
        raise ValueError(f"incarnation {incarnation} must be ≥ 0")
    return worker if incarnation == 0 else f"{worker}.r{incarnation}"


def starts_before(worker: str, folder: Path | None = None) -> int:
    """How many times a worker of this id started before here, counting this start (a file per id in
    ``folder``, by default this user's folder in the temporary directory).

    A container restarted in place keeps its host name, so its pid-1 worker id, and its writable
    layer: the count there is the worker's restarts, and its seeds and episode ids move on
    (`episode_stem`) instead of replaying the episodes it already sent. A container made anew (`down`,
    `up`) has a new host name and starts at 0 under its new id. `hgcr up` says the restart count
    itself (``HGCR_INCARNATION``), which wins over this file."""
    folder = folder or Path(tempfile.gettempdir()) / f"hgcr-starts-{os.getuid()}"
    folder.mkdir(mode=0o700, parents=True, exist_ok=True)
    path = folder / hashlib.blake2b(worker.encode(), digest_size=8).hexdigest()
    try:
        n = int(path.read_text().split()[0])
    except (OSError, ValueError, IndexError):
        n = 0
    tmp = path.with_suffix(".tmp")
    tmp.write_text(f"{n + 1} {worker}\n")
    os.replace(tmp, path)
    return n


def default_incarnation(worker: str) -> int:
    """A worker's incarnation when nothing says it: `starts_before` for the default id (host name
    and pid: a container's), 0 for an id a person chose (tests, named workers: the same seeds every run)."""
    return starts_before(worker) if worker == default_worker() else 0


class WorkerSettings(Settings):
    """What every worker that streams transitions to the learner (actor, NMPC demonstrations) is
    configured by: its run and identity on the bus, its seeds, and how its transitions go out."""

    run: str = "default"
    worker: str = Field(default_factory=lambda: default_worker(),
                        description="Worker id: the last part of this worker's keys (default: host name and pid).")
    seed: int = Field(0, description="Root seed; episode seeds derive from it and the worker id.")
    incarnation: int = Field(default_factory=lambda data: default_incarnation(data["worker"]), ge=0,
                             description="Restarts of this worker so far: `hgcr up` sets it when it restarts one; "
                             "for the default worker id, the starts of that id counted in the temporary folder "
                             "(a container restarted in place keeps both); else 0. Episode ids and seeds then derive from "
                             "<worker>.r<N>, so a restarted worker does not replay the episodes it played before.")
    window: int = Field(1000, description="Transitions that may be ahead of the learner's last ack.")
    batch: int = Field(64, ge=1, le=4096, description="Most transitions in one message: a batch goes out at an "
                       "episode's end, when full, or --batch-delay s after its first transition (1: one per message).")
    batch_delay: float = Field(0.05, gt=0, description="Longest a transition waits in an open batch (s).")
    await_workers: list[str] = Field(["learner"], description="Worker kinds that must be alive before the "
                                     "first transition goes out (nothing is sent into an empty bus).")
