"""The recorder loop: subscribe to ``hgcr/<run>/**`` and append each sample to MCAP as received."""

from __future__ import annotations

import json
import logging
import threading
import time
from collections import defaultdict
from pathlib import Path
from typing import Any

import zenoh

from common.bus import keys
from common.bus.config import open_session
from common.bus.lifecycle import MetricsPublisher
from common.bus.liveliness import declare_presence
from common.mcaplog.writer import LogWriter
from services.recorder.settings import RecorderSettings

log = logging.getLogger(__name__)


class Recorder:
    """Rotating MCAP writer fed from Zenoh callback threads."""

    def __init__(self, s: RecorderSettings) -> None:
        self.s = s
        self.lock = threading.Lock()
        self.files: list[Path] = []
        self.per_key: dict[str, int] = defaultdict(int)
        self.messages = 0
        self.bytes = 0
        self.metadata = {"run": {"run": s.run, "started_ns": str(time.time_ns())}}
        if s.config_json:
            self.metadata["config"] = {k: json.dumps(v) if not isinstance(v, str) else v
                                       for k, v in json.loads(s.config_json).items()}
        self.writer = self._open()

    def _open(self) -> LogWriter:
        path = self.s.out / f"{self.s.run}-{len(self.files):04d}.mcap"
        self.files.append(path)
        log.info("recording to %s", path)
        return LogWriter(path, metadata=self.metadata)

    def on_sample(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        if not self.s.include_metrics and "/metrics/" in key:
            return
        payload = sample.payload.to_bytes()
        with self.lock:
            if self.writer is None:
                return
            self.writer.write(key, payload)
            self.per_key[key] += 1
            self.messages += 1
            self.bytes += len(payload)
            if self.writer.file_bytes >= self.s.rotate_mb * 1e6:
                self.writer.close()
                self.writer = self._open()

    def close(self) -> None:
        with self.lock:
            if self.writer is not None:
                self.writer.close()
                self.writer = None


def run(s: RecorderSettings, stop: threading.Event) -> dict[str, Any]:
    recorder = Recorder(s)
    session = open_session()
    sub = session.declare_subscriber(keys.run_all(s.run), recorder.on_sample)
    token = declare_presence(session, s.run, "recorder", s.ident)  # alive = subscribed
    metrics = MetricsPublisher(session, s.run, "recorder", s.ident)
    last_flush = time.monotonic()
    try:
        while not stop.wait(0.5):
            if time.monotonic() - last_flush >= s.flush_every:
                last_flush = time.monotonic()
                with recorder.lock:
                    if recorder.writer is not None:
                        recorder.writer.flush()
            with recorder.lock:
                values = {"messages": recorder.messages, "bytes": recorder.bytes, "files": len(recorder.files)}
                values.update({f"count:{k}": v for k, v in recorder.per_key.items() if "/transitions/" in k})
            metrics.maybe(values)
    finally:
        sub.undeclare()
        recorder.close()
        metrics.close()
        del token
        session.close()
    log.info("recorder wrote %d messages (%d bytes) to %s", recorder.messages, recorder.bytes,
             ", ".join(map(str, recorder.files)))
    return {"messages": recorder.messages, "bytes": recorder.bytes, "files": [str(p) for p in recorder.files],
            "per_key": dict(recorder.per_key)}
