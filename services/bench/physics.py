"""`hgcr bench sim`: simulator speed, per physics step and per grasp-and-place action."""

from __future__ import annotations

from typing import Any

from common.sim.env import ClothEnv
from common.sim.oracle import oracle_action
from common.sim.rollout import run_episode


def _oracle_policy(env, state, t):
    return oracle_action(env, t)


def bench(actions: int = 10, task: str = "diagonal-fold", seed: int = 0) -> dict[str, Any]:
    """Wall time per physics step and per grasp-and-place action over whole oracle episodes
    (at least ``actions`` actions)."""
    env = ClothEnv(task=task, mode="simple")
    seconds: list[float] = []
    steps = 0
    try:
        while len(seconds) < actions:
            result = run_episode(env, _oracle_policy, f"bench-{len(seconds)}", seed=seed + len(seconds))
            seconds += result.seconds
            steps += result.sim_steps
    finally:
        env.close()
    wall = sum(seconds)
    return {"ms_per_step": round(1000 * wall / max(steps, 1), 4),
            "seconds_per_action": round(wall / len(seconds), 4),
            "nodes": env.world.config.n ** 2, "actions": len(seconds), "task": task,
            "steps_per_action": round(steps / len(seconds), 1)}
