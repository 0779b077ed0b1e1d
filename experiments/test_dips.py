"""What a dip on a test curve is (docs/training.md, "What a dip is"): the policies a run kept at its
tests (`hgcr train --keep-tests`), each acting greedily from the run's ten test starts and from
validation starts (seeds 2,000,000 + j, which no test and no held-out figure uses), and policies made
of one test's H and another's μ, to tell which part of the policy changed. Writes one JSON file:

    hgcr train --algo 1 --task axis-fold --mode simple \\
        --demos docs/results/paper-scaled/demos/axis-fold-nmpc.mcap --demo-episodes 100 \\
        --updates-per-step 40 --epochs 5 --pretrain-rounds 20 --pretrain-test-every 5 --seed 0 \\
        --keep-tests --heldout-episodes 0 --out runs/axis-keep-s0
    python experiments/test_dips.py runs/axis-keep-s0 --rounds 20 40 60 80 100 120 --mix 80:60 60:80 \\
        --validation 40 --out docs/results/learning/axis-keep-s0/dips.json

For every episode it keeps the endpoints H chose (p_g, one digit per action), and e_t, p_p and δ
after each action, so a failed start can be read action by action.
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from common.algo.policy import Policy
from common.sim.env import ClothEnv
from common.sim.rollout import run_episode
from common.tasks import task_spec
from common.tasks.rewards import SUCCESS
from common.tasks.starts import TEST_SEED, VALIDATION_SEED
from services.output import commit, machine

Act = Callable[[np.ndarray], dict[str, Any]]


def mixed(grasp: Policy, place: Policy) -> Act:
    """H of ``grasp`` chooses p_g, μ of ``place`` places for it (both policies of one task and scale)."""

    def act(state: np.ndarray) -> dict[str, Any]:
        state = np.asarray(state, np.float32)
        p_g = int(grasp.select_grasp(state[None])[0])
        delta, p_p = place.place(state, p_g)
        return {"p_g": p_g, "delta": delta, "p_p": p_p}

    return act


def starts_of(act: Act, env: ClothEnv, seeds: list[int]) -> list[dict[str, Any]]:
    spec = task_spec(env.task)
    out = []
    for seed in seeds:
        ep = run_episode(env, lambda e, s, t: act(s), f"dip-{seed}", seed=seed, test=True)
        last = ep.transitions[-1]
        out.append({"seed": seed, "return": round(ep.summary.ret, 3),
                    "success": spec.completion(last.e_t, last.f_t) > SUCCESS,
                    "p_g": "".join(str(t.p_g) for t in ep.transitions),
                    "steps": [{"e_t": round(t.e_t, 4), "p_p": [round(float(v), 4) for v in t.p_p],
                               "delta": [round(float(v), 4) for v in t.delta], "reward": round(t.reward, 2)}
                              for t in ep.transitions]})
    return out


def figures(episodes: list[dict[str, Any]]) -> dict[str, Any]:
    r = np.array([e["return"] for e in episodes])
    return {"episodes": len(r), "mean": round(float(r.mean()), 2),
            "sem": round(float(r.std(ddof=1) / np.sqrt(len(r))), 2) if len(r) > 1 else None,
            "successes": int(sum(e["success"] for e in episodes))}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("run", type=Path, help="a run folder of `hgcr train --keep-tests`")
    ap.add_argument("--rounds", type=int, nargs="+", required=True)
    ap.add_argument("--mix", nargs="*", default=[], help="H:MU pairs of rounds: H of one test, μ of another")
    ap.add_argument("--validation", type=int, default=40, help="validation starts per policy")
    ap.add_argument("--out", type=Path, required=True)
    a = ap.parse_args()
    sha, clean = commit()  # the code that runs: as it is now, before the episodes
    result = json.loads((a.run / "result.json").read_text())
    tests = dict(zip(result["test_rounds"], result["test_rewards"]))
    mixes = [tuple(int(x) for x in m.split(":")) for m in a.mix]
    policies = {r: Policy.from_checkpoint(a.run / "tests" / f"round-{r:04d}.pt")
                for r in sorted(set(a.rounds) | {r for m in mixes for r in m})}
    env = ClothEnv(result["task"], result["mode"])
    test_seeds = [TEST_SEED + j for j in range(result["schedule"]["test_episodes"])]
    validation_seeds = [VALIDATION_SEED + j for j in range(a.validation)]
    acts: list[tuple[str, Act, dict[str, Any]]] = [
        (f"round {r}", policies[r].act, {"round": r, "test_in_run": tests[r]}) for r in a.rounds]
    acts += [(f"H of round {h}, μ of round {m}", mixed(policies[h], policies[m]), {"h_round": h, "mu_round": m})
             for h, m in mixes]
    rows = []
    try:
        for name, act, what in acts:
            on_test, on_validation = starts_of(act, env, test_seeds), starts_of(act, env, validation_seeds)
            rows.append({"policy": name, **what, "test": figures(on_test), "validation": figures(on_validation),
                         "test_starts": on_test, "validation_starts": on_validation})
            print(name, rows[-1]["test"], rows[-1]["validation"], flush=True)
    finally:
        env.close()
    out = {"commit": sha, "clean": clean, "machine": machine(), "run": str(a.run), "run_commit": result["commit"],
           "task": result["task"], "mode": result["mode"], "seed": result["seed"], "test_rewards": tests,
           "validation_starts": a.validation, "policies": rows}
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.write_text(json.dumps(out, indent=1) + "\n")


if __name__ == "__main__":
    main()
