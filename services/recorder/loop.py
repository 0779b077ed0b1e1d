"""The recorder loop: subscribe to ``hgcr/<run>/**`` and append each sample to MCAP as received.

Files are ``<run>-<UTC start time>-<worker>-NNNN.mcap``, created exclusively: a restarted recorder
(or two recorders of one run) never writes over an earlier log. A recorder that comes back after a
crash repairs the file it was cut off in (the messages of its complete chunks, as `hgcr log recover`
does), notes the ``(seq, t)`` of every message on a reliable key that its earlier files hold, and
subscribes with history: the senders' caches (`ReliableSender`) give it what it missed while it was
down, and what the files already hold is skipped, so the run's log ends with every transition once.
A gap in a reliable key's ``seq`` that stays open (a sample zenoh.ext dropped, see `ask_caches`) is
asked for again from the senders' caches, a few times; what they no longer hold stays missing, and
the log's verdict says so.
Every process's settings
(``config/<service>/<worker>``, asked for at start and received live) go into each file's metadata as
``config/<service>/<worker>``, next to the recorder's own ``run`` entry.
"""

from __future__ import annotations

import json
import logging
import os
import threading
import time
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import zenoh
import zenoh.ext as zenoh_ext

from common.bus import keys
from common.bus.config import open_session
from common.bus.lifecycle import MetricsPublisher
from common.bus.liveliness import declare_presence
from common.bus.messages import MessageError, RunConfig, decode, message_span
from common.bus.pubsub import SENDER_CACHE, RecentSet, SeqTracker, ask_caches
from common.mcaplog.reader import LogReader
from common.mcaplog.writer import LogWriter, recover
from services.recorder.settings import RecorderSettings

log = logging.getLogger(__name__)


@dataclass
class Gap:
    """A reliable key with ``seq`` missing since ``since`` (monotonic s), when ``arrived`` messages of
    it had come: how far back its senders' caches must be asked."""

    since: float
    arrived: int
    restarts: int
    """The sender's restarts when the gap opened: a restarted sender's cache holds none of it."""
    tries: int = 0
    asked: float = 0.0


class Recorder:
    """Rotating MCAP writer fed from Zenoh callback threads."""

    def __init__(self, s: RecorderSettings) -> None:
        self.s = s
        self.lock = threading.Lock()
        self.files: list[Path] = []
        self.per_key: dict[str, int] = defaultdict(int)
        self.held: dict[str, RecentSet] = defaultdict(RecentSet)
        """What the log holds of each reliable key: what comes again is skipped (``duplicates``)."""
        self.seq = SeqTracker()
        """Each reliable key's ``seq``: what the log misses of it, and what came late to fill a gap."""
        self.arrived: dict[str, int] = defaultdict(int)
        self.gaps: dict[str, Gap] = {}
        """Keys with ``seq`` missing, to ask their senders' caches for (`repair`)."""
        self.asked = 0
        self.unrepaired: dict[str, list[tuple[int, int]]] = {}
        self.repaired: list[dict[str, Any]] = []
        self.adopted = self._adopt_earlier()
        """Messages on reliable keys that this recorder's earlier files (a crashed incarnation) hold."""
        self.duplicates = 0
        self.messages = 0
        self.bytes = 0
        started = time.time_ns()
        self.stem = f"{s.run}-{time.strftime('%Y%m%dT%H%M%SZ', time.gmtime(started / 1e9))}-{s.worker}"
        self.metadata = {"run": {"run": s.run, "recorder": s.worker, "started_ns": str(started)}}
        if s.config_json:
            self.metadata["config"] = {k: json.dumps(v) if not isinstance(v, str) else v
                                       for k, v in json.loads(s.config_json).items()}
        self.configs: dict[str, bytes] = {}
        self.writer: LogWriter | None = self._open()

    def _adopt_earlier(self) -> int:
        """Repair this recorder's cut-off files of this run and note what they hold (see the module)."""
        count = 0
        for path in sorted(self.s.out.glob(f"{self.s.run}-*-{self.s.worker}-*.mcap")):
            try:
                reader = LogReader(path)
            except ValueError as e:  # named like ours but not a log: not ours to repair
                log.error("%s; left as it is", e)
                continue
            for m in reader:  # (a cut-off file yields its complete chunks; `truncation` says so at the end)
                if keys.delivery(m.key) == "reliable" and (span := message_span(m.payload)) is not None:
                    if self.held[m.key].add(span[:2]):
                        count += 1
                        self.seq.observe(m.key, span[0], span[2], span[1])
            if reader.truncation:
                tmp = path.with_name(path.name + ".repair")
                found = recover(path, tmp)
                os.replace(tmp, path)
                self.repaired.append({"file": str(path), "messages": found["messages"], "reason": found["reason"]})
                log.warning("repaired %s, cut off when its recorder stopped (%s): %d messages kept",
                            path, found["reason"], found["messages"])
        if count:
            log.info("earlier files of %s hold %d messages on reliable keys; what the senders' caches give "
                     "again of them is skipped", self.s.worker, count)
        for key, state in self.seq.senders.items():  # what the earlier incarnation missed: asked for as well
            if state.gaps[state.open_from:]:
                # (what came after it is in those files, not counted in `arrived`: the whole cache)
                self.gaps[key] = Gap(time.monotonic(), -SENDER_CACHE, state.restarts)
        return count

    def _open(self) -> LogWriter:
        """The next file of this recorder; never one that exists (a restart within the same second
        takes the next free index)."""
        index = len(self.files)
        while True:
            path = self.s.out / f"{self.stem}-{index:04d}.mcap"
            try:
                writer = LogWriter(path, metadata=self.metadata, exclusive=True)
                break
            except FileExistsError:
                index += 1
        self.files.append(path)
        log.info("recording to %s", path)
        for key, payload in self.configs.items():  # each file names every process's settings
            self._config_metadata(writer, key, payload)
        return writer

    @staticmethod
    def _config_metadata(writer: LogWriter, key: str, payload: bytes) -> None:
        try:
            msg = decode(payload, RunConfig)
        except MessageError as e:
            log.warning("%s: settings not kept as metadata: %s", key, e)
            return
        writer.add_metadata(f"config/{msg.service}/{msg.worker}", msg.values)

    def on_config(self, key: str, payload: bytes) -> None:
        """Settings of a process (a reply to the start-up query, or a live put): metadata once per file."""
        with self.lock:
            if self.configs.get(key) == payload:
                return
            self.configs[key] = payload
            if self.writer is not None:
                self._config_metadata(self.writer, key, payload)

    def on_sample(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        try:
            parsed = keys.parse(key)
            family, reliable = parsed.family, keys.delivery(parsed) == "reliable"
        except ValueError:  # (under the run but outside the key space: kept, as a best-effort key)
            family, reliable = "", False
        if family == "metrics" and not self.s.include_metrics:
            return
        payload = sample.payload.to_bytes()
        if family == "config":
            self.on_config(key, payload)
        transitions = family == "transitions"
        span = message_span(payload) if reliable else None
        with self.lock:
            if self.writer is None:
                return
            if span is not None and not self.held[key].add(span[:2]):
                self.duplicates += span[2]  # sent again (a cut link, a cache's history): the log has it
                return
            self.writer.write(key, payload)
            if span is not None:
                self.arrived[key] += 1
                if self.seq.observe(key, span[0], span[2], span[1]).missing and key not in self.gaps:
                    self.gaps[key] = Gap(time.monotonic(), self.arrived[key], self.seq.senders[key].restarts)
            # transitions keys count transitions (a batch holds many), the way senders and the learner count
            self.per_key[key] += (0 if span is None else span[2]) if transitions else 1
            self.messages += 1
            self.bytes += len(payload)
            if self.writer.file_bytes >= self.s.rotate_mb * 1e6:
                self.writer.close()
                self.writer = self._open()

    GRACE_S = 1.0
    """A gap younger than this may still fill by itself (history replies after the live samples)."""
    ASK_EVERY_S = 3.0
    TRIES = 3

    def open_gaps(self, key: str) -> list[tuple[int, int]]:
        """``seq`` ranges (inclusive) of ``key``'s current sender that the log misses."""
        state = self.seq.senders.get(key)
        return [] if state is None else state.gaps[state.open_from:]

    def repair(self, session: zenoh.Session, now: float, final: bool = False) -> int:
        """Ask the senders' caches for the keys whose gaps stayed open ``GRACE_S`` s, every ``ASK_EVERY_S``
        s, ``TRIES`` times (``final``: once more, at once, as the recorder stops); what comes back goes
        through `on_sample`. Returns how many keys were asked."""
        due: list[tuple[str, int]] = []
        with self.lock:
            for key, gap in list(self.gaps.items()):
                open_ = self.open_gaps(key)
                missing = _count(open_)
                state = self.seq.senders[key]
                if state.restarts != gap.restarts:  # its cache went with it
                    lost = state.gaps[:state.open_from]
                    if lost:
                        log.error("%s: its sender restarted with %d message(s) of its earlier run missing (seq "
                                  "%s); the log's verdict will say so", key, _count(lost), _named(lost))
                        self.unrepaired[key] = list(lost)
                    gap.restarts, gap.tries, gap.since, gap.arrived = state.restarts, 0, now, self.arrived[key]
                if not missing:
                    if gap.tries:
                        log.info("%s: the gap is filled (asked its senders' caches %d time(s))", key, gap.tries)
                    del self.gaps[key]
                    continue
                if not final and (now - gap.since < self.GRACE_S or now - gap.asked < self.ASK_EVERY_S):
                    continue
                if gap.tries >= self.TRIES and not final:
                    log.error("%s: %d message(s) still missing (seq %s) after asking its senders' caches %d "
                              "times: they no longer hold them, and the log's verdict will say so", key,
                              missing, _named(open_), gap.tries)
                    self.unrepaired[key] = list(open_)
                    del self.gaps[key]
                    continue
                if gap.tries == 0:
                    log.warning("%s: %d message(s) missing (seq %s); asking its senders' caches", key, missing,
                                _named(open_))
                gap.tries, gap.asked = gap.tries + 1, now
                # every message that came since the gap opened, and as many again as seqs are missing
                due.append((key, self.arrived[key] - gap.arrived + missing + 8))
        for key, last in due:  # (outside the lock: the replies come through on_sample)
            ask_caches(session, key, last, self.on_sample)
            self.asked += 1
        return len(due)

    def close(self) -> None:
        with self.lock:
            if self.writer is not None:
                self.writer.close()
                self.writer = None


def run(s: RecorderSettings, stop: threading.Event) -> dict[str, Any]:
    session = open_session()
    token_key = keys.worker_token(s.run, "recorder", s.worker)
    deadline = time.monotonic() + s.alive_wait  # a crashed one's token outlives it until the router notices
    while any(r.ok is not None for r in session.liveliness().get(token_key, timeout=2.0)):
        if time.monotonic() > deadline or stop.wait(0.5):
            session.close()
            raise ValueError(f"another recorder {s.worker} of run {s.run} is alive ({token_key}): its files are "
                             "its own; give this one another --worker, or stop that one first")
    recorder = Recorder(s)
    sub = zenoh_ext.declare_advanced_subscriber(  # history: what the senders' caches hold that we missed
        session, keys.run_all(s.run), recorder.on_sample,
        # max_samples is also how many live samples per sender wait for the history's reply: without it
        # (zenoh-ext's default, 0) a sample sent while the query is out is delivered first and the
        # cached ones before it, arriving after, are dropped as old (a restarted recorder lost one)
        history=zenoh_ext.HistoryConfig(detect_late_publishers=True, max_samples=SENDER_CACHE),
        recovery=zenoh_ext.RecoveryConfig(periodic_queries=None, heartbeat=True))
    for reply in session.get(keys.config_all(s.run), timeout=2.0):  # processes that started before us
        if reply.ok is not None:
            recorder.on_config(str(reply.ok.key_expr), reply.ok.payload.to_bytes())
    token = declare_presence(session, s.run, "recorder", s.worker)  # alive = subscribed
    metrics = MetricsPublisher(session, s.run, "recorder", s.worker)
    last_flush = time.monotonic()
    try:
        while not stop.wait(0.5):
            recorder.repair(session, time.monotonic())
            if time.monotonic() - last_flush >= s.flush_every:
                last_flush = time.monotonic()
                with recorder.lock:
                    if recorder.writer is not None:
                        recorder.writer.flush()
            with recorder.lock:
                values = {"messages": recorder.messages, "bytes": recorder.bytes, "files": len(recorder.files),
                          "file_bytes": _on_disk(recorder.files)}
                values.update({f"count:{k}": v for k, v in recorder.per_key.items() if keys.family(k) == "transitions"})
            metrics.maybe(values)
    finally:
        if recorder.repair(session, time.monotonic(), final=True):  # what is still missing: once more
            deadline = time.monotonic() + 3.0
            while recorder.gaps and time.monotonic() < deadline and not _filled(recorder):
                time.sleep(0.05)
        sub.undeclare()
        recorder.close()
        metrics.close()
        del token
        session.close()
    on_disk = _on_disk(recorder.files)
    log.info("recorder wrote %d messages (%d bytes of payload, %d bytes on disk) to %s", recorder.messages,
             recorder.bytes, on_disk, ", ".join(map(str, recorder.files)))
    return {"messages": recorder.messages, "bytes": recorder.bytes, "file_bytes": on_disk,
            "files": [str(p) for p in recorder.files], "repaired": recorder.repaired, "adopted": recorder.adopted,
            "per_key": dict(recorder.per_key), "duplicates": recorder.duplicates,
            "asked_caches": recorder.asked, "late": sum(st.late for st in recorder.seq.senders.values()),
            "missing": {k: n for k in recorder.seq.senders if (n := _count(recorder.open_gaps(k)))}}


def _count(ranges: list[tuple[int, int]]) -> int:
    """How many seqs inclusive ``(lo, hi)`` ranges hold."""
    return sum(hi - lo + 1 for lo, hi in ranges)


def _named(ranges: list[tuple[int, int]]) -> str:
    """The first ranges, for a log line."""
    return ", ".join(f"{lo}-{hi}" for lo, hi in ranges[:5])


def _filled(recorder: Recorder) -> bool:
    with recorder.lock:
        return not any(recorder.open_gaps(k) for k in recorder.gaps)


def _on_disk(files) -> int:
    """The log files' size on disk now (compressed chunks; a file being written counts what is flushed)."""
    total = 0
    for f in files:
        try:
            total += Path(f).stat().st_size
        except OSError:  # (moved or removed by hand: not this recorder's to count)
            pass
    return total
