"""The evaluator loop: the learner's policy from a fixed set of starts, while the run goes on.

Inputs: ``weights`` (the newest only) and the learner's ``weights/pretrained`` queryable. Output: one
`Evaluation` on ``evaluations/<worker>`` per evaluation, and its figures in ``metrics``. It evaluates
the end of pre-training's policy once, as soon as the learner has it (the policy the demonstrations
alone give), then the newest weights every ``every`` seconds (from the first weights on, for a learner
without pre-training). On the held-out starts (the default) that is the live answer to "do the actors
help?"; on the validation starts with ``keep`` (compose.yaml's ``validator``) it also writes the
weights that scored best so far, since the newest weights of a run that goes on drifting are not the
best policy it reached (docs/training.md, "The same in the pipeline"). Its episodes are not sent to
the learner: these starts never reach the buffers.
"""

from __future__ import annotations

import json
import logging
import os
import threading
import time
from pathlib import Path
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
from common.policy_holder import save_weights
from common.sim.engine import SimConfig
from common.sim.env import ClothEnv
from common.sim.rollout import start_outcome
from common.tasks.starts import SPLITS
from services.evaluator.settings import EvaluatorSettings

log = logging.getLogger(__name__)


def evaluate(env: ClothEnv, weights: Weights, label: Literal["pretrained", "latest"], s: EvaluatorSettings,
             stop: threading.Event) -> Evaluation | None:
    """``weights``' greedy policy from the split's starts; None if stopped first or refused."""
    try:
        policy = Policy.from_weights(weights)
    except ValueError as e:
        log.error("weights version %d cannot be evaluated: %s", weights.version, e)
        return None
    start, first = time.perf_counter(), SPLITS[s.split]
    runs = []
    for j in range(s.episodes):
        if stop.is_set():
            return None
        runs.append(start_outcome(env, lambda st: policy.act(st, explore=False), first + j, weights.version))
    returns, finals, _, steps, completion = (list(x) for x in zip(*runs))
    o = outcomes(returns, finals, completion, steps)
    return Evaluation(task=s.task, mode=s.mode, engine=s.engine, label=label, policy_version=weights.version,
                      updates=-1 if weights.updates is None else weights.updates, split=s.split, seed=first,
                      episodes=s.episodes, mean=o["mean"], sem=o["sem"] or 0.0, success_rate=o["success_rate"],
                      completion_mean=o["completion_mean"], completion_ge_06=o["completion_ge_0.6"],
                      completion_ge_08=o["completion_ge_0.8"], steps_mean=o["steps_mean"],
                      seconds=round(time.perf_counter() - start, 2))


def keep(path: Path, weights: Weights, figures: dict[str, Any], s: EvaluatorSettings) -> None:
    """Write ``weights`` as a policy file (`common.policy_holder.save_weights`) with the evaluation that
    chose them (``figures``), and that evaluation beside it as JSON (``<path>.json``) for people."""
    save_weights(path, weights, mode=s.mode, engine=s.engine, state_source="mesh", evaluation=figures)
    sidecar = path.with_suffix(".json")
    tmp = sidecar.with_name(sidecar.name + ".tmp")
    tmp.write_text(json.dumps({"kept": str(path), **figures}, indent=1))
    os.replace(tmp, sidecar)


def kept_before(s: EvaluatorSettings) -> dict[str, Any] | None:
    """What an earlier incarnation of this validator kept (restarted, or a resumed run): the evaluation
    beside ``keep``, if it is of this task on the validation starts, so that a restart only replaces
    the kept weights with better ones."""
    if s.keep is None or not s.keep.is_file():
        return None
    try:
        found = json.loads(s.keep.with_suffix(".json").read_text())
    except (OSError, ValueError):
        log.warning("%s has no readable evaluation beside it: the first evaluation replaces it", s.keep)
        return None
    if not isinstance(found, dict):
        found = {}
    if found.get("task") != s.task or found.get("split") != s.split:
        log.warning("%s was kept for %s on the %s starts, not for this run: the first evaluation replaces it",
                    s.keep, found.get("task", "?"), found.get("split", "?"))
        return None
    return found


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
    name = "held-out" if s.split == "heldout" else s.split
    best = kept_before(s)  # {"mean", "policy_version", …} of the kept weights
    if best is not None:
        log.info("%s holds weights v%d (mean %.1f on the %s starts): kept unless beaten", s.keep,
                 best["policy_version"], best["mean"], name)

    def publish(ev: Evaluation, weights: Weights) -> None:
        nonlocal best
        out.put(ev)
        done.append({k: v for k, v in msgspec.structs.asdict(ev).items() if k not in ("v", "seq", "t")})
        log.info("%s evaluation of %s weights v%d (%d updates): %.1f ± %.1f, success %.0f %% (%.0f s)", name,
                 ev.label, ev.policy_version, ev.updates, ev.mean, ev.sem, 100 * ev.success_rate, ev.seconds)
        if s.keep is not None and (best is None or ev.mean > best["mean"]):
            try:
                keep(s.keep, weights, done[-1], s)
                best = done[-1]
                log.info("kept weights v%d as %s (the best %s mean so far)", weights.version, s.keep, name)
            except OSError as e:  # a full or read-only disk: the run goes on, the figures still go out
                log.error("could not keep weights v%d as %s: %s", weights.version, s.keep, e)
        metrics.maybe({"evaluations": len(done), f"{s.split}_mean": ev.mean, f"{s.split}_sem": ev.sem,
                       f"{s.split}_success": ev.success_rate, f"{s.split}_version": ev.policy_version,
                       **({"pretrained_mean": ev.mean, "pretrained_success": ev.success_rate}
                          if ev.label == "pretrained" else {}),
                       **({"kept_mean": best["mean"], "kept_version": best["policy_version"]} if best is not None else {})},
                      force=True)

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
                        publish(ev, weights)
                        last_version = max(last_version, weights.version)
                        next_at = time.monotonic() + s.every
                    continue
            if newest is not None and newest.version > last_version and now >= next_at:
                next_at = now + s.every
                ev = evaluate(env, newest, "latest", s, stop)
                if ev is not None:
                    last_version = newest.version
                    publish(ev, newest)
                continue
            stop.wait(0.2)
        return {"source": "evaluator", "split": s.split, "evaluations": done, "weights_decode_errors": inbox.decode_errors,
                **({"kept": str(s.keep) if best is not None else None,
                    "kept_version": best["policy_version"] if best is not None else None} if s.keep is not None else {})}
    finally:
        close_all(out.close, inbox.close, metrics.close, config.close, env.close)
        del token
        close_session(session)
