"""`hgcr demo-ui`: serve the demo page until stopped; with --run, kept episodes also go on the bus."""

from __future__ import annotations

import logging
import queue
import threading
import time
from typing import Any

from services.demo_ui.session import DemoSession
from services.demo_ui.settings import DemoUISettings

log = logging.getLogger(__name__)


class BusPublisher:
    """Kept episodes as `demo` transitions on ``transitions/demo/<worker>``, sent once a learner of the
    run is alive (nothing goes into an empty bus); a thread, so the page never waits on the bus."""

    def __init__(self, run: str, worker: str) -> None:
        from common.bus import keys
        from common.bus.config import BusSettings, open_session
        from common.bus.liveliness import PresenceWatcher
        from common.bus.pubsub import ReliableSender

        self.session = open_session(BusSettings())
        self.watcher = PresenceWatcher(self.session, run)
        self.sender = ReliableSender(self.session, keys.transitions(run, "demo", worker))
        self.episodes = ReliableSender(self.session, keys.episodes(run, "demo", worker))
        self.queue: queue.Queue = queue.Queue()
        self.sent = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, name="demo-bus", daemon=True)
        self._thread.start()

    def __call__(self, transitions: list, episode: Any) -> None:
        self.queue.put((transitions, episode))

    def _loop(self) -> None:
        while not self._stop.is_set():
            try:
                transitions, episode = self.queue.get(timeout=0.2)
            except queue.Empty:
                continue
            while not self._stop.is_set() and not self.watcher.wait_for(
                    lambda alive: any(w.startswith("learner/") for w in alive), 1.0):
                pass
            for tr in transitions:
                self.sender.put(tr)
            self.episodes.put(episode)
            self.sent += len(transitions)

    def close(self) -> None:
        deadline = time.monotonic() + 10
        while not self.queue.empty() and time.monotonic() < deadline:  # what was kept still goes out
            time.sleep(0.1)
        self._stop.set()
        self._thread.join(timeout=5)
        self.sender.close()
        self.episodes.close()  # both flush first
        self.watcher.close()
        self.session.close()


def run(s: DemoUISettings, stop: threading.Event) -> dict[str, Any]:
    from common.web import WebServer, free_port
    from services.demo_ui.app import create_app

    publisher = BusPublisher(s.run, s.worker) if s.run else None
    session = DemoSession(s.task, s.mode, s.dataset(), seed=s.seed, run=s.run or "human", worker=s.worker,
                          publish=publisher)
    server = WebServer(create_app(session), s.host, s.port or free_port(s.host)).start()
    print(f"demo page: {server.url}", flush=True)
    try:
        stop.wait()
    finally:
        server.close()
        if publisher is not None:
            publisher.close()
        session.close()
    return {"url": server.url, "dataset": str(session.dataset), **session.stats.as_dict(s.task),
            "published": publisher.sent if publisher else 0}
