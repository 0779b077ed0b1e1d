"""Process lifecycle shared by the services: stop cleanly on SIGTERM/SIGINT, publish metrics."""

from __future__ import annotations

import json
import logging
import signal
import sys
import threading
import time
from collections.abc import Callable, Mapping

import zenoh

from common.bus import keys
from common.bus.messages import MessageError, Metrics, RunConfig, decode, encode
from common.bus.pubsub import LatestSender

log = logging.getLogger(__name__)


def close_all(*closers: Callable[[], object]) -> None:
    """Call each closer in turn; one that fails (the session already gone) is logged at debug level
    and does not keep the others from running or hide the error that ended the loop."""
    for closer in closers:
        try:
            closer()
        except Exception:
            log.debug("close failed", exc_info=True)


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

    def __init__(self, session: zenoh.Session, run: str, service: str, worker: str, period: float = 1.0) -> None:
        self.service, self.worker, self.period = service, worker, period
        self._sender = LatestSender(session, keys.metrics(run, service, worker))
        self._last = 0.0
        self._values: dict[str, float] = {}

    def maybe(self, values: Mapping[str, float] | Callable[[], Mapping[str, float]], force: bool = False) -> None:
        """Put ``values`` if the period is up; a callable is only evaluated then (hot loops)."""
        now = time.monotonic()
        if force or now - self._last >= self.period:
            self._last = now
            if callable(values):
                values = values()
            self._values = {k: float(v) for k, v in values.items()}
            self._sender.put(Metrics(service=self.service, worker=self.worker, values=self._values))

    def close(self) -> None:
        """Put the last values once more with ``finished`` = 1 and ``exit_code`` (1 when called while
        an exception is on its way out, as from a loop's ``finally``), so a watcher tells a process that
        ended from one that was lost (killed: its token goes, and no such message comes)."""
        raised = sys.exc_info()[0]
        failed = raised is not None and not issubclass(raised, KeyboardInterrupt)
        try:
            self._sender.put(Metrics(service=self.service, worker=self.worker,
                                     values=self._values | {"finished": 1.0, "exit_code": float(failed)}))
        except Exception:  # (a session already closed: nothing to say it on)
            log.debug("final metrics of %s/%s not sent", self.service, self.worker, exc_info=True)
        self._sender.close()


class MetricsWatcher:
    """The newest ``metrics/**`` values of every service of a run, keyed ``<service>/<id>``."""

    def __init__(self, session: zenoh.Session, run: str) -> None:
        self.latest: dict[str, dict[str, float]] = {}
        self._lock = threading.Lock()
        self._sub = session.declare_subscriber(keys.metrics_all(run), self._on_sample)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        try:
            m = decode(sample.payload.to_bytes(), Metrics)
        except MessageError:
            return
        with self._lock:
            self.latest[f"{m.service}/{m.worker}"] = dict(m.values)

    def snapshot(self) -> dict[str, dict[str, float]]:
        with self._lock:
            return dict(self.latest)

    def get(self, who: str, name: str, default: float = 0.0) -> float:
        with self._lock:
            return self.latest.get(who, {}).get(name, default)

    def close(self) -> None:
        self._sub.undeclare()


class ConfigAnnouncement:
    """``config/<service>/<worker>``: this process's settings, put once and answered to every query
    (a recorder that starts later asks), so that every log file holds the run's hyperparameters and seeds."""

    def __init__(self, session: zenoh.Session, run: str, service: str, worker: str,
                 settings: dict[str, object]) -> None:
        self.key = keys.config(run, service, worker)
        msg = RunConfig(service=service, worker=worker,
                        values={str(k): json.dumps(v, default=str) for k, v in settings.items()})
        msg.t = time.time_ns()
        self.payload = encode(msg)
        self._queryable = session.declare_queryable(self.key, lambda q: q.reply(self.key, self.payload))
        session.put(self.key, self.payload, congestion_control=zenoh.CongestionControl.BLOCK)

    def close(self) -> None:
        self._queryable.undeclare()
