"""The learner's newest weights in a worker: a policy swapped in between actions, and the wait for the
first weights (the actor acts with them; the NMPC worker's teacher rounds hand over from them); and a
policy's file, whether a trainer's checkpoint or weights kept from the bus (`save_weights`,
`load_policy`). The bridge of the bus and the policy's networks, outside common/bus so that the bus
loads no torch."""

from __future__ import annotations

import logging
import os
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
import zenoh

from common.algo.policy import Policy, read_checkpoint
from common.bus import keys
from common.bus.messages import MessageError, Weights, decode, encode
from common.bus.pubsub import LatestInbox, ask_weights

log = logging.getLogger(__name__)


def save_weights(path: Path, weights: Weights, **record: Any) -> None:
    """Write ``weights`` as a policy file `load_policy` (and so `hgcr eval`, an actor's ``--checkpoint``)
    reads: the message as the bus encodes it beside ``record`` (the env it acts in: ``task``,
    ``mode``, ``engine``, ``state_source``; what chose it), replaced atomically."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    torch.save({"weights": encode(weights), "task": weights.task, "version": weights.version,
                "updates": weights.updates, **record}, tmp)
    os.replace(tmp, path)


def load_policy(path: str | Path, task: str | None = None, seed: int = 0) -> Policy:
    """The policy of a file: a checkpoint of `hgcr train` or of the learner (`Policy.from_checkpoint`),
    or weights written by `save_weights` (the validator's ``validated.pt``)."""
    d = read_checkpoint(path)  # read once: a learner's checkpoint holds its buffers too
    if isinstance(d, dict) and "weights" in d and "agent" not in d:
        try:
            msg = decode(d["weights"], Weights)
        except (MessageError, TypeError) as e:
            raise ValueError(f"{path} holds weights that do not decode: {e}") from None
        if task is not None and msg.task != task:
            raise ValueError(f"{path} holds a policy for {msg.task}, not for {task}")
        return Policy.from_weights(msg, seed)
    return Policy.from_checkpoint_data(d, path, task, seed)


class PolicyHolder:
    """The newest weights, swapped in between actions. With an ``inbox`` (a `LatestInbox` on the
    weights key) only the newest message is decoded, when the actor is about to act."""

    def __init__(self, task: str, seed: int, inbox: LatestInbox | None = None) -> None:
        self.task, self.seed, self.inbox = task, seed, inbox
        self.policy: Policy | None = None
        self.rejected = 0
        self._pending: Weights | None = None
        self._lock = threading.Lock()
        self.ready = threading.Event()

    def poll(self) -> bool:
        """Offer the inbox's newest message, if one came; True if one did."""
        if self.inbox is None:
            return False
        msg = self.inbox.take()
        if msg is not None:
            self.offer(self.inbox.key_expr, msg)
        return msg is not None

    @property
    def version(self) -> int:
        return -1 if self.policy is None else self.policy.version

    def offer(self, key: str, msg: Weights) -> None:
        if msg.task != self.task:
            log.warning("ignoring weights for task %s (this actor runs %s)", msg.task, self.task)
            return
        with self._lock:
            if self._pending is None or msg.version > self._pending.version:
                self._pending = msg
        self.ready.set()

    def swap(self) -> None:
        self.poll()
        with self._lock:
            msg, self._pending = self._pending, None
        if msg is None or msg.version <= self.version:
            return
        try:
            if self.policy is not None and self.policy.fits(msg):
                self.policy.load_weights(msg)  # same networks: new tensors in place
            else:
                self.policy = Policy.from_weights(msg, seed=self.seed)
        except ValueError as e:
            self.rejected += 1
            log.error("weights version %d rejected: %s", msg.version, e)

    def act(self, env: Any, state: np.ndarray, t: int, explore: bool) -> dict[str, Any]:
        """The rollout Policy signature (``env`` unused): the newest weights, then an action."""
        self.swap()
        assert self.policy is not None
        return self.policy.act(state, explore=explore)


def fetch_latest(session: zenoh.Session, run: str, holder: PolicyHolder, timeout: float = 2.0) -> bool:
    """Ask ``weights/latest`` once; True if an answer arrived."""
    weights = ask_weights(session, keys.weights_latest(run), timeout)
    if weights is not None:
        holder.offer(keys.weights_latest(run), weights)
    return weights is not None


def await_weights(session: zenoh.Session, run: str, holder: PolicyHolder, stop: threading.Event,
                  timeout: float) -> LatestInbox:
    """Subscribe ``holder`` to the run's weights and wait for the first (asking ``weights/latest``
    once a second); the inbox, for the caller to close. A TimeoutError after ``timeout`` s names what
    is missing; a set ``stop`` returns with the holder possibly empty."""
    inbox = holder.inbox = LatestInbox(session, keys.weights(run), Weights)
    deadline = time.monotonic() + timeout
    asked = 0.0
    while not holder.ready.is_set() and not stop.is_set():
        if holder.poll():
            break
        if time.monotonic() - asked >= 1.0:
            asked = time.monotonic()
            if fetch_latest(session, run, holder):
                break
        if time.monotonic() > deadline:
            inbox.close()
            raise TimeoutError(f"no weights on {keys.weights(run)} after {timeout:.0f} s: "
                               "is the learner of this run up (and does it have demonstrations)?")
        stop.wait(0.05)
    holder.swap()
    return inbox
