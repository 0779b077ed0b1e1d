"""`hgcr experiment report DIR`: the paper's tables and curves, rebuilt from a grid's cells alone.

Every number comes from DIR/cells/*/result.json (the test rewards of each test epoch and episode);
the paper's figures beside them are the only typed-in numbers, marked as the paper's.
"""

from __future__ import annotations

import json
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from common.algo import metrics
from common.algo.hgcr import LATER_DEFAULTS, comparable
from common.algo.variants import ALGORITHMS
from services.experiment.grid import DEFAULT_ENGINE, cell_id, task_label
from services.output import digest

PAPER_GLOBAL = {1: (76.3, 4.8), 2: (60.1, 11.2), 3: (57.1, 11.9), 4: (57.8, 8.1), 5: (67.4, 6.7),
                6: (52.2, 14.0), 7: (52.4, 12.7), 8: (37.9, 10.6)}
"""The paper's global table (Table "Global Performance Metrics"): global average reward and std by code."""
PAPER_NMPC = {"demo": (76.3, 4.8), "nmpc": (76.1, 4.0)}
"""HGCR-DDPG trained with human (D_demo) and NMPC demonstrations: global average reward and std."""


def components(code: int) -> str:
    """An algorithm named by what it is made of (the paper's codes 2–7 are ambiguous; see the report)."""
    v = ALGORITHMS[code]
    parts = ["GABC" if v.gabc else None, "CPL" if v.cpl else None,
             {"htsk": "HTSK", "random": "random p_g", "uniform": "uniform p_g", "neural": "neural p_g"}[v.grasp]]
    return "Rainbow-DDPG + " + " + ".join(p for p in parts if p) if code != 1 else "HGCR-DDPG (GABC + CPL + HTSK)"


UNRECORDED = "an unrecorded machine (cells run before the runner wrote where they ran)"


@dataclass
class CellResult:
    algo: int
    task: str
    mode: str
    source: str
    demo_episodes: int
    seed: int
    rewards: np.ndarray
    """(test epochs, episodes): total test rewards."""
    rounds: list[int]
    best: float
    wall_s: float
    machine: str = ""
    """Where the cell ran (its cell.json; empty for cells run before it was recorded)."""
    engine: str = DEFAULT_ENGINE
    heldout: dict[str, Any] = field(default_factory=dict)
    """The cell's held-out evaluation (`hgcr train`'s result["heldout"]; empty for earlier cells)."""
    commit: str = "unknown"
    """The commit the cell's run started at ("unknown": a cell from before results recorded it)."""
    clean: bool | None = None
    settings: str = ""
    """A hash of the cell's resolved hyperparameters and schedule (what must match within one table)."""
    packages: dict[str, Any] = field(default_factory=dict)
    seconds: dict[str, float] = field(default_factory=dict)
    """Where the cell's time went (`hgcr train`'s result["seconds"]; empty for earlier cells)."""
    config: dict[str, Any] = field(default_factory=dict)
    """The cell's resolved hyperparameters (`HGCRConfig`)."""
    cpu_s: float | None = None
    """CPU seconds of its training run and held-out evaluation (`hgcr train`'s result["cpu_s"]; None for
    earlier cells)."""

    @property
    def core_s(self) -> float:
        """The cell's core-seconds: its training run and its held-out evaluation, measured as CPU time
        where the cell recorded it (wall time counts a paused run, or one that shared its core)."""
        return self.cpu_s if self.cpu_s is not None else self.wall_total_s

    @property
    def wall_total_s(self) -> float:
        """Wall seconds of its training run and its held-out evaluation (the clock of `seconds`)."""
        return self.wall_s + float(self.seconds.get("heldout", 0.0))

    @property
    def experiment(self) -> str:
        return f"{task_label(self.task, self.engine)}/{self.mode}/{self.source}-{self.demo_episodes}"

    @property
    def id(self) -> str:
        return cell_id(self.task, self.mode, self.source, self.demo_episodes, self.algo, self.seed, self.engine)


def load(out: Path) -> list[CellResult]:
    cells = []
    for res in sorted((out / "cells").glob("*/result.json")):
        cell = json.loads((res.parent / "cell.json").read_text())
        if cell.get("pipeline"):
            continue
        r = json.loads(res.read_text())
        settings = digest({"config": comparable(r.get("config") or {}), "schedule": r.get("schedule")})
        cells.append(CellResult(cell["algo"], cell["task"], cell["mode"], cell["source"], cell["demo_episodes"],
                                cell["seed"], np.asarray(r["test_rewards_all"], np.float64), r["test_rounds"],
                                float(r["best"]), float(r["wall_s"]), cell.get("machine", ""),
                                cell.get("engine", DEFAULT_ENGINE), r.get("heldout") or {},
                                r.get("commit", "unknown"), r.get("clean"), settings, r.get("packages") or {},
                                r.get("seconds") or {}, r.get("config") or {}, r.get("cpu_s")))
    return cells


def _named(cells: list[CellResult], most: int = 4) -> str:
    ids = sorted(c.id for c in cells)
    return ", ".join(ids[:most]) + (f" and {len(ids) - most} more" if len(ids) > most else "")


def mixtures(cells: list[CellResult]) -> list[str]:
    """What makes these cells not one experiment's: several commits, or within one task's table several
    sets of hyperparameters and schedule. Empty when they are one."""
    out = []
    commits: dict[str, list[CellResult]] = defaultdict(list)
    for c in cells:
        commits[c.commit].append(c)
    if len(commits) > 1:
        out.append("cells of " + str(len(commits)) + " commits: " + "; ".join(
            f"{k} ({len(v)} cells: {_named(v)})" for k, v in sorted(commits.items())))
    tasks: dict[str, dict[str, list[CellResult]]] = defaultdict(lambda: defaultdict(list))
    for c in cells:
        tasks[task_label(c.task, c.engine)][c.settings].append(c)
    for task, groups in sorted(tasks.items()):
        if len(groups) > 1:
            out.append(f"{task}: cells of {len(groups)} settings (hyperparameters or schedule): " + "; ".join(
                f"{k} ({len(v)} cells: {_named(v)})" for k, v in sorted(groups.items())))
    return out


def by_experiment(cells: list[CellResult]) -> dict[str, dict[int, np.ndarray]]:
    """experiment → algorithm → rewards (seeds, test epochs, episodes), seeds in order."""
    groups: dict[str, dict[int, list[CellResult]]] = defaultdict(lambda: defaultdict(list))
    for c in cells:
        groups[c.experiment][c.algo].append(c)
    out: dict[str, dict[int, np.ndarray]] = {}
    for exp, algos in sorted(groups.items()):
        out[exp] = {a: np.stack([c.rewards for c in sorted(cs, key=lambda c: c.seed)])
                    for a, cs in sorted(algos.items())}
    return out


def experiment_tables(groups: dict[str, dict[int, np.ndarray]]) -> dict[str, dict[int, dict[str, float]]]:
    """experiment → algorithm → R_avg, σ_avg and their ranks within the experiment."""
    out: dict[str, dict[int, dict[str, float]]] = {}
    for exp, algos in groups.items():
        s = {a: metrics.summary(r) | {"seeds": r.shape[0]} for a, r in algos.items()}
        r_rank = metrics.rank({a: v["R_avg"] for a, v in s.items()})
        s_rank = metrics.rank({a: v["sigma_avg"] for a, v in s.items()}, higher_is_better=False)
        out[exp] = {a: v | {"rank_R": r_rank[a], "rank_sigma": s_rank[a]} for a, v in s.items()}
    return out


def global_table(tables: dict[str, dict[int, dict[str, float]]], experiments: list[str]) -> dict[int, dict[str, float]]:
    """Per algorithm over ``experiments``: global average reward and std, average ranks."""
    out: dict[int, dict[str, float]] = {}
    algos = sorted({a for e in experiments for a in tables[e]})
    for a in algos:
        rows = [tables[e][a] for e in experiments if a in tables[e]]
        out[a] = {k: float(np.mean([r[k] for r in rows])) for k in ("R_avg", "sigma_avg", "rank_R", "rank_sigma")}
        out[a]["experiments"] = len(rows)
    return out


def _round(x: float, nd: int = 3) -> float | None:
    return round(x, nd) if x is not None and np.isfinite(x) else None


def _fmt(x: float | None, nd: int = 1) -> str:
    return "–" if x is None or not np.isfinite(x) else f"{x:.{nd}f}"


def plot_curves(exp: str, algos: dict[int, np.ndarray], rounds: list[int], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4), dpi=120)
    colors = plt.get_cmap("tab10")
    for i, (a, r) in enumerate(sorted(algos.items())):
        mean, std = metrics.smooth(metrics.curve(r)), metrics.smooth(metrics.std_curve(r))
        x = rounds[: len(mean)]
        ax.plot(x, mean, "-o", ms=3, color=colors(i), label=f"{a}: {ALGORITHMS[a].name} ({r.shape[0]} seeds)")
        ax.fill_between(x, mean - std, mean + std, color=colors(i), alpha=0.15)
    ax.set_xlabel("training rounds")
    ax.set_ylabel("R_avg^t (total test reward, smoothed, window 3)")
    ax.set_title(exp)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def heldout_table(cells: list[CellResult], exps: list[str], algos: list[int]) -> list[str]:
    """The headline: the final policy on the held-out starts, and its gain over the end of pre-training,
    as mean ± sample std over seeds; nothing where no cell of these experiments has one."""
    found = {(c.experiment, c.algo, c.seed): c.heldout for c in cells if c.heldout.get("final")}
    if not any(e == k[0] for k in found for e in exps):
        return []

    def cell(e: str, a: int) -> str:
        runs = [h for (exp, algo, _), h in sorted(found.items()) if exp == e and algo == a]
        if not runs:
            return "–"
        final = metrics.over_seeds([h["final"]["mean"] for h in runs])
        success = metrics.over_seeds([100 * h["final"]["success_rate"] for h in runs])
        gains = [h["gain"]["mean"] for h in runs if "gain" in h]
        sd = "" if final["std"] is None else f" ± {_fmt(final['std'])}"
        return (f"{_fmt(final['mean'])}{sd}, success {_fmt(success['mean'], 0)} %"
                + (f", gain {', '.join(f'{g:+.1f}' for g in gains)}" if gains else "") + f" ({len(runs)} seeds)")

    lines = ["| algorithm (held out: final policy, mean ± std over seeds; success; gain over the end of "
             "pre-training per seed) | " + " | ".join(e.split("/", 1)[1] for e in exps) + " |",
             "|---" * (len(exps) + 1) + "|"]
    lines += [f"| {a}: {components(a)} | " + " | ".join(cell(e, a) for e in exps) + " |" for a in algos]
    return lines + [""]


PAPER = {"depth": 50, "width": 16, "target_update": "interaction", "placement_frame": "base"}
"""What the paper says of the settings the deviations list compares (Algorithm 1, Section IV.A)."""


def deviations(cells: list[CellResult], configs: dict[str, dict[str, Any]]) -> list[str]:
    """One line per way these cells differ from the paper, each with the doc that measures or explains it."""
    engines = sorted({c.engine for c in cells})
    sources = sorted({c.source for c in cells})
    cfgs = list(configs.values())

    def value(c: dict[str, Any], key: str) -> Any:
        """A cell's setting; one from before the field existed: the value that does what the code did then."""
        head, _, tail = key.partition(".")
        v = c.get(head) if not tail else (c.get(head) or {}).get(tail)
        return LATER_DEFAULTS.get(key) if v is None else v

    def values(key: str) -> list[str]:
        return sorted({f"{v:g}" if isinstance(v, float) else str(v) for v in (value(c, key) for c in cfgs)})

    def per_task(key: str) -> str:
        """A setting's values, each with the tasks whose cells used it where the tasks differ in it."""
        tasks: dict[str, set[str]] = {}
        for c in cells:
            v = value(configs[c.id], key)
            tasks.setdefault(f"{v:g}" if isinstance(v, float) else str(v), set()).add(c.task)
        if len(tasks) == 1:
            return next(iter(tasks))
        return ", ".join(f"{v} ({', '.join(sorted(ts))})" for v, ts in sorted(tasks.items()))

    out = [f"- **Demonstrations**: {', '.join(sources)} (the paper's tables: human demonstrations; NMPC is its "
           "Algorithm 2, docs/nmpc.md; the person-like source is scripted, docs/experiments.md).",
           f"- **Cloth physics**: {', '.join(engines)} (the paper: PyBullet; MuJoCo's layers collide, docs/sim.md).",
           "- **Episodes end when the task is complete** (e_t ≤ 0.1, f_t ≥ 0.9) or after t_m actions (docs/sim.md).",
           "- **λ_bc**, exploration σ and the demonstration bonus: the paper gives no values; these cells use "
           f"λ_bc {per_task('lambda_bc')}, σ {', '.join(values('explore_sigma'))}, ε_D "
           f"{', '.join(values('demo_bonus'))} (docs/training.md, \"Why the policy fell after pre-training\")."]
    out.append(f"- **H's refits**: {', '.join(values('htsk.refit'))} (the paper does not say how H is retrained; "
               "docs/training.md, \"A cause found\").")
    nets = sorted({(c.get("depth"), c.get("width")) for c in cfgs})
    if nets != [(PAPER["depth"], PAPER["width"])]:
        out.append(f"- **Networks**: {', '.join(f'{d} × {w}' for d, w in nets)} hidden layers × units (the paper: "
                   "50 × 16; docs/training.md, \"What limits flattening\").")
    for key, doc in (("target_update", "targets soft-updated after every gradient step, where Algorithm 1 updates "
                                       "them once per interaction (docs/training.md, \"Defaults\")"),
                     ("placement_frame", "μ's placement in the grasp frame, where the paper's is in the base frame "
                                         "(docs/training.md, \"Placement frame\")")):
        if any(value(c, key) not in (None, PAPER[key]) for c in cfgs):
            out.append(f"- **{key}**: {doc}.")
    return out


def cost_line(cells: list[CellResult]) -> str:
    """Core-hours of these cells and, where they recorded it, the share of the simulator, the updates,
    the tests and the held-out evaluation."""
    text = f"{len(cells)} cells, {sum(c.core_s for c in cells) / 3600:.1f} core-hours"
    timed = [c for c in cells if c.seconds]
    if timed:
        total = sum(c.wall_total_s for c in timed)  # on the parts' own clock
        parts = {k: sum(float(c.seconds.get(k, 0.0)) for c in timed) for k in ("sim", "updates", "tests", "heldout")}
        text += (f"; of the {len(timed)} that recorded it: " + ", ".join(
            f"{name} {100 * v / total:.0f} %" for name, v in zip(
                ("the simulator in training rounds", "updates", "tests", "held-out evaluation"), parts.values())))
    return text


def _code_line(cells: list[CellResult], mixed: list[str]) -> str:
    """Which code made the cells, and with which packages."""
    commits = sorted({c.commit for c in cells})
    dirty = [c for c in cells if c.clean is False]
    if commits == ["unknown"]:
        text = "The cells do not record the commit they ran at (they were run before results recorded it)."
    elif len(commits) == 1:
        text = f"Every cell ran at commit {commits[0]}" + (
            f" ({len(dirty)} of them from a tree with uncommitted changes: {_named(dirty)})." if dirty
            else ", from a clean tree.")
    else:
        text = "Cells of several commits, built with `--mixed`."
    if mixed:
        text += " Mixed: " + " | ".join(mixed) + "."
    pk = sorted({json.dumps(c.packages, sort_keys=True) for c in cells if c.packages})
    if len(pk) == 1:
        text += " Packages: " + ", ".join(f"{k} {v}" for k, v in json.loads(pk[0]).items() if v) + "."
    elif pk:
        text += f" The cells ran with {len(pk)} different sets of package versions (their result.json)."
    return text


def report(out: Path, mixed: bool = False) -> dict[str, Any]:
    """Write DIR/report.md and DIR/img/*.png from DIR's finished cells; returns the figures. Cells of
    several commits, or of several settings in one task's table, are refused unless ``mixed``."""
    stamp = out / "grid.yaml"
    if not stamp.is_file():
        raise FileNotFoundError(f"{out} holds no grid run (no {stamp}); run `hgcr experiment run` first")
    grid = yaml.safe_load(stamp.read_text())
    cells = load(out)
    if not cells:
        raise ValueError(f"{out} has no finished cells yet")
    mix = mixtures(cells)
    if mix and not mixed:
        raise ValueError(f"{out} holds cells that are not one experiment: " + " | ".join(mix)
                         + ". Rerun those cells at one commit, or pass --mixed to build the report anyway "
                         "(it then names them)")
    groups = by_experiment(cells)
    tables = experiment_tables(groups)
    bests: dict[tuple[str, int], list[float]] = defaultdict(list)
    for c in sorted(cells, key=lambda c: c.seed):
        bests[(c.experiment, c.algo)].append(round(c.best, 3))
    rounds = {c.experiment: c.rounds for c in cells}
    img = out / "img"
    img.mkdir(exist_ok=True)
    lines: list[str] = [f"# Experiment report: {grid.get('name', 'grid')}", ""]
    p = grid["protocol"]
    n_test = 1 + p["pretrain_rounds"] // p["pretrain_test_every"] + p["epochs"]
    lines += [
        f"Built by `hgcr experiment report {out}` from {len(cells)} finished cells "
        f"(`hgcr experiment run GRID.yaml --out {out}`; the grid as run is `{stamp.name}`).", "",
        f"**Scale.** {p['pretrain_rounds']} pre-training rounds tested every {p['pretrain_test_every']}, "
        f"{p['epochs']} epochs of {p['rounds_per_epoch']} rounds, {p['test_episodes']} test episodes per test "
        f"epoch ({n_test} test epochs); t_n {p.get('updates_per_step') or 'the paper’s (80 / 40 / 20)'}; "
        f"hyperparameter overrides {p.get('set') or 'none'}. The paper: 20 rounds tested every 5, 30 epochs of "
        "20 rounds, 10 test episodes, 35 test epochs, 3 seeds.", "",
        f"**Machine.** The cells ran on {'; '.join(sorted({c.machine or UNRECORDED for c in cells}))}. "
        f"Cost: {cost_line(cells)}.", "",
        f"**Code.** {_code_line(cells, mix)}", "",
        "**Where these cells differ from the paper** (each line names the doc that measures or explains it):", "",
        *deviations(cells, {c.id: c.config for c in cells}), "",
        "**Test reward** = the total reward of a test episode (the paper's R_j); R_avg = mean over test epochs "
        "of R_avg^t (the mean over seeds of each seed's 10-episode mean); σ_avg = mean over test epochs of the "
        "sample standard deviation over seeds (ddof 1; the paper does not say which; none for one seed); "
        "ranks within an experiment (1 = best; for σ, 1 = smallest).", "",
        "**Algorithm codes.** Tables name each algorithm by its parts. Codes 1 (HGCR-DDPG) and 8 (Rainbow-DDPG) "
        "are the paper's; 2–7 follow the order of the paper's list of compared algorithms (docs/training.md), "
        "and the comparison of 2–7 with the paper's global table assumes that mapping. Read that way the "
        "paper's table contradicts its text (code 5, CPL + uniform p_g, scores 67.4, above code 3's 57.1 for "
        "CPL + HTSK, while the text credits HTSK), so the rows 2–7 beside the paper's are a guess at its codes.", "",
    ]
    # --- per-task tables (the supplementary tables) ---
    by_task: dict[str, list[str]] = defaultdict(list)
    for exp in tables:
        by_task[exp.split("/")[0]].append(exp)
    figures: dict[str, Any] = {"experiments": {}}
    for task, exps in by_task.items():
        lines += [f"## {task}", ""]
        algos = sorted({a for e in exps for a in tables[e]})
        for what, key, rank_key in (("R_avg / rank", "R_avg", "rank_R"), ("σ_avg / rank", "sigma_avg", "rank_sigma")):
            lines.append(f"| algorithm ({what}) | " + " | ".join(f"{e.split('/', 1)[1]}" for e in exps) + " | average |")
            lines.append("|---" * (len(exps) + 2) + "|")
            for a in algos:
                row = [tables[e].get(a) for e in exps]
                vals = [r[key] for r in row if r]
                ranks = [r[rank_key] for r in row if r]
                cells_txt = [f"{_fmt(r[key])} / {_fmt(r[rank_key])}" if r else "–" for r in row]
                lines.append(f"| {a}: {components(a)} | " + " | ".join(cells_txt)
                             + f" | {_fmt(float(np.mean(vals)))} / {_fmt(float(np.mean(ranks)))} |")
            lines.append("")
        # the best test epoch of each seed (the figure the paper's "learns the task" claims rest on)
        lines.append("| algorithm (best test reward of each seed) | " + " | ".join(e.split("/", 1)[1] for e in exps) + " |")
        lines.append("|---" * (len(exps) + 1) + "|")
        for a in algos:
            lines.append(f"| {a}: {components(a)} | " + " | ".join(
                ", ".join(_fmt(b) for b in bests[(e, a)]) if (e, a) in bests else "–" for e in exps) + " |")
        lines.append("")
        lines += heldout_table(cells, exps, algos)
        seeds = {e: sorted({v["seeds"] for v in tables[e].values()}) for e in exps}
        lines += [f"Cost of this task's cells: {cost_line([c for c in cells if task_label(c.task, c.engine) == task])}.", ""]
        lines += ["Seeds per cell: " + "; ".join(f"{e.split('/', 1)[1]}: {', '.join(map(str, s))}"
                                                 for e, s in seeds.items()), ""]
        for e in exps:
            png = img / (e.replace("/", "_") + ".png")
            plot_curves(e, groups[e], rounds[e], png)
            lines += [f"![{e}](img/{png.name})", ""]
            figures["experiments"][e] = {str(a): {k: _round(v) for k, v in t.items()} | {"best": bests[(e, a)]}
                                         for a, t in tables[e].items()}
    # --- the global table ---
    full = [e for e in tables if len(tables[e]) == len(ALGORITHMS)]
    lines += ["## Global table", ""]
    if full:
        g = global_table(tables, full)
        figures["global"] = {str(a): {k: _round(v) for k, v in r.items()} for a, r in g.items()}
        sources = sorted({e.split("/")[2].rsplit("-", 1)[0] for e in full})
        lines += [f"Over the {len(full)} experiment(s) that ran all eight algorithms ({', '.join(full)}), from "
                  f"{' and '.join(sources)} demonstrations; the paper's table beside it was trained on human "
                  "demonstrations:", "",
                  "| code | algorithm | global average reward | global average std | average reward rank | "
                  "average std rank | the paper's reward / std |", "|---|---|---|---|---|---|---|"]
        for a, r in g.items():
            pr, ps = PAPER_GLOBAL[a]
            lines.append(f"| {a} | {components(a)} | {_fmt(r['R_avg'])} | {_fmt(r['sigma_avg'])} | "
                         f"{_fmt(r['rank_R'])} | {_fmt(r['rank_sigma'])} | {pr} / {ps} |")
        lines.append("")
    else:
        lines += ["No experiment of this grid ran all eight algorithms yet.", ""]
    both = [e for e in tables if 1 in tables[e] and 8 in tables[e]]
    # a ratio of averages means something only where both learn: a negative R_avg in the average
    # (a task neither learns) pulls the ratio wherever its sign takes it
    learns = [e for e in both if tables[e][1]["R_avg"] > 0 and tables[e][8]["R_avg"] > 0]
    left_out = [e for e in both if e not in learns]
    if both:
        figures["headline"] = {"experiments": learns, "left_out": left_out}
        lines += [f"**Headline: HGCR-DDPG (1) against Rainbow-DDPG (8)**, over the {len(learns)} experiment(s) "
                  f"with both where both have a positive R_avg ({', '.join(learns) or 'none'})"
                  + ("; left out, where one of them does not learn (R_avg ≤ 0): "
                     + ", ".join(f"{e} ({_fmt(tables[e][1]['R_avg'])} / {_fmt(tables[e][8]['R_avg'])})"
                                 for e in left_out) if left_out else "") + ":"]
        if learns:
            g18 = global_table({e: {a: tables[e][a] for a in (1, 8)} for e in learns}, learns)
            r1, r8 = g18[1], g18[8]
            ratio_r = r1["R_avg"] / r8["R_avg"]
            ratio_s = r1["sigma_avg"] / r8["sigma_avg"] if r8["sigma_avg"] else float("nan")
            figures["headline"] |= {"R_avg_1": round(r1["R_avg"], 3), "R_avg_8": round(r8["R_avg"], 3),
                                    "sigma_avg_1": _round(r1["sigma_avg"]), "sigma_avg_8": _round(r8["sigma_avg"]),
                                    "reward_ratio": round(ratio_r, 3), "std_ratio": _round(ratio_s)}
            lines[-1] += (f" HGCR-DDPG {_fmt(r1['R_avg'])} ± {_fmt(r1['sigma_avg'])}, Rainbow-DDPG "
                          f"{_fmt(r8['R_avg'])} ± {_fmt(r8['sigma_avg'])}: reward ratio **{_fmt(ratio_r, 2)}×** "
                          f"(the paper: 2.01×), std ratio **{_fmt(100 * ratio_s, 0)} %** (the paper: 45 %).")
        else:
            figures["headline"] |= {"reward_ratio": None, "std_ratio": None}
            lines[-1] += " none, so no ratio is given."
        lines.append("")
    # --- demonstration sources ---
    pairs: dict[tuple[str, str, str], dict[str, np.ndarray]] = defaultdict(dict)
    for e, _t in tables.items():
        task, mode, src = e.split("/")
        source, n = src.rsplit("-", 1)
        if 1 in groups[e]:
            pairs[(task, mode, n)][source] = groups[e][1]
    comp = {k: v for k, v in pairs.items() if len(v) > 1}
    if comp:
        lines += ["## Demonstration sources (HGCR-DDPG)", "",
                  "| experiment | source | R_avg | σ_avg | vs nmpc: reward % / std % | RCS | RDT | RPC | SCS | SDT | SPC |",
                  "|---|---|---|---|---|---|---|---|---|---|---|"]
        figures["sources"] = {}
        for (task, mode, n), srcs in sorted(comp.items()):
            ref = srcs.get("nmpc")
            for source, rewards in sorted(srcs.items()):
                s = metrics.summary(rewards)
                line = f"| {task}/{mode}/{n} | {source} | {_fmt(s['R_avg'])} | {_fmt(s['sigma_avg'])} |"
                if ref is not None and source != "nmpc" and ref.shape[1] == rewards.shape[1]:
                    sr = metrics.summary(ref)
                    sim = metrics.similarity(ref, rewards)
                    pct = (_fmt(100 * sr['R_avg'] / s['R_avg'], 1) if sr["R_avg"] > 0 and s["R_avg"] > 0
                           else "– (R_avg ≤ 0)")  # no ratio of negative averages
                    line += (f" {pct} / {_fmt(100 * sr['sigma_avg'] / s['sigma_avg'], 1)} | "
                            + " | ".join(_fmt(sim[k], 3) for k in ("RCS", "RDT", "RPC", "SCS", "SDT", "SPC")) + " |")
                    figures["sources"][f"{task}/{mode}/{n}/{source}"] = {k: round(v, 4) for k, v in sim.items()}
                else:
                    line += " – | – | – | – | – | – | – |"
                lines.append(line)
        lines += ["", "The paper (human D_demo against D_NMPC): NMPC reaches 99.7 % of the reward (76.1 against "
                  "76.3) with 83.3 % of the std (4.0 against 4.8). The person-like source here is scripted (grasps "
                  "chosen by the cloth's pose, `hgcr sim person`), not a person: this compares NMPC with a "
                  "scripted teacher, not with the paper's human demonstrations.", ""]
    # --- the distributed pipeline against the reference trainer ---
    pipe = sorted((out / "cells").glob("pipeline-*/result.json"))
    if pipe:
        lines += ["## The distributed pipeline against the reference trainer", "",
                  "The same dataset, algorithm and seed on `hgcr up` (the learner preloads the dataset; actors "
                  "test every 5th episode, from their own start states): the mean of its last 10 test episodes "
                  "and the best mean of 10 consecutive ones, beside the trainer cell's last and best test epoch "
                  "(total rewards).", "",
                  "| cell | pipeline: test episodes | last 10 | best 10 | updates | wall | trainer: last | best |",
                  "|---|---|---|---|---|---|---|---|"]
        figures["pipeline"] = {}
        trainer = {c.id: c for c in cells}
        for res in pipe:
            r = json.loads(res.read_text())
            tr = np.asarray(r.get("test_rewards", []), np.float64)
            last = float(tr[-10:].mean()) if len(tr) else float("nan")
            best = max((float(tr[i:i + 10].mean()) for i in range(max(len(tr) - 9, 1))), default=float("nan")) \
                if len(tr) else float("nan")
            trained = trainer.get(res.parent.name.removeprefix("pipeline-"))
            t_last = float(trained.rewards[-1].mean()) if trained else float("nan")
            t_best = float(trained.rewards.mean(axis=1).max()) if trained else float("nan")
            figures["pipeline"][res.parent.name] = {"test_episodes": len(tr), "last10": round(last, 3),
                                                    "best10": round(best, 3), "trainer_last": round(t_last, 3),
                                                    "trainer_best": round(t_best, 3)}
            lines.append(f"| {res.parent.name.removeprefix('pipeline-')} | {len(tr)} | {_fmt(last)} | {_fmt(best)} | "
                         f"{r.get('updates', 0)} | {r.get('wall_s', 0):.0f} s | {_fmt(t_last)} | {_fmt(t_best)} |")
        lines.append("")
    notes = out / "notes.md"
    if notes.is_file():  # what the runs showed and why, written by whoever ran them; figures from above
        lines += ["## Findings", "", notes.read_text().strip(), ""]
    path = out / "report.md"
    path.write_text("\n".join(lines) + "\n")
    return {"report": str(path), "cells": len(cells), "experiments": len(tables)} | figures
