"""`hgcr probe`: can a demonstration dataset be learned? Pre-training alone, measured on the data.

Fits H and runs Algorithm 1's pre-training (GABC on D_demo) on all but the last ``holdout``
episodes, without the simulator, and reports after each block of updates how well the policy
reproduces the demonstrations, per step index, on the episodes it trained on and on the held-out
ones: H's grasp accuracy, μ's placement error ‖p_p − p_p,demo‖ and offset error ‖δ − δ_demo‖ (cm),
the share of demonstration samples the Q filter let BC act on, and how much the critic's Q_1 of the
demonstrated (s, a) and μ's output vary over them (``q_spread``, ``mu_spread``): a 50-layer ReLU stack
can come to give nearly the same output for every input, and then it says so. A policy that cannot reproduce
held-out demonstrations will not fold in the env either (docs/training.md).
"""

from __future__ import annotations

import logging
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
from pydantic import Field
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from common.algo.core import Algorithm1
from common.algo.hgcr import HGCRDDPG, HGCRConfig
from common.algo.loop import demo_steps
from common.algo.networks import cpu_setup
from common.algo.settings import AlgoSettings
from common.algo.variants import AlgoCode
from common.tasks import TaskName, task_spec
from services.output import console

log = logging.getLogger(__name__)


class ProbeSettings(AlgoSettings):
    """`hgcr probe`: the dataset and the measurement, and (inherited) every hyperparameter, as `hgcr train`'s."""

    demos: list[Path] = Field(description="MCAP files of demonstration transitions, read in turn (repeat the "
                              "flag); --holdout keeps the last of the K episodes read.")
    task: TaskName = "diagonal-fold"
    demo_episodes: int = Field(20, ge=2, description="Use the first K episodes of the files.")
    holdout: int = Field(4, ge=0, description="Keep the last N of them out of training, to measure on.")
    updates: int = Field(3200, ge=1, description="Pre-training updates (the axis fold's 20 rounds: 3,200).")
    reports: int = Field(4, ge=1, description="Measurements along the way.")
    algo: AlgoCode = Field("1", description="Algorithm 1–8 or its name.")
    seed: int = 0


FLAT_SPREAD = 1e-3
"""Below this spread over the demonstrations (reward units for Q_1, unit action for μ), a network's
output counts as no longer depending on its input."""


def _errors(agent: HGCRDDPG, steps) -> dict[str, Any]:
    s = np.stack([st.state for _, st in steps])
    g = np.array([st.p_g for _, st in steps])
    b = np.stack([st.b for _, st in steps])
    t = np.array([st.t for _, st in steps])
    s_norm = agent.norm(s)
    with torch.no_grad():
        b_pi = agent.policy(s_norm, torch.as_tensor(g)).numpy()
    d_pi, p_pi = agent.scale.from_unit(b_pi, s, g)  # both in the base frame, whichever μ learns in
    d, p = agent.scale.from_unit(b, s, g)
    e_p = 100 * np.linalg.norm(p_pi - p, axis=1)
    e_d = 100 * np.linalg.norm(d_pi - d, axis=1)
    acc = agent.select_grasp(s) == g
    with torch.no_grad():  # Q_1 of the demonstrated (s, a), in reward units
        q = agent.critic(agent.critic_in(s_norm, torch.as_tensor(g), torch.as_tensor(b)))[0, :, 0]
    q = q.numpy() / agent.cfg.reward_scale
    return {"grasp_accuracy": round(float(acc.mean()), 3),
            "p_p_error_cm": {int(k): round(float(e_p[t == k].mean()), 2) for k in np.unique(t)},
            "delta_error_cm": round(float(e_d.mean()), 2),
            "q_spread": float(f"{q.std():.3g}"), "mu_spread": float(f"{b_pi.std(axis=0).mean():.3g}")}


def probe(task: str, episodes: list[list[dict[str, Any]]], algo: str, updates: int, holdout: int, reports: int,
          config: HGCRConfig, seed: int = 0) -> dict[str, Any]:
    cpu_setup()
    if holdout >= len(episodes):
        raise ValueError(f"--holdout {holdout} leaves no episode to train on (the file holds {len(episodes)})")
    spec = task_spec(task)
    agent = HGCRDDPG(algo, spec.state_dim, spec.endpoints, spec.action_scale(config.placement_frame), config, seed=seed)
    train_eps, held_eps = episodes[: len(episodes) - holdout], episodes[len(episodes) - holdout:]
    steps, held = demo_steps(agent, train_eps), demo_steps(agent, held_eps)
    core = Algorithm1(agent, t_n=0, head_start=updates, min_demos=len(steps), seed=seed)
    core.add([stream for stream, _ in steps], [st for _, st in steps])
    core.maybe_ready()
    rows: list[dict[str, Any]] = []
    every = max(updates // max(reports, 1), 1)
    start = time.perf_counter()
    with Progress(TextColumn(f"probe {task}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                  console=console) as bar:
        job = bar.add_task("updates", total=updates)
        for i in range(1, updates + 1):
            core.update(pretrain=True)
            bar.advance(job)
            if i % every == 0 or i == updates:
                means = core.stats.means(config.reward_scale)
                core.stats.reset()
                row: dict[str, Any] = {"updates": i, "bc_active": round(means["bc_active"], 3), "loss_bc": round(means["loss_bc"], 4),
                       "train": _errors(agent, steps)}
                if held:
                    row["held_out"] = _errors(agent, held)
                rows.append(row)
                bar.console.log(f"{i} updates: train {row['train']['p_p_error_cm']}"
                                + (f" · held-out {row['held_out']['p_p_error_cm']}" if held else "")
                                + f" · BC active {row['bc_active']:.2f}")
                for net, spread in (("critic", row["train"]["q_spread"]), ("actor", row["train"]["mu_spread"])):
                    if spread < FLAT_SPREAD and len(steps) > 1:
                        log.warning("after %d updates the %s's output hardly depends on its input (spread %.3g "
                                    "over the demonstrations): a deep narrow ReLU stack can lose its input "
                                    "(docs/training.md)",
                                    i, net, spread)
    return {"task": task, "algo": agent.variant.code, "episodes": len(train_eps), "held_out": len(held_eps),
            "transitions": len(steps), "updates": updates, "seconds": round(time.perf_counter() - start, 1),
            "reports": rows}
