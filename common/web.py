"""Serve an ASGI app (FastAPI) with uvicorn in a thread, so a service's loop keeps its own stop event."""

from __future__ import annotations

import logging
import socket
import threading
import time
from pathlib import Path

log = logging.getLogger(__name__)

ASSETS = Path(__file__).with_name("webassets")
"""Assets every page of the project shares (its style sheet), served as ``/assets/<name>``."""


def add_shared_assets(app) -> None:
    """Serve `ASSETS` under ``/assets`` (vendored files only: the pages work with no internet)."""
    from fastapi.staticfiles import StaticFiles

    app.mount("/assets", StaticFiles(directory=ASSETS), name="assets")


class WebServer:
    """uvicorn serving ``app`` on ``host:port`` in a daemon thread; `close` stops it."""

    def __init__(self, app, host: str = "127.0.0.1", port: int = 8080, log_level: str = "warning") -> None:
        import uvicorn

        self._check_free(host, port)
        config = uvicorn.Config(app, host=host, port=port, log_level=log_level, lifespan="off", ws="websockets-sansio")
        self.server = uvicorn.Server(config)
        self.host, self.port = host, port
        self._thread = threading.Thread(target=self.server.run, name=f"web-{port}", daemon=True)

    @staticmethod
    def _check_free(host: str, port: int) -> None:
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
            try:
                s.bind((host, port))
            except OSError as e:
                raise ConnectionError(f"cannot serve on {host}:{port}: {e.strerror or e}") from None

    @property
    def url(self) -> str:
        return f"http://{self.host}:{self.port}/"

    def start(self, timeout: float = 10.0) -> WebServer:
        self._thread.start()
        deadline = time.monotonic() + timeout
        while not self.server.started:
            if not self._thread.is_alive() or time.monotonic() > deadline:
                raise ConnectionError(f"the web server on {self.host}:{self.port} did not start")
            time.sleep(0.05)
        log.info("serving %s", self.url)
        return self

    def close(self) -> None:
        self.server.should_exit = True
        self._thread.join(timeout=10)


