"""Which half of a run's policy changed for the worse: μ or H. Swaps the grasp-point selector H
between a run's end-of-pre-training checkpoint and its final one and evaluates the four pairs from
the same validation starts (seeds 2,000,000 + j: not the held-out ones, which only final figures use).

    python experiments/policy_swap.py RUN_DIR --task axis-fold [--episodes 30] [--out RUN_DIR/policy-swap.json]

RUN_DIR is an `hgcr train` folder with pretrained.pt and checkpoint.pt (checkpoints stay out of git).
"""

from __future__ import annotations

import argparse
import copy
import json
import statistics
from pathlib import Path

from common.algo.policy import Policy
from common.sim.env import ClothEnv
from common.sim.rollout import start_outcome
from common.tasks.starts import VALIDATION_SEED
from services.output import provenance


def with_selector(mu_from: Policy, h_from: Policy) -> Policy:
    """μ (and its normaliser) of one policy, H (with its own normaliser) of the other."""
    policy = copy.deepcopy(mu_from)
    policy.selector = copy.deepcopy(h_from.selector)
    return policy


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("run", type=Path)
    ap.add_argument("--task", required=True)
    ap.add_argument("--mode", default="simple")
    ap.add_argument("--episodes", type=int, default=30)
    ap.add_argument("--out", type=Path)
    a = ap.parse_args()
    pre = Policy.from_checkpoint(a.run / "pretrained.pt", a.task)
    fin = Policy.from_checkpoint(a.run / "checkpoint.pt", a.task)
    env = ClothEnv(task=a.task, mode=a.mode)
    out: dict = {"run": str(a.run), "task": a.task, "mode": a.mode, "seed": VALIDATION_SEED, "episodes": a.episodes,
                 **provenance()}
    for name, policy in [("final mu, final H", fin), ("final mu, pretrained H", with_selector(fin, pre)),
                         ("pretrained mu, final H", with_selector(pre, fin)), ("pretrained mu, pretrained H", pre)]:
        def act(state, p: Policy = policy) -> dict:
            return p.act(state, explore=False)

        runs = [start_outcome(env, act, VALIDATION_SEED + j) for j in range(a.episodes)]
        out[name] = {"mean": round(statistics.fmean(r[0] for r in runs), 3),
                     "success_rate": round(sum(r[4] > 0.9 for r in runs) / len(runs), 3)}
        print(name, out[name], flush=True)
    path = a.out or a.run / "policy-swap.json"
    path.write_text(json.dumps(out, indent=1) + "\n")


if __name__ == "__main__":
    main()
