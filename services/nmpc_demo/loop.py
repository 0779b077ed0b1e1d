"""The NMPC demonstration worker: Algorithm 2 in a loop, kept episodes streamed to the learner.

With ``--teach``, after its ``--episodes`` from the starts it goes on with teacher rounds: the
learner's newest policy (weights on ``weights``) takes the first 1 … t_m − 1 actions of an episode, the
NMPC the rest, and the NMPC's steps of a kept episode go out as demonstrations like any other.

Outputs: ``transitions/demo/<worker>`` (every transition of each kept episode, after it ends: the
paper adds D_temp to D_NMPC only when its final reward reaches r_ts) and ``episodes/demo/<worker>``
(the kept episodes' summaries); ``metrics/demo/<worker>`` carries kept/discarded counts, Ipopt
failures by status and solve times. An Ipopt or physics failure discards that episode only.
"""

from __future__ import annotations

import logging
import statistics
import threading
from collections import Counter
from dataclasses import asdict
from typing import Any

import numpy as np

from common.algo.loop import handover_step
from common.bus import keys
from common.bus.config import close_session, open_session
from common.bus.lifecycle import ConfigAnnouncement, MetricsPublisher
from common.bus.liveliness import PresenceWatcher, await_workers, declare_presence
from common.bus.messages import Episode, Transition
from common.bus.pubsub import BatchingSender, ReliableSender, close_senders
from common.nmpc.demo import DemoEpisode, Demonstrator, Teacher, run_demo_episode, run_takeover_episode
from common.policy_holder import PolicyHolder, await_weights
from common.sim.engine import SimConfig
from common.sim.env import ClothEnv
from common.workers import episode_seed, episode_stem
from services.nmpc_demo.settings import NMPCDemoSettings

log = logging.getLogger(__name__)

SOURCE = "demo"


def demo_env(s: NMPCDemoSettings) -> ClothEnv:
    """The worker's env: ``s.engine``'s cloth; episodes end at --max-steps under the stopping rule and
    at the task's t_m without it."""
    return ClothEnv(s.task, "simple", max_actions=s.max_steps if s.stop else None,
                    sim=SimConfig.for_task(s.task, s.engine))


def _metric_values(counts: dict[str, Any], failures: Counter[str]) -> dict[str, float]:
    """Counters as floats, one ``failed:<reason>`` entry per failure kind."""
    return {**counts, **{f"failed:{reason}"[:60]: n for reason, n in failures.items()}}


def run(settings: NMPCDemoSettings, stop: threading.Event) -> dict[str, Any]:
    """Collect until ``stop`` is set or ``settings.episodes`` episodes have been kept (with ``teach``:
    that many, then teacher rounds until ``stop``); returns counters."""
    s = settings
    session = open_session()
    token = declare_presence(session, s.run, SOURCE, s.worker)
    watcher = PresenceWatcher(session, s.run)
    config = ConfigAnnouncement(session, s.run, SOURCE, s.worker,
                                s.model_dump(mode="json") | {"demo_config": asdict(s.demo_config())})
    env = demo_env(s)
    transitions = BatchingSender(ReliableSender(session, keys.transitions(s.run, SOURCE, s.worker), window=s.window),
                                 max_n=s.batch, max_delay=s.batch_delay)
    episodes = ReliableSender(session, keys.episodes(s.run, SOURCE, s.worker))
    metrics = MetricsPublisher(session, s.run, SOURCE, s.worker)
    failures: Counter[str] = Counter()
    solve_s: list[float] = []
    counts: dict[str, Any] = {"transitions": 0, "episodes": 0, "kept": 0, "discarded": 0, "failed": 0,
                              "last_reward": 0.0}
    inbox = None
    try:
        demo = Demonstrator(env, s.demo_config())
        n, stem = 0, episode_stem(s.worker, s.incarnation)

        def deliver(result: DemoEpisode) -> bool:
            """Count one episode and send it if kept; False where the worker must stop."""
            counts["episodes"] += 1
            solve_s.extend(result.solve_seconds)
            if result.failure:
                counts["failed"] += 1
                failures[result.failure] += 1
            elif result.kept:
                if not await_workers(watcher, s.await_workers, stop, f"demo worker {s.worker}"):
                    return False
                for tr in result.transitions:
                    transitions.put(Transition.of(tr))
                assert result.summary is not None  # a kept episode has its summary
                episodes.put(Episode.of(result.summary))
                counts["kept"] += 1
                counts["transitions"] += len(result.transitions)
            else:
                counts["discarded"] += 1
            if not result.failure:
                counts["last_reward"] = result.final_reward
            counts["solve_s_median"] = round(statistics.median(solve_s), 4) if solve_s else 0.0
            metrics.maybe(lambda: _metric_values(counts, failures))
            return True

        first = s.episodes if s.teach else s.episodes or None  # None: until stopped
        while not stop.is_set() and (first is None or counts["kept"] < first):
            if not transitions.sender.wait_matched(stop, f"demo worker {s.worker}"):
                break
            result = run_demo_episode(env, demo, f"{stem}-{n}", seed=episode_seed(s.seed, stem, n))
            n += 1
            if not deliver(result):
                break
        if s.teach and not stop.is_set():
            env.close()  # the teacher's episodes end where a policy's do (the task's t_m), not at --max-steps
            env = ClothEnv(s.task, "simple", sim=SimConfig.for_task(s.task, s.engine))
            teacher = Teacher(env, s.demo_config())
            holder = PolicyHolder(s.task, episode_seed(s.seed, s.worker, -1))
            inbox = await_weights(session, s.run, holder, stop, s.weights_timeout)
            log.info("demo worker %s teaches from weights version %d on", s.worker, holder.version)
            counts["taught"] = 0
            while not stop.is_set():
                if not transitions.sender.wait_matched(stop, f"demo worker {s.worker}"):
                    break
                seed = episode_seed(s.seed, stem, n)
                result = run_takeover_episode(env, teacher, lambda state, t: holder.act(env, state, t, explore=False),
                                              f"{stem}-{n}", handover_step(np.random.default_rng(seed), env.t_max),
                                              seed=seed)
                n += 1
                counts["taught"] += 1
                counts["policy_version"] = holder.version
                if not deliver(result):
                    break
        metrics.maybe(_metric_values(counts, failures), force=True)
        return {**counts, "source": SOURCE, "key": transitions.key, "failures": dict(failures), "resent": transitions.sender.resent}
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
