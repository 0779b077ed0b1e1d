"""Free TCP ports for tests, ``--port 0`` and the grid's per-cell routers.

A port found by binding port 0 comes from the kernel's ephemeral range, the same range every outgoing
connection takes its source port from; on a busy machine (Zenoh sessions retrying their connects) such a
port can be taken between the check and the listener that wanted it. So ports are drawn from below the
ephemeral range, checked by binding, and never handed out twice by one process.
"""

from __future__ import annotations

import random
import socket
import threading
from pathlib import Path

_RANGE_FILE = Path("/proc/sys/net/ipv4/ip_local_port_range")
_LOWEST = 20_000
_given: set[int] = set()
_lock = threading.Lock()


def _ephemeral_low() -> int:
    try:
        return int(_RANGE_FILE.read_text().split()[0])
    except (OSError, ValueError, IndexError):
        return 32_768  # Linux's default; IANA's is 49152


def _bindable(host: str, port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        try:
            s.bind((host, port))
        except OSError:
            return False
    return True


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port nothing listens on now, outside the ephemeral range, not given out before here."""
    high = _ephemeral_low() - 1
    with _lock:
        if high - _LOWEST > 1000:
            rng = random.Random()
            for _ in range(200):
                port = rng.randint(_LOWEST, high)
                if port not in _given and _bindable(host, port):
                    _given.add(port)
                    return port
        for _ in range(50):  # an odd range setting: the kernel's choice, still never twice
            with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
                s.bind((host, 0))
                port = s.getsockname()[1]
            if port not in _given:
                _given.add(port)
                return port
    raise RuntimeError(f"no free TCP port on {host}")
