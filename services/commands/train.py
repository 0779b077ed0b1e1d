"""`hgcr train`: the single-process reference trainer (Algorithm 1 against the cloth env)."""

from __future__ import annotations

import json
import logging
import resource
import shutil
import time
from collections import OrderedDict
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
import torch
from pydantic import Field
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from common.algo.hgcr import HGCRDDPG, comparable
from common.algo.loop import Schedule, TestResult, TrainLog, train
from common.algo.metrics import smooth
from common.algo.networks import cpu_setup
from common.algo.settings import AlgoSettings
from common.algo.variants import AlgoCode
from common.mcaplog.dataset import check_engine, read_transitions
from common.nmpc.demo import DemoConfig, Teacher
from common.sim.engine import DEFAULT_ENGINE, Engine, SimConfig
from common.sim.env import ClothEnv, StateSource
from common.tasks import Mode, TaskName, task_spec
from common.tasks.starts import HELDOUT_EPISODES, check_training_seeds
from services.commands.evaluate import HELDOUT_DIRS, compare_heldout, heldout_line
from services.output import console, digest, file_digest, provenance
from services.plots import learning_panels


def load_demos(paths: Path | list[Path], task: str, episodes: int) -> list[list[dict[str, Any]]]:
    """The first ``episodes`` episodes of ``task`` in MCAP files of transitions: each file's in log
    order, the files in the order given (an episode is one file's: two files may reuse a name)."""
    paths = [Path(paths)] if isinstance(paths, (str, Path)) else [Path(p) for p in paths]
    if not paths:
        raise ValueError("no demonstration file given")
    for path in paths:
        if not path.is_file():
            raise FileNotFoundError(f"demonstration file {path} does not exist")
    by_episode: OrderedDict[tuple[int, str], list[dict[str, Any]]] = OrderedDict()
    for i, path in enumerate(paths):
        for _, tr in read_transitions(path):
            if tr.task != task:
                continue
            by_episode.setdefault((i, tr.episode), []).append(
                {"state": tr.state, "p_g": tr.p_g, "delta": tr.delta, "p_p": tr.p_p, "reward": tr.reward,
                 "next_state": tr.next_state, "done": tr.done, "step": tr.step})
    if len(by_episode) < episodes:
        where = f"{paths[0]} holds" if len(paths) == 1 else f"the {len(paths)} files hold"
        raise ValueError(f"{where} {len(by_episode)} episodes of {task}; "
                         f"--demo-episodes {episodes} asks for more")
    out = []
    for ep in list(by_episode.values())[:episodes]:
        out.append(sorted(ep, key=lambda tr: tr["step"]))
    return out


class TrainSettings(AlgoSettings):
    """`hgcr train`: the run's settings and (inherited) every hyperparameter of the algorithm
    (``--lambda-bc 500``, ``--htsk.refit guarded`` / ``HGCR_LAMBDA_BC``, ``HGCR_HTSK__REFIT`` / a
    ``--config`` file): the one model the command line is made from, as the learner's."""

    algo: AlgoCode = Field("1", description="Algorithm 1–8 or its name (1 = hgcr-ddpg, 8 = rainbow-ddpg).")
    task: TaskName = Field("diagonal-fold", description="The task.")
    mode: Mode = Field("simple", description="simple or challenging.")
    demos: list[Path] = Field(description="MCAP files of demonstration transitions (e.g. `hgcr sim oracle --out`); "
                              "repeat the flag to train on several, in the order given.")
    demo_episodes: int = Field(20, ge=1, description="Use the first K episodes of the files.")
    seed: int = 0
    epochs: int = Field(30, ge=0, description="Training epochs after pre-training.")
    pretrain_rounds: int = Field(20, ge=0, description="M_p: rounds with GABC, sampling D_demo only.")
    pretrain_test_every: int = Field(5, ge=1, description="A test after every this many pre-training rounds.")
    rounds_per_epoch: int = Field(20, ge=1)
    updates_per_step: int | None = Field(None, ge=1, description="t_n (default: the task's, 80 / 40 / 20).")
    test_episodes: int = Field(10, ge=1)
    teacher_every: int = Field(0, ge=0, description="Every K-th interaction round the NMPC demonstrator (the task's "
                               "settings) takes the episode over after 1 … t_m − 1 of the agent's actions; its steps "
                               "join D_demo when the episode reaches r_ts. 0: never (the paper). docs/training.md, "
                               "\"Teacher rounds\".")
    out: Path | None = Field(None, description="Output folder (checkpoints, curve.png, result.json); "
                             "default runs/train-TASK-MODE-aALGO-sSEED.")
    overwrite: bool = Field(False, description="Replace a run already in --out (else refused).")
    resume: bool = Field(False, description="Go on from the last test of the run in --out (its resume.pt), the "
                         "same as a run that did not stop; more --epochs extend a finished one. Starts a new run "
                         "where --out holds none.")
    state_source: StateSource = Field("mesh", description="s_t from the simulator's mesh (ground truth) or from "
                                      "the camera pipeline on the simulated camera's frames (docs/perception.md).")
    engine: Engine = Field(DEFAULT_ENGINE, description="The cloth's physics: pybullet, or mujoco (a cloth whose "
                           "layers collide, for flattening; docs/training.md).")
    heldout_episodes: int = Field(HELDOUT_EPISODES, ge=0, description="At the end, the end of pre-training's and "
                                  "the final policy act from this many held-out starts (seeds 3000000 + j, which "
                                  "no test and no tuning uses): the run's headline. 0: none.")
    keep_tests: bool = Field(False, description="Keep the policy of every test as tests/round-NNNN.pt (a checkpoint "
                             "`hgcr eval` reads), beside the last, the best and the end of pre-training's: to see "
                             "what a policy did at a test after the run.")
    eval_workers: int = Field(1, ge=1, description="Processes for the held-out evaluation (one per free core).")

    def output(self) -> Path:
        return self.out or Path("runs") / f"train-{self.task}-{self.mode}-a{self.algo}-s{self.seed}"


def plot_curve(tests: list[TestResult], path: Path, title: str, pretrain_rounds: int = 0,
               heldout: dict[str, Any] | None = None) -> None:
    """Test rewards, and below them the mean losses, Q and BC activity between tests; with
    ``heldout``, the held-out figures of the end of pre-training's and the final policy beside them."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    x = [t.round for t in tests]
    y = [t.mean for t in tests]
    fig, (ax, lax, qax) = plt.subplots(3, 1, figsize=(7, 8), dpi=120, sharex=True,
                                      gridspec_kw={"height_ratios": [2, 1, 1]})
    later = [t for t in tests if t.losses]
    learning_panels(lax, qax, [t.round for t in later], [t.losses | {"bc_active": t.bc_active} for t in later],
                    "training rounds")
    if pretrain_rounds:
        ax.axvspan(0, pretrain_rounds, color="tab:blue", alpha=0.08, label="pre-training (D_demo only)")
    episodes = len(tests[-1].returns) if tests else 0
    ax.plot(x, y, "o", color="tab:red", alpha=0.5, label=f"test reward: total ({episodes} episodes)")
    ax.plot(x, [t.final_mean for t in tests], "x", color="tab:gray", alpha=0.7, label="final reward")
    ax.plot(x, smooth(np.array(y), 3), "-", color="tab:red", label="smoothed (window 3)")
    for name, round_ in (("pretrained", pretrain_rounds), ("final", x[-1])):
        h = (heldout or {}).get(name)
        if h:
            ax.errorbar([round_], [h["mean"]], yerr=[1.96 * (h["sem"] or 0.0)], fmt="s", color="tab:green",
                        capsize=4, label=None if name == "final" else
                        f"held out ({h['episodes']} starts, 95 % interval)")
            ax.annotate(f"{h['mean']:.1f}, success {100 * h['success_rate']:.0f} %", (round_, h["mean"]),
                        textcoords="offset points", xytext=(-6, -14), ha="right", fontsize=8, color="tab:green")
    ax.axhline(80, color="grey", ls=":", lw=1)
    ax.set_ylabel("mean test reward")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(loc="lower right", fontsize=8, framealpha=0.6)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


log = logging.getLogger(__name__)

TESTS_DIR = "tests"
"""Where `--keep-tests` keeps each test's policy."""
RUN_FILES = ("result.json", "checkpoint.pt", "best.pt", "pretrained.pt", "resume.pt", "curve.png")
"""What a training run writes into its folder (result.json last, once it has finished): the last
test's checkpoint (the final policy), the best test's (the first of the highest mean test reward),
the end of pre-training's (the policy its demonstrations alone give, which the final one is measured
against on held-out starts); resume.pt, everything `--resume` needs to go on from the last test."""

SCHEDULE_MAY_GROW = ("epochs",)
"""What a resumed run may change: more epochs extend a run (a finished one too)."""


def _schedule(schedule: Schedule) -> dict[str, Any]:
    """The schedule as the run's identity and settings hash see it: without teacher rounds where
    there are none, so that a run without them is the same run as one from before they existed."""
    return {k: v for k, v in asdict(schedule).items() if not (k == "teacher_every" and v == 0)}


def _identity(**run: Any) -> dict[str, Any]:
    """What must be the same for a run to go on from another's resume.pt (as JSON-like values)."""
    return json.loads(json.dumps(run, default=str))


def _resume_state(out: Path, identity: dict[str, Any]) -> dict[str, Any] | None:
    """The resume.pt of the run in ``out`` if it is this run's; None if ``out`` holds no run. A run of
    other settings, or one without resume.pt (from before it existed), is a ValueError."""
    path = out / "resume.pt"
    if not path.is_file():
        earlier = [name for name in RUN_FILES if (out / name).exists()]
        if earlier:
            raise ValueError(f"{out} holds a training run without resume.pt ({', '.join(earlier)}): it cannot "
                             "go on; pass --overwrite to replace it, or choose another --out")
        return None
    state = torch.load(path, weights_only=False)
    theirs = dict(state.get("identity", {}))
    if isinstance(theirs.get("config"), dict):  # fields added since at their earlier behaviour are the same run
        theirs["config"] = comparable(theirs["config"])
    diff = [k for k in sorted(set(theirs) | set(identity)) if theirs.get(k) != identity.get(k)]
    if diff:
        shown = "; ".join(f"{k}: {theirs.get(k)!r} there, {identity.get(k)!r} now" for k in diff)
        raise ValueError(f"{out} holds a run with other settings ({shown}): --resume goes on with the same "
                         "ones (only --epochs may grow)")
    return state


def cpu_seconds() -> float:
    """CPU seconds this process and its finished children (held-out evaluation workers) have used: the
    cost of a run in core-seconds, which wall time is not where the run shared its cores or was paused."""
    own, children = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + children.ru_utime + children.ru_stime


def run(s: TrainSettings) -> dict[str, Any]:
    """Algorithm 1 for one cell; ``state_source`` "camera" trains and tests on the states the camera
    pipeline perceives (the real cell's), "mesh" on the simulator's ground truth; ``engine`` is the
    cloth's physics (`SimConfig.engine`), which demonstrations recorded on another engine are refused
    for. A run already in ``out`` is a ValueError unless ``overwrite``, which removes its files first
    so that the folder never mixes two runs, or ``resume``, which goes on from its last test (the same
    run, update for update, as one that did not stop; more epochs extend it). At the end the policy
    of the end of pre-training and the final one act from ``heldout_episodes`` held-out starts
    (`common.tasks.starts`; 0: none), the run's headline: result["heldout"]."""
    config = s.hgcr_config(s.task)
    algo, task, mode, seed, epochs, engine, state_source = s.algo, s.task, s.mode, s.seed, s.epochs, s.engine, s.state_source
    demo_episodes, heldout_episodes, out = s.demo_episodes, s.heldout_episodes, s.output()
    demo_paths = list(s.demos)
    spec = task_spec(task)
    demo_eps = load_demos(demo_paths, task, demo_episodes)
    for path in demo_paths:
        check_engine(path, engine, fix="pass --engine {engine}")
    schedule = Schedule(pretrain_rounds=s.pretrain_rounds, epochs=epochs, rounds_per_epoch=s.rounds_per_epoch,
                        updates_per_step=s.updates_per_step or spec.t_n, test_episodes=s.test_episodes,
                        pretrain_test_every=s.pretrain_test_every, teacher_every=s.teacher_every)
    check_training_seeds(seed, schedule.rounds)
    identity = _identity(algo=algo, task=task, mode=mode, seed=seed, demo_episodes=demo_episodes,
                         demos=[str(p) for p in demo_paths],
                         state_source=state_source, engine=engine, config=comparable(config.model_dump()),
                         schedule={k: v for k, v in _schedule(schedule).items() if k not in SCHEDULE_MAY_GROW})
    datasets = [{"path": str(p), "sha256": file_digest(p), "bytes": p.stat().st_size} for p in demo_paths]
    # every setting the figures depend on, by content: the same hash is the same experiment
    settings = {k: v for k, v in identity.items() if k != "demos"} | {
        "schedule": _schedule(schedule), "config": config.model_dump(), "heldout_episodes": heldout_episodes,
        "datasets": [d["sha256"] for d in datasets]}
    state = None
    if s.resume and not s.overwrite:
        state = _resume_state(out, identity)
        if state is not None and state["round"] >= schedule.rounds:
            if (out / "result.json").is_file():  # finished, with as many epochs or more
                return json.loads((out / "result.json").read_text())
            if state["round"] > schedule.rounds:
                raise ValueError(f"{out} has gone {state['round']} rounds, more than --epochs {epochs} has "
                                 f"({schedule.rounds}): pass more epochs")
            # exactly there (stopped after its last test, before writing its result): only the result is left
        (out / "result.json").unlink(missing_ok=True)  # its presence means finished, which it is not now
    else:
        earlier = [out / name for name in RUN_FILES if (out / name).exists()]
        if earlier and not s.overwrite:
            raise ValueError(f"{out} already holds a training run ({', '.join(p.name for p in earlier)}): "
                             "pass --resume to go on with it, --overwrite to replace it, or choose another --out")
        for path in earlier:
            path.unlink()
        for name in (*HELDOUT_DIRS, TESTS_DIR):
            shutil.rmtree(out / name, ignore_errors=True)
    cpu_setup()
    env, test_env = (ClothEnv(task, mode, state_source=state_source, sim=SimConfig.for_task(task, engine))
                     for _ in range(2))
    teacher = Teacher(env, DemoConfig.for_task(task)) if s.teacher_every else None
    agent = HGCRDDPG(algo, spec.state_dim, spec.endpoints, spec.action_scale(config.placement_frame), config, seed=seed)
    out.mkdir(parents=True, exist_ok=True)
    start, cpu_start = time.perf_counter(), cpu_seconds()
    wall_before = float(state.get("wall_s", 0.0)) if state else 0.0
    # (a snapshot from before CPU time was kept: the run's cost is unknown, not its resumed part's)
    cpu_before = state.get("cpu_s") if state else 0.0

    def cpu_so_far() -> float | None:
        return None if cpu_before is None else cpu_before + cpu_seconds() - cpu_start

    # where the run was started (a resumed run keeps its first part's; snapshots from before this: unknown)
    started = (state.get("provenance") or {"commit": "unknown", "clean": None, "machine": "unknown"}) if state \
        else provenance()
    bar = Progress(TextColumn(f"train {agent.variant.name} {task}/{mode}"), BarColumn(), MofNCompleteColumn(),
                   TimeElapsedColumn(), TextColumn("{task.fields[status]}"), console=console)

    def on_round(e: int, lg: TrainLog) -> None:
        rate = lg.updates / max(time.perf_counter() - start, 1e-9)
        last = lg.tests[-1].mean if lg.tests else float("nan")
        bar.update(job, completed=e, status=f"test {last:.1f} · train {lg.train_rewards[-1]:.1f} · "
                                          f"{rate:.0f} upd/s · D_grasp {len(agent.selector)}")

    def on_test(result: TestResult, lg: TrainLog) -> None:
        torch.save({"agent": agent.state_dict(), "task": task, "mode": mode, "engine": engine,
                    "state_source": state_source, "tests": [asdict(t) for t in lg.tests], "round": result.round},
                   out / "checkpoint.pt")
        if all(result.mean > t.mean for t in lg.tests[:-1]):
            shutil.copyfile(out / "checkpoint.pt", out / "best.pt")
        if result.round == schedule.pretrain_rounds:
            shutil.copyfile(out / "checkpoint.pt", out / "pretrained.pt")
        if s.keep_tests:
            (out / TESTS_DIR).mkdir(exist_ok=True)
            shutil.copyfile(out / "checkpoint.pt", out / TESTS_DIR / f"round-{result.round:04d}.pt")
        bar.console.log(f"test after {result.round:4d} rounds: {result.mean:7.2f}")

    def on_snapshot(snap: dict[str, Any]) -> None:
        tmp = out / "resume.pt.tmp"  # whole or not at all: a run stopped while writing keeps the last one
        torch.save(snap | {"identity": identity, "wall_s": wall_before + time.perf_counter() - start,
                           "cpu_s": cpu_so_far(),
                           "provenance": started}, tmp)
        tmp.replace(out / "resume.pt")

    if state is not None:
        log.info("resuming %s after round %d of %d", out, state["round"], schedule.rounds)
    with bar:
        job = bar.add_task("train", total=schedule.rounds, completed=state["round"] if state else 0, status="")
        try:
            lg = train(agent, env, test_env, demo_eps, schedule, seed=seed, on_round=on_round, on_test=on_test,
                       on_snapshot=on_snapshot, resume=state, teacher=teacher)
        finally:
            env.close()
            test_env.close()
    wall = wall_before + time.perf_counter() - start
    tick = time.perf_counter()
    heldout = (compare_heldout(out / "pretrained.pt", out / "checkpoint.pt", out, heldout_episodes, s.eval_workers,
                               same=epochs == 0) if heldout_episodes else {})
    heldout_s = time.perf_counter() - tick
    # training and held-out evaluation, on every core it used
    cpu = cpu_so_far()
    means = [t.mean for t in lg.tests]
    png = out / "curve.png"
    plot_curve(lg.tests, png, f"{agent.variant.name} · {task}/{mode} · {demo_episodes} demos · seed {seed}",
               schedule.pretrain_rounds, heldout)
    result = {
        "heldout": heldout,
        "algo": agent.variant.code, "algo_name": agent.variant.name, "task": task, "mode": mode, "seed": seed,
        "demo_episodes": demo_episodes, "epochs": epochs, "state_source": state_source, "engine": engine, "schedule": asdict(schedule),
        "demos": str(demo_paths[0]) if len(demo_paths) == 1 else [str(p) for p in demo_paths],  # one file: its path
        "test_rounds": [t.round for t in lg.tests],
        "test_rewards": [round(m, 3) for m in means],
        "test_rewards_all": [[round(r, 3) for r in t.returns] for t in lg.tests],
        "test_final_rewards": [round(t.final_mean, 3) for t in lg.tests],
        "test_final_rewards_all": [[round(r, 3) for r in t.rewards] for t in lg.tests],
        "bc_active": [None if np.isnan(t.bc_active) else round(t.bc_active, 3) for t in lg.tests],
        "R_avg": round(float(np.mean(means)), 3), "best": round(max(means), 3), "final": round(means[-1], 3),
        "updates": lg.updates, "grasp_refits": lg.grasp_refits, "sim_errors": lg.sim_errors,
        **({"teacher": {"rounds": lg.teacher_rounds, "kept": lg.teacher_kept, "steps": lg.teacher_steps,
                        "failures": lg.teacher_failures}} if s.teacher_every else {}),
        "seconds": {k: round(v, 1) for k, v in lg.seconds.items()} | {"heldout": round(heldout_s, 1)},
        "losses": [t.losses for t in lg.tests],
        "config": config.model_dump(), "settings_hash": digest(settings), "datasets": datasets,
        **started, "finished": provenance(), "wall_s": round(wall, 1), "cpu_s": None if cpu is None else round(cpu, 1),
        "checkpoint": str(out / "checkpoint.pt"), "pretrained_checkpoint": str(out / "pretrained.pt"),
        "best_checkpoint": str(out / "best.pt"), "best_round": lg.tests[int(np.argmax(means))].round, "curve_png": str(png),
    }
    if heldout.get("final"):
        console.print(heldout_line(heldout))
    tmp = out / "result.json.tmp"  # written last and whole: its presence means the run finished
    tmp.write_text(json.dumps(result, indent=1))
    tmp.replace(out / "result.json")
    return result
