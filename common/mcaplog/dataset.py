"""Demonstration datasets: MCAP files of transitions and episode summaries, as the bus carries them.

A dataset written here reads back exactly like a recorder log, so the trainer, the learner's
``--preload`` and replay treat oracle, NMPC, human and recorded data the same way.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Iterator

from common.bus import keys
from common.bus.messages import Episode, Message, Transition, decode, encode
from common.mcaplog.reader import LogReader
from common.mcaplog.writer import LogWriter


class DatasetWriter:
    """Write transitions and episodes of one worker, stamping ``seq`` per key like a bus sender."""

    def __init__(self, path: str | Path, run: str, source: str, worker: str,
                 metadata: dict[str, str] | None = None) -> None:
        self._log = LogWriter(path, metadata={"dataset": dict(metadata or {})})
        self._keys = {Transition: keys.transitions(run, source, worker),
                      Episode: keys.episodes(run, source, worker)}
        self._seq = {k: 0 for k in self._keys.values()}

    def add(self, msg: Message) -> None:
        key = self._keys[type(msg)]
        msg.seq = self._seq[key]
        msg.t = time.time_ns()
        self._log.write(key, encode(msg), log_time_ns=msg.t)
        self._seq[key] += 1

    @property
    def transitions(self) -> int:
        return self._seq[self._keys[Transition]]

    def close(self) -> None:
        self._log.close()

    def __enter__(self) -> "DatasetWriter":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def read_transitions(paths: str | Path | list[str | Path], source: str | None = None) -> Iterator[tuple[str, Transition]]:
    """(key, Transition) of every transition in the files, in log order; bad payloads raise."""
    for path in [paths] if isinstance(paths, (str, Path)) else paths:
        for m in LogReader(path, "hgcr/*/transitions/**"):
            if source is not None and keys.parse(m.key).parts[0] != source:
                continue
            yield m.key, decode(m.payload, Transition)
