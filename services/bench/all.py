"""`hgcr bench all`: every benchmark in one run, one JSON file.

Each benchmark runs as its own `hgcr bench NAME --json` process, one after another (they time the
machine's cores, so never two at once), and its JSON object goes under its name, with the machine
and the commit it measured. `nmpc-flatten` is `hgcr bench nmpc --task flatten`; with `nmpc` beside it
the result carries `nmpc_flatten_to_diagonal`, the ratio of their median solves.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, get_args

from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from services.bench.settings import BenchName
from services.output import commit, console, last_json

BENCHES: tuple[str, ...] = get_args(BenchName)
ARGS = {"nmpc-flatten": ["nmpc", "--task", "flatten"]}
"""CLI arguments of the entries that are not simply `hgcr bench NAME`."""


def run(names: tuple[str, ...] = BENCHES, out: Path | None = None, timeout_s: float = 1800) -> dict[str, Any]:
    from services.output import machine

    result: dict[str, Any] = {"started": datetime.now(UTC).isoformat(timespec="seconds"),
                              "machine": machine(), "commit": commit()[0], "benches": {}, "failed": {}}
    with Progress(TextColumn("bench {task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                  console=console) as bar:
        job = bar.add_task("all", total=len(names))
        for name in names:
            bar.update(job, description=name)
            start = time.monotonic()
            try:
                proc = subprocess.run([sys.executable, "-m", "services.cli", "bench", *ARGS.get(name, [name]), "--json"],
                                      capture_output=True, text=True, timeout=timeout_s)
                figures = last_json(proc.stdout)
                if proc.returncode != 0 or not figures:
                    tail = (proc.stderr or "").strip().splitlines()[-3:]
                    result["failed"][name] = f"exit {proc.returncode}: {' / '.join(tail)}"
                else:
                    result["benches"][name] = figures | {"bench_wall_s": round(time.monotonic() - start, 1)}
            except subprocess.TimeoutExpired:
                result["failed"][name] = f"no result within {timeout_s:.0f} s"
            bar.console.log(f"{name}: {'failed' if name in result['failed'] else 'done'} "
                            f"({time.monotonic() - start:.0f} s)")
            bar.advance(job)
    nmpc, flat = result["benches"].get("nmpc"), result["benches"].get("nmpc-flatten")
    if nmpc and flat:  # the target: flattening's median solve at most twice the diagonal fold's
        result["nmpc_flatten_to_diagonal"] = round(flat["solve_s_median"] / nmpc["solve_s_median"], 3)
    if out is not None:
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(result, indent=1))
        result["out"] = str(out)
    return result
