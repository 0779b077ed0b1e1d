"""Run one episode of a policy in a ClothEnv, as domain records (`common.records`; the bus converts
them to its messages where it sends them)."""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from common.records import POLICY_SCRIPTED, EpisodeRecord, TransitionRecord


class EpisodeEnv(Protocol):
    """What an episode runs on: `ClothEnv`, or the robot over the bus (`common.robot.bus_env.RobotEnv`)."""

    task: str
    mode: str

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict]: ...

    def step(self, action: dict[str, Any]) -> tuple[np.ndarray, float, bool, bool, dict]: ...


Policy = Callable[[Any, np.ndarray, int], dict]
"""(env, s_t, t) → the action dict; env is the `EpisodeEnv` it acts in."""
"""policy(env, state, t) -> action dict."""


@dataclass
class EpisodeResult:
    transitions: list[TransitionRecord]
    """The last one's reward is the episode's decisive reward, the figure the paper's tables report."""
    summary: EpisodeRecord
    seconds: list[float] = field(default_factory=list)
    """Wall time of each action."""
    sim_steps: int = 0
    error: str = ""
    last_info: dict = field(default_factory=dict)
    """The env's info of the last step (a robot env's ground truth, where a simulated cell gives one)."""


def run_episode(env: EpisodeEnv, policy: Policy, episode_id: str, seed: int | None = None,
                policy_version: int | Callable[[], int] = POLICY_SCRIPTED, test: bool = False,
                on_transition: Callable[[TransitionRecord], None] | None = None,
                should_stop: Callable[[], bool] | None = None) -> EpisodeResult:
    """Roll out one episode. ``policy_version`` may be a callable read after each action (a policy
    whose weights change mid-episode); ``on_transition`` sees each transition as it happens;
    ``should_stop`` ends the episode early between actions (its summary then has fewer steps)."""
    state, info = env.reset(seed=seed)
    transitions: list[TransitionRecord] = []
    seconds: list[float] = []
    steps = 0
    ret = 0.0
    error = ""
    done = truncated = False
    t = 0
    while not (done or truncated):
        if should_stop is not None and t > 0 and should_stop():
            break
        action = policy(env, state, t)
        version = policy_version() if callable(policy_version) else policy_version
        start = time.perf_counter()
        next_state, r, done, truncated, info = env.step(action)
        seconds.append(time.perf_counter() - start)
        steps += info.get("sim_steps", 0)
        error = info.get("error", "")
        tr = TransitionRecord.of_step(env.task, episode_id, t, state, action, r, next_state, done or truncated,
                                      info, version)
        transitions.append(tr)
        if on_transition is not None:
            on_transition(tr)
        ret += r
        state = next_state
        t += 1
    summary = EpisodeRecord.of_steps(env.mode, transitions, ret, seed, test, error)
    return EpisodeResult(transitions, summary, seconds, steps, error, dict(info))


def start_outcome(env: EpisodeEnv, act: Callable[[np.ndarray], dict], seed: int,
                  policy_version: int = POLICY_SCRIPTED) -> tuple[float, float, float, int, float]:
    """A greedy policy ``act(state)`` from one seeded start, as an evaluation counts it: total reward,
    final reward, f_t, number of actions and final task completion (`TaskSpec.completion`)."""
    from common.tasks import task_spec

    ep = run_episode(env, lambda e, s, t: act(s), f"eval-{seed}", seed=seed, policy_version=policy_version, test=True)
    s = ep.summary
    return s.ret, ep.transitions[-1].reward, s.f_t, s.steps, task_spec(env.task).completion(s.e_t, s.f_t)
