"""`hgcr train` and `hgcr bench learner` as a user runs them (tiny networks, a few rounds)."""

from __future__ import annotations

import json
import subprocess

import cv2
import numpy as np
import pytest
import torch
from conftest import PYTHON, REPO, refused


def hgcr(*args, timeout=600, ok=True):
    out = subprocess.run([PYTHON, "-m", "services.cli", *args], cwd=REPO, capture_output=True, text=True,
                         timeout=timeout)
    if ok:
        assert out.returncode == 0, out.stderr
    return out


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    path = tmp_path_factory.mktemp("demos") / "oracle.mcap"
    hgcr("sim", "oracle", "--episodes", "2", "--out", str(path), "--json")
    return path


def test_train_writes_curve_checkpoint_and_json(demos, tmp_path):
    out = hgcr("train", "--algo", "1", "--task", "diagonal-fold", "--demos", str(demos), "--demo-episodes", "2",
               "--pretrain-rounds", "1", "--epochs", "1", "--rounds-per-epoch", "1", "--updates-per-step", "3",
               "--test-episodes", "1", "--depth", "2", "--width", "8", "--seed", "3", "--out", str(tmp_path),
               "--lambda-bc", "2", "--heldout-episodes", "2", "--keep-tests", "--json")
    result = json.loads(out.stdout.strip().splitlines()[-1])
    assert result["algo"] == 1 and result["algo_name"] == "hgcr-ddpg" and result["seed"] == 3
    assert result["test_rounds"] == [0, 1, 2] and len(result["test_rewards"]) == 3  # always at pre-training's end
    assert result["updates"] == 2 * 2 * 3  # 2 rounds × t_m = 2 actions × t_n = 3
    # the headline: the end of pre-training's and the final policy from the same held-out starts
    heldout = result["heldout"]
    assert heldout["seed"] == 3_000_000 and heldout["episodes"] == 2
    for name in ("pretrained", "final"):
        figures = heldout[name]
        assert figures["episodes"] == 2 and 0 <= figures["success_rate"] <= 1 and 0 <= figures["completion_mean"] <= 1
        evaluated = json.loads((tmp_path / f"heldout-{name}" / "eval.json").read_text())
        assert evaluated["split"] == "heldout" and evaluated["mean"] == figures["mean"]
        assert evaluated["success_rate"] == np.mean([c > 0.9 for c in evaluated["completion"]])
    assert heldout["gain"]["mean"] == pytest.approx(heldout["final"]["mean"] - heldout["pretrained"]["mean"], abs=2e-3)
    assert torch.load(tmp_path / "pretrained.pt", weights_only=False)["round"] == 1
    kept = sorted((tmp_path / "tests").iterdir())  # --keep-tests: every test's policy
    assert [p.name for p in kept] == ["round-0000.pt", "round-0001.pt", "round-0002.pt"]
    assert [torch.load(p, weights_only=False)["round"] for p in kept] == [0, 1, 2]
    assert result["commit"] and result["machine"] and "clean" in result
    assert 0 < result["cpu_s"]  # what the run cost, evaluation included
    assert result["finished"]["commit"] == result["commit"]  # started and finished at one commit
    assert result["R_avg"] == pytest.approx(np.mean(result["test_rewards"]), abs=1e-3)
    assert result["config"]["lambda_bc"] == 2.0 and result["config"]["depth"] == 2
    image = cv2.imread(result["curve_png"])
    assert image is not None and image.shape[0] > 100
    ckpt = torch.load(result["checkpoint"], weights_only=False)
    assert ckpt["agent"]["variant"] == 1 and ckpt["round"] == 2
    best = torch.load(result["best_checkpoint"], weights_only=False)  # the first test of the highest mean
    assert best["round"] == result["best_round"] == result["test_rounds"][int(np.argmax(result["test_rewards"]))]
    assert [t["round"] for t in best["tests"]][-1] == best["round"]
    assert json.loads((tmp_path / "result.json").read_text())["test_rewards"] == result["test_rewards"]

    # --resume with one epoch more goes on from the last test: the tests so far are kept as they were
    longer = hgcr("train", "--algo", "1", "--task", "diagonal-fold", "--demos", str(demos), "--demo-episodes", "2",
                  "--pretrain-rounds", "1", "--epochs", "2", "--rounds-per-epoch", "1", "--updates-per-step", "3",
                  "--test-episodes", "1", "--depth", "2", "--width", "8", "--seed", "3", "--out", str(tmp_path),
                  "--lambda-bc", "2", "--resume", "--heldout-episodes", "0", "--json")
    extended = json.loads(longer.stdout.strip().splitlines()[-1])
    assert extended["test_rounds"] == [0, 1, 2, 3] and extended["updates"] == 3 * 2 * 3
    assert extended["test_rewards_all"][:3] == result["test_rewards_all"]
    # its cost goes on from the snapshot's (the first part's training, without that part's evaluation)
    assert extended["cpu_s"] >= round(torch.load(tmp_path / "resume.pt", weights_only=False)["cpu_s"], 1) > 0
    straight = hgcr("train", "--algo", "1", "--task", "diagonal-fold", "--demos", str(demos), "--demo-episodes", "2",
                    "--pretrain-rounds", "1", "--epochs", "2", "--rounds-per-epoch", "1", "--updates-per-step", "3",
                    "--test-episodes", "1", "--depth", "2", "--width", "8", "--seed", "3",
                    "--out", str(tmp_path.with_name(tmp_path.name + "-straight")), "--lambda-bc", "2",
                    "--heldout-episodes", "0", "--json")
    assert json.loads(straight.stdout.strip().splitlines()[-1])["test_rewards_all"] == extended["test_rewards_all"]
    assert torch.load(extended["checkpoint"], weights_only=False)["round"] == 3
    # stopped after its last test's snapshot, before its result was written: --resume only writes the result
    (tmp_path / "result.json").unlink()
    # … also for a run that recorded hyperparameters now left out at their earlier behaviour (older runs did)
    snap = torch.load(tmp_path / "resume.pt", weights_only=False)
    snap["identity"]["config"] |= {"demo_bonus": 100.0, "placement_frame": "base"}
    del snap["cpu_s"]  # (and did not keep their CPU time: the run's is then unknown, not its last part's)
    torch.save(snap, tmp_path / "resume.pt")
    finished = hgcr("train", "--algo", "1", "--task", "diagonal-fold", "--demos", str(demos), "--demo-episodes", "2",
                    "--pretrain-rounds", "1", "--epochs", "2", "--rounds-per-epoch", "1", "--updates-per-step", "3",
                    "--test-episodes", "1", "--depth", "2", "--width", "8", "--seed", "3", "--out", str(tmp_path),
                    "--lambda-bc", "2", "--resume", "--heldout-episodes", "0", "--json")
    again = json.loads(finished.stdout.strip().splitlines()[-1])
    assert again["commit"] == result["commit"]  # the commit the run started at, kept across --resume
    assert again["test_rewards_all"] == extended["test_rewards_all"] and again["updates"] == extended["updates"]
    assert again["cpu_s"] is None
    # hgcr eval acts as a test does: from the test starts it gives the last test's returns, then goes on;
    # spread over two processes, each start's result is still the one it has alone
    evaluated = json.loads(hgcr("eval", extended["checkpoint"], "--episodes", "2", "--seed", "1000000", "--workers", "2",
                                "--out", str(tmp_path.with_name(tmp_path.name + "-eval")),
                                "--json").stdout.splitlines()[-1])
    assert evaluated["returns"][0] == pytest.approx(extended["test_rewards_all"][-1][0], abs=1e-3)
    assert evaluated["split"] == "test"
    assert evaluated["episodes"] == 2 and len(evaluated["f_t"]) == 2 and evaluated["engine"] == "pybullet"
    assert evaluated["mean"] == pytest.approx(np.mean(evaluated["returns"]), abs=1e-3)
    assert cv2.imread(evaluated["png"]) is not None
    refused_resume = refused("train", "--demos", str(demos), "--demo-episodes", "2", "--pretrain-rounds", "1",
                             "--epochs", "2", "--rounds-per-epoch", "1", "--updates-per-step", "3", "--test-episodes",
                             "1", "--depth", "2", "--width", "8", "--seed", "9", "--out", str(tmp_path), "--lambda-bc", "2", "--resume")
    assert "other settings" in refused_resume and "seed: 3 there, 9 now" in refused_resume
    result = extended

    # the same folder again: refused, and the finished run's files are left as they were
    before = {p.name: p.read_bytes() for p in tmp_path.rglob("*") if p.is_file()}
    again = refused("train", "--demos", str(demos), "--demo-episodes", "2", "--out", str(tmp_path))
    assert "already holds a training run" in again and "--overwrite" in again
    assert {p.name: p.read_bytes() for p in tmp_path.rglob("*") if p.is_file()} == before
    # --overwrite replaces the run whole
    hgcr("train", "--demos", str(demos), "--demo-episodes", "2", "--pretrain-rounds", "1", "--pretrain-test-every", "1",
         "--epochs", "0", "--updates-per-step", "1", "--test-episodes", "1", "--depth", "2", "--width", "8",
         "--seed", "4", "--out", str(tmp_path), "--overwrite", "--heldout-episodes", "0", "--json")
    replaced = json.loads((tmp_path / "result.json").read_text())
    assert replaced["seed"] == 4 and replaced["test_rounds"] == [0, 1]
    assert not (tmp_path / "heldout-final").exists()  # the replaced run's evaluations went with it
    assert not (tmp_path / "tests").exists()  # and its kept policies
    assert torch.load(replaced["checkpoint"], weights_only=False)["round"] == 1


def test_train_errors_name_the_problem(demos, tmp_path):
    missing = refused("train", "--demos", str(tmp_path / "none.mcap"))
    assert "none.mcap" in missing and "does not exist" in missing
    assert "holds 2 episodes" in refused("train", "--demos", str(demos), "--demo-episodes", "5")
    assert "holds 0 episodes of flatten" in refused("train", "--demos", str(demos), "--task", "flatten")
    assert "unknown algorithm" in refused("train", "--demos", str(demos), "--algo", "9")
    assert "unrecognized arguments: --nope 1" in refused("train", "--demos", str(demos), "--nope", "1")
    assert "--demo-episodes: Input should be greater than or equal to 1 (got '0')" in refused(
        "train", "--demos", str(demos), "--demo-episodes", "0")
    assert "--demos: Field required" in refused("train")
    engine = refused("train", "--demos", str(demos), "--demo-episodes", "2", "--engine", "mujoco")  # the other cloth
    assert "recorded on the pybullet cloth" in engine and "--engine pybullet" in engine
    assert "--engine: Input should be 'pybullet' or 'mujoco' (got 'bullet')" in refused(
        "train", "--demos", str(demos), "--engine", "bullet")
    assert "does not exist" in refused("eval", str(tmp_path / "none.pt"))
    (tmp_path / "garbage.pt").write_bytes(b"not a checkpoint")
    assert "garbage.pt is not a readable checkpoint" in refused("eval", str(tmp_path / "garbage.pt"))
    # a MuJoCo dataset recorded before the engine's friction changed (1.2, no settings record) is refused
    old = REPO / "tests/data/mujoco-before-settings-record.mcap"
    settings = refused("train", "--demos", str(old), "--task", "flatten", "--engine", "mujoco", "--demo-episodes", "2")
    assert "other settings: friction 1.2 (now 0.6)" in settings
    # … and one recorded with another MuJoCo version, which crumples the same seeds to other cloths
    from common.mcaplog.dataset import DatasetWriter, dataset_metadata, read_transitions
    from common.sim.flex import VERSION_KEY

    now = REPO / "tests/data/mujoco-nmpc-flatten-2.mcap"
    other = tmp_path / "other-version.mcap"
    with DatasetWriter(other, run="r", source="demo", worker="w",
                       metadata=dataset_metadata(now) | {VERSION_KEY: "3.3.7"}) as w:
        for _, tr in read_transitions(now):
            w.add(tr)
    version = refused("train", "--demos", str(other), "--task", "flatten", "--engine", "mujoco", "--demo-episodes", "2")
    assert "recorded with MuJoCo 3.3.7 and this is 4.0.0" in version and "mujoco==3.3.7" in version


def test_training_data_may_come_from_several_files(demos):
    """Datasets collected apart (demo workers on several hosts, later NMPC rounds) train together;
    an episode belongs to its file, so two files may reuse episode names."""
    from services.commands.train import load_demos

    one, both = load_demos(demos, "diagonal-fold", 2), load_demos([demos, demos], "diagonal-fold", 4)
    assert len(both) == 4 and all(np.array_equal(a[0]["state"], b[0]["state"]) for a, b in zip(one + one, both))
    with pytest.raises(ValueError, match="the 2 files hold 4 episodes of diagonal-fold"):
        load_demos([demos, demos], "diagonal-fold", 5)
    with pytest.raises(FileNotFoundError, match="none.mcap"):
        load_demos([demos, demos.with_name("none.mcap")], "diagonal-fold", 1)


def test_bench_learner_json():
    out = hgcr("bench", "learner", "--updates", "20", "--depth", "4", "--json")
    result = json.loads(out.stdout.strip().splitlines()[-1])
    assert set(result) >= {"updates_per_s", "naive_updates_per_s", "speedup"}
    assert result["updates_per_s"] > 0 and result["naive_updates_per_s"] > 0
    assert result["speedup"] == pytest.approx(result["updates_per_s"] / result["naive_updates_per_s"], rel=0.02)


def test_probe_measures_a_dataset_on_held_out_episodes(demos):
    out = hgcr("probe", "--demos", str(demos), "--demo-episodes", "2", "--holdout", "1", "--updates", "20",
               "--reports", "2", "--depth", "2", "--width", "8", "--json")
    result = json.loads(out.stdout.strip().splitlines()[-1])
    assert result["episodes"] == 1 and result["held_out"] == 1 and [r["updates"] for r in result["reports"]] == [10, 20]
    last = result["reports"][-1]
    for part in ("train", "held_out"):
        assert 0 <= last[part]["grasp_accuracy"] <= 1 and last[part]["p_p_error_cm"]["0"] >= 0
    both = hgcr("probe", "--demos", str(demos), "--demo-episodes", "2", "--holdout", "0", "--updates", "10",
                "--reports", "1", "--depth", "2", "--width", "8", "--json")
    train = json.loads(both.stdout.strip().splitlines()[-1])["reports"][-1]["train"]  # two (s, a), one per episode
    assert train["q_spread"] > 1e-3 and train["mu_spread"] > 1e-3  # a small net's outputs follow its inputs
    bad = hgcr("probe", "--demos", str(demos), "--demo-episodes", "2", "--holdout", "2", ok=False)
    assert bad.returncode == 2 and "leaves no episode to train on" in bad.stderr
