"""Presence through Zenoh liveliness: each process declares a token, watchers see joins and leaves.

A process killed with SIGKILL shows as a leave at once (its TCP link closes); a hung or cut-off one only
after the link lease (``transport/link/tx/lease``, 10 s by default), so receivers also watch for
silence on the data they expect.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import zenoh

from common.bus import keys

log = logging.getLogger(__name__)


def declare_presence(session: zenoh.Session, run: str, kind: str, worker: str) -> zenoh.LivelinessToken:
    """Declare ``workers/<kind>/<id>``; keep the returned token alive as long as the process is up."""
    return session.liveliness().declare_token(keys.worker_token(run, kind, worker))


@dataclass(frozen=True)
class PresenceEvent:
    t: float
    """Wall time (s) when this process saw the event."""
    change: str
    """``join`` or ``leave``."""
    worker: str
    """``<kind>/<id>``."""


class PresenceWatcher:
    """Tracks which workers of a run are alive, including those already up when it starts."""

    def __init__(self, session: zenoh.Session, run: str,
                 on_event: Callable[[PresenceEvent], None] | None = None) -> None:
        self._prefix = keys.run_prefix(run) + "/workers/"
        self._lock = threading.Lock()
        self._on_event = on_event
        self.alive: set[str] = set()
        self.events: list[PresenceEvent] = []
        self.joins: dict[str, int] = {}
        self._subscriber = session.liveliness().declare_subscriber(
            keys.workers_all(run), self._on_sample, history=True
        )

    def _on_sample(self, sample: zenoh.Sample) -> None:
        worker = str(sample.key_expr).removeprefix(self._prefix)
        joined = sample.kind == zenoh.SampleKind.PUT
        event = PresenceEvent(time.time(), "join" if joined else "leave", worker)
        with self._lock:
            if joined:
                self.alive.add(worker)
                self.joins[worker] = self.joins.get(worker, 0) + 1
            else:
                self.alive.discard(worker)
            self.events.append(event)
        log.info("worker %s %s%s", worker, "joined" if joined else "left",
                 f" (join #{self.joins[worker]})" if joined and self.joins[worker] > 1 else "")
        if self._on_event is not None:
            self._on_event(event)

    def snapshot(self) -> set[str]:
        """The tokens alive now (``<kind>/<worker>``)."""
        with self._lock:
            return set(self.alive)

    def wait_for(self, predicate: Callable[[set[str]], bool], timeout: float) -> bool:
        """Poll until ``predicate(alive)`` holds; False after ``timeout`` seconds."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            with self._lock:
                if predicate(set(self.alive)):
                    return True
            time.sleep(0.01)
        return False

    def close(self) -> None:
        self._subscriber.undeclare()


def await_workers(watcher: PresenceWatcher, kinds: list[str], stop: threading.Event | None = None,
                  what: str = "this process", every: float = 10.0) -> bool:
    """Block until, for each kind, some ``<kind>/<id>`` is alive (a learner before a demo worker sends,
    a recorder before a learner declares itself), saying every ``every`` s what is awaited. False if
    ``stop`` was set first. This is what makes a deployment lossless in whatever order it starts."""
    if not kinds:
        return True
    missing = lambda alive: [k for k in kinds if not any(w.split("/", 1)[0] == k for w in alive)]  # noqa: E731
    start = last_said = time.monotonic()
    while not watcher.wait_for(lambda alive: not missing(alive), timeout=0.5):
        if stop is not None and stop.is_set():
            return False
        if time.monotonic() - last_said >= every:
            last_said = time.monotonic()
            log.info("%s waits for %s of its run (liveliness workers/<kind>/*) before it goes on; %.0f s so far",
                     what, " and ".join(missing(watcher.alive)), last_said - start)
    if time.monotonic() - start > 1.0:
        log.info("%s: %s alive, going on", what, " and ".join(kinds))
    return True
