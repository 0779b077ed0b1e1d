"""`hgcr eval`: a trained policy on start states its training never tested on.

`hgcr train` tests on the same ten starts after every block and keeps the best test's checkpoint
(``best.pt``). That best is a maximum over many tests of one small set, so it overstates the policy;
on flattening, test rewards move by 20–40 from one epoch to the next on the same starts. This command
acts with a checkpoint's greedy policy (as a test does) from other starts, as many as asked, and
reports the mean total reward with its standard error: the figure to expect from the policy.
"""

from __future__ import annotations

import importlib.util
import json
import logging
import multiprocessing as mp
import statistics
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
from pydantic import Field
from pydantic_settings import CliPositionalArg
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from common.algo.metrics import outcomes
from common.algo.networks import cpu_setup
from common.algo.policy import Policy
from common.policy_holder import load_policy
from common.settings import Settings
from common.sim.engine import Engine, SimConfig
from common.sim.env import ClothEnv, StateSource
from common.sim.rollout import start_outcome
from common.tasks import Mode, TaskName
from common.tasks.starts import HELDOUT_EPISODES, HELDOUT_SEED, SPLITS, VALIDATION_SEED, split_of
from services.output import console, provenance

log = logging.getLogger(__name__)

EVAL_SEED = VALIDATION_SEED
"""The first start of `hgcr eval` by default: the validation starts (`common.tasks.starts`), for
comparing settings and checkpoints; the held-out starts (``--split heldout``) are for final figures."""

RECORDED = ("mode", "engine", "state_source")
"""What a checkpoint records about the env it was trained in (checkpoints older than this record only
the task and, from `hgcr train`, the mode)."""


def recorded_env(checkpoint: Path) -> dict[str, str]:
    """The env settings a checkpoint names (a subset of `RECORDED`); read after `load_policy`
    has checked that the file is one."""
    d = torch.load(checkpoint, weights_only=False, map_location="cpu")
    found = {k: str(d[k]) for k in RECORDED if isinstance(d, dict) and d.get(k) is not None}
    run = checkpoint.parent / "result.json"  # an older checkpoint: its run's result names the rest
    if len(found) < len(RECORDED) and run.is_file():
        try:
            result = json.loads(run.read_text())
        except ValueError:
            result = {}
        found = {k: str(result[k]) for k in RECORDED if result.get(k) is not None} | found
    return found


class EvalSettings(Settings):
    """`hgcr eval CHECKPOINT`: which starts, which env, where the figures go."""

    checkpoint: CliPositionalArg[Path] = Field(description="A checkpoint of `hgcr train` (checkpoint.pt, best.pt) "
                                               "or of the learner (learner.pt).")
    episodes: int = Field(50, ge=1, description="Starts to act from.")
    split: Literal["validation", "heldout", "test"] = Field(
        "validation", description="Which starts: validation (seeds 2000000 + j, to compare settings and "
        "checkpoints), heldout (3000000 + j, for final figures only: the ones `hgcr train` reports) or test "
        "(1000000 + j, `hgcr train`'s test starts).")
    seed: int | None = Field(None, description="The first start's seed, instead of --split's.")
    mode: Mode | None = Field(None, description="Default: the checkpoint's.")
    engine: Engine | None = Field(None, description="Default: the checkpoint's.")
    state_source: StateSource | None = Field(None, description="Default: the checkpoint's.")
    task: TaskName | None = Field(None, description="Only for checkpoints that do not name their task.")
    out: Path | None = Field(None, description="Write eval.json and eval.png (each start's total reward) here.")
    workers: int = Field(1, ge=1, description="Processes to spread the starts over (one per free core); each "
                         "start's result does not depend on it.")

    def first_seed(self) -> int:
        return SPLITS[self.split] if self.seed is None else self.seed


def evaluate(checkpoint: Path, episodes: int = 50, seed: int = EVAL_SEED, mode: str | None = None,
             engine: str | None = None, state_source: str | None = None, task: str | None = None,
             out: Path | None = None, workers: int = 1) -> dict[str, Any]:
    """Roll out ``checkpoint``'s greedy policy from starts ``seed`` … ``seed + episodes − 1``. The env
    is the one the checkpoint records unless ``mode``/``engine``/``state_source`` name another (a
    policy may be measured on another engine on purpose; it is logged). With ``out``, writes
    ``eval.json`` and ``eval.png`` there. ``workers`` > 1 spreads the starts over that many processes,
    each with its own env; every start's result is the same as in one process."""
    policy = load_policy(checkpoint, task)
    recorded = recorded_env(checkpoint)
    given = {"mode": mode, "engine": engine, "state_source": state_source}
    for k, v in given.items():
        if v is not None and recorded.get(k, v) != v:
            log.warning("%s was trained with %s %s; evaluating it with %s %s", checkpoint, k, recorded[k], k, v)
    env_s = {"mode": "simple", "engine": "pybullet", "state_source": "mesh"} | recorded | {
        k: v for k, v in given.items() if v is not None}
    if env_s["engine"] == "mujoco" and importlib.util.find_spec("mujoco") is None:
        raise ValueError(f"{checkpoint} acts on the mujoco cloth, which needs the mujoco package: "
                         "pip install 'mujoco>=4.0'")
    runs = [seed + j for j in range(episodes)]
    by_seed: dict[int, tuple[float, float, float, int, float]] = {}
    workers = max(1, min(workers, episodes))
    with Progress(TextColumn(f"eval {policy.variant.name} {policy.task}/{env_s['mode']}"), BarColumn(),
                  MofNCompleteColumn(), TimeElapsedColumn(), TextColumn("{task.fields[status]}"),
                  console=console) as bar:
        job = bar.add_task("eval", total=episodes, status="")

        def done(s: int, r: tuple[float, float, float, int, float]) -> None:
            by_seed[s] = r
            bar.update(job, advance=1, status=f"mean {statistics.fmean(x[0] for x in by_seed.values()):.1f}")

        if workers == 1:
            _open(checkpoint, policy.task, env_s, policy)
            try:
                for s in runs:
                    done(s, _one(s))
            finally:
                _close()
        else:
            ctx = mp.get_context("spawn")  # torch, PyBullet and MuJoCo are not fork-safe
            with ProcessPoolExecutor(workers, mp_context=ctx, initializer=_open,
                                     initargs=(checkpoint, policy.task, env_s)) as pool:
                futures = {pool.submit(_one, s): s for s in runs}
                for f in as_completed(futures):
                    done(futures[f], f.result())
    returns, finals, f_t, steps, completion = (list(x) for x in zip(*(by_seed[s] for s in runs)))
    result: dict[str, Any] = {
        "checkpoint": str(checkpoint), "algo": policy.variant.code, "algo_name": policy.variant.name,
        "task": policy.task, **env_s, "seed": seed, "split": split_of(seed),
        **outcomes(returns, finals, completion, steps), "f_t_mean": round(statistics.fmean(f_t), 4),
        "returns": [round(x, 3) for x in returns], "final_rewards": [round(x, 3) for x in finals],
        "completion": [round(x, 4) for x in completion], "f_t": [round(x, 4) for x in f_t], "steps": steps,
        **provenance(),
    }
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        plot_eval(result, out / "eval.png")
        result["png"] = str(out / "eval.png")
        (out / "eval.json").write_text(json.dumps(result, indent=1))
    return result


HELDOUT_DIRS = ("heldout-pretrained", "heldout-final", "heldout-validated")
"""Where `compare_heldout` writes each policy's eval.json and eval.png, inside a run's folder."""

OUTCOME_KEYS = ("episodes", "mean", "std", "sem", "final_mean", "completion_mean", "success_rate", "success_sem",
                "completion_ge_0.6", "completion_ge_0.8", "steps_mean")
"""The figures of an evaluation a run's result keeps (`common.algo.metrics.outcomes`)."""


def compare_heldout(pretrained: Path, final: Path, out: Path, episodes: int = HELDOUT_EPISODES, workers: int = 1,
                    same: bool = False, validated: Path | None = None) -> dict[str, Any]:
    """The end of pre-training's policy and the final one from the same held-out starts: what a run
    (`hgcr train`, `hgcr up`, a grid cell) is judged by, since a best test is a maximum over many tests
    of the ten test starts. ``gain`` is final − pre-trained, in mean total reward and in success
    rate. ``same``: no interaction happened, so the final policy is the pre-trained one (evaluated
    once). ``validated``: also the policy a run chose by its validation starts (the validator's
    ``validated.pt``), with ``validated_gain`` against the pre-trained one; the final policy stays
    the headline. A checkpoint that does not exist is left out (a run without pre-training has none)."""
    found: dict[str, Any] = {"seed": HELDOUT_SEED, "episodes": episodes}
    for name, ckpt in (("pretrained", pretrained), ("final", final), ("validated", validated)):
        if name == "final" and same and "pretrained" in found:
            found["final"] = found["pretrained"]
            continue
        if ckpt is None or not ckpt.is_file():
            continue
        r = evaluate(ckpt, episodes, HELDOUT_SEED, out=out / f"heldout-{name}", workers=workers)
        found[name] = {k: r[k] for k in OUTCOME_KEYS}
        if name == "validated":
            chosen = torch.load(ckpt, weights_only=False, map_location="cpu").get("evaluation") or {}
            found[name] |= {"version": chosen.get("policy_version"), "updates": chosen.get("updates"),
                            "chosen_by": {k: chosen.get(k) for k in ("split", "seed", "episodes", "mean", "success_rate")}}
    for name, key in (("final", "gain"), ("validated", "validated_gain")):
        if "pretrained" in found and name in found:
            f, p = found[name], found["pretrained"]
            found[key] = {"mean": round(f["mean"] - p["mean"], 3),
                          "success_rate": round(f["success_rate"] - p["success_rate"], 4)}
    return found


def heldout_line(heldout: dict[str, Any]) -> str:
    """The headline of a run in one line."""
    h, p, v = heldout["final"], heldout.get("pretrained"), heldout.get("validated")
    line = (f"held out ({h['episodes']} starts from {heldout['seed']}): final policy {h['mean']:.1f} ± "
            f"{h['sem'] or 0:.1f}, success {100 * h['success_rate']:.0f} %")
    if p:
        line += f"; end of pre-training {p['mean']:.1f} ± {p['sem'] or 0:.1f}, success {100 * p['success_rate']:.0f} %"
    if v:
        line += (f"; chosen by validation (v{v.get('version')}, {v.get('updates')} updates) {v['mean']:.1f} ± "
                 f"{v['sem'] or 0:.1f}, success {100 * v['success_rate']:.0f} %")
    return line


_worker: dict[str, Any] = {}
"""A process's policy and env while it evaluates (one of each per process)."""


def _open(checkpoint: Path, task: str, env_s: dict[str, str], policy: Policy | None = None) -> None:
    """Load the policy (unless given) and make the env a process acts in."""
    cpu_setup()
    _worker["policy"] = policy if policy is not None else load_policy(checkpoint, task)
    _worker["env"] = ClothEnv(task, env_s["mode"], state_source=env_s["state_source"],
                              sim=SimConfig.for_task(task, env_s["engine"]))


def _close() -> None:
    env = _worker.pop("env", None)
    if env is not None:
        env.close()
    _worker.pop("policy", None)


def _one(seed: int) -> tuple[float, float, float, int, float]:
    """One start's total reward, final reward, f_t, number of actions and final task completion."""
    policy = _worker["policy"]
    return start_outcome(_worker["env"], lambda s: policy.act(s, explore=False), seed, policy.version)


def plot_eval(result: dict[str, Any], path: Path) -> None:
    """Each start's total reward, sorted, with the mean and its 95 % interval."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    y = np.sort(np.asarray(result["returns"]))
    fig, ax = plt.subplots(figsize=(7, 4), dpi=120)
    ax.plot(np.arange(1, len(y) + 1), y, "o", color="tab:red", alpha=0.6, label="one start's total reward")
    m = result["mean"]
    ax.axhline(m, color="tab:red", lw=1.5, label=f"mean {m:.1f}")
    if result["sem"] is not None:
        ax.axhspan(m - 1.96 * result["sem"], m + 1.96 * result["sem"], color="tab:red", alpha=0.12,
                   label=f"95 % interval ± {1.96 * result['sem']:.1f}")
    ax.set_xlabel("starts, sorted by total reward")
    ax.set_ylabel("total reward")
    ax.set_title(f"{result['algo_name']} · {result['task']}/{result['mode']} · {result['engine']} · "
                 f"{result['episodes']} {result['split'] or ''} starts from seed {result['seed']} · "
                 f"success {100 * result['success_rate']:.0f} %", fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(loc="lower right")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
