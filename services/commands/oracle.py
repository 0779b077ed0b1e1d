"""`hgcr sim oracle` and `hgcr sim person`: scripted demonstrations, optionally written as a dataset."""

from __future__ import annotations

import statistics
from pathlib import Path
from typing import Any

from pydantic import Field
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from common.settings import Settings
from common.sim.env import ClothEnv
from common.sim.oracle import PersonDemonstrator, oracle_action
from common.sim.rollout import run_episode
from common.tasks import Mode, TaskName
from services.output import console


class ScriptedSettings(Settings):
    """`hgcr sim oracle` / `hgcr sim person`: which scripted episodes, and the dataset they go to."""

    task: TaskName = "diagonal-fold"
    mode: Mode = "simple"
    episodes: int = Field(10, ge=1)
    seed: int = Field(0, description="Episode i starts from seed + i; the person's placement noise is seeded too.")
    out: Path | None = Field(None, description="Write the episodes as a demonstration dataset (MCAP).")
    run: str | None = Field(None, description="Run name in the dataset's keys (default: oracle or person).")
    overwrite: bool = Field(False, description="Replace a dataset already at --out (else refused).")


def _oracle_policy(env, state, t):
    return oracle_action(env, t)


def oracle(task: str, mode: str, episodes: int, seed: int, out: Path | None = None,
           run: str = "oracle", style: str = "oracle", overwrite: bool = False) -> dict[str, Any]:
    """Roll out the scripted policy (``style`` oracle, or person: `PersonDemonstrator`); optionally
    write the episodes as a demonstration dataset (one already at ``out`` is refused unless ``overwrite``)."""
    from common.mcaplog.dataset import DatasetWriter, check_new_dataset

    check_new_dataset(out, overwrite)
    if style not in ("oracle", "person"):
        raise ValueError(f"unknown demonstrator {style!r}; expected oracle or person")
    policy = _oracle_policy if style == "oracle" else PersonDemonstrator(seed)
    env = ClothEnv(task=task, mode=mode)
    writer = None
    if out is not None:
        writer = DatasetWriter(out, run=run, source="demo", worker=f"{style}-{seed}", metadata={
            "task": task, "mode": mode, "seed": str(seed), "episodes": str(episodes), "policy": style})
    grasps: dict[str, int] = {}
    rewards, steps, seconds, f_final, errors = [], [], [], [], 0
    try:
        with Progress(TextColumn(f"{style} {{task.description}}"), BarColumn(), MofNCompleteColumn(),
                      TimeElapsedColumn(), TextColumn("{task.fields[last]}"), console=console) as bar:
            job = bar.add_task(f"{task}/{mode}", total=episodes, last="")
            for ep in range(episodes):
                result = run_episode(env, policy, f"{style}-{seed}-{ep}", seed=seed + ep)
                first = f"p{result.transitions[0].p_g + 1}"
                grasps[first] = grasps.get(first, 0) + 1
                errors += bool(result.error)
                r = result.transitions[-1].reward
                rewards.append(r)
                steps.append(result.summary.steps)
                seconds += result.seconds
                f_final.append(result.summary.f_t)
                if writer is not None:
                    writer.add_episode(result.transitions, result.summary)
                bar.update(job, advance=1, last=f"reward {r:.1f}")
    finally:
        env.close()
        if writer is not None:
            writer.close()
    return {
        "task": task, "mode": mode, "episodes": episodes,
        "mean_reward": round(statistics.fmean(rewards), 3),
        "std_reward": round(statistics.pstdev(rewards), 3),
        "mean_steps": round(statistics.fmean(steps), 3),
        "seconds_per_action": round(statistics.fmean(seconds), 3),
        "mean_final_f": round(statistics.fmean(f_final), 4),
        "min_reward": round(min(rewards), 3),
        "sim_errors": errors,
        "first_grasps": dict(sorted(grasps.items())),
        "out": str(out) if out else None,
    }
