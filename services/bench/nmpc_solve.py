"""`hgcr bench nmpc`: the production NMPC formulation against a straightforward Opti/MX one."""

from __future__ import annotations

import statistics
from dataclasses import replace
from typing import Any

import numpy as np

from common.nmpc.demo import DemoConfig, Demonstrator
from common.nmpc.problem import Solution, as_flatten_target, naive_solve
from common.sim.env import ClothEnv
from services.output import console


def bench(task: str = "diagonal-fold", starts: int = 6, horizon: int | None = None, seed: int = 0,
          flatten_target: str | None = None) -> dict[str, Any]:
    """Production NMPC vs the straightforward Opti/MX formulation, same horizon and start states.

    Start states are the first ``starts`` cloth states the production controller meets in NMPC
    episodes from seeds ``seed``, ``seed + 1``, … (flat, folded part-way, done), so that they are the
    states the closed loop solves from."""
    base = DemoConfig.for_task(task)
    cfg = replace(base, nmpc=replace(base.nmpc, horizon=horizon or base.nmpc.horizon,
                                     flatten_target=as_flatten_target(flatten_target) if flatten_target else base.nmpc.flatten_target))
    env = ClothEnv(task, "simple", max_actions=cfg.max_steps)
    try:
        demo = Demonstrator(env, cfg)
        states: list[np.ndarray] = []
        prod: list[Solution] = []
        weights: list[np.ndarray] = []
        with console.status(f"production NMPC on {starts} start states…"):
            episode = 0
            while len(prod) < starts:
                state, _ = env.reset(seed=seed + episode)
                demo.reset()
                for t in range(cfg.max_steps):
                    x_t = demo.particles()
                    action = demo(env, state, t)
                    assert demo.last is not None  # every call that returns sets it
                    states.append(x_t)
                    weights.append(demo.last.rho)
                    prod.append(demo.last.solution)
                    if action is None or len(prod) == starts:  # the NMPC is done with this episode
                        break
                    state, _, done, truncated, _ = env.step(action)
                    if done or truncated:
                        break
                episode += 1
        naive = []
        for i, (x_t, rho) in enumerate(zip(states, weights)):
            with console.status(f"naive Opti/MX formulation, start {i + 1}/{starts}…"):
                naive.append(naive_solve(demo.model, task, env.workspace, x_t, cfg.nmpc, demo.nmpc.side, rho))
    finally:
        env.close()
    p_s, n_s = [s.seconds for s in prod], [s.seconds for s in naive]
    return {
        "task": task, "horizon": cfg.nmpc.horizon, "starts": len(prod),
        **({"flatten_target": cfg.nmpc.flatten_target} if task == "flatten" else {}),
        "solve_s_median": round(statistics.median(p_s), 4), "solve_s_p90": round(float(np.percentile(p_s, 90)), 4),
        "naive_solve_s_median": round(statistics.median(n_s), 4),
        "speedup": round(statistics.median(n_s) / statistics.median(p_s), 2),
        "iterations": [s.iterations for s in prod], "naive_iterations": [s.iterations for s in naive],
        "cost": [round(s.cost, 5) for s in prod], "naive_cost": [round(s.cost, 5) for s in naive],
        "naive_status": [s.status for s in naive],
    }

