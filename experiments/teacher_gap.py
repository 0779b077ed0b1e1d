"""How far a trained fold policy is from its NMPC teacher, start by start (docs/training.md, "The
policy against its teacher"). Writes one JSON file and prints its summary:

    python experiments/teacher_gap.py docs/results/paper-114fc5c/cells/axis-fold-simple-nmpc100-a1-s1/checkpoint.pt \\
        --task axis-fold --episodes 50 --out docs/results/learning/teacher-gap/axis-s1.json

The teacher alone (no checkpoint), with settings of `hgcr nmpc collect` other than the task's (the
flattening teacher on MuJoCo's cloth whose demonstrations the flattening runs use):

    python experiments/teacher_gap.py --task flatten --episodes 50 --set engine=mujoco --set grasp=deficit \\
        --set delta_rule=zero --set placement=outward --set overshoot=0.24 --set max_steps=10 \\
        --out docs/results/learning/teacher-gap/flatten-teacher.json

From each of the first ``--episodes`` held-out starts (`common.tasks.starts`, seeds 3,000,000 + j):

- the teacher: the NMPC demonstrator with the task's settings, acting until the env ends the
  episode (the task complete or t_m actions, as a policy is tested: `--no-stop`);
- the policy: the checkpoint's greedy policy, and at every state it meets the action the teacher
  would take there (solved on the same cloth, not executed), so the first step where the two part —
  another endpoint p_g, or a placement p_p more than ``--placement-tol`` away — is known.

Success is the paper's: final completion 1 − e_t > 0.9.
"""

from __future__ import annotations

import argparse
import json
import statistics
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np

from common.algo.policy import Policy
from common.nmpc.demo import Demonstrator, run_demo_episode
from common.nmpc.problem import SolveError
from common.sim.engine import SimConfig
from common.sim.env import ClothEnv
from common.tasks import task_spec
from common.tasks.starts import HELDOUT_SEED
from services.commands.collect import CollectSettings
from services.output import provenance


def teacher_runs(task: str, episodes: int, s: CollectSettings) -> list[dict[str, Any]]:
    env = ClothEnv(task, "simple", sim=SimConfig.for_task(task, s.engine))
    demo = Demonstrator(env, s.demo_config())
    spec, out = task_spec(task), []
    try:
        for j in range(episodes):
            r = run_demo_episode(env, demo, f"teacher-{j}", seed=HELDOUT_SEED + j)
            last = r.transitions[-1]
            out.append({"start": j, "actions": len(r.transitions), "final_reward": round(last.reward, 3),
                        "total_reward": round(sum(x.reward for x in r.transitions), 3),
                        "completion": round(spec.completion(last.e_t, last.f_t), 4), "failure": r.failure})
    finally:
        env.close()
    return out


def policy_runs(checkpoint: Path, task: str, episodes: int, sets: dict[str, Any]) -> list[dict[str, Any]]:
    policy = Policy.from_checkpoint(checkpoint, task)
    s = CollectSettings(task=task, **sets)
    env = ClothEnv(task, "simple", sim=SimConfig.for_task(task, s.engine))
    spec, out = task_spec(task), []
    try:
        for j in range(episodes):
            state, info = env.reset(seed=HELDOUT_SEED + j)
            demo = Demonstrator(env, s.demo_config())  # a fresh teacher: its notion of "moved" starts here
            steps, done, truncated, t = [], False, False, 0
            while not (done or truncated):
                a = policy.act(state, explore=False)
                try:
                    d = demo(env, state, t)
                except SolveError:
                    d = None
                step: dict[str, Any] = {"t": t, "p_g": int(a["p_g"]), "teacher_p_g": None if d is None else int(d["p_g"])}
                if d is not None:
                    step["p_p_off_m"] = round(float(np.linalg.norm(np.asarray(a["p_p"]) - np.asarray(d["p_p"]))), 4)
                state, _, done, truncated, info = env.step(a)
                step["e_t"] = round(float(info["e_t"]), 4)
                steps.append(step)
                t += 1
            out.append({"start": j, "completion": round(spec.completion(info["e_t"], info["f_t"]), 4), "steps": steps})
    finally:
        env.close()
    return out


def first_parting(run: dict[str, Any], tol: float) -> tuple[str, int | None]:
    for s in run["steps"]:
        if s["teacher_p_g"] is None:
            return "the teacher has nothing worth a grasp", s["t"]
        if s["p_g"] != s["teacher_p_g"]:
            return "another endpoint", s["t"]
        if s["p_p_off_m"] > tol:
            return "the placement", s["t"]
    return "never", None


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("checkpoint", type=Path, nargs="?", help="a policy to compare (none: the teacher alone)")
    ap.add_argument("--task", default="axis-fold")
    ap.add_argument("--episodes", type=int, default=50)
    ap.add_argument("--placement-tol", type=float, default=0.03, help="m")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="a setting of `hgcr nmpc collect` for the teacher (and the policy's env: engine)")
    ap.add_argument("--out", type=Path, required=True)
    a = ap.parse_args()
    sets: dict[str, Any] = dict(item.split("=", 1) for item in a.set)
    settings = CollectSettings(task=a.task, **{**sets, "stop": False})
    teacher = teacher_runs(a.task, a.episodes, settings)
    won = {r["start"] for r in teacher if r["completion"] > 0.9}
    finals, totals = [r["final_reward"] for r in teacher], [r["total_reward"] for r in teacher]
    summary: dict[str, Any] = {
        "starts": a.episodes, "teacher_success": round(len(won) / a.episodes, 3),
        "teacher_mean_final_reward": round(statistics.fmean(finals), 2),
        "teacher_mean_total_reward": round(statistics.fmean(totals), 2),
        "teacher_total_reward_sem": round(statistics.stdev(totals) / len(totals) ** 0.5, 2) if len(totals) > 1 else None,
        "teacher_completion_mean": round(statistics.fmean(r["completion"] for r in teacher), 4),
        "teacher_completion_ge_0.8": round(sum(r["completion"] >= 0.8 for r in teacher) / a.episodes, 3),
        "teacher_actions_mean": round(statistics.fmean(r["actions"] for r in teacher), 2),
    }
    policy = policy_runs(a.checkpoint, a.task, a.episodes, sets) if a.checkpoint else []
    if policy:
        summary.update(policy_summary(policy, won, a.placement_tol))
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.write_text(json.dumps({"summary": summary, "checkpoint": a.checkpoint and str(a.checkpoint), "task": a.task,
                                 "settings": settings.model_dump(mode="json"),
                                 "placement_tol_m": a.placement_tol, "heldout_seed": HELDOUT_SEED,
                                 **provenance(), "teacher": teacher, "policy": policy}, indent=1) + "\n")
    print(json.dumps(summary))


def policy_summary(policy: list[dict[str, Any]], won: set[int], tol: float) -> dict[str, Any]:
    """Where the policy's failures part from the teacher's actions, and how close it places when both grasp alike."""
    failed = [r for r in policy if r["completion"] <= 0.9]
    same = [s["p_p_off_m"] for r in policy for s in r["steps"] if s.get("p_p_off_m") is not None
            and s["p_g"] == s["teacher_p_g"]]
    return {
        "policy_success": round(1 - len(failed) / len(policy), 3),
        "policy_failures_the_teacher_solves": sum(r["start"] in won for r in failed),
        "policy_failures_first_parting": {f"{k} at action {t}": n for (k, t), n in
                                          Counter(first_parting(r, tol) for r in failed).most_common()},
        "policy_successes_first_parting": dict(Counter(first_parting(r, tol)[0]
                                                       for r in policy if r["completion"] > 0.9)),
        "placement_off_m_same_endpoint": {"median": round(statistics.median(same), 4),
                                          "p90": round(float(np.percentile(same, 90)), 4)} if same else None,
    }


if __name__ == "__main__":
    main()
