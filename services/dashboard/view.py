"""What the live page shows of a run, gathered from the bus: processes and their liveliness, each
sender's transitions/s, the learner's numbers, the test-reward curve, the held-out evaluations (the
end of pre-training's policy against the newest ones) and the newest camera frame.

Camera frames and metrics are kept as the newest message per key and decoded only when a snapshot is
taken, so a busy run costs this process little.
"""

from __future__ import annotations

import base64
import math
import threading
import time
from collections import defaultdict, deque
from typing import Any

import zenoh

from common.bus import keys
from common.bus.lifecycle import MetricsWatcher
from common.bus.liveliness import PresenceWatcher
from common.bus.messages import CameraFrame, Episode, Evaluation, MessageError, decode

RATE_WINDOW_S = 5.0


def learning_verdict(heldout: list[dict[str, Any]]) -> str:
    """Whether the run's actors are making the policy better than its demonstrations, in a sentence:
    the newest held-out evaluation against the end of pre-training's, the same starts, with their
    standard errors (a difference within twice its standard error is noise)."""
    pre = next((e for e in heldout if e["label"] == "pretrained"), None)
    newest = next((e for e in reversed(heldout) if e["label"] != "pretrained"), None)
    if pre is None:
        return "waiting for the held-out evaluation of the end of pre-training"
    base = f"end of pre-training {pre['mean']:.1f} ± {pre['sem']:.1f} (success {100 * pre['success_rate']:.0f} %)"
    if newest is None:
        return f"{base}; newer weights are evaluated on the same starts as the run goes on"
    d = newest["mean"] - pre["mean"]
    noise = 2 * math.hypot(newest["sem"], pre["sem"])
    now = f"weights v{newest['version']}: {newest['mean']:.1f} ± {newest['sem']:.1f} (success {100 * newest['success_rate']:.0f} %)"
    if d > noise:
        return f"learning: {now}, {d:+.1f} over the {base}"
    if d < -noise:
        return f"worse than its demonstrations: {now}, {d:+.1f} against the {base}"
    return f"no change beyond noise yet: {now} against the {base} (±{noise:.1f})"


def behind_verdict(behind: float | None, updates_per_s: float | None = None) -> str:
    """The learner's backlog (updates the received transitions ask for, t_n each, not done yet) as
    time at its present rate, and advice."""
    if behind is None:
        return "–"
    if behind <= 0:
        return "keeping up"
    time = f" (≈ {behind / updates_per_s:.0f} s of updates at {updates_per_s:.0f}/s)" if updates_per_s else ""
    return (f"behind by {behind:,.0f} updates{time}: the actors send faster than the learner trains "
            "(fewer actors, or a smaller network with --depth/--width, lets it keep up)")


def process_state(alive: bool, values: dict[str, float]) -> str:
    """``running`` while its liveliness token is there; once it is gone, ``finished (exit 0)`` or
    ``failed (exit 1)`` when the process said so on its way out (`MetricsPublisher.close`), else
    ``lost`` (killed, or its link cut: nothing said goodbye)."""
    if alive:
        return "running"
    if values.get("finished") == 1.0:
        code = int(values.get("exit_code", 0.0))
        return f"finished (exit {code})" if code == 0 else f"failed (exit {code})"
    return "lost"


class RunView:
    def __init__(self, session: zenoh.Session, run: str, task: str = "", algo: str = "",
                 duration: float = 0.0, mode: str = "", engine: str = "") -> None:
        self.run, self.task, self.algo, self.duration = run, task, algo, duration
        self.mode, self.engine = mode, engine
        self.started = time.time()
        self.metrics = MetricsWatcher(session, run)
        self.presence = PresenceWatcher(session, run)
        self._lock = threading.Lock()
        self.test_rewards: list[tuple[float, float, str]] = []
        self.episodes: dict[str, int] = defaultdict(int)
        self._frames: dict[str, bytes] = {}
        self._counts: dict[str, deque] = defaultdict(lambda: deque(maxlen=64))
        self.bad_messages = 0
        self.evaluations: list[dict[str, Any]] = []
        self._subs = [session.declare_subscriber(keys.episodes_all(run), self._on_episode),
                      session.declare_subscriber(keys.evaluations_all(run), self._on_evaluation),
                      session.declare_subscriber(f"{keys.run_prefix(run)}/camera/*/color", self._on_frame)]

    def _on_episode(self, sample: zenoh.Sample) -> None:
        try:
            ep = decode(sample.payload.to_bytes(), Episode)
        except MessageError:
            with self._lock:
                self.bad_messages += 1
            return
        worker = str(sample.key_expr).rsplit("/", 1)[-1]
        with self._lock:
            self.episodes[worker] += 1
            if ep.test:
                self.test_rewards.append((time.time() - self.started, float(ep.ret), worker))

    def _on_evaluation(self, sample: zenoh.Sample) -> None:
        try:
            ev = decode(sample.payload.to_bytes(), Evaluation)
        except MessageError:
            with self._lock:
                self.bad_messages += 1
            return
        with self._lock:
            self.evaluations.append({"t": round(time.time() - self.started, 1), "label": ev.label, "split": ev.split,
                                     "version": ev.policy_version, "updates": ev.updates, "episodes": ev.episodes,
                                     "mean": round(ev.mean, 2), "sem": round(ev.sem, 2),
                                     "success_rate": round(ev.success_rate, 4),
                                     "completion_mean": round(ev.completion_mean, 4), "steps_mean": ev.steps_mean})

    def _on_frame(self, sample: zenoh.Sample) -> None:
        with self._lock:
            self._frames[str(sample.key_expr)] = sample.payload.to_bytes()

    def _camera(self) -> dict[str, Any] | None:
        with self._lock:
            frames = dict(self._frames)
        for key, payload in sorted(frames.items()):
            try:
                frame = decode(payload, CameraFrame)
            except MessageError:
                continue
            mime = "image/jpeg" if frame.format == "jpeg" else "image/png"
            return {"key": key, "cam": frame.cam, "t": frame.t,
                    "data": f"data:{mime};base64," + base64.b64encode(frame.data).decode()}
        return None

    def snapshot(self) -> dict[str, Any]:
        now = time.time()
        metrics = self.metrics.snapshot()
        alive = self.presence.snapshot()
        processes: list[dict[str, Any]] = []
        senders: list[dict[str, Any]] = []
        for who, values in sorted(metrics.items()):
            service, worker = who.split("/", 1)
            token = next((a for a in alive if a.endswith("/" + worker)), None)
            processes.append({"name": worker, "service": service, "alive": token is not None,
                              "state": process_state(token is not None, values),
                              "values": {k: (round(v, 4) if v == v else None) for k, v in values.items()}})
            if "transitions" in values:  # a sender (actor, demo worker): its count and rate
                n = values["transitions"]
                history = self._counts[who]
                if not history or history[-1][1] != n:
                    history.append((now, n))
                old = [h for h in history if now - h[0] <= RATE_WINDOW_S] or [history[-1]]
                t0, n0 = old[0]
                rate = (n - n0) / (now - t0) if now - t0 > 0.5 else 0.0
                senders.append({"name": worker, "service": service, "transitions": n, "per_s": round(rate, 2)})
        listed = {p["name"] for p in processes}
        for token in sorted(alive):
            kind, worker = token.split("/", 1) if "/" in token else ("", token)
            if worker not in listed:
                processes.append({"name": worker, "service": kind, "alive": True, "state": "running", "values": {}})
        learner: dict[str, Any] = next((p["values"] for p in processes if p["service"] == "learner"), {})
        with self._lock:
            curve = [{"t": round(t, 1), "reward": r, "worker": w} for t, r, w in self.test_rewards]
            bad = self.bad_messages
            heldout = [e for e in self.evaluations if e["split"] == "heldout"]
            validation = [e for e in self.evaluations if e["split"] != "heldout"]  # the validator's: choosing, not judging
        elapsed = now - self.started
        return {"run": self.run, "task": self.task, "mode": self.mode, "engine": self.engine, "algo": self.algo,
                "t": round(elapsed, 1),
                "left": round(max(0.0, self.duration - elapsed), 0) if self.duration else None,
                "verdict": learning_verdict(heldout), "behind_verdict": behind_verdict(learner.get("behind"), learner.get("updates_per_s")),
                "processes": processes, "senders": senders,
                "learner": {k: learner.get(k) for k in ("received", "updates", "updates_per_s", "behind",
                                                        "policy_lag", "weights_version", "test_reward", "buffer",
                                                        "demos")},
                "test_rewards": curve, "heldout": heldout, "validation": validation,
                "kept_version": next((p["values"]["kept_version"] for p in processes if "kept_version" in p["values"]),
                                     None),  # the validator's own choice (a restarted one remembers its earlier)
                "camera": self._camera(), "bad_messages": bad}

    def close(self) -> None:
        for sub in self._subs:
            sub.undeclare()
        self.metrics.close()
        self.presence.close()
