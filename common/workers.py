"""Worker ids and per-worker seed streams: how a process names itself on the bus and seeds its episodes."""

from __future__ import annotations

import hashlib
import os
import re
import socket


def default_worker() -> str:
    """Unique per process and per container (compose replicas differ in host name)."""
    host = re.sub(r"[^A-Za-z0-9_.-]", "-", socket.gethostname())[:40] or "host"
    return f"{host}-{os.getpid()}"


def episode_seed(root: int, worker: str, episode: int) -> int:
    """A seed per (root seed, worker id, episode), stable across runs and machines."""
    digest = hashlib.blake2b(f"{root}/{worker}/{episode}".encode(), digest_size=4).digest()
    return int.from_bytes(digest, "little")
