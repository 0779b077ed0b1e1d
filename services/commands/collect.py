"""`hgcr nmpc collect`: Algorithm 2 without the bus, the dataset table of the kept episodes."""

from __future__ import annotations

import json
import logging
import statistics
from collections import Counter
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any

import numpy as np
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from common.nmpc.demo import R_TS, DemoConfig, DemoEpisode, Demonstrator, run_demo_episode
from common.nmpc.problem import naive_solve
from common.sim.env import ClothEnv
from services.output import console

log = logging.getLogger(__name__)


def _stats(xs: list[float], digits: int = 4) -> dict[str, float | None]:
    if not xs:
        return {"median": None, "p90": None, "max": None}
    return {"median": round(float(np.median(xs)), digits), "p90": round(float(np.percentile(xs, 90)), digits),
            "max": round(float(max(xs)), digits)}


def collect(task: str, episodes: int, out: Path | None, seed: int = 0, top: int | None = None,
            horizon: int | None = None, r_ts: float | None = None, max_steps: int = 15,
            run: str = "nmpc", flatten_target: str = "shape", held: str | None = None,
            overshoot: float | None = None, state_source: str = "mesh") -> dict[str, Any]:
    """Run ``episodes`` NMPC episodes; write the kept ones (the best ``top`` of them) to ``out``.
    ``held`` and ``overshoot`` override the task's `DemoConfig` (the settings docs/nmpc.md compares).
    ``state_source`` "camera" records s_t as the camera pipeline perceives it (the state a policy
    meets on the real cell) and maps the NMPC's forces to actions from those endpoints; the NMPC
    itself still reads the mesh."""
    from common.mcaplog.dataset import DatasetWriter

    base = DemoConfig.for_task(task)
    cfg = replace(base, nmpc=replace(base.nmpc, horizon=horizon or base.nmpc.horizon,
                                     flatten_target=flatten_target),
                  max_steps=max_steps, r_ts=r_ts, held=held or base.held,
                  overshoot=base.overshoot if overshoot is None else overshoot)
    env = ClothEnv(task, "simple", max_actions=max_steps, state_source=state_source)
    kept: list[DemoEpisode] = []
    finals: list[float] = []
    failures: Counter[str] = Counter()
    solve_s: list[float] = []
    iterations: list[int] = []
    try:
        demo = Demonstrator(env, cfg)
        with Progress(TextColumn("nmpc {task.description}"), BarColumn(), MofNCompleteColumn(),
                      TimeElapsedColumn(), TextColumn("{task.fields[last]}"), console=console) as bar:
            job = bar.add_task(task, total=episodes, last="")
            for ep in range(episodes):
                result = run_demo_episode(env, demo, f"nmpc-{seed}-{ep}", seed=seed + ep)
                solve_s += result.solve_seconds
                iterations += result.iterations
                if result.failure:
                    failures[result.failure] += 1
                    last = result.failure
                else:
                    finals.append(result.final_reward)
                    if result.kept:
                        kept.append(result)
                    last = f"reward {result.final_reward:.1f} in {len(result.transitions)} steps" + \
                        ("" if result.kept else " (below r_ts)")
                bar.update(job, advance=1, last=last)
    finally:
        env.close()
    kept.sort(key=lambda r: -r.final_reward)
    chosen = kept[:top] if top else kept
    if out is not None:
        writer = DatasetWriter(out, run=run, source="demo", worker=f"nmpc-{seed}", metadata={
            "task": task, "mode": "simple", "seed": str(seed), "episodes": str(episodes), "policy": "nmpc",
            "state_source": state_source, "horizon": str(cfg.nmpc.horizon), "demo_config": json.dumps(asdict(cfg))})
        try:
            for result in chosen:
                for tr in result.transitions:
                    writer.add(tr)
                writer.add(result.summary)
        finally:
            writer.close()
    rewards = [r.final_reward for r in chosen]
    steps = [len(r.transitions) for r in chosen]
    solve = _stats(solve_s)
    return {
        "task": task, "episodes": episodes, "kept": len(kept), "written": len(chosen),
        "keep_rate": round(len(kept) / episodes, 3),
        "r_ts": R_TS[task] if r_ts is None else r_ts,
        "mean_reward": round(statistics.fmean(rewards), 2) if rewards else None,
        "std_reward": round(statistics.pstdev(rewards), 2) if rewards else None,
        "mean_steps": round(statistics.fmean(steps), 2) if steps else None,
        "all_mean_reward": round(statistics.fmean(finals), 2) if finals else None,
        "failures": dict(failures),
        "solves": len(solve_s), "solve_s_median": solve["median"], "solve_s_p90": solve["p90"],
        "solve_s_max": solve["max"], "ipopt_iterations_median": float(np.median(iterations)) if iterations else None,
        "horizon": cfg.nmpc.horizon, "state_source": state_source, "out": str(out) if out else None,
    }
