"""`hgcr up`: the whole system on one machine — an embedded router and every service as a process."""

from __future__ import annotations

import json
import logging
import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from rich.live import Live
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table
from rich.console import Group

from common.bus import keys
from common.bus.config import BusSettings, open_session
from common.bus.liveliness import PresenceWatcher
from common.bus.lifecycle import MetricsWatcher
from common.bus.router import EmbeddedRouter
from services.tools.output import console, last_json

log = logging.getLogger(__name__)


@dataclass
class Proc:
    name: str
    kind: str
    args: list[str]
    popen: subprocess.Popen | None = None
    log_path: Path | None = None
    result: dict[str, Any] = field(default_factory=dict)


@dataclass
class UpConfig:
    task: str = "diagonal-fold"
    mode: str = "simple"
    algo: str = "1"
    actors: int = 2
    demo_workers: int = 1
    demo_episodes: int = 10
    """Episodes each demonstration worker contributes (NMPC: kept episodes)."""
    demos: str = "nmpc"
    """Demonstration workers: ``nmpc`` (services/nmpc_demo, the paper's) or ``oracle`` (scripted)."""
    duration: float = 0.0
    out: Path = Path("runs/up")
    run: str = "up"
    listen: str = "tcp/127.0.0.1:7447"
    seed: int = 0
    depth: int = 50
    width: int = 16
    test_every: int = 5


def _service_cmd(service: str, *args: str) -> list[str]:
    return [sys.executable, "-m", f"services.{service}", *args, "--json"]


def plan(c: UpConfig) -> list[Proc]:
    common = ["--run", c.run]
    procs = [
        Proc("recorder", "recorder", _service_cmd("recorder", *common, "--out", str(c.out / "logs"),
                                                  "--config-json", json.dumps({"task": c.task, "mode": c.mode,
                                                                               "algo": c.algo, "seed": c.seed}))),
        Proc("learner", "learner", _service_cmd(
            "learner", *common, "--task", c.task, "--mode", c.mode, "--algo", c.algo, "--seed", str(c.seed),
            "--depth", str(c.depth), "--width", str(c.width), "--checkpoint-dir", str(c.out / "checkpoints"),
            "--catch-up", str(c.out / "logs"),
            "--min-demos", str(max(1, min(20, c.demo_workers * c.demo_episodes)) if c.demo_workers else 1))),
    ]
    if c.demos not in ("nmpc", "oracle"):
        raise ValueError(f"demos must be 'nmpc' or 'oracle', got {c.demos!r}")
    for i in range(c.demo_workers):
        seeds = ["--worker", f"demo-{i}", "--seed", str(c.seed + 1000 + i), "--episodes", str(c.demo_episodes)]
        if c.demos == "nmpc":
            cmd = _service_cmd("nmpc_demo", *common, "--task", c.task, *seeds)
        else:
            cmd = _service_cmd("actor", *common, "--task", c.task, "--mode", c.mode, "--policy", "oracle", *seeds)
        procs.append(Proc(f"demo-{i}", "demo", cmd))
    for i in range(c.actors):
        procs.append(Proc(f"actor-{i}", "actor", _service_cmd(
            "actor", *common, "--task", c.task, "--mode", c.mode, "--worker", f"actor-{i}", "--seed", str(c.seed + i),
            "--test-every", str(c.test_every))))
    return procs


def status_table(values: dict[str, dict[str, float]], procs: list[Proc]) -> Table:
    """One row per process from the newest metrics of each (see MetricsWatcher)."""
    t = Table(title="hgcr up", expand=False)
    for col in ("process", "state", "transitions", "episodes", "last return", "test reward", "details"):
        t.add_column(col)
    for p in procs:
        rc = p.popen.poll() if p.popen else None
        state = "running" if rc is None else f"exited {rc}"
        if p.kind in ("actor", "demo"):
            v = values.get(f"{'demo' if p.kind == 'demo' else 'actor'}/{p.name}", {})
            t.add_row(p.name, state, f"{v.get('transitions', 0):.0f}", f"{v.get('episodes', 0):.0f}",
                      f"{v.get('last_return', 0):.1f}", f"{v.get('last_test_reward', 0):.1f}" if v.get("test_episodes") else "-",
                      f"policy v{v.get('policy_version', -1):.0f}")
        elif p.kind == "learner":
            v = values.get("learner/learner-0", {})
            t.add_row(p.name, state, f"{v.get('received', 0):.0f}", "", f"{v.get('mean_train_return', 0):.1f}",
                      f"{v.get('test_reward', float('nan')):.1f}",
                      f"buffer {v.get('buffer', 0):.0f} (demos {v.get('demos', 0):.0f}) · {v.get('updates', 0):.0f} "
                      f"updates · {v.get('updates_per_s', 0):.0f}/s · weights v{v.get('weights_version', 0):.0f} · "
                      f"lag {v.get('policy_lag', 0):.1f} · behind {v.get('behind', 0):.0f} · workers {v.get('workers', 0):.0f}")
        else:
            v = values.get("recorder/recorder-0", {})
            t.add_row(p.name, state, f"{v.get('messages', 0):.0f} msgs", "", "", "",
                      f"{v.get('bytes', 0) / 1e6:.1f} MB in {v.get('files', 0):.0f} file(s)")
    return t


def _start(p: Proc, env: dict[str, str], logs: Path) -> None:
    p.log_path = logs / f"{p.name}.log"
    p.popen = subprocess.Popen(p.args, env=env, stdout=subprocess.PIPE, stderr=open(p.log_path, "w"), text=True,
                               start_new_session=True)


def _stop(procs: list[Proc], timeout: float = 60.0) -> None:
    for p in procs:
        if p.popen and p.popen.poll() is None:
            p.popen.send_signal(signal.SIGTERM)
    for p in procs:
        if not p.popen:
            continue
        try:
            out, _ = p.popen.communicate(timeout=timeout)
        except subprocess.TimeoutExpired:
            log.warning("%s did not stop within %.0f s; killing it", p.name, timeout)
            p.popen.kill()
            out, _ = p.popen.communicate()
        p.result = last_json(out) or p.result


def up(c: UpConfig) -> dict[str, Any]:
    c.out.mkdir(parents=True, exist_ok=True)
    logs = c.out / "process-logs"
    logs.mkdir(exist_ok=True)
    router = EmbeddedRouter(c.listen).start()
    env = {k: v for k, v in os.environ.items() if not k.startswith("ZENOH_")}
    env.update(ZENOH_CONNECT=c.listen, PYTHONUNBUFFERED="1")
    procs = plan(c)
    session = open_session(BusSettings(connect=[c.listen]))
    status = MetricsWatcher(session, c.run)
    stop = threading.Event()
    previous = {s: signal.signal(s, lambda *_: stop.set()) for s in (signal.SIGINT, signal.SIGTERM)}
    start = time.monotonic()
    watcher = PresenceWatcher(session, c.run)
    try:
        core = [p for p in procs if p.kind in ("learner", "recorder")]
        for p in core:
            _start(p, env, logs)
        # workers start once the learner and the recorder are subscribed, so nothing they send is missed
        need = {"learner/learner-0", "recorder/recorder-0"}
        with console.status("starting the learner and the recorder…"):
            if not watcher.wait_for(lambda alive: need <= alive, timeout=120):
                raise RuntimeError(f"the learner or the recorder did not come up within 120 s; see {logs}")
        for p in procs:
            if p not in core:
                _start(p, env, logs)
        bar = Progress(TextColumn("run {task.description}"), BarColumn(), TimeElapsedColumn(), console=console)
        job = bar.add_task(c.run, total=c.duration or None)
        with Live(Group(status_table(status.snapshot(), procs), bar), console=console, refresh_per_second=2, transient=False) as live:
            while not stop.is_set():
                elapsed = time.monotonic() - start
                bar.update(job, completed=elapsed)
                live.update(Group(status_table(status.snapshot(), procs), bar))
                if c.duration and elapsed >= c.duration:
                    break
                if any(p.popen.poll() is not None for p in core):
                    console.log("[red]a core service exited; stopping the run[/red] (see process-logs/)")
                    break
                stop.wait(0.5)
        # stop order: workers first (they flush what they sent), then the learner, then the recorder
        workers = [p for p in procs if p.kind in ("actor", "demo")]
        _stop(workers)
        time.sleep(1.0)  # let the last transitions reach the learner and the recorder
        _stop([p for p in procs if p.kind == "learner"])
        time.sleep(0.5)
        _stop([p for p in procs if p.kind == "recorder"])
    finally:
        for s, h in previous.items():
            signal.signal(s, h)
        for p in procs:
            if p.popen and p.popen.poll() is None:
                p.popen.kill()
        status.close()
        watcher.close()
        session.close()
        router.close()
    return summarise(c, procs, time.monotonic() - start)


def summarise(c: UpConfig, procs: list[Proc], wall: float) -> dict[str, Any]:
    sent: dict[str, int] = {}
    for p in procs:
        if p.kind in ("actor", "demo") and p.result:
            source = "demo" if p.kind == "demo" else "actor"
            sent[keys.transitions(c.run, source, p.name)] = int(p.result.get("transitions", 0))
    learner = next((p.result for p in procs if p.kind == "learner"), {})
    recorder = next((p.result for p in procs if p.kind == "recorder"), {})
    recorded = {k: v for k, v in recorder.get("per_key", {}).items() if "/transitions/" in k}
    result = {
        "run": c.run, "task": c.task, "wall_s": round(wall, 1), "sent": sent,
        "received": learner.get("received_per_sender", {}), "recorded": recorded,
        "updates": int(learner.get("updates", 0)), "weights_version": int(learner.get("weights_version", 0)),
        "test_rewards": learner.get("test_rewards", []), "missing": learner.get("missing"),
        "decode_errors": learner.get("decode_errors"), "logs": recorder.get("files", []),
        "checkpoint": str(c.out / "checkpoints" / "learner.pt"),
        "exit_codes": {p.name: (p.popen.returncode if p.popen else None) for p in procs},
        "process_logs": str(c.out / "process-logs"),
    }
    if result["test_rewards"]:
        result["curve_png"] = str(plot_tests(result["test_rewards"], c.out / "test_rewards.png", c))
    return result


def plot_tests(rewards: list[float], path: Path, c: UpConfig) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4), dpi=120)
    ax.plot(range(1, len(rewards) + 1), rewards, "o-", color="tab:red", alpha=0.7)
    ax.axhline(80, color="grey", ls=":", lw=1)
    ax.set_xlabel("test episode (in arrival order)")
    ax.set_ylabel("final reward")
    ax.set_title(f"hgcr up · {c.task}/{c.mode} · algo {c.algo} · {c.actors} actors")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path
