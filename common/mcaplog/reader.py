"""Read MCAP logs of bus messages in log order, tolerating files cut off by a crash.

The reader streams records instead of seeking to the summary, so a file with no footer (its writer
was killed) yields every message of every complete chunk and then stops, recording why in
`LogReader.truncation` instead of raising.
"""

from __future__ import annotations

import logging
import struct
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import zenoh
from mcap.exceptions import McapError
from mcap.records import Channel, Footer, Message, Metadata
from mcap.stream_reader import StreamReader

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class LogMessage:
    key: str
    payload: bytes
    log_time: int
    publish_time: int
    sequence: int


MCAP_MAGIC = b"\x89MCAP0\r\n"
"""How every MCAP file starts: a file that does not is refused (an empty or a just-created one, whose
writer has not written it yet, reads as empty)."""


class LogReader:
    """Iterate the messages of one file, optionally only those whose key matches ``keys``.

    ``keys`` is a Zenoh key expression (``hgcr/run1/transitions/**``). Metadata records are collected
    in `metadata` as they are passed; `truncation` says why reading stopped early, or is None.
    """

    def __init__(self, path: str | Path, keys: str | None = None, live: bool = False) -> None:
        """``live``: the file may still be being written, so an end without footer is expected
        (logged at debug level instead of as a warning)."""
        self.live = live
        self.path = Path(path)
        if not self.path.is_file():
            raise FileNotFoundError(f"MCAP log {self.path} does not exist")
        with open(self.path, "rb") as f:
            head = f.read(len(MCAP_MAGIC))
        if not MCAP_MAGIC.startswith(head):  # (an empty file, or a header being written, is a prefix)
            raise ValueError(f"{self.path} is not an MCAP log (it does not start with MCAP's magic bytes)")
        self._pattern = zenoh.KeyExpr(keys) if keys else None
        self.metadata: dict[str, dict[str, str]] = {}
        self.channels: dict[int, str] = {}
        self.truncation: str | None = None
        self.complete = False

    def count(self) -> int | None:
        """Messages on the matching channels, from the file's summary without reading the data;
        None when the file has no summary (cut off, or still being written)."""
        from mcap.reader import make_reader

        try:
            with open(self.path, "rb") as f:
                summary = make_reader(f).get_summary()
        except Exception:  # a cut-off file: no footer to read the summary from
            return None
        if summary is None or summary.statistics is None:
            return None
        cache: dict[int, bool] = {}
        return sum(n for cid, n in summary.statistics.channel_message_counts.items()
                   if cid in summary.channels and self._matches(summary.channels[cid].topic, cache, cid))

    def _matches(self, topic: str, cache: dict[int, bool], channel_id: int) -> bool:
        hit = cache.get(channel_id)
        if hit is None:
            try:
                hit = self._pattern is None or self._pattern.intersects(zenoh.KeyExpr(topic))
            except zenoh.ZError:
                hit = False
            cache[channel_id] = hit
        return hit

    def __iter__(self) -> Iterator[LogMessage]:
        cache: dict[int, bool] = {}
        with open(self.path, "rb") as f:
            records = StreamReader(f, validate_crcs=True).records
            while True:
                try:
                    record = next(records)
                except StopIteration:
                    break
                except (McapError, EOFError, struct.error, ValueError, OSError) as e:
                    self.truncation = f"{type(e).__name__}: {e}" if str(e) else type(e).__name__
                    (log.debug if self.live else log.warning)("%s is cut off after %d complete records (%s)", self.path,
                                len(self.channels), self.truncation)
                    break
                except Exception as e:  # zstd errors and the like from a damaged chunk
                    self.truncation = f"{type(e).__name__}: {e}"
                    break
                if isinstance(record, Message):
                    topic = self.channels.get(record.channel_id)
                    if topic is not None and self._matches(topic, cache, record.channel_id):
                        yield LogMessage(topic, record.data, record.log_time, record.publish_time,
                                         record.sequence)
                elif isinstance(record, Channel):
                    self.channels[record.id] = record.topic
                elif isinstance(record, Metadata):
                    self.metadata[record.name] = dict(record.metadata)
                elif isinstance(record, Footer):
                    self.complete = True


def read_messages(paths: str | Path | list[str | Path], keys: str | None = None) -> Iterator[LogMessage]:
    """Messages of several files, one file after another, each in log order."""
    for path in [paths] if isinstance(paths, (str, Path)) else paths:
        yield from LogReader(path, keys)
