"""Perception on frames its own renderer does not make, at scale: every case of
tests/test_perception_scenes.py (tests/scenes.py's generator: a tilted eye-to-hand camera, wood grain,
checkered tables, striped cloth, shadows, exposure, an arm, a hand or a block over a corner, depth
holes and flying pixels, a table that moved) over many random cameras and poses, each ending measured
(with its error against the truth) or refused (with the gate that refused it).

    python experiments/perception_scenes.py --seeds 30 > docs/results/perception-gates/scenes.json
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections import defaultdict
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
import test_perception_scenes as T  # noqa: E402  (the cases and their truth)

from services.output import provenance  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=30)
    args = ap.parse_args()
    stamp = provenance()  # the code that runs is the code at the start
    cases: dict[str, dict] = {}
    errors_all: list[float] = []
    t0 = time.perf_counter()
    for name in T.MEASURED + list(T.REFUSED) + T.EITHER:
        gates_seen: dict[str, int] = defaultdict(int)
        errs: list[float] = []
        measured = 0
        for seed in range(args.seeds):
            sc, task, seen, reasons = T._outcome(name, seed)
            if reasons:
                for g in sorted({r.split(":")[0] for r in reasons}):
                    gates_seen[g] += 1
                continue
            measured += 1
            e = T._errors(sc, task, seen)
            errs += e.tolist()
        errors_all += errs
        a = 1000 * np.array(errs) if errs else np.zeros(0)
        cases[name] = {"expected": "measured" if name in T.MEASURED else
                       (f"refused ({T.REFUSED[name]})" if name in T.REFUSED else "either"),
                       "frames": args.seeds, "measured": measured, "refused": args.seeds - measured,
                       "refused_by": dict(gates_seen),
                       "endpoint_error_mm": ({"median": round(float(np.median(a)), 2),
                                              "p95": round(float(np.percentile(a, 95)), 2),
                                              "max": round(float(a.max()), 2)} if len(a) else None)}
    a = 1000 * np.array(errors_all)
    print(json.dumps({
        "command": f"python experiments/perception_scenes.py --seeds {args.seeds} > "
                   "docs/results/perception-gates/scenes.json",
        **stamp,
        "seconds": round(time.perf_counter() - t0, 1),
        "what": "per case, frames measured (error of each endpoint against the truth: the nearest true corner "
                "in 3-D for the folds, the true outline for flattening's points) or refused (the gates that "
                "refused it); a measured frame above 5 mm is a silent error",
        "all_measured_endpoints_mm": {"n": int(len(a)), "median": round(float(np.median(a)), 2),
                                      "p95": round(float(np.percentile(a, 95)), 2), "max": round(float(a.max()), 2),
                                      "over_5mm": int((a > 5).sum()), "over_20mm": int((a > 20).sum())},
        "cases": cases}, indent=1))


if __name__ == "__main__":
    main()
