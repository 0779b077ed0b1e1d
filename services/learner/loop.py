"""The learner loop: ingest transitions, rate-limit updates to the data, publish weights, checkpoint.

Data flow: ``transitions/**`` → adder (n-step) → PER buffer (demonstrations in D_demo, never evicted)
and D_grasp; updates run while ``updates < pretrain budget + t_n × agent transitions`` (the paper's
t_n updates per interaction as a samples-per-insert limiter); the first updates are GABC pre-training
on D_demo alone. Weights go out with DROP on ``weights`` and are served on ``weights/latest``.
"""

from __future__ import annotations

import logging
import os
import threading
import time
from collections import defaultdict, deque
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
import torch
import zenoh

from common.algo.adder import NStepAdder, Step
from common.algo.hgcr import ActionScale, HGCRConfig, HGCRDDPG
from common.algo.replay import PrioritizedReplay
from common.bus import keys
from common.bus.config import close_session, open_session
from common.bus.lifecycle import MetricsPublisher
from common.bus.liveliness import PresenceWatcher, declare_presence
from common.bus.messages import Ack, Episode, MessageError, Transition, Weights, decode
from common.bus.pubsub import Inbox, LatestSender, SenderSeq, SeqTracker
from common.mcaplog.dataset import read_transitions
from common.mcaplog.reader import LogReader
from common.sim.env import DELTA_MAX, workspace_box
from common.sim.rewards import advances_task, reward, task_error
from common.sim.world import SimConfig
from common.tasks import task_spec
from services.learner.settings import LearnerSettings

log = logging.getLogger(__name__)

T_Z = 0.01


class Learner:
    """Everything the learner holds; ``ingest`` and ``step`` are called from one loop thread."""

    def __init__(self, s: LearnerSettings) -> None:
        self.s = s
        self.spec = task_spec(s.task)
        lo, hi = workspace_box(SimConfig.for_task(s.task))
        self.agent = HGCRDDPG(s.algo, self.spec.state_dim, self.spec.endpoints, ActionScale(DELTA_MAX, lo, hi),
                              HGCRConfig(depth=s.depth, width=s.width), seed=s.seed)
        self.buffer = PrioritizedReplay(self.spec.state_dim, seed=s.seed)
        self.adder = NStepAdder(self.agent.cfg.n_step, self.agent.cfg.gamma)
        self.t_n = s.updates_per_insert or self.spec.t_n
        self.pretrain = (s.pretrain_updates if s.pretrain_updates >= 0
                         else 20 * self.spec.max_actions(s.mode) * int(self.t_n))
        self.ready = False
        self.received: dict[str, int] = defaultdict(int)
        self.last_seq: dict[str, int] = {}
        self.last_seen: dict[str, float] = {}
        self.agent_inserts = 0
        self.demo_inserts = 0
        self.rejected = 0
        self.dropped_demos = 0
        self.duplicates = 0
        self.seq = SeqTracker()
        self.last_t: dict[str, int] = {}
        self.failed = 0
        self.lag: deque[int] = deque(maxlen=200)
        self.test_rewards: list[tuple[int, float]] = []
        self.train_returns: deque[float] = deque(maxlen=50)
        self.demo_states: list[np.ndarray] = []

    # --- data ---------------------------------------------------------------------------------------

    def ingest(self, key: str, tr: Transition) -> None:
        source = keys.parse(key).parts[0]
        if tr.task != self.s.task:
            self.rejected += 1
            if self.rejected <= 10:
                log.warning("%s: transition for task %s ignored (this learner trains %s)", key, tr.task, self.s.task)
            return
        if key in self.last_t and tr.t <= self.last_t[key] and tr.seq <= self.last_seq[key]:
            self.duplicates += 1  # already ingested (from the live stream or from the logs)
            return
        missing = self.seq.observe(key, tr.seq)
        if missing:
            log.warning("%s: %d transition(s) missing before seq %d", key, missing, tr.seq)
        self.received[key] += 1
        self.last_seq[key] = tr.seq
        self.last_t[key] = tr.t
        self.last_seen[key] = time.monotonic()
        demo = source == "demo"
        e_prev = task_error(self.s.task, tr.state[: 3 * self.spec.endpoints].reshape(-1, 3), float(tr.state[-1]))
        advanced = advances_task(self.s.task, e_prev, tr.e_t, float(tr.state[-1]), tr.f_t, T_Z)
        step = Step(tr.state, tr.p_g, self.agent.scale.to_unit(tr.delta, tr.p_p), tr.reward, tr.next_state,
                    tr.done, tr.step, demo=demo, grasp=demo or advanced)
        for item in self.adder.add(f"{key}/{tr.episode}", step):
            try:
                self.buffer.add(item)
            except OverflowError as e:  # D_demo full: keep learning, say so once
                self.dropped_demos += 1
                if self.dropped_demos == 1:
                    log.warning("%s; further demonstrations are dropped", e)
        if demo:
            self.demo_inserts += 1
            if not self.ready:
                self.demo_states.append(tr.state)
                self.agent.selector.add(tr.state, tr.p_g)
            else:
                self.agent.observe_grasp(tr.state, tr.p_g)
        else:
            self.agent_inserts += 1
            if tr.policy_version >= 0:
                self.lag.append(self.agent.version - tr.policy_version)
            if advanced and self.ready:
                self.agent.observe_grasp(tr.state, tr.p_g)

    def ingest_episode(self, key: str, ep: Episode) -> None:
        if ep.task != self.s.task:
            return
        final = reward(ep.task, True, ep.e_t, ep.e_t, ep.f_t, ep.f_t, T_Z)
        if ep.test:
            self.test_rewards.append((ep.policy_version, final))
            log.info("test episode %s (policy v%d): final reward %.1f", ep.episode, ep.policy_version, final)
        elif keys.parse(key).parts[0] == "actor":
            self.train_returns.append(ep.ret)

    def preload(self, paths: list[Path]) -> int:
        n = 0
        for key, tr in read_transitions(paths):
            self.ingest(key, tr)
            n += 1
        for item in self.adder.flush():
            self.buffer.add(item)
        log.info("preloaded %d transitions from %d file(s): %d demonstrations", n, len(paths), self.demo_inserts)
        return n

    def catch_up(self, paths: list[Path]) -> int:
        """Ingest what the recorder logged and this learner has not seen (e.g. while it was down)."""
        files: list[Path] = []
        for p in paths:
            p = Path(p)
            files += sorted(p.glob("*.mcap")) if p.is_dir() else ([p] if p.is_file() else [])
        if not files:
            log.warning("catch-up: no MCAP files in %s", ", ".join(map(str, paths)))
            return 0
        before, bad = sum(self.received.values()), 0
        for path in files:
            for m in LogReader(path, "hgcr/*/transitions/**", live=True):
                if keys.parse(m.key).run != self.s.run:
                    continue
                try:
                    tr = decode(m.payload, Transition)
                except MessageError:
                    bad += 1
                    continue
                self.ingest(m.key, tr)
        got = sum(self.received.values()) - before
        log.info("caught up %d transitions from %d log file(s) (%d already held, %d undecodable)", got, len(files),
                 self.duplicates, bad)
        return got

    def maybe_ready(self) -> bool:
        """Fit the normaliser and H once enough demonstrations are in (Algorithm 1, lines 1–4)."""
        if not self.ready and self.demo_inserts >= self.s.min_demos:
            self.agent.fit_normalizer(np.stack(self.demo_states))
            self.agent.fit_grasp()
            self.ready = True
            log.info("ready: %d demonstrations, H fitted on %d samples", self.demo_inserts, len(self.agent.selector))
            return True
        return False

    # --- learning -----------------------------------------------------------------------------------

    @property
    def allowed_updates(self) -> int:
        return int(self.pretrain + self.t_n * self.agent_inserts)

    def can_update(self) -> bool:
        return self.ready and len(self.buffer) >= self.s.min_size and self.agent.updates < self.allowed_updates

    def waiting_for(self) -> str:
        """Why no update can run now ('' if one can)."""
        if not self.ready:
            return f"demonstrations ({self.demo_inserts}/{self.s.min_demos} before H is fitted)"
        if len(self.buffer) < self.s.min_size:
            return f"replay items ({len(self.buffer)}/{self.s.min_size}, --min-size)"
        if self.agent.updates >= self.allowed_updates:
            return (f"agent transitions (rate limit: {self.agent.updates} updates = {self.pretrain} pre-training "
                    f"+ {self.t_n:g} × {self.agent_inserts} transitions)")
        return ""

    def update(self) -> None:
        pretrain = self.agent.updates < self.pretrain
        batch = self.buffer.sample(self.agent.cfg.batch, demo_only=pretrain)
        losses = self.agent.update(batch, pretrain=pretrain)
        self.buffer.update_priorities(batch.index, losses.td_error.numpy())

    def weights(self) -> Weights:
        actor, selector = self.agent.policy_weights()
        c = self.agent.cfg
        return Weights(version=self.agent.version, algo=str(self.agent.variant.code), task=self.s.task,
                       actor=actor, selector=selector,
                       meta={"depth": str(c.depth), "width": str(c.width), "explore_sigma": str(c.explore_sigma),
                             "updates": str(self.agent.updates)})

    # --- checkpoints --------------------------------------------------------------------------------

    def checkpoint(self, path: Path) -> None:
        tmp = path.with_suffix(".tmp")
        torch.save({"agent": self.agent.state_dict(), "buffer": self.buffer.state_dict(),
                    "adder": self.adder.state_dict(),
                    "received": dict(self.received), "last_seq": dict(self.last_seq), "last_t": dict(self.last_t),
                    "seq": {k: asdict(v) for k, v in self.seq.senders.items()},
                    "agent_inserts": self.agent_inserts, "demo_inserts": self.demo_inserts,
                    "test_rewards": self.test_rewards, "ready": self.ready}, tmp)
        os.replace(tmp, path)

    def restore(self, path: Path) -> None:
        d = torch.load(path, weights_only=False)
        self.agent.load_state_dict(d["agent"])
        self.buffer.load_state_dict(d["buffer"])
        if "adder" in d:  # checkpoints from before the adder was saved have no open windows
            self.adder.load_state_dict(d["adder"])
        self.received.update(d["received"])
        self.last_seq.update(d["last_seq"])
        self.last_t.update(d.get("last_t", {}))
        self.seq.senders = {k: SenderSeq(**{**v, "gaps": [tuple(g) for g in v["gaps"]]})
                            for k, v in d.get("seq", {}).items()}
        self.agent_inserts, self.demo_inserts = int(d["agent_inserts"]), int(d["demo_inserts"])
        self.test_rewards = [tuple(x) for x in d["test_rewards"]]
        self.ready = bool(d["ready"])
        log.info("resumed from %s: weights version %d, %d updates, buffer %d (%d demonstrations)", path,
                 self.agent.version, self.agent.updates, len(self.buffer), self.buffer.demo_count)

    def status(self) -> dict[str, float]:
        out = {"test_reward": self.test_rewards[-1][1]} if self.test_rewards else {}
        return out | {"updates": self.agent.updates, "weights_version": self.agent.version,
                "buffer": len(self.buffer), "demos": self.buffer.demo_count, "d_grasp": len(self.agent.selector),
                "received": sum(self.received.values()), "agent_inserts": self.agent_inserts,
                "allowed_updates": self.allowed_updates, "ready": float(self.ready),
                "behind": max(0, self.allowed_updates - self.agent.updates),
                "policy_lag": float(np.mean(self.lag)) if self.lag else 0.0,
                "test_episodes": len(self.test_rewards), "rejected": self.rejected,
                "dropped_demos": self.dropped_demos, "failed": self.failed, "duplicates": self.duplicates,
                "missing": self.seq.missing,
                "mean_train_return": float(np.mean(self.train_returns)) if self.train_returns else 0.0}


def run(s: LearnerSettings, stop: threading.Event) -> dict[str, Any]:
    torch.set_num_threads(1)
    learner = Learner(s)
    ckpt = s.checkpoint_dir / "learner.pt" if s.checkpoint_dir else None
    resumed = False
    if ckpt is not None:
        s.checkpoint_dir.mkdir(parents=True, exist_ok=True)
        if ckpt.is_file():
            learner.restore(ckpt)
            resumed = True
    if s.preload and resumed:
        log.info("preload skipped: resumed from a checkpoint whose buffers already hold those transitions")
    elif s.preload:
        learner.preload(s.preload)
    session = open_session()
    watcher = PresenceWatcher(session, s.run)
    transitions = Inbox(session, keys.transitions_all(s.run), kind=Transition, check_seq=False)
    episodes = Inbox(session, keys.episodes_all(s.run), kind=Episode)
    weights_pub = LatestSender(session, keys.weights(s.run))
    latest: dict[str, bytes] = {}

    def on_query(query: zenoh.Query) -> None:
        if "payload" in latest:
            query.reply(keys.weights_latest(s.run), latest["payload"])

    queryable = session.declare_queryable(keys.weights_latest(s.run), on_query)
    metrics = MetricsPublisher(session, s.run, "learner", s.ident)
    token = declare_presence(session, s.run, "learner", s.ident)  # alive = subscribed
    if s.catch_up:  # subscribed first, so everything after this point also arrives live (deduplicated)
        stop.wait(s.catch_up_wait)
        learner.catch_up(s.catch_up)

    ack_senders: dict[str, LatestSender] = {}
    acked: dict[str, tuple[int, float]] = {}

    def send_acks() -> None:
        """Credit for each sender's window: the last seq now in the buffers. Acks are DROP (latest
        wins), so an unchanged one is repeated every second: a dropped ack must not stall its sender."""
        now = time.monotonic()
        for key, seq in list(learner.last_seq.items()):
            last = acked.get(key)
            if (last is not None and last[0] == seq and now - last[1] < 1.0) or keys.parse(key).run != s.run:
                continue
            sender = ack_senders.get(key)
            if sender is None:
                sender = ack_senders[key] = LatestSender(session, keys.acks_for(key))
            sender.put(Ack(receiver=s.ident, ingested=seq))
            acked[key] = (seq, now)

    def publish() -> None:
        learner.agent.version += 1
        latest["payload"] = weights_pub.put(learner.weights())

    if learner.ready:
        publish()
    last_ckpt = time.monotonic()
    start, start_updates = time.monotonic(), learner.agent.updates
    rate_t, rate_u, rate = time.monotonic(), learner.agent.updates, 0.0
    warned: set[str] = set()
    last_idle_log = time.monotonic() - 25.0
    last_behind_log = 0.0
    last_ack = 0.0
    try:
        while not stop.is_set():
            for key, tr in transitions.drain(2000):
                try:
                    learner.ingest(key, tr)
                except Exception:  # one transition must not take the learner down
                    learner.failed += 1
                    log.exception("%s: transition seq %d could not be ingested", key, tr.seq)
            for key, ep in episodes.drain():
                learner.ingest_episode(key, ep)
            if learner.maybe_ready():
                publish()
            burst = 0
            while burst < 10 and learner.can_update():
                learner.update()
                burst += 1
                if learner.agent.updates % s.publish_every == 0:
                    publish()
            if s.max_updates and learner.agent.updates >= s.max_updates:
                break
            now = time.monotonic()
            if now - last_ack >= s.ack_every:
                last_ack = now
                send_acks()
            behind = learner.allowed_updates - learner.agent.updates
            if burst and behind > 20 * learner.t_n and now - last_behind_log >= 30.0:
                last_behind_log = now
                log.warning("learning is %d updates behind the data (t_n = %g per agent transition, %.0f updates/s): "
                            "fewer actors, smaller networks (--depth) or --updates-per-insert would match them",
                            behind, learner.t_n, rate)
            if burst == 0:
                if now - last_idle_log >= 30.0:
                    last_idle_log = now
                    log.info("waiting for %s", learner.waiting_for())
                time.sleep(0.005)
            if now - rate_t >= 2.0:
                rate = (learner.agent.updates - rate_u) / (now - rate_t)
                rate_t, rate_u = now, learner.agent.updates
                for key, seen in learner.last_seen.items():
                    worker = "/".join(keys.parse(key).parts)
                    if worker in watcher.alive and now - seen > s.silence_warn and key not in warned:
                        warned.add(key)
                        log.warning("%s is alive but sent nothing for %.0f s (hung simulator?)", worker, now - seen)
            metrics.maybe(lambda: learner.status() | {
                "updates_per_s": rate, "decode_errors": transitions.decode_errors + episodes.decode_errors,
                "workers": len(watcher.alive)})
            if ckpt is not None and now - last_ckpt >= s.checkpoint_every:
                learner.checkpoint(ckpt)
                last_ckpt = now
        if ckpt is not None:
            learner.checkpoint(ckpt)
        result = learner.status()
        result.update(received_per_sender=dict(learner.received),
                      decode_errors=transitions.decode_errors + episodes.decode_errors,
                      test_rewards=[r for _, r in learner.test_rewards],
                      updates_per_s=(learner.agent.updates - start_updates) / max(time.monotonic() - start, 1e-9))
        metrics.maybe(learner.status, force=True)
        return result
    finally:
        for sender in ack_senders.values():
            sender.close()
        for closer in (transitions.close, episodes.close, weights_pub.close, queryable.undeclare, watcher.close,
                       metrics.close):
            try:
                closer()
            except Exception:  # closing after the session died must not hide the real error
                log.debug("close failed", exc_info=True)
        del token
        close_session(session)
