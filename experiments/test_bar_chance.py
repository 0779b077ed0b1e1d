"""How often a policy's own test falls below the issue's no-collapse bar by chance (docs/training.md,
"μ anchored to its pre-trained weights"): a test is one policy greedily from ten starts, so a run's
final policy, drawn ten held-out returns at a time, says how likely a dip below 0.8 × the test at the
end of pre-training is when the policy does not change. Writes one JSON file and prints it:

    python experiments/test_bar_chance.py docs/results/learning/axis-fin-s{0,1,2} \\
        docs/results/learning/axis-anchor1-s{0,1,2} --out docs/results/learning/test-bar-chance.json

Each run folder holds `result.json` (its tests) and `heldout-final/eval.json` (its final policy's
returns on the held-out starts, seeds 3,000,000 + j).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from services.output import commit, machine


def chance(run: Path, draws: int, test_episodes: int, seed: int) -> dict:
    """The bar of one run, and the chance that a test of its final policy falls below it."""
    result = json.loads((run / "result.json").read_text())
    rounds, tests = result["test_rounds"], result["test_rewards"]
    end = result["schedule"]["pretrain_rounds"]
    at_end = tests[rounds.index(end)]
    after = [t for r, t in zip(rounds, tests) if r > end]
    returns = np.asarray(json.loads((run / "heldout-final" / "eval.json").read_text())["returns"], float)
    bar = 0.8 * at_end
    test_episodes = test_episodes or result["schedule"]["test_episodes"]
    means = np.random.default_rng(seed).choice(returns, (draws, test_episodes)).mean(axis=1)
    p = float((means < bar).mean())
    return {"run": run.name, "test_episodes": test_episodes, "test_at_end_of_pretraining": at_end, "bar": bar,
            "tests_after": len(after), "lowest_test_after": min(after), "final_heldout_mean": float(returns.mean()),
            "p_one_test_below": p, "p_every_test_passes": (1 - p) ** len(after)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("runs", nargs="+", type=Path)
    ap.add_argument("--draws", type=int, default=100_000)
    ap.add_argument("--test-episodes", type=int, default=0, help="starts per test (0: the run's own)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path)
    a = ap.parse_args()
    rows = [chance(r, a.draws, a.test_episodes, a.seed) for r in a.runs]
    sha, clean = commit()
    out = {"commit": sha, "clean": clean, "machine": machine(), "draws": a.draws,
           "seed": a.seed, "runs": rows}
    text = json.dumps(out, indent=1)
    if a.out:
        a.out.parent.mkdir(parents=True, exist_ok=True)
        a.out.write_text(text + "\n")
    print(text)


if __name__ == "__main__":
    main()
