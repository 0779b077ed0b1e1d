"""`hgcr experiment run`: every cell of a grid through the reference trainer, resumable.

DIR/
  grid.yaml            the grid as first run (a later run may add cells, not change the protocol)
  demos/<task>-<source>[-<engine>].mcap   one demonstration dataset per task, source and engine
                       (the engine's name only where it is not pybullet), made once
  cells/<cell id>/     one `hgcr train` run: result.json (written last, so its presence means
                       finished), checkpoint.pt, curve.png, train.log, command.txt
  cells/pipeline-<cell id>/   a pipeline cell: one `hgcr up` run (up.json, up.log, logs, checkpoints)
  claims/<job>         "host pid" of the runner that runs a cell or makes a dataset now

Each cell is a separate `hgcr train` process (single-threaded torch), so a cell can be rerun by hand
with the command in its command.txt; as many run at once as there are cores. A stopped grid (Ctrl-C,
a closed session) resumes where it stopped: finished cells are kept, unfinished ones go on from their
last test (`hgcr train --resume`), so a cell longer than a session still finishes.
Several runners may work on one DIR at once (a second terminal, a second machine on a shared disk):
each job is claimed before it starts, so no two runners run the same cell or make the same dataset.
"""

from __future__ import annotations

import json
import logging
import math
import os
import shlex
import shutil
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from common.bus.router import free_tcp_endpoint
from services.experiment.grid import DEFAULT_ENGINE, Cell, Grid, PipelineCell, task_label
from services.output import console, machine

log = logging.getLogger(__name__)

THREAD_ENV = {k: "1" for k in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS")}


def _hgcr() -> list[str]:
    return [sys.executable, "-m", "services.cli"]


def _dataset_name(task: str, source: str, engine: str) -> str:
    return f"{task}-{source}" + ("" if engine == DEFAULT_ENGINE else f"-{engine}")


def dataset_path(out: Path, task: str, source: str, engine: str = DEFAULT_ENGINE) -> Path:
    return out / "demos" / f"{_dataset_name(task, source, engine)}.mcap"


def cell_claim(out: Path, cell: Cell | PipelineCell) -> Path:
    return out / "claims" / cell.id


def dataset_claim(out: Path, task: str, source: str, engine: str = DEFAULT_ENGINE) -> Path:
    return out / "claims" / f"demos-{_dataset_name(task, source, engine)}"


def claim_held(path: Path) -> bool:
    """Whether a live runner holds the claim ``path``. A claim of another host cannot be checked and
    counts as held until it is removed; one of a process that is gone (a killed runner) does not."""
    try:
        host, pid = path.read_text().split()
    except FileNotFoundError:
        return False
    except (OSError, ValueError):  # being written this instant, or unreadable: leave it alone
        return True
    if host != socket.gethostname():
        return True
    if int(pid) == os.getpid():
        return False
    try:
        os.kill(int(pid), 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def take_claim(path: Path) -> bool:
    """Claim a job for this process: False while another live runner holds it (`claim_held`)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    for _ in range(2):
        try:
            fd = os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
        except FileExistsError:
            if claim_held(path):
                return False
            path.unlink(missing_ok=True)  # a stopped runner's
            continue
        with os.fdopen(fd, "w") as f:
            f.write(f"{socket.gethostname()} {os.getpid()}\n")
        return True
    return False


def dataset_command(grid: Grid, task: str, source: str, episodes: int, path: Path,
                    engine: str = DEFAULT_ENGINE) -> list[str]:
    """The command that makes the (task, source, engine) dataset with at least ``episodes`` episodes."""
    seed = str(grid.demos.seed)
    if source == "nmpc":
        attempts = math.ceil(episodes * grid.demos.attempts(task))
        return _hgcr() + ["nmpc", "collect", "--task", task, "--episodes", str(attempts), "--top", str(episodes),
                          "--seed", seed, "--engine", engine, *grid.demos.nmpc_options(task, engine).args(),
                          "--out", str(path), "--overwrite", "--json"]
    if engine != DEFAULT_ENGINE:
        raise ValueError(f"the {source} source scripts PyBullet's cloth only, not {engine}'s")
    if source in ("oracle", "person"):  # (path is the runner's temporary name, renamed once complete)
        return _hgcr() + ["sim", source, "--task", task, "--episodes", str(episodes), "--seed", seed,
                          "--out", str(path), "--overwrite", "--json"]
    raise ValueError(f"no command makes demonstrations of source {source!r}")


def cell_command(grid: Grid, cell: Cell, demos: Path, out: Path) -> list[str]:
    p = grid.protocol
    cmd = _hgcr() + ["train", "--algo", str(cell.algo), "--task", cell.task, "--mode", cell.mode,
                     "--demos", str(demos), "--demo-episodes", str(cell.demo_episodes), "--seed", str(cell.seed),
                     "--epochs", str(p.epochs), "--pretrain-rounds", str(p.pretrain_rounds),
                     "--pretrain-test-every", str(p.pretrain_test_every),
                     "--rounds-per-epoch", str(p.rounds_per_epoch), "--updates-per-step", str(p.t_n(cell.task)),
                     "--test-episodes", str(p.test_episodes), "--heldout-episodes", str(p.heldout_episodes),
                     "--engine", cell.engine, "--out", str(out), "--json",
                     "--resume"]  # a cell that has not finished goes on from its last test
    for k, v in p.set.items():  # a hyperparameter's flag: --lambda-bc 500, --htsk.refit guarded, --bc-on-ties
        flag = "--" + k.replace("_", "-")
        if isinstance(v, bool):  # a yes/no setting is a bare flag (common.settings)
            cmd.append(flag if v else "--no-" + flag[2:])
        else:
            cmd += [flag, str(v)]
    return cmd


def pipeline_command(grid: Grid, cell: PipelineCell, demos: Path, out: Path, listen: str) -> list[str]:
    """`hgcr up` for a pipeline cell: the learner preloads the dataset, no demonstration workers, the
    grid's hyperparameter overrides as the learner's HGCR_* variables."""
    hyper = []
    for k, v in grid.protocol.set.items():
        hyper += ["--env", f"learner:HGCR_{k.replace('.', '__').upper()}={v}"]
    return _hgcr() + ["up", "--task", cell.task, "--mode", cell.mode, "--algo", str(cell.algo), "--seed", str(cell.seed),
                      "--actors", str(cell.actors), "--demo-workers", "0", "--duration", f"{cell.duration_s:g}",
                      "--engine", cell.engine,
                      "--out", str(out), "--run", f"grid-{cell.task}-s{cell.seed}", "--listen", listen,
                      "--env", f"learner:HGCR_PRELOAD={json.dumps([str(demos.resolve())])}",
                      "--env", "learner:HGCR_MIN_DEMOS=1", "--json"] + hyper


def finished(cell_dir: Path) -> bool:
    return (cell_dir / "result.json").is_file()


def prepare(grid: Grid, out: Path) -> None:
    """Create DIR, or check that DIR holds the same protocol (cells may be added)."""
    out.mkdir(parents=True, exist_ok=True)
    stamp = out / "grid.yaml"
    mine = {"protocol_key": grid.protocol_key(), **json.loads(grid.model_dump_json())}
    if stamp.is_file():
        theirs = yaml.safe_load(stamp.read_text()) or {}
        if theirs.get("protocol_key") != mine["protocol_key"]:
            raise ValueError(f"{out} holds a grid run with another protocol, demonstration settings or default "
                             f"hyperparameters ({stamp}); results would not be comparable: use another --out")
        blocks = theirs.get("blocks", [])
        for b in mine["blocks"]:  # keep every block ever run, so the report knows all cells
            if b not in blocks:
                blocks.append(b)
        mine["blocks"] = blocks
    stamp.write_text(yaml.safe_dump(mine, sort_keys=False))


@dataclass
class Running:
    """A cell's `hgcr train`, or (``cell`` None) the command making dataset ``dataset``."""

    cell: Cell | PipelineCell | None
    proc: subprocess.Popen
    started: float
    log_file: Any
    dataset: tuple[str, str, str] | None = None
    tmp: Path | None = None
    claim: Path | None = None


@dataclass
class RunSummary:
    cells: int = 0
    finished_before: int = 0
    failed: dict[str, str] = field(default_factory=dict)
    datasets: dict[str, str] = field(default_factory=dict)
    stopped: bool = False


def _start_dataset(grid: Grid, out: Path, task: str, source: str, engine: str) -> Running:
    """Make the (task, source, engine) dataset: written under a temporary name, renamed when complete."""
    path = dataset_path(out, task, source, engine)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".partial.mcap")
    tmp.unlink(missing_ok=True)
    cmd = dataset_command(grid, task, source, grid.datasets()[(task, source, engine)], tmp, engine)
    f = open(path.with_suffix(".log"), "w")
    f.write(shlex.join(cmd) + "\n")
    f.flush()
    proc = subprocess.Popen(cmd, stdout=f, stderr=subprocess.STDOUT, env=os.environ | THREAD_ENV,
                            start_new_session=True)
    return Running(None, proc, time.monotonic(), f, (task, source, engine), tmp,
                   dataset_claim(out, task, source, engine))


def _next_job(grid: Grid, out: Path, queue: list[Cell | PipelineCell], running: list[Running],
              broken: set[tuple[str, str, str]]) -> Running | None:
    """The dataset the first waiting cell needs, if no job makes it yet; else the first queued cell
    whose dataset exists. Datasets go first: a dataset is the long job that unblocks its cells, and
    started last it would run alone on a machine whose other cells are done. Jobs another runner
    holds are skipped; cells it finished leave the queue."""
    making = {r.dataset for r in running if r.dataset}
    if any(isinstance(r.cell, PipelineCell) for r in running):
        return None  # a pipeline cell has the machine to itself
    queue[:] = [c for c in queue if not finished(out / "cells" / c.id)]
    for c in queue:
        key = c.dataset
        if dataset_path(out, *key).is_file() or key in making or key in broken:
            continue
        if take_claim(dataset_claim(out, *key)):
            if not dataset_path(out, *key).is_file():  # another runner may have just finished it
                return _start_dataset(grid, out, *key)
            dataset_claim(out, *key).unlink(missing_ok=True)
    for c in queue:
        if not dataset_path(out, *c.dataset).is_file():
            continue
        if isinstance(c, PipelineCell):  # only on an idle machine, after every trainer cell
            if running or any(isinstance(q, Cell) for q in queue) or _others_busy(out):
                continue
        if not take_claim(cell_claim(out, c)):
            continue
        queue.remove(c)
        if finished(out / "cells" / c.id):  # finished by another runner just before the claim
            cell_claim(out, c).unlink(missing_ok=True)
            return None
        return _start_pipeline(grid, c, out) if isinstance(c, PipelineCell) else _start(grid, c, out)
    return None


def _others_busy(out: Path) -> bool:
    """Whether another runner holds a job in ``out`` (a pipeline cell wants the machine alone)."""
    return any(claim_held(p) for p in (out / "claims").glob("*"))


def _held_elsewhere(out: Path, queue: list[Cell | PipelineCell]) -> bool:
    return any(claim_held(cell_claim(out, c)) or claim_held(dataset_claim(out, *c.dataset)) for c in queue)


def run(grid_file: Path, out: Path, workers: int | None = None) -> dict[str, Any]:
    """Run every unfinished cell of the grid in ``grid_file`` into ``out``.

    Datasets are jobs like cells: a cell starts once its dataset exists, and a free core makes a
    missing dataset before it starts another cell, so the cores stay busy and a slow dataset holds
    back only its own cells."""
    grid = Grid.load(grid_file)
    prepare(grid, out)
    start = time.monotonic()
    summary = RunSummary()
    summary.datasets = {f"{task_label(t, e)}/{s}": str(dataset_path(out, t, s, e)) for t, s, e in grid.datasets()}
    cells: list[Cell | PipelineCell] = [*grid.cells(), *grid.pipeline]
    summary.cells = len(cells)
    queue = [c for c in cells if not finished(out / "cells" / c.id)]
    summary.finished_before = len(cells) - len(queue)
    n_workers = workers or grid.workers or os.cpu_count() or 1
    stop = {"flag": False}

    def on_signal(signum, frame):  # start nothing new; the running jobs are stopped below
        stop["flag"] = True

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    running: list[Running] = []
    broken: set[tuple[str, str, str]] = set()
    try:
        with Progress(TextColumn("grid {task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                      TextColumn("{task.fields[status]}"), console=console) as bar:
            job = bar.add_task(grid.name, total=len(cells), completed=summary.finished_before, status="")
            while (queue or running) and not stop["flag"]:
                while len(running) < n_workers and not stop["flag"]:
                    nxt = _next_job(grid, out, queue, running, broken)
                    if nxt is None:
                        break
                    running.append(nxt)
                if not running and queue and _held_elsewhere(out, queue):
                    time.sleep(2)  # another runner has the rest
                    continue
                if not running:  # every remaining cell waits on a dataset that failed
                    for c in queue:
                        summary.failed[c.id] = f"its dataset {dataset_path(out, *c.dataset)} could not be made"
                    break
                time.sleep(0.5)
                for r in list(running):
                    rc = r.proc.poll()
                    if rc is None:
                        continue
                    running.remove(r)
                    r.log_file.close()
                    if r.claim is not None:
                        r.claim.unlink(missing_ok=True)
                    if r.cell is None:
                        _dataset_done(r, rc, out, broken, bar)
                    else:
                        _cell_done(r, rc, out, summary, bar, job)
                bar.update(job, status=" · ".join(_label(r) for r in running))
    finally:
        for r in running:  # stopped: the unfinished jobs rerun next time
            r.proc.send_signal(signal.SIGTERM)
        for r in running:
            try:
                r.proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                r.proc.kill()
                r.proc.wait()
            r.log_file.close()
            if r.claim is not None:
                r.claim.unlink(missing_ok=True)
        for s, h in old.items():
            signal.signal(s, h)
    summary.stopped = stop["flag"]
    # from the folder: a cell stopped after it wrote its result.json is finished too
    done = sum(finished(out / "cells" / c.id) for c in cells)
    return {"grid": grid.name, "out": str(out), "cells": summary.cells, "finished": done,
            "finished_before": summary.finished_before, "finished_now": done - summary.finished_before,
            "remaining": summary.cells - done, "failed": summary.failed, "stopped": summary.stopped,
            "workers": n_workers, "datasets": summary.datasets, "wall_s": round(time.monotonic() - start, 1)}


def _label(r: Running) -> str:
    if r.cell is not None:
        return r.cell.id
    assert r.dataset is not None  # a job is a cell or a dataset
    return f"demos {task_label(r.dataset[0], r.dataset[2])}/{r.dataset[1]}"


def _dataset_done(r: Running, rc: int, out: Path, broken: set, bar) -> None:
    assert r.dataset is not None
    path = dataset_path(out, *r.dataset)
    if rc == 0 and r.tmp is not None and r.tmp.is_file():
        os.replace(r.tmp, path)
        bar.console.log(f"demonstrations {path.name} made ({time.monotonic() - r.started:.0f} s)")
    else:
        broken.add(r.dataset)
        bar.console.log(f"[red]making {path} failed (exit {rc}); see {path.with_suffix('.log')}")


def _cell_done(r: Running, rc: int, out: Path, summary: RunSummary, bar, job) -> None:
    cell = r.cell
    assert cell is not None
    d = out / "cells" / cell.id
    if isinstance(cell, PipelineCell) and rc == 0:  # `hgcr up --json`: its last line is the result
        from services.output import last_json

        up = last_json((d / "up.json").read_text() if (d / "up.json").is_file() else "")
        if up:
            tmp = d / "result.json.tmp"
            tmp.write_text(json.dumps(up | {"cell": cell.model_dump()}, indent=1))
            tmp.replace(d / "result.json")
            bar.advance(job)
            bar.console.log(f"{cell.id}: {len(up.get('test_rewards', []))} test episodes, "
                            f"{up.get('updates', 0)} updates ({time.monotonic() - r.started:.0f} s)")
            return
    if rc == 0 and finished(d):
        bar.advance(job)
        res = json.loads((d / "result.json").read_text())
        bar.console.log(f"{cell.id}: best {res['best']:.1f}, R_avg {res['R_avg']:.1f} "
                        f"({time.monotonic() - r.started:.0f} s)")
    else:
        summary.failed[cell.id] = f"exit {rc}; see {d / 'train.log'}"
        bar.console.log(f"[red]{cell.id} failed (exit {rc}); see {d / 'train.log'}")


def _start_pipeline(grid: Grid, cell: PipelineCell, out: Path) -> Running:
    d = out / "cells" / cell.id
    if d.exists():
        shutil.rmtree(d)
    d.mkdir(parents=True)
    cmd = pipeline_command(grid, cell, dataset_path(out, *cell.dataset), d, free_tcp_endpoint())
    (d / "command.txt").write_text(shlex.join(cmd) + "\n")
    (d / "cell.json").write_text(json.dumps(cell.model_dump() | {"pipeline": True, "machine": machine()}))
    f = open(d / "up.json", "w")  # stdout: the JSON result; the progress goes to up.log
    log_f = open(d / "up.log", "w")
    proc = subprocess.Popen(cmd, stdout=f, stderr=log_f, env=os.environ | THREAD_ENV, start_new_session=True)
    log_f.close()
    return Running(cell, proc, time.monotonic(), f, claim=cell_claim(out, cell))


def _start(grid: Grid, cell: Cell, out: Path) -> Running:
    d = out / "cells" / cell.id
    going_on = (d / "resume.pt").is_file()  # an unfinished earlier attempt goes on from its last test
    if d.exists() and not going_on:  # (one stopped before its first test, or from before resume.pt)
        shutil.rmtree(d)
    d.mkdir(parents=True, exist_ok=True)
    cmd = cell_command(grid, cell, dataset_path(out, *cell.dataset), d)
    (d / "command.txt").write_text(shlex.join(cmd) + "\n")
    (d / "cell.json").write_text(json.dumps(cell.as_dict() | {"experiment": cell.experiment, "machine": machine()}))
    f = open(d / "train.log", "a" if going_on else "w")
    proc = subprocess.Popen(cmd, stdout=f, stderr=subprocess.STDOUT, env=os.environ | THREAD_ENV,
                            start_new_session=True)
    return Running(cell, proc, time.monotonic(), f, claim=cell_claim(out, cell))
