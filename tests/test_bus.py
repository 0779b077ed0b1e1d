"""The Zenoh layer with real sessions over an embedded router on a random loopback port."""

from __future__ import annotations

import json
import os
import select
import signal
import socket
import subprocess
import time

import msgpack
import numpy as np
import pytest
from conftest import PYTHON, REPO, until

from common.bus import keys
from common.bus.liveliness import PresenceWatcher, declare_presence
from common.bus.messages import Metrics, Transition, encode
from common.bus.pubsub import Backpressure, Inbox, LatestSender, ReliableSender, SeqTracker

PROCS = str(REPO / "tests" / "busprocs.py")


def wait_until(predicate, timeout=10.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.01)
    return predicate()


def test_two_processes_exchange_100k_transitions_without_loss(child_env):
    """100,000 transitions in batches (an episode of 10 closes one), as actors send them by default."""
    n = 100_000
    sub = subprocess.Popen([PYTHON, PROCS, "sub", "t1", str(n), "60"], env=child_env,
                           stdout=subprocess.PIPE, text=True)
    pub = subprocess.Popen([PYTHON, PROCS, "pub", "t1", "w0", str(n), "64"], env=child_env,
                           stdout=subprocess.PIPE, text=True)
    pub_out, _ = pub.communicate(timeout=300)
    sub_out, _ = sub.communicate(timeout=300)
    assert pub.returncode == 0 and sub.returncode == 0
    sent = json.loads(pub_out.splitlines()[-1])
    # an episode of 10 closes a batch; so does the batch's 50 ms timer when the sender waits on credit
    # mid-episode (a loaded machine), which splits that episode in two: a few more messages, not fewer
    assert sent["sent"] == n and n // 10 <= sent["messages"] <= n // 10 + 200, sent
    got = json.loads(sub_out.splitlines()[-1])
    assert got == {"received": n, "first": 0, "last": n - 1, "in_order": True, "missing": 0, "errors": 0,
                   "duplicates": 0}, got


def test_seq_tracker_reports_gaps_duplicates_and_restarts():
    t = SeqTracker()
    for s in [0, 1, 2, 5, 6, 6, 0, 1]:
        t.observe("a", s)
    t.observe("b", 3)
    a, b = t.senders["a"], t.senders["b"]
    assert a.gaps == [(3, 4)] and a.missing == 2 and a.duplicates == 1 and a.restarts == 1
    assert b.gaps == [(0, 2)] and t.missing == 5


def test_seq_tracker_lets_a_late_message_fill_its_gap_and_tells_a_restart_by_its_stamp():
    """A sender's cache answers a history query after live samples have come: seq 31 before 30. That
    is late, not lost and not a duplicate; a seq seen before with its old stamp is a duplicate; an old
    seq with a newer stamp is the sender restarted."""
    t = SeqTracker()
    assert t.observe("k", 0, 4, t=10) == (0, [(0, 3)])
    assert t.observe("k", 8, 4, t=30) == (4, [(8, 11)])  # 4 … 7 missing, for now
    assert t.observe("k", 5, 1, t=21).new == [(5, 5)]  # late: fills part of the gap
    assert t.observe("k", 3, 4, t=20) == (0, [(4, 4), (6, 6)])  # (3 and 5 already seen: duplicates)
    assert t.observe("k", 7, 1, t=22).new == [(7, 7)]
    k = t.senders["k"]
    assert k.missing == 0 and k.gaps == [] and k.late == 4 and k.duplicates == 2 and k.count == 12
    assert t.observe("k", 0, 4, t=10).new == [] and k.restarts == 0  # the first batch again (a log read twice)
    assert t.observe("k", 2, 2, t=40) == (2, [(2, 3)]) and k.restarts == 1  # restarted; its 0, 1 not seen
    assert t.observe("k", 0, 2, t=35).new == [(0, 1)] and k.missing == 0  # … until now


def transition(i=0, **over):
    fields = dict(task="diagonal-fold", episode="e", step=0, state=np.zeros(13, np.float32), p_g=0,
                  delta=np.zeros(3, np.float32), p_p=np.zeros(3, np.float32), reward=float(i),
                  next_state=np.zeros(13, np.float32), done=False, policy_version=0, e_t=0.0, f_t=1.0,
                  advanced=False)
    fields.update(over)
    return Transition(**fields)


@pytest.mark.parametrize("in_drain", [False, True], ids=["decode-on-arrival", "decode-in-drain"])
def test_inbox_counts_bad_payloads_and_keeps_every_good_one(session, in_drain):
    """Either where it decodes (Zenoh's thread, or the thread that drains: the learner's)."""
    run = f"t2{int(in_drain)}"
    key = keys.transitions(run, "actor", "0")
    inbox = Inbox(session, keys.transitions_all(run), kind=Transition, decode_in_drain=in_drain)
    good = [encode(transition(i, seq=i)) for i in range(5)]
    nan = msgpack.unpackb(good[0])
    nan["reward"] = float("nan")
    bad = [b"\x00\x01garbage", msgpack.packb({**msgpack.unpackb(good[0]), "v": 99}),
           msgpack.packb(nan), msgpack.packb({**msgpack.unpackb(good[0]), "state": {"dtype": "<f4", "shape": [2], "data": b"\0" * 8}})]
    pub = session.declare_publisher(key)
    for g, b in zip(good, bad + [b""]):
        pub.put(g)
        pub.put(b)
    got: list[int] = []
    assert wait_until(lambda: got.extend(msg.seq for _, msg in inbox.drain())
                      or (inbox.received == 5 and inbox.decode_errors == 5))
    got += [msg.seq for _, msg in inbox.drain()]
    assert got == [0, 1, 2, 3, 4] and inbox.seq.missing == 0
    assert inbox.errors == {key: 5}
    inbox.close()


def test_handler_exception_does_not_stop_the_subscriber(session):
    seen = []

    def handler(key, msg):
        seen.append(msg.seq)
        if msg.seq == 0:
            raise RuntimeError("boom")

    inbox = Inbox(session, keys.transitions_all("t3"), on_message=handler)
    sender = ReliableSender(session, keys.transitions("t3", "demo", "1"))
    for i in range(3):
        sender.put(transition(i))
    sender.close()
    assert wait_until(lambda: seen == [0, 1, 2])
    inbox.close()


def test_reliable_sender_raises_backpressure_instead_of_waiting_forever(session):
    receiver = Inbox(session, keys.transitions_all("t4"))  # a subscriber matches: the sender puts
    sender = ReliableSender(session, keys.transitions("t4", "actor", "0"), maxsize=1)
    assert wait_until(sender._matched.is_set)
    sender._publisher.undeclare()  # the drain thread now fails: nothing empties the queue
    sender.put(transition(0))
    assert wait_until(lambda: sender._error is not None)
    with pytest.raises(RuntimeError, match="failed"):
        sender.put(transition(1))
    blocked = ReliableSender.__new__(ReliableSender)
    import queue
    import threading
    blocked.key, blocked.seq, blocked._error, blocked.window = "k", 0, None, None
    blocked._queue = queue.Queue(1)
    blocked._queue.put(b"x")
    blocked._matched = threading.Event()  # nothing subscribes: the error says why the queue is held
    t0 = time.monotonic()
    with pytest.raises(Backpressure, match="still queued after 0.2 s .held: no subscriber matches the key"):
        blocked.put(transition(2), timeout=0.2)
    assert time.monotonic() - t0 < 2 and blocked.seq == 0
    receiver.close()


def test_latest_sender_stamps_seq_and_delivers(session):
    inbox = Inbox(session, keys.metrics_all("t5"))
    pub = LatestSender(session, keys.metrics("t5", "learner", "0"))
    for i in range(3):
        pub.put(Metrics(service="learner", worker="0", values={"i": float(i)}))
    assert wait_until(lambda: inbox.received == 3)
    assert [m.values["i"] for _, m in inbox.drain()] == [0.0, 1.0, 2.0]


def test_liveliness_reports_join_and_sigkill_as_leave(session, child_env):
    watcher = PresenceWatcher(session, "t6")
    token = declare_presence(session, "t6", "learner", "0")
    assert watcher.wait_for(lambda alive: "learner/0" in alive, 5)
    child = subprocess.Popen([PYTHON, PROCS, "presence", "t6", "a1"], env=child_env,
                             stdout=subprocess.PIPE, text=True)
    try:
        assert child.stdout.readline().strip() == "ready"
        assert watcher.wait_for(lambda alive: "actor/a1" in alive, 5)
        t_kill = time.time()
        os.kill(child.pid, signal.SIGKILL)
        assert watcher.wait_for(lambda alive: "actor/a1" not in alive, 5)
        leave = [e for e in watcher.events if e.change == "leave" and e.worker == "actor/a1"][0]
        assert leave.t - t_kill < 3.0
    finally:
        child.kill()
        child.wait()
    # a watcher that starts later still sees workers that are already up
    late = PresenceWatcher(session, "t6")
    assert late.wait_for(lambda alive: alive == {"learner/0"}, 5)
    token.undeclare()
    assert watcher.wait_for(lambda alive: not alive, 5)



def test_window_holds_a_sender_until_the_receiver_acks(session):
    import time

    from busprocs import transition

    from common.bus import keys
    from common.bus.messages import Ack
    from common.bus.pubsub import Backpressure, LatestSender, ReliableSender

    key = keys.transitions("win", "actor", "a")
    sender = ReliableSender(session, key, window=5, ack_timeout=30)
    for i in range(20):  # no ack yet: no receiver known, the window does not apply
        sender.put(transition(i), timeout=1)
    acks = LatestSender(session, keys.acks_for(key))
    deadline = time.monotonic() + 10
    while sender.acked != 14 and time.monotonic() < deadline:  # acks are DROP: the learner repeats them
        acks.put(Ack(receiver="learner-0", ingested=14))
        time.sleep(0.05)
    assert sender.acked == 14
    # seqs 15..19 are the 5 the window allows beyond the ack: seq 20 must wait for credit
    with pytest.raises(Backpressure, match="unacknowledged"):
        sender.put(transition(20), timeout=0.5)
    acks.put(Ack(receiver="learner-0", ingested=16))
    sender.put(transition(20), timeout=5)  # credit again
    assert sender.acked == 16 and sender.seq == 21
    acks.close()
    sender.close()


def _env_for(endpoint: str) -> dict:
    env = dict(os.environ)
    env["ZENOH_CONNECT"] = endpoint
    env["PYTHONPATH"] = str(REPO) + os.pathsep + env.get("PYTHONPATH", "")
    return env


def test_free_ports_are_distinct_and_outside_the_ephemeral_range():
    """A port from the ephemeral range can be taken by any outgoing connection (a Zenoh session
    retrying its connect) before the router that wanted it listens: CI lost a run to that."""
    from common.net import _ephemeral_low, free_port

    ports = [free_port() for _ in range(300)]
    assert len(set(ports)) == len(ports)
    assert all(20_000 <= p < _ephemeral_low() for p in ports), sorted(ports)[-3:]
    with socket.socket() as s:  # each was free: the last one can still be bound
        s.bind(("127.0.0.1", ports[-1]))


def test_transitions_cross_two_linked_routers_without_loss():
    """Across hosts: the receiver on router A, the sender on router B, B linked to A."""
    from common.bus.router import EmbeddedRouter, free_tcp_endpoint

    a, b = free_tcp_endpoint(), free_tcp_endpoint()
    n = 20_000
    with EmbeddedRouter(a), EmbeddedRouter(b, connect=[a]):
        sub = subprocess.Popen([PYTHON, PROCS, "sub", "t2", str(n), "120"], env=_env_for(a),
                               stdout=subprocess.PIPE, text=True)
        pub = subprocess.Popen([PYTHON, PROCS, "pub", "t2", "w0", str(n), "64"], env=_env_for(b),
                               stdout=subprocess.PIPE, text=True)
        pub_out, _ = pub.communicate(timeout=120)
        sub_out, _ = sub.communicate(timeout=120)
    sent = json.loads(pub_out.splitlines()[-1])
    # batches, as actors send: one per episode of 10, a few more where the batch's 50 ms timer fired
    # mid-episode on a loaded machine (2,001 in one run of the suite), as in the test above
    assert sent["sent"] == n and n // 10 <= sent["messages"] <= n // 10 + 200, sent
    got = json.loads(sub_out.splitlines()[-1])
    assert got == {"received": n, "first": 0, "last": n - 1, "in_order": True, "missing": 0, "errors": 0,
                   "duplicates": 0}, got


def test_a_cut_link_between_routers_loses_nothing():
    """Router B (the sender's) stops mid-run, at full speed, and comes back on the same port. The
    sender holds back when the acks stop (window 50), sends again what was not acked when a subscriber
    matches again (what was in the dying router's buffers is gone: 2–3 of 3,000 before it did), and
    finishes; every message arrives once, in order, and what came twice is counted, not kept."""
    from common.bus.router import EmbeddedRouter, free_tcp_endpoint

    a, b = free_tcp_endpoint(), free_tcp_endpoint()
    n, window = 3000, 50
    with EmbeddedRouter(a):
        router_b = EmbeddedRouter(b, connect=[a]).start()
        ack_key = keys.acks_for(keys.transitions("t3", "actor", "w0"))
        sub = subprocess.Popen([PYTHON, PROCS, "sub", "t3", str(n), "120", ack_key], env=_env_for(a),
                               stdout=subprocess.PIPE, text=True)
        pub = subprocess.Popen([PYTHON, PROCS, "paced_pub", "t3", "w0", str(n), str(window), "3"],
                               env=_env_for(b), stdout=subprocess.PIPE, text=True)
        ready, _, _ = select.select([pub.stdout], [], [], 60)  # the run is under way (a message per ms or so)
        assert ready and pub.stdout.readline().strip() == "sending", "the sender did not start within 60 s"
        router_b.close()
        time.sleep(2.0)
        router_b = EmbeddedRouter(b, connect=[a]).start()
        try:
            pub_out, _ = pub.communicate(timeout=120)
            sub_out, _ = sub.communicate(timeout=120)
        finally:
            router_b.close()
    sent = json.loads(pub_out.splitlines()[-1])
    got = json.loads(sub_out.splitlines()[-1])
    assert sent["sent"] == n and sent["held"] > 0, sent  # it waited for credit while the link was down
    assert 0 < sent["resent"] <= 2 * window, sent  # the unacked, sent again once the link was back
    assert got["last"] == n - 1 and got["errors"] == 0, got
    assert got["received"] == n and got["in_order"] and got["missing"] == 0 and got["gaps"] == [], got
    assert got["duplicates"] <= sent["resent"], got


def test_latest_inbox_keeps_only_the_newest_and_decodes_it_when_taken(session):
    """Weights: a receiver that takes between actions decodes one message, the newest, however many came."""
    from common.bus.messages import Ack
    from common.bus.pubsub import LatestInbox

    inbox = LatestInbox(session, "hgcr/t9/weights", Ack)
    arrived: list[bytes] = []  # a second subscriber in the same session: what has landed so far
    probe = session.declare_subscriber("hgcr/t9/weights", lambda sample: arrived.append(sample.payload.to_bytes()))
    sender = LatestSender(session, "hgcr/t9/weights")
    assert inbox.take() is None
    for i in range(50):
        sender.put(Ack(receiver="learner-0", ingested=i))
    assert wait_until(lambda: len(arrived) == 50), f"{len(arrived)} of 50 landed"
    msg = inbox.take()
    assert msg is not None and msg.ingested == 49 and inbox.taken == 1
    assert inbox.take() is None  # nothing new since
    session.put("hgcr/t9/weights", b"junk")
    assert wait_until(lambda: len(arrived) == 51)
    assert inbox.take() is None and inbox.decode_errors == 1
    sender.put(Ack(receiver="learner-0", ingested=50))
    got: list = []
    assert wait_until(lambda: got.append(inbox.take()) or got[-1] is not None)
    assert got[-1].ingested == 50 and inbox.taken == 2
    probe.undeclare()
    sender.close()
    inbox.close()


def test_a_process_says_how_it_ended_in_its_last_metrics(session):
    """`MetricsPublisher.close` puts the last values with ``finished`` and ``exit_code``: 0 from a loop
    that returned, 1 from one an exception is leaving; the live page tells these from a lost process."""
    from common.bus.lifecycle import MetricsPublisher, MetricsWatcher

    watcher = MetricsWatcher(session, "ends")
    ok = MetricsPublisher(session, "ends", "actor", "a0")
    ok.maybe({"transitions": 7}, force=True)
    ok.close()
    bad = MetricsPublisher(session, "ends", "actor", "a1")
    with pytest.raises(RuntimeError):
        try:
            raise RuntimeError("the loop failed")
        finally:
            bad.close()
    until(lambda: {"actor/a0", "actor/a1"} <= set(watcher.snapshot()), 10, "both final metrics")
    final = watcher.snapshot()
    assert final["actor/a0"] == {"transitions": 7.0, "finished": 1.0, "exit_code": 0.0}
    assert final["actor/a1"] == {"finished": 1.0, "exit_code": 1.0}
    watcher.close()


def test_a_sender_closes_within_a_containers_stop_grace_when_the_router_is_gone():
    """With the router gone, a worker's `BatchingSender.close` gives what it holds a short grace and
    drops it, counted, instead of waiting out its 30 s timeout (compose SIGKILLs after 10 s)."""
    from common.bus.config import BusSettings, open_session
    from common.bus.pubsub import BatchingSender
    from common.bus.router import EmbeddedRouter, free_tcp_endpoint

    endpoint = free_tcp_endpoint()
    router = EmbeddedRouter(endpoint).start()
    sender_session = open_session(BusSettings(connect=[endpoint]))
    receiver = open_session(BusSettings(connect=[endpoint]))
    key = keys.transitions("grace", "actor", "a0")
    sub = receiver.declare_subscriber(key, lambda sample: None)
    sender = BatchingSender(ReliableSender(sender_session, key), max_n=8, max_delay=0.05)
    until(lambda: sender.sender.matched, 10, "the subscriber to match")
    sub.undeclare()
    receiver.close()
    router.close()  # the router goes: nothing matches any more
    until(lambda: not sender.sender.matched, 10, "the match to be lost")
    for i in range(20):
        sender.put(transition(i))
    start = time.monotonic()
    sender.close(unmatched_grace=3.0)
    took = time.monotonic() - start
    assert took < 8.0, f"close took {took:.1f} s"
    assert sender.sender.dropped > 0
    sender_session.close()


def test_importing_the_bus_loads_no_image_codec_or_simulator():
    """Every service imports common/bus; OpenCV (the frames' codec) loads on the first frame only, and
    nothing of the bus pulls in a cloth engine."""
    code = ("import pkgutil, importlib, sys, common.bus as b\n"
            "for m in pkgutil.iter_modules(b.__path__): importlib.import_module('common.bus.' + m.name)\n"
            "print(sorted(n for n in ('cv2', 'pybullet', 'mujoco', 'torch') if n in sys.modules))")
    out = subprocess.run([PYTHON, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip() == "[]", out.stdout
