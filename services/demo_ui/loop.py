"""`hgcr demo-ui`: serve the demo page until stopped; with --run, kept episodes also go on the bus."""

from __future__ import annotations

import logging
import queue
import threading
import time
from typing import Any

from common.bus.liveliness import await_workers
from common.bus.messages import Episode, Transition
from common.records import EpisodeRecord, TransitionRecord
from services.demo_ui.session import DemoSession
from services.demo_ui.settings import DemoUISettings

log = logging.getLogger(__name__)


class BusPublisher:
    """Kept episodes as `demo` transitions on ``transitions/demo/<worker>``, sent once a learner of the
    run is alive (nothing goes into an empty bus); a thread, so the page never waits on the bus."""

    def __init__(self, session, run: str, worker: str) -> None:
        from common.bus import keys
        from common.bus.liveliness import PresenceWatcher
        from common.bus.pubsub import BatchingSender, ReliableSender

        self.session = session
        self.watcher = PresenceWatcher(self.session, run)
        self.sender = BatchingSender(ReliableSender(self.session, keys.transitions(run, "demo", worker)))
        self.episodes = ReliableSender(self.session, keys.episodes(run, "demo", worker))
        self.queue: queue.Queue = queue.Queue()
        self.sent = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, name="demo-bus", daemon=True)
        self._thread.start()

    def __call__(self, transitions: list[TransitionRecord], episode: EpisodeRecord) -> None:
        self.queue.put((transitions, episode))

    def _loop(self) -> None:
        while not self._stop.is_set():
            try:
                transitions, episode = self.queue.get(timeout=0.2)
            except queue.Empty:
                continue
            if not await_workers(self.watcher, ["learner"], self._stop, "the demo page"):
                return
            for tr in transitions:
                self.sender.put(Transition.of(tr))
            self.episodes.put(Episode.of(episode))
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


def run(s: DemoUISettings, stop: threading.Event) -> dict[str, Any]:
    from common.net import free_port
    from common.web import WebServer
    from services.demo_ui.app import create_app
    from services.demo_ui.scenes import RobotScene

    session = publisher = scene = demo = server = None
    try:
        if s.run:
            from common.bus.config import BusSettings, open_session

            session = open_session(BusSettings())
            publisher = BusPublisher(session, s.run, s.worker)
        if s.gateway and s.run:
            scene = RobotScene(session, s.run, s.task, s.mode, s.gateway, s.camera, s.reset, s.reset_wait)
        demo = DemoSession(s.task, s.mode, s.dataset(), seed=s.seed, run=s.run or "human", worker=s.worker,
                           publish=publisher, scene=scene)
        server = WebServer(create_app(demo), s.host, s.port or free_port(s.host)).start()
        print(f"demo page: {server.url} ({demo.scene.where})", flush=True)
        stop.wait()
    finally:
        if server is not None:
            server.close()
        if publisher is not None:
            publisher.close()
        if demo is not None:
            demo.close()
        elif scene is not None:
            scene.close()
        if session is not None:
            from common.bus.config import close_session

            close_session(session)  # closing at once would drop what Zenoh still queues
    return {"url": server.url, "dataset": str(demo.dataset), "where": demo.scene.where,
            **demo.stats.as_dict(s.task), "published": publisher.sent if publisher else 0}
