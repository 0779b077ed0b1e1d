"""Write bus messages to MCAP: one channel per key expression, payload bytes exactly as on the wire.

Channels carry ``message_encoding = "msgpack"`` and, where the key's message kind is known, a JSON
schema of that kind (arrays shown as their ``{dtype, shape, data}`` map), so tools can describe them.
Chunks are zstd-compressed; a file whose writer died keeps every chunk it had finished.
"""

from __future__ import annotations

import json
import logging
import time
from pathlib import Path
from typing import BinaryIO

from mcap.writer import CompressionType, Writer

from common.bus.messages import json_schema, kind_for_key, kind_name

log = logging.getLogger(__name__)

PROFILE = "hgcr"
MESSAGE_ENCODING = "msgpack"
DEFAULT_CHUNK_BYTES = 256 * 1024
"""Small chunks bound what a crash can lose (at most one unfinished chunk)."""


class LogWriter:
    """An MCAP file being written. Use as a context manager or call `close` to finalise it."""

    def __init__(self, path: str | Path, metadata: dict[str, dict[str, str]] | None = None,
                 chunk_size: int = DEFAULT_CHUNK_BYTES, exclusive: bool = False) -> None:
        """``exclusive``: refuse (FileExistsError) rather than overwrite an existing file."""
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file: BinaryIO = open(self.path, "xb" if exclusive else "wb")
        self._writer = Writer(self._file, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        self._writer.start(profile=PROFILE, library="hgcr")
        self._channels: dict[str, int] = {}
        self._schemas: dict[str, int] = {}
        self._sequence: dict[int, int] = {}
        self.messages = 0
        self.bytes = 0
        for name, data in (metadata or {}).items():
            self.add_metadata(name, data)

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        """A named string map (run config, seeds, versions), kept in the file's metadata section."""
        self._writer.add_metadata(name, {str(k): str(v) for k, v in data.items()})

    def _channel(self, key: str) -> int:
        channel = self._channels.get(key)
        if channel is None:
            kind = kind_for_key(key)
            schema_id = 0
            if kind is not None:
                name = f"hgcr.{kind_name(kind)}"
                schema_id = self._schemas.get(name, 0)
                if not schema_id:
                    schema_id = self._writer.register_schema(
                        name=name, encoding="jsonschema",
                        data=json.dumps(json_schema(kind)).encode(),
                    )
                    self._schemas[name] = schema_id
            channel = self._writer.register_channel(
                topic=key, message_encoding=MESSAGE_ENCODING, schema_id=schema_id
            )
            self._channels[key] = channel
            self._sequence[channel] = 0
        return channel

    def write(self, key: str, payload: bytes, log_time_ns: int | None = None,
              publish_time_ns: int | None = None) -> None:
        """Append one message received on ``key`` at ``log_time_ns`` (default: now)."""
        channel = self._channel(key)
        now = time.time_ns() if log_time_ns is None else log_time_ns
        self._writer.add_message(
            channel_id=channel, log_time=now, data=payload,
            publish_time=now if publish_time_ns is None else publish_time_ns,
            sequence=self._sequence[channel] & 0xFFFFFFFF,
        )
        self._sequence[channel] += 1
        self.messages += 1
        self.bytes += len(payload)

    def flush(self) -> None:
        """End the chunk in progress and write it out, so that readers (and a crash) see everything so far."""
        self._writer.flush()

    @property
    def file_bytes(self) -> int:
        return self._file.tell()

    def close(self) -> None:
        """Write the summary and footer. Without this the file is readable only up to its last chunk."""
        if self._file.closed:
            return
        self._writer.finish()
        self._file.close()

    def __enter__(self) -> LogWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def recover(src: str | Path, dst: str | Path) -> dict[str, object]:
    """Rewrite a cut-off (or whole) MCAP log as a complete file: every readable message and metadata.

    Returns ``{"messages", "truncated", "reason"}`` describing what was read from ``src``.
    """
    from common.mcaplog.reader import LogReader

    reader = LogReader(src)
    with LogWriter(dst) as out:
        for msg in reader:
            out.write(msg.key, msg.payload, msg.log_time, msg.publish_time)
        for name, data in reader.metadata.items():
            out.add_metadata(name, data)
        count = out.messages
    log.info("recovered %d messages from %s into %s%s", count, src, dst,
             f" (source cut off: {reader.truncation})" if reader.truncation else "")
    return {"messages": count, "truncated": reader.truncation is not None,
            "reason": reader.truncation or ""}
