"""`hgcr nmpc collect`: Algorithm 2 without the bus, the dataset table of the kept episodes.

With ``--out``, every finished episode is saved at once in a folder beside the dataset
(``<out>.parts/``: one small MCAP and one JSON per episode, the JSON written last), so a collection that
is stopped — a flattening episode takes minutes — resumes where it stopped when run again with the
same settings (``--episodes`` may grow); the folder is removed when the dataset is written (kept
when it holds episodes beyond ``--episodes``).
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import statistics
from collections import Counter
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import Field
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from common.bus import keys
from common.bus.messages import Episode, TransitionData, decode, transition_rows
from common.mcaplog.reader import LogReader
from common.nmpc.demo import R_TS, DemoEpisode, Demonstrator, run_demo_episode
from common.sim.engine import DEFAULT_ENGINE, SimConfig, engine_record
from common.sim.env import ClothEnv, StateSource
from services.nmpc_demo.settings import NMPCEpisodeSettings
from services.output import console

log = logging.getLogger(__name__)


def _stats(xs: list[float], digits: int = 4) -> dict[str, float | None]:
    if not xs:
        return {"median": None, "p90": None, "max": None}
    return {"median": round(float(np.median(xs)), digits), "p90": round(float(np.percentile(xs, 90)), digits),
            "max": round(float(max(xs)), digits)}


def parts_dir(out: Path) -> Path:
    """Where a collection into ``out`` keeps its finished episodes until the dataset is written."""
    return out.with_name(out.name + ".parts")


LATER_DEMO_FIELDS = {"grasp": "force", "stop": True, "delta_rule": "forces", "deficit_choices": 1, "placement": "forces"}
"""`DemoConfig` fields added after collections were stopped, at the value that behaves as before."""


def _open_parts(parts: Path, settings: dict[str, Any]) -> dict[int, DemoEpisode]:
    """The episodes a stopped collection with the same settings finished (index → episode); a folder
    of other settings is an error, not silently mixed in."""
    stamp = parts / "collect.json"
    if stamp.exists():
        saved = json.loads(stamp.read_text())
        if isinstance(saved.get("demo_config"), dict):  # a folder from before these fields: their old behaviour
            saved["demo_config"] = {**LATER_DEMO_FIELDS, **saved["demo_config"]}
        if saved != settings:
            diff = ", ".join(f"{k}: {saved.get(k)!r} → {settings.get(k)!r}" for k in sorted(set(saved) | set(settings))
                             if saved.get(k) != settings.get(k))
            raise ValueError(f"{parts} holds a stopped collection with other settings ({diff}); "
                             "rerun with those settings to resume it, or remove the folder")
    else:
        parts.mkdir(parents=True, exist_ok=True)
        stamp.write_text(json.dumps(settings, sort_keys=True))
    done: dict[int, DemoEpisode] = {}
    for record in sorted(parts.glob("ep-*.json")):
        ep = int(record.stem.split("-")[1])
        r = json.loads(record.read_text())
        transitions, summary = [], None
        if (parts / f"ep-{ep:06d}.mcap").exists():
            for m in LogReader(parts / f"ep-{ep:06d}.mcap"):
                if keys.family(m.key) == "transitions":
                    transitions += [tr.record() for tr in transition_rows(decode(m.payload, TransitionData))]
                elif keys.family(m.key) == "episodes":
                    summary = decode(m.payload, Episode).record()
        done[ep] = DemoEpisode(transitions, summary, r["solve_seconds"], r["iterations"], r["failure"],
                               float(r["final_reward"]), bool(r["kept"]))
    return done


def _save_part(parts: Path, ep: int, result: DemoEpisode, run: str, seed: int) -> None:
    from common.mcaplog.dataset import DatasetWriter

    if result.transitions or result.summary is not None:
        with DatasetWriter(parts / f"ep-{ep:06d}.mcap", run=run, source="demo", worker=f"nmpc-{seed}") as w:
            w.add_episode(result.transitions, result.summary)
    record = {"solve_seconds": result.solve_seconds, "iterations": result.iterations, "failure": result.failure,
              "final_reward": result.final_reward, "kept": result.kept}
    tmp = parts / f".ep-{ep:06d}.json.tmp"
    tmp.write_text(json.dumps(record))
    os.replace(tmp, parts / f"ep-{ep:06d}.json")  # the episode counts as done only once this exists


class CollectSettings(NMPCEpisodeSettings):
    """`hgcr nmpc collect`: how episodes are made (shared with `hgcr nmpc-demo`) and where they go."""

    episodes: int = Field(20, ge=1, description="Episodes to run.")
    out: Path | None = Field(None, description="Write the kept episodes as a demonstration dataset (MCAP); finished "
                             "episodes wait in OUT.parts/, so a stopped collection resumes.")
    seed: int = Field(0, description="Episode i starts from seed + i.")
    top: int | None = Field(None, ge=1, description="Keep only the best N kept episodes (the paper: 100).")
    state_source: StateSource = Field("mesh", description="Record s_t from the simulator's mesh or as the camera "
                                      "pipeline perceives it (the real cell's; the NMPC still reads the mesh).")
    run: str = Field("nmpc", description="Run name in the dataset's keys.")
    overwrite: bool = Field(False, description="Replace a dataset already at --out (else refused).")


def collect(s: CollectSettings) -> dict[str, Any]:
    """Run ``s.episodes`` NMPC episodes; write the kept ones (the best ``top`` of them) to ``out``.
    The episode settings override the task's `DemoConfig` (the settings docs/nmpc.md compares).
    ``state_source`` "camera" records s_t as the camera pipeline perceives it (the state a policy
    meets on the real cell) and maps the NMPC's forces to actions from those endpoints; the NMPC
    itself still reads the mesh. ``engine`` is the cloth's physics (`SimConfig.engine`), recorded in
    the dataset's metadata. A dataset already at ``out`` is refused unless ``overwrite``."""
    from common.mcaplog.dataset import DatasetWriter, check_new_dataset

    check_new_dataset(s.out, s.overwrite)
    task, episodes, out, seed, top, run, engine = s.task, s.episodes, s.out, s.seed, s.top, s.run, s.engine
    r_ts, state_source, max_steps, stop = s.r_ts, s.state_source, s.max_steps, s.stop
    cfg = s.demo_config()
    parts = parts_dir(out) if out is not None else None
    done: dict[int, DemoEpisode] = {}
    if parts is not None:
        on = ({"engine": engine} | engine_record(engine)) if engine != DEFAULT_ENGINE else {}
        done = _open_parts(parts, {"task": task, "seed": seed, "run": run, "state_source": state_source,
                                   "demo_config": asdict(cfg)} | on)
        resumed = sum(ep < episodes for ep in done)
        if resumed:
            log.info("resuming: %d of %d episodes already in %s", resumed, episodes, parts)
    kept: list[DemoEpisode] = []
    finals: list[float] = []
    failures: Counter[str] = Counter()
    solve_s: list[float] = []
    iterations: list[int] = []

    def count(result: DemoEpisode) -> str:
        solve_s.extend(result.solve_seconds)
        iterations.extend(result.iterations)
        if result.failure:
            failures[result.failure] += 1
            return result.failure
        finals.append(result.final_reward)
        if result.kept:
            kept.append(result)
        return f"reward {result.final_reward:.1f} in {len(result.transitions)} steps" + \
            ("" if result.kept else " (below r_ts)")

    env = ClothEnv(task, "simple", max_actions=max_steps if stop else None, state_source=state_source,
                   sim=SimConfig.for_task(task, engine))
    try:
        demo = Demonstrator(env, cfg)
        with Progress(TextColumn("nmpc {task.description}"), BarColumn(), MofNCompleteColumn(),
                      TimeElapsedColumn(), TextColumn("{task.fields[last]}"), console=console) as bar:
            job = bar.add_task(task, total=episodes, last="")
            for ep in range(episodes):
                if ep in done:
                    result = done[ep]
                else:
                    result = run_demo_episode(env, demo, f"nmpc-{seed}-{ep}", seed=seed + ep)
                    if parts is not None:
                        _save_part(parts, ep, result, run, seed)
                bar.update(job, advance=1, last=count(result))
    finally:
        env.close()
    kept.sort(key=lambda r: -r.final_reward)
    chosen = kept[:top] if top else kept
    if out is not None:
        writer = DatasetWriter(out, run=run, source="demo", worker=f"nmpc-{seed}", metadata={
            "task": task, "mode": "simple", "seed": str(seed), "episodes": str(episodes), "policy": "nmpc",
            "state_source": state_source, "horizon": str(cfg.nmpc.horizon), "demo_config": json.dumps(asdict(cfg)),
            "engine": engine} | engine_record(engine))
        with writer:
            for result in chosen:
                writer.add_episode(result.transitions, result.summary)
        if parts is not None:
            beyond = sum(ep >= episodes for ep in done)
            if beyond:  # a smaller --episodes than an earlier run: those episodes stay for a later one
                log.info("kept %s: it holds %d episodes beyond --episodes %d", parts, beyond, episodes)
            else:
                shutil.rmtree(parts)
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
        "resumed_episodes": sum(ep < episodes for ep in done),
    }
