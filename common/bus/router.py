"""An embedded Zenoh router: eclipse-zenoh's own session in router mode, for `hgcr up` and tests."""

from __future__ import annotations

import json
import logging
from pathlib import Path

import zenoh

from common.bus.config import DEFAULT_ENDPOINT
from common.net import free_port

log = logging.getLogger(__name__)


def free_tcp_endpoint(host: str = "127.0.0.1") -> str:
    """A ``tcp/<host>:<port>`` endpoint on a port that is free right now (for tests)."""
    return f"tcp/{host}:{free_port(host)}"


class EmbeddedRouter:
    """A Zenoh router listening on ``listen`` with scouting off; a context manager."""

    def __init__(self, listen: str | list[str] = DEFAULT_ENDPOINT, config_file: str | Path | None = None,
                 connect: list[str] | None = None) -> None:
        """``config_file``: a full router configuration (JSON5; e.g. a real cell's, with TLS, users and
        access control from `common.bus.security`), whose listeners are used instead of ``listen``.
        ``connect``: other routers to link to (a worker host's router linked to the learner's); the
        link is retried for as long as the router runs, so the other side may come and go."""
        self.endpoints = [listen] if isinstance(listen, str) else list(listen)
        self.connect = list(connect or [])
        self.config_file = Path(config_file) if config_file is not None else None
        self._session: zenoh.Session | None = None

    def start(self) -> EmbeddedRouter:
        if self.config_file is not None:
            if not self.config_file.is_file():
                raise RuntimeError(f"router configuration {self.config_file} does not exist")
            conf = zenoh.Config.from_file(str(self.config_file))
            self.endpoints = json.loads(conf.get_json("listen/endpoints"))
        else:
            conf = zenoh.Config()
            conf.insert_json5("mode", '"router"')
            conf.insert_json5("listen/endpoints", json.dumps(self.endpoints))
            conf.insert_json5("scouting/multicast/enabled", "false")
        if self.connect:
            conf.insert_json5("connect/endpoints", json.dumps(self.connect))
            conf.insert_json5("connect/timeout_ms", "-1")  # keep trying at start: the other router may be later
            conf.insert_json5("connect/exit_on_failure", "false")
        try:
            self._session = zenoh.open(conf)
        except zenoh.ZError as e:
            raise RuntimeError(f"cannot start the embedded Zenoh router on {self.endpoints}: {e}") from e
        log.info("embedded zenoh router listening on %s", ", ".join(self.endpoints))
        return self

    @property
    def session(self) -> zenoh.Session:
        if self._session is None:
            raise RuntimeError("router not started")
        return self._session

    def close(self) -> None:
        if self._session is not None:
            self._session.close()
            self._session = None

    def __enter__(self) -> EmbeddedRouter:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()
