"""`hgcr real dry-run`: the whole real path with the simulated UR5e, and the same policy in the plain env.

The compose topology's `real` profile (robot gateway with the sim driver, perception on its camera
frames, a robot actor) runs with the recorder and the learner against an embedded router; the robot
actor acts with a checkpoint's policy, every episode a test episode. The same policy then acts in the
plain simulated env (ground-truth states) on the same start states, and the two sets of final
rewards are compared; the learner's counts of the robot's transitions and the log are checked for gaps.
The robot path's rewards come from perceived states, as on a real cell; the sim driver also reports the
mesh's final reward of each robot episode (`robot_path_true_rewards`), the fold as it really is.

Compare means, not episodes: a fold is chaotic in its state. ``noise_floor`` σ > 0 runs the plain env
once more with N(0, σ²) added to every endpoint coordinate the policy sees (perception's error is a
few millimetres); measured with σ = 2 mm, single episodes moved by up to 55 points and the mean by 3.4
(docs/real-robot.md), so no perception, however good, makes single episodes agree.
"""

from __future__ import annotations

import json
import statistics
from pathlib import Path
from typing import Any

import numpy as np

from common.policy_holder import load_policy
from common.sim.env import ClothEnv
from common.workers import episode_seed
from services.output import provenance
from services.supervisor.up import UpSettings, up

ROBOT_ACTOR = "robot_actor-0"


def plain_env_rewards(checkpoint: Path, task: str, seed: int, episodes: int,
                      state_noise: float = 0.0) -> list[float]:
    """The policy's final rewards in the plain env on the robot actor's start states; with
    ``state_noise`` σ (m), the endpoints it sees carry N(0, σ²) noise (the env's own state does not)."""
    policy = load_policy(checkpoint, task)
    env = ClothEnv(task)
    spec = env.spec_task
    rng = np.random.default_rng(seed)
    out = []
    try:
        for n in range(episodes):
            state, _ = env.reset(seed=episode_seed(seed, ROBOT_ACTOR, n))
            done = truncated = False
            r = 0.0
            while not (done or truncated):
                seen = state.copy()
                if state_noise > 0:
                    seen[:3 * spec.endpoints] += rng.normal(0.0, state_noise, 3 * spec.endpoints)
                state, r, done, truncated, _ = env.step(policy.act(seen, explore=False))
            out.append(float(r))
    finally:
        env.close()
    return out


def dry_run(checkpoint: Path, task: str, episodes: int, out: Path, seed: int = 0,
            listen: str = "tcp/127.0.0.1:7447", noise_floor: float = 0.0, cell: Path | None = None,
            overwrite: bool = False) -> dict[str, Any]:
    if not checkpoint.is_file():
        raise FileNotFoundError(f"checkpoint {checkpoint} does not exist")
    load_policy(checkpoint, task)  # refuse a wrong checkpoint before anything starts
    config = UpSettings(task=task, seed=seed, out=out, run="dryrun", listen=listen, cell=cell, overwrite=overwrite,
                      actors=0, demo_workers=0, heldout_episodes=0,  # (the robot path is judged, not the learner)
                      profiles=("real",), until=("robot_actor",), env=[
                          "robot_actor:HGCR_POLICY=checkpoint", f"robot_actor:HGCR_CHECKPOINT={checkpoint.resolve()}",
                          f"robot_actor:HGCR_EPISODES={episodes}", "robot_actor:HGCR_TEST_EVERY=1"])
    run = up(config)
    robot = run["test_final_rewards"]
    truth = run["results"].get(ROBOT_ACTOR, {}).get("true_test_rewards", [])
    plain = plain_env_rewards(checkpoint, task, seed, episodes)
    noisy = plain_env_rewards(checkpoint, task, seed, episodes, noise_floor) if noise_floor > 0 else []
    diffs = [abs(a - b) for a, b in zip(robot, plain)]
    mean = lambda xs: round(statistics.fmean(xs), 2) if xs else None  # noqa: E731
    key = f"hgcr/dryrun/transitions/robot/{ROBOT_ACTOR}"
    result = {
        "task": task, "episodes": episodes, "robot_path_rewards": [round(x, 2) for x in robot],
        "plain_env_rewards": [round(x, 2) for x in plain],
        "robot_path_true_rewards": truth,
        "max_abs_difference": round(max(diffs), 2) if diffs else None,
        "max_abs_difference_true": round(max(abs(a - b) for a, b in zip(truth, plain)), 2) if truth else None,
        "mean_robot": mean(robot), "mean_robot_true": mean(truth), "mean_plain": mean(plain),
        "mean_difference": round(statistics.fmean(robot) - statistics.fmean(plain), 2) if robot and plain else None,
        "mean_difference_true": round(statistics.fmean(truth) - statistics.fmean(plain), 2) if truth and plain else None,
        "robot_transitions_sent": run["sent"].get(key, 0), "received": run["received"].get(key, 0),
        "recorded": run["recorded"].get(key, 0), "missing": run["missing"], "exit_codes": run["exit_codes"],
        "logs": run["logs"], "process_logs": run["process_logs"],
        "router": f"secured ({cell})" if cell is not None else f"open ({listen})",
        "checkpoint": str(checkpoint), "seed": seed, **provenance(),
    }
    if noisy:
        result.update(noise_floor_m=noise_floor, plain_env_noisy_rewards=[round(x, 2) for x in noisy],
                      mean_plain_noisy=mean(noisy), max_abs_difference_noisy=round(
                          max(abs(a - b) for a, b in zip(noisy, plain)), 2))
    (out / "dry_run.json").write_text(json.dumps(result, indent=1))
    return result
