"""Child processes for the bus tests: `python tests/busprocs.py pub|sub|presence ...`.

They join the router named by ZENOH_CONNECT, like every service does.
"""

from __future__ import annotations

import json
import sys
import time

import numpy as np

from common.bus import keys
from common.bus.config import open_session
from common.bus.liveliness import declare_presence
from common.bus.messages import Transition
from common.bus.pubsub import Inbox, ReliableSender


def transition(i: int) -> Transition:
    s = np.full(28, i % 1000, np.float32)
    return Transition(task="flatten", episode=f"ep-{i // 10}", step=i % 10, state=s, p_g=i % 8,
                      delta=np.zeros(3, np.float32), p_p=np.ones(3, np.float32), reward=float(i),
                      next_state=s, done=i % 10 == 9, policy_version=0, e_t=0.5, f_t=0.5, advanced=False)


def pub(run: str, worker: str, n: int) -> None:
    session = open_session()
    watch = session.liveliness().declare_subscriber(keys.workers_all(run), history=True)
    # wait until the subscriber has announced itself, so that no message goes out before it listens
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        if watch.try_recv() is not None:
            break
        time.sleep(0.01)
    sender = ReliableSender(session, keys.transitions(run, "actor", worker), maxsize=1024)
    for i in range(n):
        sender.put(transition(i))
    sender.close()
    print(json.dumps({"sent": sender.seq}), flush=True)
    session.close()


def sub(run: str, n: int, timeout: float) -> None:
    session = open_session()
    seqs: list[int] = []
    inbox = Inbox(session, keys.transitions_all(run), on_message=lambda k, m: seqs.append(m.seq),
                  kind=Transition)
    token = declare_presence(session, run, "sub", "0")
    deadline = time.monotonic() + timeout
    while len(seqs) < n and time.monotonic() < deadline:
        time.sleep(0.05)
    time.sleep(0.2)
    in_order = all(b == a + 1 for a, b in zip(seqs, seqs[1:]))
    print(json.dumps({"received": len(seqs), "first": seqs[0] if seqs else None,
                      "last": seqs[-1] if seqs else None, "in_order": in_order,
                      "missing": inbox.seq.missing, "errors": inbox.decode_errors}), flush=True)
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
        pub(args[0], args[1], int(args[2]))
    elif cmd == "sub":
        sub(args[0], int(args[1]), float(args[2]))
    elif cmd == "presence":
        presence(args[0], args[1])
