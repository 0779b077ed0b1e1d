"""The actor loop: reset, act with the newest weights, publish each transition and the episode."""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable
from dataclasses import replace
from typing import Any

import numpy as np

from common.bus import keys
from common.bus.config import close_session, open_session
from common.bus.lifecycle import ConfigAnnouncement, MetricsPublisher
from common.bus.liveliness import PresenceWatcher, await_workers, declare_presence
from common.bus.messages import Episode, Transition
from common.bus.pubsub import BatchingSender, ReliableSender, close_senders
from common.policy_holder import PolicyHolder, await_weights, load_policy
from common.records import POLICY_SCRIPTED, TransitionRecord
from common.robot.bus_env import RobotEnv, RobotRefused, StateRefused
from common.sim.engine import SimConfig
from common.sim.env import ClothEnv
from common.sim.oracle import oracle_action
from common.sim.rollout import run_episode
from common.workers import episode_seed, episode_stem
from services.actor.settings import ActorSettings

log = logging.getLogger(__name__)


def sim_env(s: ActorSettings) -> ClothEnv:
    """The sim env of an actor: ``s.engine``'s cloth; out-of-range actions are clipped, not refused."""
    return ClothEnv(s.task, s.mode, clip_actions=True,
                    sim=replace(SimConfig.for_task(s.task, s.engine), self_collision=s.sim_self_collision))


def run(settings: ActorSettings, stop: threading.Event) -> dict[str, Any]:
    """Run episodes until ``stop`` is set or ``settings.episodes`` are done; returns counters."""
    s = settings
    if s.env == "robot" and s.policy == "oracle":
        raise ValueError("the scripted oracle reads the simulator's mesh: it cannot drive a robot (--env robot)")
    source = "robot" if s.env == "robot" else "demo" if s.policy == "oracle" else "actor"
    session = open_session()
    token = declare_presence(session, s.run, source, s.worker)
    config = ConfigAnnouncement(session, s.run, source, s.worker, s.model_dump(mode="json"))
    env: RobotEnv | ClothEnv
    if s.env == "robot":
        env = RobotEnv(session, s.run, s.task, s.mode, s.robot, s.camera, s.reset, s.reset_wait, holder=s.worker)
    else:
        env = sim_env(s)
    holder = PolicyHolder(s.task, episode_seed(s.seed, s.worker, -1))
    inbox = None
    transitions = BatchingSender(ReliableSender(session, keys.transitions(s.run, source, s.worker), window=s.window),
                                 max_n=s.batch, max_delay=s.batch_delay)
    episodes = ReliableSender(session, keys.episodes(s.run, source, s.worker))
    metrics = MetricsPublisher(session, s.run, source, s.worker)
    watcher = PresenceWatcher(session, s.run)
    truth: list[float] = []
    counts: dict[str, Any] = {"source": source, "transitions": 0, "episodes": 0, "test_episodes": 0, "last_return": 0.0, "last_test_reward": 0.0,
              "policy_version": -1, "sim_errors": 0}
    try:
        if s.policy == "checkpoint":
            if s.checkpoint is None:
                raise ValueError("--policy checkpoint needs --checkpoint PATH")
            holder.policy = load_policy(s.checkpoint, s.task, seed=holder.seed)
            log.info("actor %s acts with %s (weights version %d)", s.worker, s.checkpoint, holder.version)
        elif s.policy == "learned":
            inbox = await_weights(session, s.run, holder, stop, s.weights_timeout)
            log.info("actor %s starts with weights version %d", s.worker, holder.version)

        if not await_workers(watcher, s.await_workers, stop, f"{source} {s.worker}"):
            return counts

        def publish(tr: TransitionRecord) -> None:
            transitions.put(Transition.of(tr))
            counts["transitions"] += 1

        n, stem = 0, episode_stem(s.worker, s.incarnation)
        while not stop.is_set() and (s.episodes == 0 or n < s.episodes):
            if not transitions.sender.wait_matched(stop, f"{source} {s.worker}"):
                break
            test = s.policy != "oracle" and s.test_every > 0 and n % s.test_every == s.test_every - 1
            policy: Callable[[Any, np.ndarray, int], dict]
            version: int | Callable[[], int]
            if s.policy == "oracle":
                policy, version = (lambda e, st, t: oracle_action(e, t)), POLICY_SCRIPTED
            else:

                def act(e: Any, st: np.ndarray, t: int, explore: bool = not test) -> dict:
                    return holder.act(e, st, t, explore)

                policy = act
                version = lambda: holder.version  # noqa: E731
            try:
                result = run_episode(env, policy, f"{stem}-{n}", seed=episode_seed(s.seed, stem, n),
                                     policy_version=version, test=test, on_transition=publish,
                                     should_stop=stop.is_set)
            except (RobotRefused, StateRefused) as e:  # nothing to act on or from: hold, say why, ask again later
                counts["robot_refusals"] = counts.get("robot_refusals", 0) + 1
                counts["robot_holding"] = 1
                metrics.maybe({k: v for k, v in counts.items() if k != "source"}, force=True)
                log.error("holding: %s (asking again in %.0f s)", e, s.refused_wait)
                stop.wait(s.refused_wait)
                continue
            if s.env == "robot":
                counts["robot_holding"] = 0
            episodes.put(Episode.of(result.summary))
            n += 1
            counts["episodes"] += 1
            counts["sim_errors"] += bool(result.error)
            counts["policy_version"] = holder.version
            acked = transitions.sender.acked  # the last seq the learner said it holds
            counts["acked"] = -1 if acked is None else acked
            counts["resent"] = transitions.sender.resent  # sent again after a link came back
            counts["weights_rejected"] = holder.rejected
            counts["weights_decode_errors"] = inbox.decode_errors if inbox is not None else 0
            if test:
                counts["test_episodes"] += 1
                counts["last_test_reward"] = result.transitions[-1].reward
                if "true_final_reward" in result.last_info:  # a simulated robot cell: the mesh's verdict too
                    truth.append(round(result.last_info["true_final_reward"], 3))
            else:
                counts["last_return"] = result.summary.ret
            metrics.maybe(lambda: {k: v for k, v in counts.items() if k != "source"})
        metrics.maybe({k: v for k, v in counts.items() if k != "source"}, force=True)
        return counts | {"key": transitions.key} | ({"true_test_rewards": truth} if truth else {})
    finally:
        close_senders(transitions, episodes)  # (side by side: a stop ends within a container's grace)
        if inbox is not None:
            inbox.close()
        metrics.close()
        config.close()
        watcher.close()
        env.close()
        del token
        close_session(session)
