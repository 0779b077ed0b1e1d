"""Worker ids and per-worker seed streams: how a process names itself on the bus and seeds its episodes."""

from __future__ import annotations

import hashlib
import os
import re
import socket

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
