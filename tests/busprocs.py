"""Child processes for the bus tests: `python tests/busprocs.py pub|sub|presence ...`.

They join the router named by ZENOH_CONNECT, like every service does.
"""

from __future__ import annotations

import json
import sys
import time

import numpy as np

from common.bus import keys
from common.bus.config import close_session, open_session
from common.bus.liveliness import declare_presence
from common.bus.messages import Ack, Transition, TransitionData, seq_span
from common.bus.pubsub import Backpressure, BatchingSender, Inbox, LatestSender, ReliableSender


def stop_processes(running: dict, names: list[str], timeout: float = 90.0) -> dict[str, tuple[int | None, str]]:
    """SIGTERM each of ``names`` in ``running`` (name → Popen) in that order and collect its exit code
    and stdout; one that does not stop within ``timeout`` s is killed (a test's teardown)."""
    import signal
    import subprocess

    results: dict[str, tuple[int | None, str]] = {}
    for name in names:
        proc = running.get(name)
        if proc is None:
            continue
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
        try:
            out, _ = proc.communicate(timeout=timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            out, _ = proc.communicate()
        results[name] = (proc.returncode, out)
    return results


def transition(i: int) -> Transition:
    s = np.full(28, i % 1000, np.float32)
    return Transition(task="flatten", episode=f"ep-{i // 10}", step=i % 10, state=s, p_g=i % 8,
                      delta=np.zeros(3, np.float32), p_p=np.ones(3, np.float32), reward=float(i),
                      next_state=s, done=i % 10 == 9, policy_version=0, e_t=0.5, f_t=0.5, advanced=False)


def pub(run: str, worker: str, n: int, batch: int = 1) -> None:
    """``n`` transitions as fast as the bus takes them; ``batch`` > 1 packs them (episodes of 10 close a batch)."""
    session = open_session()
    watch = session.liveliness().declare_subscriber(keys.workers_all(run), history=True)
    # wait until the subscriber has announced itself, so that no message goes out before it listens
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        if watch.try_recv() is not None:
            break
        time.sleep(0.01)
    sender = ReliableSender(session, keys.transitions(run, "actor", worker), maxsize=1024)
    out = BatchingSender(sender, max_n=batch) if batch > 1 else sender
    for i in range(n):
        out.put(transition(i))
    out.close()
    print(json.dumps({"sent": sender.seq, "messages": getattr(out, "batches", n)}), flush=True)
    close_session(session)  # closing at once would drop what Zenoh still queues


def paced_pub(run: str, worker: str, n: int, window: int, ack_timeout: float) -> None:
    """A sender that waits for credit as an actor does: a message every millisecond, at most ``window``
    ahead of the receiver's acks, retrying when it is held back (counted)."""
    session = open_session()
    watch = session.liveliness().declare_subscriber(keys.workers_all(run), history=True)
    while watch.try_recv() is None:
        time.sleep(0.01)
    sender = ReliableSender(session, keys.transitions(run, "actor", worker), window=window, ack_timeout=ack_timeout)
    held = 0
    for i in range(n):
        while True:
            try:
                sender.put(transition(i), timeout=0.5)
                break
            except Backpressure:
                held += 1
        if i == 200:
            print("sending", flush=True)  # the test cuts the link once this is under way
        time.sleep(0.001)
    sender.close()
    print(json.dumps({"sent": sender.seq, "held": held, "window_lapses": sender.window_lapses,
                      "resent": sender.resent}), flush=True)
    session.close()


def sub(run: str, n: int, timeout: float, ack_key: str | None = None) -> None:
    """Counts what arrives, skipping what it already has (a resend), as the learner does; with
    ``ack_key``, acks the highest seq received."""
    session = open_session()
    seqs: list[int] = []

    def on_message(key: str, m: TransitionData) -> None:
        seqs.extend(i for i in range(m.seq, m.seq + seq_span(m)) if not seqs or i > seqs[-1])

    inbox = Inbox(session, keys.transitions_all(run), on_message=on_message, kind=TransitionData)
    acks = LatestSender(session, ack_key) if ack_key else None
    token = declare_presence(session, run, "sub", "0")
    deadline = time.monotonic() + timeout
    while (not seqs or seqs[-1] < n - 1) and time.monotonic() < deadline:
        if acks is not None and seqs:
            acks.put(Ack(receiver="sub-0", ingested=seqs[-1]))
        time.sleep(0.05)
    time.sleep(0.2)
    in_order = all(b == a + 1 for a, b in zip(seqs, seqs[1:]))
    print(json.dumps({"received": len(seqs), "first": seqs[0] if seqs else None,
                      "last": seqs[-1] if seqs else None, "in_order": in_order,
                      "missing": inbox.seq.missing, "errors": inbox.decode_errors,
                      "duplicates": sum(st.duplicates for st in inbox.seq.senders.values())}
                     | ({"gaps": [list(g) for st in inbox.seq.senders.values() for g in st.gaps]} if ack_key else {})),
          flush=True)
    token.undeclare()
    session.close()


def presence(run: str, worker: str) -> None:
    session = open_session()
    token = declare_presence(session, run, "actor", worker)  # dropping it would undeclare it
    print("ready", flush=True)
    time.sleep(600)
    token.undeclare()


if __name__ == "__main__":
    cmd, *args = sys.argv[1:]
    if cmd == "pub":
        pub(args[0], args[1], int(args[2]), *map(int, args[3:4]))
    elif cmd == "sub":
        sub(args[0], int(args[1]), float(args[2]), *args[3:4])
    elif cmd == "paced_pub":
        paced_pub(args[0], args[1], int(args[2]), int(args[3]), float(args[4]))
    elif cmd == "presence":
        presence(args[0], args[1])
