"""The scripted oracle reaches the paper's demonstration quality, and its datasets read back."""

from __future__ import annotations

import json
import subprocess

import numpy as np
import pytest
from conftest import PYTHON, REPO, refused

from common.mcaplog.dataset import read_transitions
from common.records import POLICY_SCRIPTED
from services.commands import oracle as simtools


def hgcr(*args, timeout=900):
    out = subprocess.run([PYTHON, "-m", "services.cli", *args], cwd=REPO, capture_output=True,
                         text=True, timeout=timeout)
    assert out.returncode == 0, out.stderr[-2000:]
    lines = out.stdout.splitlines()
    assert len(lines) == 1, f"--json must print exactly one line on stdout, got {lines[:5]}"
    return json.loads(lines[0])


def test_sim_oracle_cli_writes_a_readable_demonstration_dataset(tmp_path):
    out = tmp_path / "demo.mcap"
    result = hgcr("sim", "oracle", "--task", "diagonal-fold", "--episodes", "2", "--seed", "3",
                  "--out", str(out), "--json")
    assert {"task", "mode", "episodes", "mean_reward", "std_reward", "mean_steps",
            "seconds_per_action"} <= result.keys()
    # the first fold completes the task (e_t ≤ 0.1), which ends the episode
    assert result["episodes"] == 2 and result["mean_steps"] == 1.0
    got = list(read_transitions(out))
    assert len(got) == 2
    assert [t.seq for _, t in got] == [0, 1]
    assert all(k == "hgcr/oracle/transitions/demo/oracle-3" for k, _ in got)
    assert [t.done for _, t in got] == [True, True] and all(t.e_t <= 0.1 for _, t in got)
    assert all(t.policy_version == POLICY_SCRIPTED and t.state.shape == (13,) for _, t in got)
    finals = [t.reward for _, t in got if t.done]
    assert np.mean(finals) == pytest.approx(result["mean_reward"], abs=1e-3)

    # someone's demonstrations are not written over by accident
    before = out.read_bytes()
    again = refused("sim", "oracle", "--episodes", "1", "--out", str(out))
    assert "already exists" in again and "--overwrite" in again
    assert out.read_bytes() == before
    replaced = hgcr("sim", "oracle", "--episodes", "1", "--seed", "4", "--out", str(out), "--overwrite", "--json")
    assert replaced["episodes"] == 1 and len(list(read_transitions(out))) == 1


def test_bench_sim_json():
    result = hgcr("bench", "sim", "--actions", "2", "--json")
    assert result["nodes"] == 81 and result["actions"] == 2
    assert result["ms_per_step"] > 0 and result["seconds_per_action"] > 0


@pytest.mark.slow
def test_oracle_diagonal_fold_simple_reaches_90():
    r = simtools.oracle("diagonal-fold", "simple", episodes=10, seed=0)
    assert r["mean_reward"] >= 90 and r["sim_errors"] == 0


@pytest.mark.slow
def test_oracle_axis_fold_reaches_80():
    r = simtools.oracle("axis-fold", "simple", episodes=10, seed=0)
    assert r["mean_reward"] >= 80 and r["sim_errors"] == 0


@pytest.mark.slow
def test_oracle_flattening_reaches_final_area_085():
    """The first three starts (seeds 0–2: 0.922 on average, the lowest episode reward 81.3); over seeds
    0–9 the mean is 0.894, seed 3 ending at 0.69."""
    r = simtools.oracle("flatten", "simple", episodes=3, seed=0)
    assert r["mean_final_f"] >= 0.85 and r["sim_errors"] == 0
