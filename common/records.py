"""What happened in an episode, as the domain keeps it: one record per grasp-and-place step and one
per finished episode, in the paper's names and SI units (the robot base frame).

Rollouts (`common.sim.rollout`), the NMPC demonstrator (`common.nmpc.demo`) and the demonstration UI
produce these; they know nothing of the bus. The bus and the logs carry them as messages
(`common.bus.messages.Transition` and `Episode`, which add the wire's header: schema version, ``seq``,
send time) and convert at their edge: ``Transition.of(record)`` / ``message.record()``, the same for
episodes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

POLICY_SCRIPTED = -1
"""``policy_version`` of a step no learned policy chose (the oracle, the NMPC, a person)."""

SUCCESS_REWARD = 80.0
"""An episode's ``success`` as rollouts count it: its final reward at least this (the summary's flag;
the paper's success rate, completion > 0.9, is `common.tasks.TaskSpec.completion`'s)."""


@dataclass(slots=True)
class TransitionRecord:
    """One grasp-and-place step: s_t, a_t = (p_g, δ, p_p), r_t, s_{t+1}, done, e_t / f_t of s_{t+1},
    and whether the step significantly advanced the task (D_grasp's rule, decided where it happened)."""

    task: str
    episode: str
    step: int
    state: np.ndarray
    p_g: int
    delta: np.ndarray
    p_p: np.ndarray
    reward: float
    next_state: np.ndarray
    done: bool
    policy_version: int
    e_t: float
    f_t: float
    advanced: bool

    @classmethod
    def of_step(cls, task: str, episode: str, step: int, state: np.ndarray, action: dict, reward: float,
                next_state: np.ndarray, done: bool, info: dict, policy_version: int = POLICY_SCRIPTED) -> TransitionRecord:
        """The record of ``env.step(action)`` from ``state`` (its ``info`` gives e_t, f_t, advanced)."""
        return cls(task=task, episode=episode, step=step, state=np.asarray(state, np.float32),
                   p_g=int(action["p_g"]), delta=np.asarray(action["delta"], np.float32),
                   p_p=np.asarray(action["p_p"], np.float32), reward=float(reward),
                   next_state=np.asarray(next_state, np.float32), done=bool(done), policy_version=int(policy_version),
                   e_t=float(info["e_t"]), f_t=float(info["f_t"]), advanced=bool(info["advanced"]))


@dataclass(slots=True)
class EpisodeRecord:
    """A finished episode's summary."""

    task: str
    mode: str
    episode: str
    steps: int
    ret: float
    success: bool
    e_t: float
    f_t: float
    policy_version: int
    test: bool = False
    seed: int = -1
    """The env seed the episode started from (``reset(seed=...)``); −1 when the start was not seeded."""

    @classmethod
    def of_steps(cls, mode: str, steps: list[TransitionRecord], ret: float, seed: int | None = None,
                 test: bool = False, error: str = "") -> EpisodeRecord:
        """The summary of an episode that took ``steps`` (at least one): its last step decides."""
        last = steps[-1]
        return cls(task=last.task, mode=mode, episode=last.episode, steps=len(steps), ret=float(ret),
                   success=not error and last.reward >= SUCCESS_REWARD, e_t=last.e_t, f_t=last.f_t,
                   policy_version=last.policy_version, test=test, seed=-1 if seed is None else seed)
