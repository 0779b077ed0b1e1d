"""Publishers and subscribers with the flow-control rules of docs/architecture.md ("Flow control").

- `ReliableSender`: transitions and episodes. Reliable, BLOCK congestion control, and a bounded
  sender queue in front of it. Zenoh's BLOCK waits and then closes the transport (5 s), so the caller
  must never wait on Zenoh without bound: `put` waits at most ``timeout`` for room in the queue and
  otherwise raises `Backpressure`, leaving the decision (slow down, drop, stop) to the application.
- `LatestSender`: weights and metrics. DROP (latest wins): a slow receiver skips versions, never
  stalls the sender.
- `Inbox`: subscribes, decodes every sample, counts and logs bad payloads without stopping, and checks
  each sender's ``seq`` for gaps with a `SeqTracker`.
- `LatestInbox`: weights. Keeps only the newest sample (Zenoh's ring channel of one) and decodes it
  when the receiver asks, so versions it will never use are never decoded.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections import defaultdict, deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Generic, NamedTuple, TypeVar

import zenoh
import zenoh.ext as zenoh_ext

from common.bus import keys
from common.bus.messages import (
    Ack,
    Kind,
    Message,
    MessageError,
    Transition,
    TransitionBatch,
    Weights,
    decode,
    encode,
    seq_span,
)

log = logging.getLogger(__name__)

_STOP = object()


class Backpressure(RuntimeError):
    """The sender queue stayed full for the whole timeout: the receivers are not keeping up."""


SENDER_CACHE = 1024
"""Messages each `ReliableSender` keeps for a subscriber that joins late with history (the recorder
after a crash); that subscriber asks for as many (`services.recorder.loop`)."""


class ReliableSender:
    """One key, reliable and lossless: stamps ``seq``/``t``, encodes, and queues for a sender thread.

    With ``window`` (transitions keys), at most that many messages may be ahead of the receiver's
    last ``Ack`` on ``acks/<source>/<worker>``: ``put`` waits for credit instead of letting Zenoh's
    queues overflow (under sustained overload a router closes a congested transport and messages are
    lost). Until a first ack arrives, or when the ack has not advanced for ``ack_timeout`` s (no
    learner any more, or what was in flight is lost), the window is not applied, so a sender never
    waits on a receiver that is not there.

    While no subscriber matches the key (Zenoh's matching status: the link to the receivers' router is
    down, or none has subscribed yet) queued messages are held, not put into the void, and go out in
    order once one matches again; `close` gives held messages a short grace for one to appear and then
    drops them, saying how many (``dropped``).

    A link that breaks and comes back loses messages at both ends: those inside a router's or a
    socket's buffers when it died, and those sent in the first moments after the subscriber matches
    again, before the far router routes from this side (seen: the first one or two after a 3 s cut,
    in about one run in fifteen on a loaded machine). So with ``window`` the sender keeps what it
    has sent and the receiver has not acked (at most ``maxsize`` messages) and, when a subscriber
    matches again after a lost match, sends those again, and the next new one, and sends nothing newer
    until the receiver's ack covers them, sending them again every ``rto`` s until it does (up to
    ``ack_timeout``; ``resent`` counts them). The receiver gets them in order and skips what it already
    holds by ``seq`` (the learner, the recorder), so a cut link loses nothing. A sender that has never
    had an ack (no learner: a recorder alone), or has no window (episodes), sends at once and cannot
    tell; the receiver's seq check reports what it misses.

    The publisher is zenoh.ext's `AdvancedPublisher` with a cache of the last ``cache`` messages and
    publisher detection: a subscriber that (re)joins later with history (the recorder, restarted after
    a crash) gets what it missed from the cache, in order. (Its Python class has no matching status,
    so a plain publisher on the same key, which never puts, reports whether anything subscribes.)
    """

    def __init__(self, session: zenoh.Session, key: str, maxsize: int = 4096,
                 priority: zenoh.Priority = zenoh.Priority.DATA, window: int | None = None,
                 ack_timeout: float = 10.0, rto: float = 2.0, cache: int = SENDER_CACHE) -> None:
        self.key = key
        self.seq = 0
        self.window, self.ack_timeout, self.rto = window, ack_timeout, rto
        self.acked: int | None = None
        self.window_lapses = 0
        """How often ``put`` went ahead without credit because the ack had not advanced for ack_timeout s."""
        self._ack_at = 0.0
        self._credit = threading.Condition()
        self._ack_sub = None
        if window is not None:
            self._ack_sub = session.declare_subscriber(keys.acks_for(key), self._on_ack)
        self._publisher = zenoh_ext.declare_advanced_publisher(
            session, key,
            congestion_control=zenoh.CongestionControl.BLOCK,
            reliability=zenoh.Reliability.RELIABLE,
            priority=priority,
            cache=zenoh_ext.CacheConfig(cache),
            publisher_detection=True,
            sample_miss_detection=zenoh_ext.MissDetectionConfig(heartbeat=None, sporadic_heartbeat=1.0),
        )
        self._matcher = session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK,
                                                  reliability=zenoh.Reliability.RELIABLE, priority=priority)
        self._queue: queue.Queue[Any] = queue.Queue(maxsize)
        self._unacked: deque[tuple[int, bytes]] = deque(maxlen=maxsize)
        """(last seq in it, payload) of each message handed to Zenoh and not yet acked, oldest first."""
        self._unacked_lock = threading.Lock()
        self._resend = threading.Event()
        self.resent = 0
        """Messages sent again after a subscriber matched again, before the receiver acked them."""
        self._was_matched = False
        self._error: BaseException | None = None
        self.dropped = 0
        """Messages given up at `close` because no subscriber matched the key within its timeout."""
        self._matched = threading.Event()
        self._abandon = threading.Event()
        self._matching = self._matcher.declare_matching_listener(self._on_matching)
        if self._matcher.matching_status.matching:  # type: ignore[attr-defined]  # a MatchingStatus, not the stub's bool
            self._was_matched = True
            self._matched.set()
        self._thread = threading.Thread(target=self._drain, name=f"send {key}", daemon=True)
        self._thread.start()

    @property
    def matched(self) -> bool:
        """Whether a subscriber matches the key now (False: what is put is held)."""
        return self._matched.is_set()

    def wait_matched(self, stop: threading.Event, what: str) -> bool:
        """Block until a subscriber matches the key again (or ``stop``); a worker calls it between
        episodes, so it does not simulate for nobody while its link is down. False when stopped."""
        if self._matched.is_set():
            return True
        log.warning("%s: nothing subscribes to %s (link to the learner's router down?); pausing until "
                    "something does", what, self.key)
        start = time.monotonic()
        while not self._matched.wait(0.5):
            if stop.is_set():
                return False
        log.info("%s: %s has a subscriber again after %.0f s; going on", what, self.key, time.monotonic() - start)
        return True

    def _on_matching(self, status: zenoh.MatchingStatus) -> None:
        if status.matching:
            if not self._matched.is_set() and self._was_matched:
                self._resend.set()  # before `matched`, so the drain thread sees it when it wakes
            self._was_matched = True
            self._matched.set()
        else:
            self._matched.clear()

    def _on_ack(self, sample: zenoh.Sample) -> None:
        try:
            ack = decode(sample.payload.to_bytes(), Ack)
        except MessageError as e:
            log.warning("bad ack on %s: %s", sample.key_expr, e)
            return
        with self._credit:
            if self.acked is None or ack.ingested > self.acked or ack.ingested < self.seq - 2 * (self.window or 0):
                self.acked = ack.ingested  # (a restarted receiver may ack less than before)
                self._ack_at = time.monotonic()
                with self._unacked_lock:
                    while self._unacked and self._unacked[0][0] <= self.acked:
                        self._unacked.popleft()
            self._credit.notify_all()

    def _wait_for_credit(self, timeout: float | None) -> None:
        """Block while more than ``window`` messages are unacknowledged (only called with a window)."""
        assert self.window is not None
        window = self.window
        deadline = None if timeout is None else time.monotonic() + timeout
        with self._credit:
            while (self.acked is not None and self.seq - self.acked > window
                   and time.monotonic() - self._ack_at < self.ack_timeout):
                left = None if deadline is None else deadline - time.monotonic()
                if left is not None and left <= 0:
                    raise Backpressure(f"{self.key}: {self.seq - self.acked} messages unacknowledged "
                                       f"(window {self.window}) after {timeout} s")
                self._credit.wait(0.1 if left is None else min(left, 0.1))
            if (self.acked is not None and self.seq - self.acked > window
                    and time.monotonic() - self._ack_at >= self.ack_timeout):
                self.window_lapses += 1
                if self.window_lapses == 1:
                    log.warning("%s: the ack stayed at %d for %.0f s; sending without the window until it moves",
                                self.key, self.acked, self.ack_timeout)

    def put(self, msg: Message, timeout: float | None = 30.0) -> int:
        """Stamp and queue ``msg``; return its ``seq`` (a batch of n transitions takes n numbers).
        Raises `Backpressure` after ``timeout`` s."""
        if self._error is not None:
            raise RuntimeError(f"sender for {self.key} failed: {self._error}") from self._error
        if self.window is not None:
            self._wait_for_credit(timeout)
        msg.seq = self.seq
        msg.t = time.time_ns()
        payload = encode(msg)
        try:
            self._queue.put((payload, msg.seq + seq_span(msg) - 1), timeout=timeout)
        except queue.Full:
            why = "" if self._matched.is_set() else " (held: no subscriber matches the key; is the receivers' router reachable?)"
            raise Backpressure(f"{self.key}: {self._queue.maxsize} messages still queued after {timeout} s{why}") from None
        self.seq += seq_span(msg)
        return msg.seq

    @property
    def pending(self) -> int:
        return self._queue.qsize()

    def flush(self, timeout: float = 30.0) -> bool:
        """Wait until every queued message has been handed to Zenoh; False on timeout."""
        deadline = time.monotonic() + timeout
        while self._queue.unfinished_tasks and time.monotonic() < deadline:
            time.sleep(0.002)
        return self._queue.unfinished_tasks == 0

    def close(self, timeout: float = 30.0, unmatched_grace: float = 5.0) -> None:
        """Flush, stop the sender thread and undeclare the publisher. Messages still held because no
        subscriber matches get ``unmatched_grace`` s for one to appear (a stop must not hang on a link
        that is down), the rest of the queue up to ``timeout`` s."""
        deadline = time.monotonic() + timeout
        unmatched_since = None
        while self._queue.unfinished_tasks and time.monotonic() < deadline:
            if self._matched.is_set():
                unmatched_since = None
            elif unmatched_since is None:
                unmatched_since = time.monotonic()
            elif time.monotonic() - unmatched_since >= unmatched_grace:
                break
            time.sleep(0.002)
        if self._queue.unfinished_tasks and not self._matched.is_set():
            self._abandon.set()
            log.warning("%s: %d message(s) held at close with no subscriber for the key; dropped", self.key,
                        self._queue.unfinished_tasks)
        elif self._queue.unfinished_tasks:
            log.warning("%s: %d message(s) still queued after %.0f s; closing anyway", self.key,
                        self._queue.unfinished_tasks, timeout)
        self._queue.put(_STOP)
        self._thread.join(timeout)
        if self._ack_sub is not None:
            self._ack_sub.undeclare()
        self._matching.undeclare()
        self._matcher.undeclare()
        self._publisher.undeclare()

    def _unacked_beyond_ack(self) -> bool:
        with self._unacked_lock:
            return bool(self._unacked) and (self.acked is None or self._unacked[-1][0] > self.acked)

    def _recover(self, new: tuple[int, bytes] | None) -> None:
        """A subscriber matches again after the match was lost: send what is not acked, and ``new`` (the
        next message, if one is waiting), and nothing after them until the ack covers them."""
        self._resend.clear()
        with self._unacked_lock:
            block = [m for m in self._unacked if self.acked is None or m[0] > self.acked]
            if new is not None and self.window is not None:
                self._unacked.append(new)
        if new is not None:
            block.append(new)
        if not block:
            return
        if self.window is None or self.acked is None:  # no acks to confirm with
            for _, payload in block:
                self._publisher.put(payload)
            self.resent += len(block) - (new is not None)
            return
        target, give_up, sent = block[-1][0], time.monotonic() + self.ack_timeout, 0

        def acked() -> bool:
            return self.acked is not None and self.acked >= target

        while True:  # (acked is set from here on: acks never unset it)
            again = [payload for end, payload in block if end > self.acked]
            for payload in again:
                self._publisher.put(payload)
            sent += len(again)
            with self._credit:
                covered = self._credit.wait_for(acked, self.rto)
            if covered or self._abandon.is_set() or not self._matched.is_set():
                break
            if time.monotonic() >= give_up:
                log.warning("%s: no ack covered the %d message(s) sent again after the link came back within "
                            "%.0f s; going on", self.key, len(block), self.ack_timeout)
                break
        self.resent += sent - (new is not None)
        log.info("%s: a subscriber matches again; %d unacknowledged message(s) sent again%s", self.key,
                 len(block) - (new is not None), "" if covered else " (not yet acked)")

    def _drain(self) -> None:
        get, put, done, matched = self._queue.get, self._publisher.put, self._queue.task_done, self._matched
        retain = self.window is not None
        while True:
            try:
                item = get(timeout=0.2)
            except queue.Empty:
                item = None
            try:
                if item is None:  # idle (with nothing unacked, the next message is the one to confirm)
                    if self._resend.is_set() and matched.is_set() and self._unacked_beyond_ack():
                        self._recover(None)
                    continue
                if item is _STOP:
                    if self._resend.is_set() and matched.is_set():
                        self._recover(None)
                    return
                payload, end = item
                if not matched.is_set() and not self._abandon.is_set():
                    log.info("%s: no subscriber matches; holding %d message(s) until one does", self.key,
                             self._queue.qsize() + 1)
                    while not matched.wait(0.1) and not self._abandon.is_set():
                        pass
                    if not matched.is_set():
                        self.dropped += 1
                        continue
                if self._resend.is_set():
                    self._recover((end, payload))
                    continue
                put(payload)
                if retain:
                    with self._unacked_lock:
                        self._unacked.append((end, payload))
            except Exception as e:  # the session was closed under us
                self._error = e
                log.error("sender for %s stopped: %s", self.key, e)
                return
            finally:
                if item is not None:
                    done()


class BatchingSender:
    """Transitions of one key packed into `TransitionBatch` messages over a `ReliableSender`.

    A batch goes out at an episode's end (a ``done`` transition), when it holds ``max_n``, or
    ``max_delay`` s after its first transition, whichever comes first, so a slow actor's transitions are
    never held back for long; a batch of one goes out as a plain `Transition`. ``seq`` counts
    transitions, so acks and the credit window keep their meaning."""

    def __init__(self, sender: ReliableSender, max_n: int = 64, max_delay: float = 0.05) -> None:
        self.sender, self.max_n, self.max_delay = sender, int(max_n), float(max_delay)
        self.key = sender.key
        self._rows: list[Transition] = []
        self._since = 0.0
        self._lock = threading.Lock()
        self._closed = threading.Event()
        self.batches = 0
        self._timer = threading.Thread(target=self._tick, name=f"batch {sender.key}", daemon=True)
        self._timer.start()

    @property
    def seq(self) -> int:
        """The seq the next transition will get (those still in the open batch counted)."""
        with self._lock:
            return self.sender.seq + len(self._rows)

    def put(self, tr: Transition, timeout: float | None = 30.0) -> int:
        """Add ``tr`` to the open batch (sent now if this completes it); return the seq it will carry."""
        with self._lock:
            if not self._rows:
                self._since = time.monotonic()
            self._rows.append(tr)
            seq = self.sender.seq + len(self._rows) - 1
            if tr.done or len(self._rows) >= self.max_n:
                self._send(timeout)
        return seq

    def _send(self, timeout: float | None) -> None:
        rows, self._rows = self._rows, []
        if rows:
            self.sender.put(rows[0] if len(rows) == 1 else TransitionBatch.of(rows), timeout)
            self.batches += 1

    def _tick(self) -> None:
        while not self._closed.wait(self.max_delay / 2):
            with self._lock:
                if self._rows and time.monotonic() - self._since >= self.max_delay:
                    self._send(30.0)

    def flush(self, timeout: float = 30.0) -> bool:
        """Send the open batch and wait until Zenoh has everything."""
        with self._lock:
            self._send(timeout)
        return self.sender.flush(timeout)

    @property
    def pending(self) -> int:
        with self._lock:
            return len(self._rows) + self.sender.pending

    def close(self, timeout: float = 30.0, unmatched_grace: float = 5.0) -> None:
        """Hand the open batch to the sender and close it: `ReliableSender.close` gives messages held
        with nothing subscribed ``unmatched_grace`` s, so a stop with the router gone ends in seconds
        instead of waiting out ``timeout`` (which a container's stop grace would cut with SIGKILL)."""
        with self._lock:
            n = len(self._rows)
            try:
                self._send(min(timeout, 1.0))
            except Backpressure as e:  # (the sender's queue is full: a stop cannot wait for room)
                log.warning("%s: the open batch of %d transitions not sent at close: %s", self.sender.key, n, e)
        self._closed.set()
        self._timer.join(timeout)
        self.sender.close(timeout, unmatched_grace)


def close_senders(*senders: ReliableSender | BatchingSender, unmatched_grace: float = 3.0) -> None:
    """Close a worker's senders side by side, so their graces for held messages (the router gone)
    overlap instead of adding up: a stop ends within a container's stop grace."""
    threads = [threading.Thread(target=s.close, kwargs={"unmatched_grace": unmatched_grace}, daemon=True)
               for s in senders]
    for t in threads:
        t.start()
    for t in threads:
        t.join()


class LatestSender:
    """One key, DROP congestion control: for weights and metrics, where the newest value wins."""

    def __init__(self, session: zenoh.Session, key: str,
                 priority: zenoh.Priority = zenoh.Priority.DATA) -> None:
        self.key = key
        self.seq = 0
        self._publisher = session.declare_publisher(
            key, congestion_control=zenoh.CongestionControl.DROP, priority=priority
        )

    def put(self, msg: Message) -> bytes:
        """Stamp, encode and put ``msg``; return the payload (e.g. to answer ``weights/latest``)."""
        msg.seq = self.seq
        msg.t = time.time_ns()
        payload = encode(msg)
        self._publisher.put(payload)
        self.seq += 1
        return payload

    def close(self) -> None:
        self._publisher.undeclare()


def ask_caches(session: zenoh.Session, key: str, last: int, on_sample: Callable[[zenoh.Sample], Any],
               timeout: float = 5.0) -> None:
    """Ask the caches of ``key``'s senders for their newest ``last`` messages (at most `SENDER_CACHE`);
    each reply's sample goes to ``on_sample`` on a Zenoh thread, oldest first per sender. Returns at once.

    What a receiver that sees a ``seq`` gap does to fill it. zenoh.ext's AdvancedSubscriber recovers
    from the same caches, but a sample it holds back while a query of its own is out can be dropped as
    old when a newer one comes first (seen in a restarted recorder: one episode of two missing, the
    next recorded); the receiver's own ``seq`` check sees that gap. The caches are zenoh.ext's
    AdvancedPublisher's (`ReliableSender`): they answer queries on ``<key>/@adv/**`` with ``_max``,
    replying on ``key`` itself, hence no consolidation and replies on any key."""
    session.get(zenoh.Selector(f"{key}/@adv/**", f"_max={max(1, min(last, SENDER_CACHE))}"),
                lambda reply: None if reply.ok is None else on_sample(reply.ok),
                consolidation=zenoh.ConsolidationMode.NONE, accept_replies=zenoh.ReplyKeyExpr.ANY,
                timeout=timeout)


class RecentSet:
    """The latest ``size`` items seen, as a set: "is this one already held?" for the recorder's
    ``(seq, t)`` per key and the learner's transition identities. Bounded, as what can come again is
    (a sender's cache, a buffer's capacity)."""

    def __init__(self, size: int = 1 << 16) -> None:
        self.order: deque[Any] = deque()
        self.items: set[Any] = set()
        self.size = size

    def add(self, item: Any) -> bool:
        """Note ``item``; False when it was already held."""
        if item in self.items:
            return False
        self.items.add(item)
        self.order.append(item)
        if len(self.order) > self.size:
            self.items.discard(self.order.popleft())
        return True

    def __len__(self) -> int:
        return len(self.order)


@dataclass
class SenderSeq:
    """What one sender's ``seq`` stream looked like to a receiver."""

    first: int
    last: int
    count: int = 1
    missing: int = 0
    gaps: list[tuple[int, int]] = field(default_factory=list)
    """Ranges still missing, inclusive (the first `SeqTracker.MAX_GAPS_KEPT`)."""
    duplicates: int = 0
    restarts: int = 0
    late: int = 0
    """Messages that came after a later one and filled its gap (a cache's history, a log read again)."""
    t: int = 0
    """The newest sender stamp seen: a message with an old ``seq`` and a newer ``t`` is a restarted sender."""
    open_from: int = 0
    """``gaps[open_from:]`` are the current incarnation's: a late message can still fill them."""


class Observed(NamedTuple):
    """What one message told a `SeqTracker`: how many went missing just before it, and which of its
    seqs (inclusive ranges) are new; the rest were already seen."""

    missing: int
    new: list[tuple[int, int]]

    @property
    def fresh(self) -> int:
        return sum(hi - lo + 1 for lo, hi in self.new)


class SeqTracker:
    """Checks that every sender's ``seq`` runs 0, 1, 2, … with nothing missing, in whatever order the
    messages come: a late one (a sender's cache answering a history query after live samples, a file
    read after another) fills the gap it left instead of counting as a duplicate.

    With the sender's stamp ``t`` (messages carry both, stamped together), a message with an old
    ``seq`` and a newer ``t`` than any seen starts a new stream (the sender restarted); without it,
    ``seq`` 0 does. A gap past `MAX_GAPS_KEPT` stays counted as missing even if its message comes later."""

    MAX_GAPS_KEPT = 1000

    def __init__(self) -> None:
        self.senders: dict[str, SenderSeq] = {}

    def observe(self, sender: str, seq: int, n: int = 1, t: int | None = None) -> Observed:
        """Record ``seq`` … ``seq + n − 1`` from ``sender`` (a batch of n transitions uses n numbers)."""
        end = seq + n - 1
        state = self.senders.get(sender)
        if state is None:
            self.senders[sender] = state = SenderSeq(first=seq, last=end, count=n, t=t or 0)
            if seq > 0:
                self._gap(state, 0, seq - 1)
            return Observed(seq, [(seq, end)])
        if seq > state.last:
            state.count += n
            missing = seq - state.last - 1
            if missing:
                self._gap(state, state.last + 1, seq - 1)
            state.last, state.t = end, max(state.t, t or 0)
            return Observed(missing, [(seq, end)])
        if (state.t < t) if t is not None else (seq == 0 and not self._in_open_gap(state, 0)):
            state.restarts += 1  # a new stream: what the old one missed stays missing
            state.open_from = len(state.gaps)
            state.count += n
            if seq > 0:
                self._gap(state, 0, seq - 1)
            state.last, state.t = end, max(state.t, t or 0)
            return Observed(seq, [(seq, end)])
        new = self._fill(state, seq, min(end, state.last))
        filled = sum(hi - lo + 1 for lo, hi in new)
        state.late += filled
        state.missing -= filled
        state.duplicates += min(end, state.last) - seq + 1 - filled
        if end > state.last:
            new.append((state.last + 1, end))
            state.last = end
        state.count += sum(hi - lo + 1 for lo, hi in new)
        return Observed(0, new)

    def _gap(self, state: SenderSeq, lo: int, hi: int) -> None:
        state.missing += hi - lo + 1
        if len(state.gaps) < self.MAX_GAPS_KEPT:
            state.gaps.append((lo, hi))

    @staticmethod
    def _in_open_gap(state: SenderSeq, seq: int) -> bool:
        return any(lo <= seq <= hi for lo, hi in state.gaps[state.open_from:])

    @staticmethod
    def _fill(state: SenderSeq, lo: int, hi: int) -> list[tuple[int, int]]:
        """Take ``lo`` … ``hi`` out of the current stream's gaps; return the ranges that were in them."""
        filled: list[tuple[int, int]] = []
        kept = state.gaps[:state.open_from]
        for a, b in state.gaps[state.open_from:]:
            if b < lo or a > hi:
                kept.append((a, b))
                continue
            filled.append((max(a, lo), min(b, hi)))
            if a < lo:
                kept.append((a, lo - 1))
            if b > hi:
                kept.append((hi + 1, b))
        if filled:
            state.gaps = kept
        return filled

    @property
    def missing(self) -> int:
        return sum(s.missing for s in self.senders.values())


Handler = Callable[[str, Any], None]


class Inbox:
    """Subscribe to ``key_expr``; decode, seq-check and hand each good message to ``on_message``.

    Without ``on_message`` the messages are kept in a FIFO (``get`` / ``drain``). A bad payload is
    counted in ``errors`` (per key) and logged, and the subscriber goes on with the next sample.
    """

    LOG_FIRST_ERRORS = 20

    def __init__(self, session: zenoh.Session, key_expr: str, on_message: Handler | None = None,
                 kind: Kind | None = None, maxsize: int = 0, check_seq: bool = True,
                 decode_in_drain: bool = False) -> None:
        self.key_expr = key_expr
        self.decode_in_drain = decode_in_drain and on_message is None
        """Keep the payloads as they come and decode them in `drain` (the caller's thread): Zenoh's
        callback thread then holds the GIL only to queue the bytes, instead of competing for it with the
        thread that uses the messages (the learner's CPU per transition 25.8 → 22.9 µs in the pipeline
        bench, docs/benchmarks.md)."""
        self.kind = kind
        self.received = 0
        self.errors: dict[str, int] = defaultdict(int)
        self.last_error = ""
        self.seq = SeqTracker()
        self.check_seq = check_seq
        """False where the receiver tracks seq itself (the learner, which also reads logs)."""
        self._lock = threading.Lock()
        self._on_message = on_message
        self._fifo: queue.Queue[tuple[str, Any]] | None = None if on_message else queue.Queue(maxsize)
        self._subscriber = session.declare_subscriber(key_expr, self._on_sample)

    @property
    def decode_errors(self) -> int:
        return sum(self.errors.values())

    def _on_sample(self, sample: zenoh.Sample) -> None:
        if self.decode_in_drain:
            assert self._fifo is not None  # decode_in_drain is only without on_message
            self._fifo.put((str(sample.key_expr), sample.payload.to_bytes()))
            return
        self._accept(str(sample.key_expr), sample.payload.to_bytes())

    def _accept(self, key: str, payload: bytes) -> Any:
        """Decode and seq-check one payload; hand it on (or return it, when decoding in `drain`)."""
        try:
            msg = decode(payload, self.kind)
        except MessageError as e:
            self._reject(key, str(e))
            return
        with self._lock:
            self.received += 1
            first = key not in self.seq.senders
            missing = self.seq.observe(key, msg.seq, seq_span(msg), msg.t).missing if self.check_seq else 0
        if missing and first:  # (a receiver started after its sender: what came before is not its to miss)
            log.info("%s: first message at seq %d", key, msg.seq)
        elif missing:
            log.warning("%s: %d message(s) missing before seq %d", key, missing, msg.seq)
        if self.decode_in_drain:
            return msg
        try:
            if self._on_message is not None:
                self._on_message(key, msg)
            else:
                assert self._fifo is not None
                self._fifo.put((key, msg))
        except Exception:  # a handler bug must not kill the subscriber thread
            log.exception("handler for %s failed on seq %d", key, msg.seq)
        return None

    def _reject(self, key: str, why: str) -> None:
        with self._lock:
            self.errors[key] += 1
            n = self.decode_errors
            self.last_error = f"{key}: {why}"
        if n <= self.LOG_FIRST_ERRORS or n % 1000 == 0:
            log.warning("bad message #%d on %s: %s", n, key, why)

    def get(self, timeout: float | None = None) -> tuple[str, Any]:
        """Next (key, message) from the FIFO; raises queue.Empty on timeout."""
        if self._fifo is None:
            raise RuntimeError("this Inbox delivers to a handler, not a FIFO")
        while True:
            key, item = self._fifo.get(timeout=timeout)
            if not self.decode_in_drain:
                return key, item
            msg = self._accept(key, item)  # a bad payload is counted and skipped
            if msg is not None:
                return key, msg

    def drain(self, limit: int = 1 << 30) -> list[tuple[str, Any]]:
        """Every (key, message) waiting in the FIFO, at most ``limit``, without blocking."""
        out: list[tuple[str, Any]] = []
        if self._fifo is None:
            return out
        try:
            while len(out) < limit:
                out.append(self._fifo.get_nowait())
        except queue.Empty:
            pass
        if self.decode_in_drain:
            out = [(key, msg) for key, payload in out if (msg := self._accept(key, payload)) is not None]
        return out

    def close(self) -> None:
        self._subscriber.undeclare()


M = TypeVar("M", bound=Message)


class LatestInbox(Generic[M]):
    """The newest message on ``key_expr``, decoded only when taken.

    Zenoh's `RingChannel` of one holds the last sample and drops older ones as new ones come, so a
    receiver that takes weights between actions decodes one message per action however fast they are
    published. A payload that does not decode is counted in ``decode_errors``, logged, and skipped."""

    def __init__(self, session: zenoh.Session, key_expr: str, kind: type[M]) -> None:
        self.key_expr, self.kind = key_expr, kind
        self.decode_errors = 0
        self.taken = 0
        self._subscriber = session.declare_subscriber(key_expr, zenoh.handlers.RingChannel(1))

    def take(self) -> M | None:
        """The newest message that came since the last call, or None (none came, or it did not decode)."""
        sample = self._subscriber.try_recv()
        if sample is None:
            return None
        try:
            msg = decode(sample.payload.to_bytes(), self.kind)
        except MessageError as e:
            self.decode_errors += 1
            if self.decode_errors <= Inbox.LOG_FIRST_ERRORS:
                log.warning("bad payload on %s: %s", sample.key_expr, e)
            return None
        self.taken += 1
        return msg

    def close(self) -> None:
        self._subscriber.undeclare()


def ask_weights(session: zenoh.Session, key: str, timeout: float = 2.0) -> Weights | None:
    """The `Weights` a queryable answers on ``key`` (``weights/latest``, ``weights/pretrained``), or
    None when nothing answered in ``timeout`` s; a reply that does not decode is logged and skipped."""
    for reply in session.get(key, timeout=timeout):
        if reply.ok is None:
            continue
        try:
            return decode(reply.ok.payload.to_bytes(), Weights)
        except MessageError as e:
            log.warning("bad reply on %s: %s", key, e)
    return None
