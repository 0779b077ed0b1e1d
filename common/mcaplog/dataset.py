"""Demonstration datasets: MCAP files of transitions and episode summaries, as the bus carries them.

A dataset written here reads back exactly like a recorder log, so the trainer, the learner's
``--preload`` and replay treat oracle, NMPC, human and recorded data the same way.
"""

from __future__ import annotations

import time
from collections.abc import Iterator, Sequence
from pathlib import Path

from common.bus import keys
from common.bus.messages import (
    Episode,
    Message,
    Transition,
    TransitionBatch,
    TransitionData,
    count_transitions,
    decode,
    encode,
    transition_rows,
)
from common.mcaplog.reader import LogReader
from common.mcaplog.writer import LogWriter
from common.records import EpisodeRecord, TransitionRecord


def check_new_dataset(out: Path | None, overwrite: bool) -> None:
    """A dataset file is someone's demonstrations: writing over one needs ``overwrite`` (checked before
    any episode is run, not after)."""
    if out is not None and Path(out).exists() and not overwrite:
        raise ValueError(f"{out} already exists: pass --overwrite to replace it, or choose another --out")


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

    def add_episode(self, transitions: list[TransitionRecord], summary: EpisodeRecord | None) -> None:
        """One episode: its transitions in order, then its summary (when it has one)."""
        for tr in transitions:
            self.add(Transition.of(tr))
        if summary is not None:
            self.add(Episode.of(summary))

    @property
    def transitions(self) -> int:
        return self._seq[self._keys[Transition]]

    def close(self) -> None:
        self._log.close()

    def __enter__(self) -> DatasetWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def read_transition_messages(paths: str | Path | Sequence[str | Path],
                              source: str | None = None) -> Iterator[tuple[str, Transition | TransitionBatch]]:
    """(key, message) of every message on a transitions key in the files, in log order, as it was
    sent (a `Transition` or a `TransitionBatch`); bad payloads raise."""
    for path in [paths] if isinstance(paths, (str, Path)) else paths:
        for m in LogReader(path, "hgcr/*/transitions/**"):
            if source is not None and keys.parse(m.key).parts[0] != source:
                continue
            yield m.key, decode(m.payload, TransitionData)


def read_transitions(paths: str | Path | Sequence[str | Path], source: str | None = None) -> Iterator[tuple[str, Transition]]:
    """(key, Transition) of every transition in the files, in log order (a batch message gives its rows,
    each with its own seq); bad payloads raise."""
    for key, msg in read_transition_messages(paths, source):
        for tr in transition_rows(msg):
            yield key, tr


def dataset_metadata(path: str | Path) -> dict[str, str]:
    """The ``dataset`` metadata record of a file (what made it: task, policy, engine, …); {} if none."""
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        for record in make_reader(f).iter_metadata():
            if record.name == "dataset":
                return dict(record.metadata)
    return {}


def check_engine(path: str | Path, engine: str, fix: str) -> None:
    """ValueError unless the dataset at ``path`` was recorded on ``engine``'s cloth as this install
    simulates it (for MuJoCo: the same cloth settings and version, which decide where a seed's start
    lies). ``fix`` says how to pick the dataset's engine instead (the flag or variable of the caller)."""
    from common.sim.engine import DEFAULT_ENGINE, check_recorded  # not at import: it loads gymnasium

    meta = dataset_metadata(path)
    made_on = meta.get("engine", DEFAULT_ENGINE)
    if made_on != engine:
        raise ValueError(f"{path} was recorded on the {made_on} cloth and this run simulates the {engine} "
                         f"one: {fix.format(engine=made_on)}, or use demonstrations of that engine")
    check_recorded(engine, meta, str(path))


def append_episode(path: str | Path, transitions: list[TransitionRecord], episode: EpisodeRecord, run: str, worker: str,
                   metadata: dict[str, str] | None = None, source: str = "demo") -> int:
    """Append one episode to the dataset at ``path`` (created if missing) and return the dataset's
    transition count. MCAP files cannot grow after their footer, so the old messages and the new
    ones go to a file beside it that then replaces it: a crash mid-write leaves the old file whole.
    ``seq`` continues per key where the file left off. Raises ValueError when the file holds
    another task's episodes."""
    import os

    path = Path(path)
    old: list = []
    meta: dict[str, dict[str, str]] = {"dataset": dict(metadata or {})}
    seq: dict[str, int] = {}
    if path.exists():
        reader = LogReader(path)
        old = list(reader)
        if reader.truncation:
            raise ValueError(f"dataset {path} is cut off ({reader.truncation}); repair it with `hgcr log recover`")
        meta = reader.metadata or meta
        task = meta.get("dataset", {}).get("task")
        if task is not None and task != episode.task:
            raise ValueError(f"dataset {path} holds {task} episodes, not {episode.task}")
        for m in old:
            seq[m.key] = seq.get(m.key, 0) + (count_transitions(m.payload) if keys.family(m.key) == "transitions" else 1)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    log_file = LogWriter(tmp, metadata=meta)
    try:
        for m in old:
            log_file.write(m.key, m.payload, log_time_ns=m.log_time)
        t_key, e_key = keys.transitions(run, source, worker), keys.episodes(run, source, worker)
        messages: list[tuple[Message, str]] = [(Transition.of(tr), t_key) for tr in transitions]
        for msg, key in messages + [(Episode.of(episode), e_key)]:
            msg.seq, msg.t = seq.get(key, 0), time.time_ns()
            seq[key] = msg.seq + 1
            log_file.write(key, encode(msg), log_time_ns=msg.t)
        log_file.close()
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return sum(n for k, n in seq.items() if keys.family(k) == "transitions")
