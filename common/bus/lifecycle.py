"""Process lifecycle shared by the services: stop cleanly on SIGTERM/SIGINT, publish metrics."""

from __future__ import annotations

import signal
import threading
import time

import zenoh

from common.bus import keys
from common.bus.messages import Metrics
from common.bus.pubsub import LatestSender


def stop_on_signals() -> threading.Event:
    """An event set by SIGTERM or SIGINT (the loop finishes its message, flushes and exits 0)."""
    stop = threading.Event()

    def handler(signum, frame):  # noqa: ARG001
        stop.set()

    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, handler)
    return stop


class MetricsPublisher:
    """Puts ``metrics/<service>/<id>`` (DROP, latest wins) at most every ``period`` seconds."""

    def __init__(self, session: zenoh.Session, run: str, service: str, ident: str, period: float = 1.0) -> None:
        self.service, self.ident, self.period = service, ident, period
        self._sender = LatestSender(session, keys.metrics(run, service, ident))
        self._last = 0.0

    def maybe(self, values: dict[str, float], force: bool = False) -> None:
        now = time.monotonic()
        if force or now - self._last >= self.period:
            self._last = now
            self._sender.put(Metrics(service=self.service, id=self.ident,
                                     values={k: float(v) for k, v in values.items()}))

    def close(self) -> None:
        self._sender.close()
