"""Algorithm 1 in one process: pre-training on D_demo, then interaction with t_n updates per step.

The in-process driver of `common.algo.core.Algorithm1` (the learner service is the other): it runs
the env, feeds each step to the core and lets the core's rate limit give exactly t_n updates per
step. Works with any env that has the ClothEnv interface (``reset(seed)``, ``step({p_g, delta, p_p})``
with ``info["advanced"]`` saying whether the step significantly advanced the task), so the tests can
run it on a small synthetic task and ``hgcr train`` on the cloth.
"""

from __future__ import annotations

import logging
import random
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from typing import Any, Protocol

import numpy as np
import torch

from common.algo.adder import Step
from common.algo.core import Algorithm1
from common.algo.hgcr import HGCRDDPG
from common.algo.replay import PrioritizedReplay
from common.tasks.starts import ROUND_SEED_STRIDE, TEST_SEED

log = logging.getLogger(__name__)


class Env(Protocol):
    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[np.ndarray, dict]: ...
    def step(self, action: dict) -> tuple[np.ndarray, float, bool, bool, dict]: ...


class Teacher(Protocol):
    """An expert that acts from any state of the training env (the NMPC demonstrator): in a teacher
    round it takes the episode over from the agent, so that D_demo gains demonstrations from the
    states the agent's own actions lead to, not only from the starts (docs/training.md, "Teacher
    rounds")."""

    r_ts: float
    """An episode the teacher finished is kept as a demonstration if its final reward reaches this
    (Algorithm 2's keep rule); below it, its steps are the agent's experience like any other."""
    max_actions: int
    """t_m of the env: the agent hands over after 1 … t_m − 1 of its own actions."""

    def begin(self) -> None:
        """A new episode starts (called right after the env's reset, before any action)."""

    def __call__(self, state: np.ndarray, t: int) -> dict | None:
        """The teacher's action at step ``t``, or None where it cannot act (a failed solve)."""


def handover_step(rng: np.random.Generator, t_max: int) -> int:
    """The step at which a teacher round hands over: after 1 … t_m − 1 of the policy's actions."""
    return int(rng.integers(1, max(t_max, 2)))


@dataclass
class Schedule:
    """The paper's schedule (Section IV.A): M_p = 20 pre-training rounds tested every 5, then epochs of
    20 rounds each followed by 10 test rounds; t_n updates per interaction."""

    pretrain_rounds: int = 20
    epochs: int = 30
    rounds_per_epoch: int = 20
    updates_per_step: int = 80
    test_episodes: int = 10
    pretrain_test_every: int = 5
    test_seed: int = TEST_SEED
    """Test episodes use seeds test_seed + j (the same start states in every test epoch)."""
    teacher_every: int = 0
    """Every this many interaction rounds (0: never), a teacher round: the agent acts for 1 … t_m − 1
    actions (drawn per round from the run's seed), then the `Teacher` finishes the episode. Not in the
    paper (docs/training.md, "Teacher rounds")."""

    @property
    def rounds(self) -> int:
        return self.pretrain_rounds + self.epochs * self.rounds_per_epoch


@dataclass
class TestResult:
    round: int
    """Training rounds completed before this test (0 = the initial policy)."""
    rewards: list[float]
    """Final (decisive) reward of each test episode."""
    returns: list[float]
    """Total reward of each test episode: what the paper records as R_j (Section IV.A)."""
    updates: int
    seconds: float
    bc_active: float = float("nan")
    """Share of demonstration samples on which the Q filter let BC act, over the updates since the
    previous test (how much the critic still rates the demonstrations above the actor)."""
    losses: dict[str, float] = field(default_factory=dict)
    """Mean losses and Q over the updates since the previous test (`UpdateStats.means`)."""

    @property
    def mean(self) -> float:
        """R^i,t_avg: the mean total reward of the test episodes."""
        return float(np.mean(self.returns))

    @property
    def final_mean(self) -> float:
        """The mean final (decisive) reward of the test episodes."""
        return float(np.mean(self.rewards))


@dataclass
class TrainLog:
    tests: list[TestResult] = field(default_factory=list)
    train_rewards: list[float] = field(default_factory=list)
    updates: int = 0
    grasp_refits: int = 0
    sim_errors: int = 0
    teacher_rounds: int = 0
    teacher_kept: int = 0
    """Teacher rounds whose episode reached the teacher's r_ts: their teacher steps went into D_demo."""
    teacher_steps: int = 0
    """Actions the teacher took (kept or not)."""
    teacher_failures: int = 0
    """Teacher rounds in which the teacher could not act (the agent finished the episode)."""
    seconds: dict[str, float] = field(default_factory=lambda: {"sim": 0.0, "updates": 0.0, "tests": 0.0})
    """Where the run's time went: the env's steps in training rounds, the updates, the tests, and with
    teacher rounds the teacher's solves (wall seconds of this process; a resumed run adds its parts)."""


def demo_steps(agent: HGCRDDPG, episodes: list[list[dict[str, Any]]]) -> list[tuple[str, Step]]:
    """Demonstration episodes (lists of {state, p_g, delta, p_p, reward, next_state, done}) as Steps."""
    out = []
    for i, ep in enumerate(episodes):
        for t, tr in enumerate(ep):
            b = agent.scale.to_unit(np.asarray(tr["delta"]), np.asarray(tr["p_p"]), np.asarray(tr["state"]),
                                    int(tr["p_g"]))
            out.append((f"demo-{i}", Step(np.asarray(tr["state"], np.float32), int(tr["p_g"]), b,
                                          float(tr["reward"]), np.asarray(tr["next_state"], np.float32),
                                          bool(tr["done"]) or t == len(ep) - 1, t, demo=True, grasp=True)))
    return out


def run_test(agent: HGCRDDPG, env: Env, schedule: Schedule, round_: int) -> TestResult:
    start = time.perf_counter()
    rewards, returns = [], []
    for j in range(schedule.test_episodes):
        state, _ = env.reset(seed=schedule.test_seed + j)
        done = truncated = False
        ret, r = 0.0, 0.0
        while not (done or truncated):
            state, r, done, truncated, _ = env.step(agent.act(state, explore=False))
            ret += r
        rewards.append(float(r))
        returns.append(ret)
    return TestResult(round_, rewards, returns, agent.updates, time.perf_counter() - start)


def snapshot(core: Algorithm1, out: TrainLog, round_: int) -> dict[str, Any]:
    """Everything a run needs to go on after training round ``round_`` as if it had not stopped: the
    core (agent, optimisers, buffers, open n-step windows, their random generators), the log so far and
    the process's global random generators (network initialisation and H's refits draw from them).
    The envs need nothing: every round and test episode starts from its own seed."""
    return {"round": round_, "core": core.state_dict(),
            "log": {"tests": [asdict(t) for t in out.tests], "train_rewards": list(out.train_rewards),
                    "updates": out.updates, "grasp_refits": out.grasp_refits, "sim_errors": out.sim_errors,
                    "teacher": [out.teacher_rounds, out.teacher_kept, out.teacher_steps, out.teacher_failures],
                    "seconds": dict(out.seconds)},
            "rng": {"torch": torch.get_rng_state(), "numpy": np.random.get_state(), "python": random.getstate()}}


def _restore(core: Algorithm1, state: dict[str, Any]) -> TrainLog:
    core.load_state_dict(state["core"])
    lg = state["log"]
    torch.set_rng_state(state["rng"]["torch"])
    np.random.set_state(state["rng"]["numpy"])
    random.setstate(state["rng"]["python"])
    out = TrainLog([TestResult(**t) for t in lg["tests"]], list(lg["train_rewards"]), int(lg["updates"]),
                   int(lg["grasp_refits"]), int(lg["sim_errors"]))
    out.teacher_rounds, out.teacher_kept, out.teacher_steps, out.teacher_failures = lg.get("teacher", [0, 0, 0, 0])
    out.seconds.update(lg.get("seconds", {}))  # (snapshots from before it was kept: from 0)
    return out


def train(agent: HGCRDDPG, env: Env, test_env: Env, demos: list[list[dict[str, Any]]], schedule: Schedule,
          seed: int = 0, buffer: PrioritizedReplay | None = None,
          on_round: Callable[[int, TrainLog], None] | None = None,
          on_test: Callable[[TestResult, TrainLog], None] | None = None,
          on_snapshot: Callable[[dict[str, Any]], None] | None = None,
          resume: dict[str, Any] | None = None, teacher: Teacher | None = None) -> TrainLog:
    """Run Algorithm 1. ``on_round`` is called after every training round, ``on_test`` after every
    test (checkpoints, progress bars), ``on_snapshot`` after every test with the `snapshot` that
    ``resume`` takes to go on from that test: the same run, update for update, as one that did not stop
    (the schedule may have more epochs than the stopped run's). ``teacher`` acts in the schedule's
    teacher rounds."""
    if not demos:
        raise ValueError("Algorithm 1 needs demonstrations: D_demo is empty")
    if schedule.teacher_every and teacher is None:
        raise ValueError(f"teacher_every {schedule.teacher_every} asks for teacher rounds, and no teacher was given")
    steps = demo_steps(agent, demos)
    core = Algorithm1(agent, t_n=schedule.updates_per_step, head_start=agent.updates, buffer=buffer,
                      min_demos=len(steps), seed=seed)
    if resume is None:
        core.add([episode for episode, _ in steps], [step for _, step in steps])  # line 1: D_demo into R and D_grasp
        core.maybe_ready()  # lines 2–4: the normaliser and H, fitted on D_demo
        out, first = TrainLog(), 1
    else:
        out, first = _restore(core, resume), int(resume["round"]) + 1

    def test(round_: int) -> None:
        result = run_test(agent, test_env, schedule, round_)
        out.seconds["tests"] += result.seconds
        if core.stats.updates:
            means = core.stats.means(agent.cfg.reward_scale)
            result.bc_active = means.pop("bc_active")
            result.losses = means
        core.stats.reset()
        out.tests.append(result)
        log.info("test after %d rounds: %.2f", round_, result.mean)
        if on_test:
            on_test(result, out)
        if on_snapshot:
            on_snapshot(snapshot(core, out, round_))

    if resume is None:
        test(0)

    def step_updates(pretrain: bool) -> None:
        while core.can_update():  # t_n updates for each agent step
            core.update(pretrain=pretrain)
            out.updates += 1

    for e in range(first, schedule.rounds + 1):
        pretrain = e <= schedule.pretrain_rounds
        state, _ = env.reset(seed=seed * ROUND_SEED_STRIDE + e)
        handover = None  # the step at which the teacher takes over (a teacher round)
        if teacher is not None and schedule.teacher_every and not pretrain \
                and (e - schedule.pretrain_rounds) % schedule.teacher_every == 0:
            handover = handover_step(np.random.default_rng([seed, e]), teacher.max_actions)
            teacher.begin()
            out.teacher_rounds += 1
        taught: list[Step] = []  # the teacher's steps, stored once the episode's end says how
        done = truncated = False
        t, r = 0, 0.0
        while not (done or truncated):
            action, by_teacher = None, False
            if handover is not None and t >= handover:
                tick = time.perf_counter()
                action = teacher(state, t)  # type: ignore[misc]  # (handover is set only with a teacher)
                out.seconds["teacher"] = out.seconds.get("teacher", 0.0) + time.perf_counter() - tick
                if action is None:  # it cannot act here: the agent finishes the episode
                    out.teacher_failures += 1
                    handover = None
                by_teacher = action is not None
            if action is None:
                action = agent.act(state, explore=True)
            tick = time.perf_counter()
            next_state, r, done, truncated, info = env.step(action)
            tock = time.perf_counter()
            out.seconds["sim"] += tock - tick
            out.sim_errors += bool(info.get("error"))
            b = agent.scale.to_unit(np.asarray(action["delta"]), np.asarray(action["p_p"]), state, int(action["p_g"]))
            step = Step(state, int(action["p_g"]), b, float(r), next_state, bool(done or truncated), t,
                        demo=False, grasp=bool(info.get("advanced", False)))
            if by_teacher:
                taught.append(step)
                out.teacher_steps += 1
            else:
                core.add([f"train-{e}"], [step])
                step_updates(pretrain)
            out.seconds["updates"] += time.perf_counter() - tock  # (with the add: the n-step window, D_grasp)
            agent.next_version()
            state, t = next_state, t + 1
        if taught:
            tock = time.perf_counter()
            keep = float(r) >= teacher.r_ts  # type: ignore[union-attr]
            out.teacher_kept += keep
            core.add([f"train-{e}"] * len(taught), [replace(st, demo=keep, grasp=keep or st.grasp) for st in taught])
            step_updates(pretrain)
            out.seconds["updates"] += time.perf_counter() - tock
        out.train_rewards.append(float(r))
        out.grasp_refits = core.n.grasp_refits
        if on_round:
            on_round(e, out)
        if pretrain and (e % schedule.pretrain_test_every == 0 or e == schedule.pretrain_rounds):
            test(e)  # and always at the end of pre-training: the policy the demonstrations alone give
        elif not pretrain and (e - schedule.pretrain_rounds) % schedule.rounds_per_epoch == 0:
            test(e)
    return out
