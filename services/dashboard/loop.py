"""`hgcr dashboard`: watch a run from its bus; serve the page and the Foxglove bridge until stopped.

It only listens (no liveliness token, nothing put), so it attaches to a run at any time, and it keeps
serving while the run's processes come and go or the router restarts (the session reconnects).
"""

from __future__ import annotations

import logging
import threading
import time
from typing import Any

from services.dashboard.settings import DashboardSettings

log = logging.getLogger(__name__)


def run(s: DashboardSettings, stop: threading.Event) -> dict[str, Any]:
    from common.bus.config import BusSettings, open_session
    from common.net import free_port
    from common.web import WebServer
    from services.dashboard.app import create_app
    from services.dashboard.foxglove_bridge import FoxgloveBridge
    from services.dashboard.view import RunView

    session = open_session(BusSettings())
    view = RunView(session, s.run, task=s.task, algo=s.algo, duration=s.duration, mode=s.mode, engine=s.engine)
    bridge = FoxgloveBridge(session, s.run, s.host, s.foxglove_port) if s.foxglove_port >= 0 else None
    server = None
    try:
        server = WebServer(create_app(view, s.refresh_s, bridge.port if bridge else None), s.host,
                           s.port or free_port(s.host)).start()
        print(f"dashboard: {server.url}" + (f" · Foxglove: ws://{s.host}:{bridge.port}" if bridge else ""),
              flush=True)
        stop.wait()
        time.sleep(s.refresh_s + 0.2)  # one more push: open pages see how the run's processes ended
        snap = view.snapshot()
    finally:
        if server is not None:
            server.close()
        if bridge is not None:
            bridge.close()
        view.close()
        session.close()
    return {"url": server.url, "foxglove_port": bridge.port if bridge else None,
            "processes": len(snap["processes"]), "test_episodes": len(snap["test_rewards"]),
            "foxglove_channels": len(bridge.channels) if bridge else 0,
            "foxglove_messages": bridge.forwarded if bridge else 0}
