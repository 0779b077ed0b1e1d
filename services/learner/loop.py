"""The learner loop: ingest transitions, rate-limit updates to the data, publish weights, checkpoint.

Data flow: ``transitions/**`` → adder (n-step) → PER buffer (demonstrations in D_demo, never evicted)
and D_grasp; updates run while ``updates < pretrain budget + t_n × agent transitions`` (the paper's
t_n updates per interaction as a samples-per-insert limiter); the first updates are GABC pre-training
on D_demo alone. Weights go out with DROP on ``weights`` and are served on ``weights/latest``.
"""

from __future__ import annotations

import json
import logging
import os
import threading
import time
from collections import defaultdict, deque
from collections.abc import Sequence
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
import torch
import zenoh

from common.algo.adder import Steps
from common.algo.core import Algorithm1
from common.algo.hgcr import HGCRDDPG
from common.algo.networks import cpu_setup
from common.bus import keys
from common.bus.config import close_session, open_session
from common.bus.lifecycle import ConfigAnnouncement, MetricsPublisher, close_all
from common.bus.liveliness import PresenceWatcher, await_workers, declare_presence
from common.bus.messages import (
    Ack,
    Episode,
    MessageError,
    RunConfig,
    Transition,
    TransitionBatch,
    TransitionData,
    Weights,
    content_ids,
    decode,
)
from common.bus.pubsub import Inbox, LatestSender, RecentSet, SenderSeq, SeqTracker
from common.mcaplog.dataset import check_engine, read_transition_messages
from common.mcaplog.reader import LogReader
from common.tasks import task_spec
from services.learner.settings import LearnerSettings

log = logging.getLogger(__name__)


class Learner:
    """The bus side of the learner around Algorithm 1's core: which transitions are new (per-sender
    seq and time, across live stream, logs and restarts), what each sender is owed in acks, what the
    run's test episodes scored. Everything is called from the one loop thread of `run`."""

    def __init__(self, s: LearnerSettings) -> None:
        self.s = s
        self.spec = task_spec(s.task)
        config = s.hgcr_config(s.task)
        self.agent = HGCRDDPG(s.algo, self.spec.state_dim, self.spec.endpoints,
                              self.spec.action_scale(config.placement_frame), config, seed=s.seed)
        self.t_n = s.updates_per_insert or self.spec.t_n
        self.pretrain = (s.pretrain_updates if s.pretrain_updates >= 0
                         else 20 * self.spec.max_actions(s.mode) * int(self.t_n))
        self.core = Algorithm1(self.agent, t_n=self.t_n, head_start=self.pretrain, pretrain_updates=self.pretrain,
                               min_demos=s.min_demos, min_size=s.min_size, seed=s.seed)
        self.buffer = self.core.buffer
        self.received: dict[str, int] = defaultdict(int)
        self.last_seen: dict[str, float] = {}
        self.rejected = 0
        self.duplicates = 0
        self.replayed = 0
        """Transitions refused because their content is already held (a restarted worker replaying its
        seeds sends the same transitions with a new seq and t): counted in ``duplicates`` too."""
        self.replayed_per_sender: dict[str, int] = defaultdict(int)
        self.held = RecentSet(self.buffer.agent.capacity + self.buffer.demos.capacity)
        self.seq = SeqTracker()
        self.failed = 0
        self.lag: deque[int] = deque(maxlen=200)
        self.test_rewards: list[tuple[int, float, float]] = []
        """(policy version, total reward, final reward) of each test episode."""
        self.train_returns: deque[float] = deque(maxlen=50)
        self.engines: dict[str, str] = {}
        """"<source>/<worker>" → the engine that sender's config announcement names."""
        self.foreign = 0
        """Transitions refused because their sender simulates another engine."""
        self.pretrained: bytes | None = None
        """The encoded weights of the end of pre-training (served on ``weights/pretrained``)."""

    @property
    def ready(self) -> bool:
        return self.core.ready

    # --- data ---------------------------------------------------------------------------------------

    def note_config(self, msg: RunConfig) -> None:
        """A process's config announcement: which engine an actor or demonstration worker simulates."""
        if "engine" not in msg.values:
            return
        try:
            engine = json.loads(msg.values["engine"])
        except ValueError:
            log.warning("config of %s/%s: engine %r is not JSON", msg.service, msg.worker, msg.values["engine"])
            return
        sender = f"{msg.service}/{msg.worker}"
        if engine != self.s.engine and self.engines.get(sender) != engine:
            log.error("%s simulates the %s cloth and this learner trains on the %s one: its transitions are "
                      "refused (start it with HGCR_ENGINE=%s)", sender, engine, self.s.engine, self.s.engine)
        self.engines[sender] = engine

    def _refused_engine(self, key: str, n: int) -> bool:
        parts = keys.parse(key).parts
        engine = self.engines.get("/".join(parts[:2]))
        if engine is None or engine == self.s.engine:
            return False
        self.rejected += n
        self.foreign += n
        return True

    def ingest(self, key: str, msg: Transition | TransitionBatch) -> None:
        """One transition, or a batch of them, from the sender of ``key`` (live, or from a log): a
        single transition (a v1 sender's, or a log's) goes in as a batch of one, so both take one path."""
        if isinstance(msg, Transition):
            one = TransitionBatch.of([msg])
            one.seq, one.t = msg.seq, msg.t
            msg = one
        self.ingest_batch(key, msg)

    def ingest_batch(self, key: str, b: TransitionBatch) -> None:
        """A batch: rows ``seq`` … ``seq + n − 1``. Rows this learner already holds (the same batch from
        the stream and a log, or a resend) are skipped; the rest go in with one pass per array."""
        n = len(b)
        if b.task != self.s.task:
            self.rejected += n
            if self.rejected <= 10 * n:
                log.warning("%s: %d transitions for task %s ignored (this learner trains %s)", key, n, b.task,
                            self.s.task)
            return
        if self._refused_engine(key, n):
            return
        seen = self.seq.observe(key, b.seq, n, b.t)
        if seen.missing:
            log.warning("%s: %d transition(s) missing before seq %d", key, seen.missing, b.seq)
        self.duplicates += n - seen.fresh  # rows already ingested (the stream and a log, a resend)
        if not seen.new:
            return
        self.last_seen[key] = time.monotonic()
        unseen = np.zeros(n, bool)
        for lo, hi in seen.new:
            unseen[lo - b.seq:hi - b.seq + 1] = True
        ids = content_ids(b)
        new = np.array([bool(u) and self.held.add(i) for u, i in zip(unseen, ids)], bool)
        if (unseen & ~new).any():
            self._replayed(key, int((unseen & ~new).sum()))
        rows = int(new.sum())
        if not rows:
            return
        self.received[key] += rows
        demo = keys.parse(key).parts[0] == "demo"
        units = self.agent.scale.to_unit(b.delta[new], b.p_p[new], b.state[new], b.p_g[new])
        self.core.add([f"{key}/{ep}" for ep, keep in zip(b.episode, new) if keep], Steps(
            b.state[new], b.p_g[new], units, b.reward[new], b.next_state[new], b.done[new],
            b.step[new], np.full(rows, demo), b.advanced[new] | demo))
        if not demo:
            versions = b.policy_version[new]
            self.lag.extend((self.agent.version - versions[versions >= 0]).tolist())

    def _replayed(self, key: str, n: int) -> None:
        self.duplicates += n
        self.replayed += n
        self.replayed_per_sender[key] += n
        if self.replayed == n or self.replayed % 1000 < n:  # the first time, then now and then
            log.warning("%s: %d transition(s) refused: their content is already held (a restarted worker "
                        "replaying episodes it sent before?); %d so far", key, n, self.replayed)

    def ingest_episode(self, key: str, ep: Episode) -> None:
        if ep.task != self.s.task:
            return
        if ep.test:  # the paper's test reward R_j: the episode's total reward (Section IV.A)
            self.test_rewards.append((ep.policy_version, ep.ret, self.spec.final_reward(ep.e_t, ep.f_t)))
            log.info("test episode %s (policy v%d): total reward %.1f, final %.1f", ep.episode,
                     ep.policy_version, ep.ret, self.spec.final_reward(ep.e_t, ep.f_t))
        elif keys.parse(key).parts[0] == "actor":
            self.train_returns.append(ep.ret)

    def preload(self, paths: Sequence[str | Path]) -> int:
        for path in paths:  # a dataset names the engine it was recorded on (a log folder does not)
            if Path(path).is_file():
                check_engine(path, self.s.engine, fix="set HGCR_ENGINE={engine}")
        n = 0
        for key, msg in read_transition_messages(paths):  # as logged: a batch goes in whole
            self.ingest(key, msg)
            n += len(msg) if isinstance(msg, TransitionBatch) else 1
        self.core.flush()
        log.info("preloaded %d transitions from %d file(s): %d demonstrations", n, len(paths),
                 self.core.n.demo_inserts)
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
            try:
                reader, noted = LogReader(path, "hgcr/*/transitions/**", live=True), dict[str, dict[str, str]]()
            except ValueError as e:  # (a file in the folder that is not a log: said, and left alone)
                log.error("catch-up: %s; skipped", e)
                continue
            for m in reader:
                if reader.metadata != noted:  # the recorder keeps each sender's config announcement as metadata
                    self._note_logged_configs(reader.metadata, noted)
                if keys.parse(m.key).run != self.s.run:
                    continue
                try:
                    tr = decode(m.payload, TransitionData)
                except MessageError:
                    bad += 1
                    continue
                self.ingest(m.key, tr)
        got = sum(self.received.values()) - before
        log.info("caught up %d transitions from %d log file(s) (%d already held, %d undecodable)", got, len(files),
                 self.duplicates, bad)
        return got

    def _note_logged_configs(self, metadata: dict[str, dict[str, str]], noted: dict[str, dict[str, str]]) -> None:
        """The ``config/<service>/<worker>`` records of a recorder log not seen yet, as announcements:
        a worker that has gone since is checked for its engine as a live one is."""
        for name, values in metadata.items():
            if noted.get(name) == values:
                continue
            noted[name] = dict(values)
            parts = name.split("/", 2)
            if len(parts) == 3 and parts[0] == "config":
                self.note_config(RunConfig(service=parts[1], worker=parts[2], values=dict(values)))

    # --- learning (Algorithm 1's core) ---------------------------------------------------------------

    def maybe_ready(self) -> bool:
        return self.core.maybe_ready()

    @property
    def allowed_updates(self) -> int:
        return self.core.allowed_updates

    def can_update(self) -> bool:
        return self.core.can_update()

    def waiting_for(self) -> str:
        return self.core.waiting_for()

    def update(self) -> None:
        self.core.update()

    def weights(self) -> Weights:
        return Weights(version=self.agent.version, task=self.s.task, **self.agent.policy_weights(),
                       meta={"learner": self.s.worker, "run": self.s.run})

    def take_losses(self) -> dict[str, float]:
        """Mean losses, Q and BC activity over the updates since the last call (none: {})."""
        stats = self.core.stats
        if not stats.updates:
            return {}
        out = {k: v for k, v in stats.means(self.agent.cfg.reward_scale).items() if np.isfinite(v)}
        stats.reset()
        return out

    # --- checkpoints --------------------------------------------------------------------------------

    def checkpoint(self, path: Path) -> None:
        tmp = path.with_suffix(".tmp")
        torch.save(self.core.state_dict() | {
            "task": self.s.task, "mode": self.s.mode, "engine": self.s.engine, "received": dict(self.received), "seq": {k: asdict(v) for k, v in self.seq.senders.items()},
            "held": np.fromiter(self.held.order, np.uint64, len(self.held)),
            "test_rewards": self.test_rewards, "pretrained_weights": self.pretrained}, tmp)
        os.replace(tmp, path)

    def policy_checkpoint(self, path: Path) -> None:
        """The policy alone (no buffers), as `Policy.from_checkpoint` and `hgcr eval` read it: the
        end of pre-training's is kept as pretrained.pt, the policy its demonstrations alone give."""
        tmp = path.with_suffix(".tmp")
        torch.save({"agent": self.agent.state_dict(), "task": self.s.task, "mode": self.s.mode, "engine": self.s.engine,
                    "state_source": "mesh", "updates": self.agent.updates, "version": self.agent.version}, tmp)
        os.replace(tmp, path)

    def restore(self, path: Path) -> None:
        d = torch.load(path, weights_only=False)
        self.core.load_state_dict(d)
        self.received.update(d["received"])
        for item in d.get("held", ()):  # (checkpoints from before content identities: none)
            self.held.add(int(item))
        last_t = d.get("last_t", {})  # (checkpoints from before SenderSeq kept the newest stamp)
        self.seq.senders = {k: SenderSeq(**{"t": last_t.get(k, 0), **v, "gaps": [tuple(g) for g in v["gaps"]]})
                            for k, v in d.get("seq", {}).items()}
        # checkpoints from before totals were kept hold (version, final reward) only
        self.test_rewards = [(int(x[0]), float(x[1]), float(x[-1])) for x in d["test_rewards"]]
        self.pretrained = d.get("pretrained_weights")
        log.info("resumed from %s: weights version %d, %d updates, buffer %d (%d demonstrations)", path,
                 self.agent.version, self.agent.updates, len(self.buffer), self.buffer.demo_count)

    def status(self) -> dict[str, float]:
        n = self.core.n
        out = {"test_reward": self.test_rewards[-1][1]} if self.test_rewards else {}
        return out | {"updates": self.agent.updates, "weights_version": self.agent.version,
                      "buffer": len(self.buffer), "demos": self.buffer.demo_count, "d_grasp": len(self.agent.selector),
                      "received": sum(self.received.values()), "agent_inserts": n.agent_inserts,
                      "allowed_updates": self.allowed_updates, "ready": float(self.ready),
                      "pretraining": float(self.core.pretraining),
                      "behind": self.core.behind, "head_start_left": max(0, self.core.head_start - self.agent.updates),
                      "policy_lag": float(np.mean(self.lag)) if self.lag else 0.0,
                      "test_episodes": len(self.test_rewards), "rejected": self.rejected, "foreign_engine": self.foreign,
                      "foreign_workers": sum(e != self.s.engine for e in self.engines.values()),
                      "dropped_demos": n.dropped_demos, "grasp_refits": n.grasp_refits, "failed": self.failed,
                      "duplicates": self.duplicates, "replayed": self.replayed, "missing": self.seq.missing,
                      "mean_train_return": float(np.mean(self.train_returns)) if self.train_returns else 0.0}


def run(s: LearnerSettings, stop: threading.Event) -> dict[str, Any]:
    cpu_setup()
    learner = Learner(s)
    ckpt = s.checkpoint_dir / "learner.pt" if s.checkpoint_dir else None
    resumed = False
    if ckpt is not None:
        ckpt.parent.mkdir(parents=True, exist_ok=True)
        if ckpt.is_file():
            learner.restore(ckpt)
            resumed = True
    if s.preload and resumed:
        log.info("preload skipped: resumed from a checkpoint whose buffers already hold those transitions")
    elif s.preload:
        learner.preload(s.preload)
    session = open_session()
    watcher = PresenceWatcher(session, s.run)
    transitions = Inbox(session, keys.transitions_all(s.run), kind=TransitionData, check_seq=False,
                        decode_in_drain=True)
    episodes = Inbox(session, keys.episodes_all(s.run), kind=Episode)
    configs = Inbox(session, keys.config_all(s.run), kind=RunConfig, check_seq=False)
    for reply in session.get(keys.config_all(s.run), timeout=2.0):  # workers that started before us
        if reply.ok is not None:
            try:
                learner.note_config(decode(reply.ok.payload.to_bytes(), RunConfig))
            except MessageError as e:
                log.warning("%s: %s", reply.ok.key_expr, e)
    weights_pub = LatestSender(session, keys.weights(s.run))
    latest: dict[str, bytes] = {}

    def on_query(query: zenoh.Query) -> None:
        if "payload" in latest:
            query.reply(keys.weights_latest(s.run), latest["payload"])

    queryable = session.declare_queryable(keys.weights_latest(s.run), on_query)

    def on_pretrained_query(query: zenoh.Query) -> None:
        if learner.pretrained is not None:  # no answer before pre-training has ended
            query.reply(keys.weights_pretrained(s.run), learner.pretrained)

    pretrained_queryable = session.declare_queryable(keys.weights_pretrained(s.run), on_pretrained_query)
    metrics = MetricsPublisher(session, s.run, "learner", s.worker)
    config = ConfigAnnouncement(session, s.run, "learner", s.worker, s.model_dump(mode="json"))
    if not await_workers(watcher, s.await_workers, stop, f"learner {s.worker}"):
        stop.set()
    token = declare_presence(session, s.run, "learner", s.worker)  # alive = subscribed
    if s.catch_up:  # subscribed first, so everything after this point also arrives live (deduplicated)
        stop.wait(s.catch_up_wait)
        learner.catch_up(s.catch_up)

    ack_senders: dict[str, LatestSender] = {}
    acked: dict[str, tuple[int, float]] = {}

    def send_acks() -> None:
        """Credit for each sender's window: the last seq now in the buffers. Acks are DROP (latest
        wins), so an unchanged one is repeated every second: a dropped ack must not stall its sender."""
        now = time.monotonic()
        for key, state in list(learner.seq.senders.items()):
            seq = state.last
            last = acked.get(key)
            if (last is not None and last[0] == seq and now - last[1] < 1.0) or keys.parse(key).run != s.run:
                continue
            sender = ack_senders.get(key)
            if sender is None:
                sender = ack_senders[key] = LatestSender(session, keys.acks_for(key))
            sender.put(Ack(receiver=s.worker, ingested=seq))
            acked[key] = (seq, now)

    def publish() -> None:
        learner.agent.next_version()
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
            for _, msg in configs.drain():  # (before the transitions a new worker sends after it)
                learner.note_config(msg)
            arrived = transitions.drain(256)
            for key, tr in arrived:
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
                if learner.pretrain and learner.agent.updates == learner.pretrain:  # pre-training's last update
                    publish()
                    learner.pretrained = latest["payload"]
                    if s.checkpoint_dir is not None:
                        learner.policy_checkpoint(s.checkpoint_dir / "pretrained.pt")
                    log.info("pre-training done after %d updates: weights version %d%s", learner.agent.updates,
                             learner.agent.version,
                             f", {s.checkpoint_dir / 'pretrained.pt'}" if s.checkpoint_dir is not None else "")
                elif learner.agent.updates % s.publish_every == 0:
                    publish()
            if s.max_updates and learner.agent.updates >= s.max_updates:
                break
            now = time.monotonic()
            if now - last_ack >= s.ack_every:
                last_ack = now
                send_acks()
            behind = learner.core.behind
            if burst and behind > 20 * learner.t_n and now - last_behind_log >= 30.0:
                last_behind_log = now
                log.warning("learning is %d updates behind the data (t_n = %g per agent transition, %.0f updates/s): "
                            "fewer actors, smaller networks (--depth) or --updates-per-insert would match them",
                            behind, learner.t_n, rate)
            if burst == 0 and not arrived:  # nothing to learn from and nothing came: wait a little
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
            metrics.maybe(lambda: learner.status() | learner.take_losses() | {
                "updates_per_s": rate, "decode_errors": transitions.decode_errors + episodes.decode_errors,  # noqa: B023
                "workers": len(watcher.alive)})
            if ckpt is not None and now - last_ckpt >= s.checkpoint_every:
                learner.checkpoint(ckpt)
                last_ckpt = now
        if ckpt is not None:
            learner.checkpoint(ckpt)
        result: dict[str, Any] = dict(learner.status())
        result.update(task=s.task, received_per_sender=dict(learner.received),
                      replayed_per_sender=dict(learner.replayed_per_sender),
                      missing_per_sender={k: v.missing for k, v in learner.seq.senders.items()},
                      gaps_per_sender={k: [list(g) for g in v.gaps] for k, v in learner.seq.senders.items() if v.gaps},
                      decode_errors=transitions.decode_errors + episodes.decode_errors,
                      test_rewards=[r for _, r, _ in learner.test_rewards],
                      test_final_rewards=[f for _, _, f in learner.test_rewards],
                      updates_per_s=(learner.agent.updates - start_updates) / max(time.monotonic() - start, 1e-9))
        metrics.maybe(learner.status, force=True)
        return result
    finally:
        for sender in ack_senders.values():
            sender.close()
        close_all(transitions.close, episodes.close, configs.close, weights_pub.close, queryable.undeclare,
                  pretrained_queryable.undeclare, watcher.close, metrics.close, config.close)
        del token
        close_session(session)
