"""`hgcr experiment run / report` on a tiny grid: the same code path as the paper-scale grid, stopped
mid-way with Ctrl-C and resumed, then a report rebuilt from the folder alone."""

from __future__ import annotations

import json
import signal
import subprocess
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
import yaml
from conftest import PYTHON, REPO

from common.algo import metrics
from services.experiment.grid import Grid
from services.experiment.runner import prepare

TINY = {
    "name": "tiny",
    "protocol": {"pretrain_rounds": 1, "pretrain_test_every": 1, "epochs": 1, "rounds_per_epoch": 1,
                 "test_episodes": 1, "updates_per_step": {"diagonal-fold": 2}, "set": {"depth": 2, "width": 8},
                 "heldout_episodes": 1},
    "demos": {"seed": 100},
    "blocks": [{"algos": [1, 8], "tasks": ["diagonal-fold"], "sources": ["oracle"], "demo_episodes": [2],
                "seeds": [0]}],
    "workers": 1,
}


def hgcr(*args, timeout=600):
    return subprocess.run([PYTHON, "-m", "services.cli", *args], cwd=REPO, capture_output=True, text=True,
                          timeout=timeout)


@pytest.mark.slow
def test_tiny_grid_stops_resumes_and_reports(tmp_path):
    grid, out = tmp_path / "grid.yaml", tmp_path / "results"
    grid.write_text(yaml.safe_dump(TINY))
    cells = out / "cells"
    # first run: stopped with Ctrl-C once the first cell has finished
    proc = subprocess.Popen([PYTHON, "-m", "services.cli", "experiment", "run", str(grid), "--out", str(out), "--json"],
                            cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 300
    while not list(cells.glob("*/result.json")) and time.monotonic() < deadline and proc.poll() is None:
        time.sleep(0.2)
    proc.send_signal(signal.SIGINT)
    stdout, stderr = proc.communicate(timeout=120)
    first = json.loads(stdout.strip().splitlines()[-1])
    assert first["stopped"] and first["cells"] == 2 and first["finished"] == 1, stderr
    done = {p.parent.name: p.stat().st_mtime_ns for p in cells.glob("*/result.json")}
    assert len(done) == first["finished"]
    assert (out / "demos" / "diagonal-fold-oracle.mcap").is_file()
    # resumed by two runners at once into the same folder: the finished cell is kept, and the other
    # one runs once (each job is claimed), by whichever runner claimed it
    procs = [subprocess.Popen([PYTHON, "-m", "services.cli", "experiment", "run", str(grid), "--out", str(out),
                               "--workers", "1", "--json"], cwd=REPO, stdout=subprocess.PIPE,
                              stderr=subprocess.STDOUT, text=True) for _ in range(2)]
    outputs = [p.communicate(timeout=600)[0] for p in procs]
    assert [p.returncode for p in procs] == [0, 0], outputs
    for text in outputs:
        second = json.loads(text.strip().splitlines()[-1])
        assert second["finished_before"] == first["finished"] and second["remaining"] == 0 and not second["failed"]
    (rest,) = {c.name for c in cells.iterdir()} - set(done)
    assert sum(f"{rest}: best" in text for text in outputs) == 1, outputs
    assert {n: (cells / n / "result.json").stat().st_mtime_ns for n in done} == done
    assert not list((out / "claims").iterdir())
    for d in cells.iterdir():
        assert "train" in (d / "command.txt").read_text()
    # the report, from the folder alone, agrees with the cells' own rewards
    rep = hgcr("experiment", "report", str(out), "--json")
    assert rep.returncode == 0, rep.stderr
    figures = json.loads(rep.stdout.strip().splitlines()[-1])
    exp = "diagonal-fold/simple/oracle-2"
    rewards = {a: np.stack([json.loads((cells / f"diagonal-fold-simple-oracle2-a{a}-s{s}" / "result.json").read_text())
                            ["test_rewards_all"] for s in seeds]) for a, seeds in ((1, (0,)), (8, (0,)))}
    for a, r in rewards.items():
        assert figures["experiments"][exp][str(a)]["R_avg"] == pytest.approx(metrics.summary(r)["R_avg"], abs=1e-3)
        assert figures["experiments"][exp][str(a)]["seeds"] == r.shape[0]
        assert figures["experiments"][exp][str(a)]["best"] == pytest.approx(
            [json.loads((cells / f"diagonal-fold-simple-oracle2-a{a}-s0" / "result.json").read_text())["best"]], abs=1e-3)
    r1, r8 = metrics.summary(rewards[1])["R_avg"], metrics.summary(rewards[8])["R_avg"]
    if r1 > 0 and r8 > 0:
        assert figures["headline"]["reward_ratio"] == pytest.approx(r1 / r8, abs=1e-3)
    else:  # no ratio where one of them does not learn
        assert figures["headline"]["reward_ratio"] is None
    text = (out / "report.md").read_text()
    assert "HGCR-DDPG (GABC + CPL + HTSK)" in text and "Scale." in text
    # each cell ended with its held-out evaluation (1 start here), and the report gives it as the headline
    held = json.loads((cells / "diagonal-fold-simple-oracle2-a1-s0" / "result.json").read_text())["heldout"]
    assert held["episodes"] == 1 and {"pretrained", "final", "gain"} <= set(held)
    assert "held out: final policy" in text and f"{held['final']['mean']:.1f}, success" in text
    from services.output import commit, file_digest, machine, packages
    assert f"**Machine.** The cells ran on {machine()}." in text  # where they ran, not where it was built
    # each cell says where it came from: commit, packages, its settings' hash, its dataset's content
    res = {a: json.loads((cells / f"diagonal-fold-simple-oracle2-a{a}-s0" / "result.json").read_text()) for a in (1, 8)}
    assert {r["commit"] for r in res.values()} == {commit()[0]} and res[1]["packages"] == packages()
    assert res[1]["datasets"][0]["sha256"] == file_digest(out / "demos" / "diagonal-fold-oracle.mcap")
    assert res[1]["settings_hash"] != res[8]["settings_hash"]  # (another algorithm)
    assert f"Every cell ran at commit {commit()[0]}" in text
    # and where its time went, which the report sums per task
    assert set(res[1]["seconds"]) == {"sim", "updates", "tests", "heldout"} and res[1]["seconds"]["sim"] > 0
    assert "of the 2 that recorded it: the simulator in training rounds" in text
    png = out / "img" / "diagonal-fold_simple_oracle-2.png"
    assert f"img/{png.name}" in text and cv2.imread(str(png)) is not None


def test_a_grid_folder_refuses_another_protocol(tmp_path):
    grid = Grid.model_validate(TINY)
    prepare(grid, tmp_path)
    prepare(grid.model_copy(update={"blocks": grid.blocks + [grid.blocks[0].model_copy(update={"seeds": [5]})]}),
            tmp_path)  # more cells: fine
    assert len(yaml.safe_load((tmp_path / "grid.yaml").read_text())["blocks"]) == 2
    other = Grid.model_validate(TINY | {"protocol": TINY["protocol"] | {"epochs": 2}})
    with pytest.raises(ValueError, match="another protocol"):
        prepare(other, tmp_path)


def test_the_committed_grid_folder_is_refused_by_the_defaults_that_replaced_its_own(tmp_path):
    """docs/results/paper-scaled was run with the defaults before λ_bc 10,000, σ 0.05 and guarded refits
    of H (docs/training.md, "Why the policy fell after pre-training"): running the grid into that folder
    now would put cells of two sets of defaults in one report, so it is refused, naming why (the grid is
    run again from this version into a folder of its own)."""
    root = Path(__file__).resolve().parents[1]
    stamp = yaml.safe_load((root / "docs/results/paper-scaled/grid.yaml").read_text())
    grid = Grid.load(root / "experiments/paper-scaled.yaml")
    assert grid.protocol_key() != stamp["protocol_key"]
    (tmp_path / "grid.yaml").write_text((root / "docs/results/paper-scaled/grid.yaml").read_text())
    with pytest.raises(ValueError, match="another protocol, demonstration settings or default hyperparameters"):
        prepare(grid, tmp_path)


def test_grid_files_name_their_mistakes(tmp_path):
    bad = tmp_path / "bad.yaml"
    for text, words in (("blocks: [{tasks: [fold]}]", "unknown task"), ("blocks: [{algos: [9]}]", "unknown algorithm"),
                        ("blocks: [{sources: [human]}]", "unknown demonstration source"),
                        ("protocol: {epochs: -1}\nblocks: [{}]", "greater than or equal"), ("[1, 2]", "mapping")):
        bad.write_text(text)
        with pytest.raises(ValueError, match=words):
            Grid.load(bad)
    bad.write_text("blocks: [{tasks: [fold]}]")  # and the command says so, with exit 2
    r = hgcr("experiment", "run", str(bad), "--out", str(tmp_path / "o"))
    assert r.returncode == 2 and "unknown task" in r.stderr, r.stderr
    r = hgcr("experiment", "run", str(tmp_path / "none.yaml"), "--out", str(tmp_path / "o"))
    assert r.returncode == 2 and "does not exist" in r.stderr
    r = hgcr("experiment", "report", str(tmp_path / "empty"))
    assert r.returncode == 2 and "no grid run" in r.stderr


def test_pipeline_cells_run_hgcr_up_on_the_whole_dataset(tmp_path):
    from services.experiment.runner import pipeline_command

    spec = TINY | {"pipeline": [{"task": "diagonal-fold", "source": "oracle", "demo_episodes": 2, "duration_s": 60}]}
    grid = Grid.model_validate(spec)
    cell = grid.pipeline[0]
    assert cell.id == "pipeline-" + cell.cell().id and grid.protocol_key() == Grid.model_validate(TINY).protocol_key()
    cmd = pipeline_command(grid, cell, tmp_path / "d.mcap", tmp_path / "o", "tcp/127.0.0.1:9")
    assert cmd[cmd.index("up") - 1] == "services.cli" and "--demo-workers" in cmd and cmd[cmd.index("--duration") + 1] == "60"
    assert f'learner:HGCR_PRELOAD=["{tmp_path / "d.mcap"}"]' in cmd and "learner:HGCR_DEPTH=2" in cmd
    with pytest.raises(ValueError, match="demo_episodes must be 2"):
        Grid.model_validate(spec | {"pipeline": [spec["pipeline"][0] | {"demo_episodes": 1}]})


def test_the_grids_hyperparameters_become_flags_hgcr_train_accepts(tmp_path):
    from services.commands.train import TrainSettings
    from services.experiment.runner import cell_command

    grid = Grid.model_validate({"blocks": [{"algos": [1], "tasks": ["axis-fold"], "seeds": [0]}], "protocol": {
        "set": {"lambda_bc": 500, "bc_on_ties": True, "explore_sigma": 0.02, "htsk.refit": "scratch"}}})
    cmd = cell_command(grid, grid.cells()[0], tmp_path / "d.mcap", tmp_path / "c")
    args = cmd[cmd.index("train") + 1:]
    s = TrainSettings(_cli_parse_args=[a for a in args if a != "--json"], _cli_kebab_case=True, _cli_exit_on_error=False)
    assert (s.lambda_bc, s.bc_on_ties, s.explore_sigma, s.htsk.refit, s.task) == (500, True, 0.02, "scratch", "axis-fold")
    grid.protocol.set["bc_on_ties"] = False
    assert "--no-bc-on-ties" in cell_command(grid, grid.cells()[0], tmp_path / "d.mcap", tmp_path / "c")


def test_an_engine_is_an_axis_of_the_grid(tmp_path):
    """`engines` makes the same cells on MuJoCo's cloth: their own folders, datasets (made with the
    grid's NMPC options for that engine) and experiments; a grid without engines keeps its ids."""
    from services.experiment.report import CellResult
    from services.experiment.runner import cell_command, dataset_command, dataset_path

    options = {"flatten@mujoco": {"delta_rule": "zero", "grasp": "deficit", "deficit_choices": 3, "overshoot": 0.16,
                                  "stop": False}}
    spec = {"blocks": [{"algos": [1], "tasks": ["flatten"], "engines": ["pybullet", "mujoco"], "seeds": [0]}],
            "demos": {"nmpc": options}}
    grid = Grid.model_validate(spec)
    plain, mujoco = grid.cells()
    assert plain.id == "flatten-simple-nmpc20-a1-s0" and mujoco.id == plain.id + "-mujoco"
    assert plain.experiment == "flatten/simple/nmpc-20" and mujoco.experiment == "flatten@mujoco/simple/nmpc-20"
    assert set(grid.datasets()) == {("flatten", "nmpc", "pybullet"), ("flatten", "nmpc", "mujoco")}
    assert dataset_path(tmp_path, *mujoco.dataset).name == "flatten-nmpc-mujoco.mcap"
    assert dataset_path(tmp_path, *plain.dataset).name == "flatten-nmpc.mcap"
    cmd = dataset_command(grid, "flatten", "nmpc", 20, tmp_path / "d.mcap", "mujoco")
    assert cmd[cmd.index("--engine") + 1] == "mujoco" and "--no-stop" in cmd
    assert cmd[cmd.index("--deficit-choices") + 1] == "3" and cmd[cmd.index("--overshoot") + 1] == "0.16"
    plain_cmd = dataset_command(grid, "flatten", "nmpc", 20, tmp_path / "d.mcap", "pybullet")
    assert "--deficit-choices" not in plain_cmd  # the options were for MuJoCo's dataset only
    train = cell_command(grid, mujoco, tmp_path / "d.mcap", tmp_path / "c")
    assert train[train.index("--engine") + 1] == "mujoco"
    result = CellResult(1, "flatten", "simple", "nmpc", 20, 0, np.zeros((1, 1)), [0], 0.0, 1.0, engine="mujoco")
    assert result.experiment == mujoco.experiment and result.id == mujoco.id  # the report groups them alike
    # the options are part of the protocol (they change the datasets); none: the key of before
    assert grid.protocol_key() != Grid.model_validate({"blocks": spec["blocks"]}).protocol_key()
    for bad, words in (({"blocks": [{"engines": ["bullet"]}]}, "unknown engine"),
                       ({"blocks": [{"engines": ["mujoco"], "sources": ["oracle"]}]}, "need NMPC"),
                       ({"blocks": [{}], "demos": {"nmpc": {"flatten@ode": {}}}}, "<task>@<engine>")):
        with pytest.raises(ValueError, match=words):
            Grid.model_validate(bad)


def _experiment(name: str):
    """A script of experiments/ as a module (registered, as its dataclasses need)."""
    import importlib.util
    import sys

    spec = importlib.util.spec_from_file_location(name, REPO / "experiments" / f"{name}.py")
    assert spec is not None and spec.loader is not None
    module = sys.modules[name] = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_flatten_limits_relative_runs_use_the_trainers_grasp_frame_and_episode_seeds_parse():
    """The flattening experiments' ``--relative`` is the product's ``placement_frame = "grasp"`` (one
    conversion, tested with the action scale), so their figures hold for `hgcr train
    --placement-frame grasp`; a demonstration's start seed is read from its name."""
    fl = _experiment("flatten_limits")
    for relative, frame in ((True, "grasp"), (False, "base")):
        agent = fl._build_agent(1, 8, 10000.0, relative, 0)
        assert agent.scale.frame == agent.cfg.placement_frame == frame
    assert fl.episode_seed("nmpc-200-7") == 207 and fl.episode_seed("nmpc-900000-12") == 900_012


def _fake_cell(out: Path, algo: int, task: str, seed: int, rewards: list[list[float]], commit: str = "abc1234",
               lambda_bc: float = 10000.0, **result: Any) -> None:
    """A finished cell's two files, as `hgcr experiment run` leaves them."""
    from common.algo.hgcr import HGCRConfig

    d = out / "cells" / f"{task}-simple-nmpc20-a{algo}-s{seed}"
    d.mkdir(parents=True)
    (d / "cell.json").write_text(json.dumps({"algo": algo, "task": task, "mode": "simple", "source": "nmpc",
                                             "demo_episodes": 20, "seed": seed, "engine": "pybullet"}))
    config = HGCRConfig(lambda_bc=lambda_bc).model_dump()
    (d / "result.json").write_text(json.dumps({
        "test_rewards_all": rewards, "test_rounds": list(range(len(rewards))), "best": max(map(np.mean, rewards)),
        "wall_s": 1.0, "commit": commit, "clean": True, "config": config, "schedule": {"epochs": 1}} | result))


def _fake_grid(out: Path) -> None:
    out.mkdir(parents=True, exist_ok=True)
    (out / "grid.yaml").write_text(yaml.safe_dump({"name": "fake", "protocol": Grid.model_validate(TINY).protocol.model_dump()}))


def test_a_report_refuses_cells_of_two_commits_or_settings_and_names_them(tmp_path):
    from services.experiment.report import report

    _fake_grid(tmp_path)
    for seed, commit in ((0, "abc1234"), (1, "def5678")):
        _fake_cell(tmp_path, 1, "diagonal-fold", seed, [[50.0, 60.0], [70.0, 80.0]], commit=commit)
    with pytest.raises(ValueError, match=r"2 commits: abc1234 \(1 cells: diagonal-fold-simple-nmpc20-a1-s0\)"):
        report(tmp_path)
    text = (tmp_path / "report.md")
    assert not text.exists()
    report(tmp_path, mixed=True)
    assert "Mixed: cells of 2 commits" in text.read_text()
    # one commit, but another λ_bc in the same task's table
    other = tmp_path / "other"
    _fake_grid(other)
    _fake_cell(other, 1, "diagonal-fold", 0, [[50.0]])
    _fake_cell(other, 1, "diagonal-fold", 1, [[50.0]], lambda_bc=1000.0)
    with pytest.raises(ValueError, match="diagonal-fold: cells of 2 settings"):
        report(other)
    # a task with its own λ_bc: one setting per table, and the deviations say which task used which
    own = tmp_path / "own"
    _fake_grid(own)
    _fake_cell(own, 1, "diagonal-fold", 0, [[50.0]])
    _fake_cell(own, 1, "axis-fold", 0, [[50.0]], lambda_bc=100000.0)
    report(own)
    assert "λ_bc 10000 (diagonal-fold), 100000 (axis-fold)," in (own / "report.md").read_text()


def test_a_cells_cost_is_its_cpu_time_where_it_recorded_it(tmp_path):
    """A paused cell, or one that shared its core, has a wall time longer than what it cost; the
    report's core-hours are the cells' CPU time, and wall time only for cells from before it was kept."""
    from services.experiment.report import cost_line, load

    _fake_cell(tmp_path, 1, "diagonal-fold", 0, [[50.0]], wall_s=9000.0, cpu_s=3600.0,
               seconds={"sim": 6000.0, "updates": 1800.0, "tests": 900.0, "heldout": 300.0})
    _fake_cell(tmp_path, 1, "diagonal-fold", 1, [[50.0]], wall_s=1800.0)  # an earlier cell: wall time only
    line = cost_line(load(tmp_path))
    assert line.startswith("2 cells, 1.5 core-hours")  # 3600 CPU s + 1800 wall s
    # the shares are of the recorded parts, all on one clock (wall): 6000 of 9300
    assert "the simulator in training rounds 65 %" in line and "held-out evaluation 3 %" in line


def test_the_headline_ratio_leaves_out_a_task_where_one_algorithm_does_not_learn(tmp_path):
    from services.experiment.report import report

    _fake_grid(tmp_path)
    for seed, (fold1, fold8, flat1, flat8) in enumerate(((80, 40, -60, -80), (90, 50, -70, -90))):
        _fake_cell(tmp_path, 1, "diagonal-fold", seed, [[fold1, fold1]])
        _fake_cell(tmp_path, 8, "diagonal-fold", seed, [[fold8, fold8]])
        _fake_cell(tmp_path, 1, "flatten", seed, [[flat1, flat1]])
        _fake_cell(tmp_path, 8, "flatten", seed, [[flat8, flat8]])
    figures = report(tmp_path)
    head = figures["headline"]
    assert head["experiments"] == ["diagonal-fold/simple/nmpc-20"] and head["left_out"] == ["flatten/simple/nmpc-20"]
    assert head["reward_ratio"] == pytest.approx(85 / 45, abs=1e-3)  # the folds alone, not (85 − 65) / (45 − 85)
    # σ^t: the sample std over seeds (80, 90 → 7.07; 40, 50 → 7.07)
    assert figures["experiments"]["diagonal-fold/simple/nmpc-20"]["1"]["sigma_avg"] == pytest.approx(50 ** 0.5, abs=1e-3)
    text = (tmp_path / "report.md").read_text()
    assert "left out, where one of them does not learn (R_avg ≤ 0): flatten/simple/nmpc-20 (-65.0 / -85.0)" in text
    # and the ways these cells differ from the paper, each naming its doc
    assert "λ_bc 10000, σ 0.05, ε_D 100 (docs/training.md" in text and "- **H's refits**: guarded" in text
