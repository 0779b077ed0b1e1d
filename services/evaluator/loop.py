"""The evaluator loop: the learner's policy from the held-out starts, while the run goes on.

Inputs: ``weights`` (the newest only) and the learner's ``weights/pretrained`` queryable. Output: one
`Evaluation` on ``evaluations/<worker>`` per evaluation, and its figures in ``metrics``. It evaluates
the end of pre-training's policy once, as soon as the learner has it (the policy the demonstrations
alone give), then the newest weights every ``every`` seconds (from the first weights on, for a learner
without pre-training): the live answer to "do the actors help?". Its episodes are not sent to the learner: the held-out starts never reach the buffers.
"""

from __future__ import annotations

import logging
import threading
import time
from typing import Any, Literal

import msgspec

from common.algo.metrics import outcomes
from common.algo.policy import Policy
from common.bus import keys
from common.bus.config import close_session, open_session
from common.bus.lifecycle import ConfigAnnouncement, MetricsPublisher, close_all
from common.bus.liveliness import declare_presence
from common.bus.messages import Evaluation, Weights
from common.bus.pubsub import LatestInbox, ReliableSender, ask_weights
from common.sim.engine import SimConfig
from common.sim.env import ClothEnv
from common.sim.rollout import start_outcome
from common.tasks.starts import HELDOUT_SEED
from services.evaluator.settings import EvaluatorSettings

log = logging.getLogger(__name__)


def evaluate(env: ClothEnv, weights: Weights, label: Literal["pretrained", "latest"], s: EvaluatorSettings,
             stop: threading.Event) -> Evaluation | None:
    """``weights``' greedy policy from the held-out starts; None if stopped first or refused."""
    try:
        policy = Policy.from_weights(weights)
    except ValueError as e:
        log.error("weights version %d cannot be evaluated: %s", weights.version, e)
        return None
    start = time.perf_counter()
    runs = []
    for j in range(s.episodes):
        if stop.is_set():
            return None
        runs.append(start_outcome(env, lambda st: policy.act(st, explore=False), HELDOUT_SEED + j, weights.version))
    returns, finals, _, steps, completion = (list(x) for x in zip(*runs))
    o = outcomes(returns, finals, completion, steps)
    return Evaluation(task=s.task, mode=s.mode, engine=s.engine, label=label, policy_version=weights.version,
                      updates=-1 if weights.updates is None else weights.updates, split="heldout", seed=HELDOUT_SEED,
                      episodes=s.episodes, mean=o["mean"], sem=o["sem"] or 0.0, success_rate=o["success_rate"],
                      completion_mean=o["completion_mean"], completion_ge_06=o["completion_ge_0.6"],
                      completion_ge_08=o["completion_ge_0.8"], steps_mean=o["steps_mean"],
                      seconds=round(time.perf_counter() - start, 2))


def run(s: EvaluatorSettings, stop: threading.Event) -> dict[str, Any]:
    session = open_session()
    token = declare_presence(session, s.run, "evaluator", s.worker)
    config = ConfigAnnouncement(session, s.run, "evaluator", s.worker, s.model_dump(mode="json"))
    inbox = LatestInbox(session, keys.weights(s.run), Weights)
    out = ReliableSender(session, keys.evaluations(s.run, s.worker))
    metrics = MetricsPublisher(session, s.run, "evaluator", s.worker)
    env = ClothEnv(s.task, s.mode, sim=SimConfig.for_task(s.task, s.engine))
    done: list[dict[str, Any]] = []
    pretrained_done = False
    newest: Weights | None = None
    last_version, next_at, asked = -1, 0.0, 0.0

    def publish(ev: Evaluation) -> None:
        out.put(ev)
        done.append({k: v for k, v in msgspec.structs.asdict(ev).items() if k not in ("v", "seq", "t")})
        log.info("held-out evaluation of %s weights v%d (%d updates): %.1f ± %.1f, success %.0f %% (%.0f s)",
                 ev.label, ev.policy_version, ev.updates, ev.mean, ev.sem, 100 * ev.success_rate, ev.seconds)
        metrics.maybe({"evaluations": len(done), "heldout_mean": ev.mean, "heldout_sem": ev.sem,
                       "heldout_success": ev.success_rate, "heldout_version": ev.policy_version,
                       **({"pretrained_mean": ev.mean, "pretrained_success": ev.success_rate}
                          if ev.label == "pretrained" else {})}, force=True)

    try:
        while not stop.is_set():
            got = inbox.take()
            if got is not None and got.task == s.task and (newest is None or got.version > newest.version):
                if newest is None and not pretrained_done:  # the newest ones: after the end of pre-training's,
                    next_at = time.monotonic() + s.every  # or one period after the first weights if it never ends
                newest = got
            now = time.monotonic()
            if not pretrained_done and now - asked >= s.poll:
                asked = now
                weights = ask_weights(session, keys.weights_pretrained(s.run))
                if weights is not None and weights.task == s.task:
                    ev = evaluate(env, weights, "pretrained", s, stop)
                    pretrained_done = ev is not None
                    if ev is not None:
                        publish(ev)
                        last_version = max(last_version, weights.version)
                        next_at = time.monotonic() + s.every
                    continue
            if newest is not None and newest.version > last_version and now >= next_at:
                next_at = now + s.every
                ev = evaluate(env, newest, "latest", s, stop)
                if ev is not None:
                    last_version = newest.version
                    publish(ev)
                continue
            stop.wait(0.2)
        return {"source": "evaluator", "evaluations": done, "weights_decode_errors": inbox.decode_errors}
    finally:
        close_all(out.close, inbox.close, metrics.close, config.close, env.close)
        del token
        close_session(session)
