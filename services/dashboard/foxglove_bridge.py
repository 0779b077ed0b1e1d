"""The run's channels, live, over the Foxglove WebSocket protocol (`foxglove-sdk`'s server).

Each key of the run becomes a channel when its first message arrives, with the schema and JSON body
`hgcr log export --foxglove` writes for it (`common.mcaplog.foxglove`), so Foxglove shows a live run
as it shows an exported log. Weights are not bridged: each version is tens of kB that every viewer
would decode, and the page shows the version. Undecodable messages are counted and skipped.
"""

from __future__ import annotations

import json
import logging
import threading
from typing import Any

import zenoh

from common.bus import keys
from common.bus.messages import MessageError, decode, kind_for_key, transition_rows
from common.mcaplog.foxglove import foxglove_message

log = logging.getLogger(__name__)


class FoxgloveBridge:
    def __init__(self, session: zenoh.Session, run: str, host: str = "127.0.0.1", port: int = 8765) -> None:
        import foxglove

        self._fg = foxglove
        self.context = foxglove.Context()
        try:
            self.server = foxglove.start_server(name=f"hgcr {run}", host=host, port=port, context=self.context)
        except Exception as e:  # the SDK raises its own error types for a port in use
            raise ConnectionError(f"cannot serve the Foxglove bridge on {host}:{port}: {e}") from None
        self.port = self.server.port
        self.channels: dict[str, Any] = {}
        self.forwarded = 0
        self.skipped = 0
        self._lock = threading.Lock()
        self._sub = session.declare_subscriber(keys.run_all(run), self._on_sample)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        kind = kind_for_key(key)
        if kind is None or keys.family(key) == "weights":
            return
        try:
            msg = decode(sample.payload.to_bytes(), kind)
        except MessageError:
            with self._lock:
                self.skipped += 1
            return
        t = int(msg.t) if getattr(msg, "t", 0) else None
        for one in transition_rows(msg) if keys.family(key) == "transitions" else [msg]:  # a batch: one message per row
            name, schema, body = foxglove_message(one, t or 0)
            with self._lock:
                channel = self.channels.get(key)
                if channel is None:
                    channel = self._fg.Channel(key, schema=self._fg.Schema(name=name, encoding="jsonschema",
                                                                            data=json.dumps(schema).encode()),
                                               message_encoding="json", context=self.context)
                    self.channels[key] = channel
                self.forwarded += 1
            channel.log(json.dumps(body).encode(), log_time=t)

    def close(self) -> None:
        self._sub.undeclare()
        self.server.stop()
