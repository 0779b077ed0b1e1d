"""`hgcr up`: the whole system on one machine — an embedded router and every service as a process."""

from __future__ import annotations

import logging
import math
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any, Literal

import numpy as np
from pydantic import Field, NonNegativeInt, field_validator, model_validator
from pydantic_settings import CliSuppress, SettingsConfigDict
from rich.console import Group
from rich.live import Live
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

from common.algo.variants import AlgoCode
from common.bus import keys
from common.bus.config import BusSettings, open_session
from common.bus.lifecycle import MetricsWatcher
from common.bus.liveliness import PresenceWatcher
from common.bus.router import EmbeddedRouter
from common.bus.security import SERVICE_OF_USER, cell_endpoints, cell_env
from common.settings import Settings
from common.sim.engine import Engine
from common.tasks.spec import Mode, TaskName
from services.commands import logs as log_files
from services.output import console, last_json, provenance
from services.plots import learning_panels
from services.supervisor import topology
from services.supervisor.topology import Proc

log = logging.getLogger(__name__)


class UpSettings(Settings):
    """`hgcr up`: what the run changes in the compose topology; None keeps the compose file's value.
    The one model its command line is made from (`hgcr up --help`; ``HGCR_UP_*`` variables, ``--config``)."""

    model_config = SettingsConfigDict(env_prefix="HGCR_UP_")

    task: TaskName | None = Field(None, description="The task (default: compose.yaml's, diagonal-fold).")
    mode: Mode | None = Field(None, description="simple or challenging (default: compose.yaml's).")
    algo: AlgoCode | None = Field(None, description="Algorithm 1–8 or its name (default: compose.yaml's, 1).")
    actors: int | None = Field(None, ge=0, description="Replicas of the `actor` service (default: compose.yaml's, 2).")
    demo_workers: int | None = Field(None, ge=0, description="Replicas of the demonstration service (`nmpc_demo`, "
                                     "or `oracle_demo` with --demos oracle; default 1).")
    demo_episodes: int | None = Field(None, ge=1, description="Episodes each demonstration worker contributes "
                                      "(NMPC: kept ones; default: compose.yaml's, 10).")
    demos: Literal["nmpc", "oracle"] = Field("nmpc", description="nmpc (services/nmpc_demo, the paper's) or oracle "
                                             "(scripted, faster).")
    duration: float = Field(0.0, ge=0, description="Stop after this many seconds (0: until Ctrl-C).")
    out: Path = Field(Path("runs/up"), description="Logs (MCAP), checkpoints, process logs, curves.")
    run: str = Field("up", min_length=1, description="Run name: every key lives under hgcr/<run>/.")
    listen: str = Field("tcp/127.0.0.1:7447", description="Where the embedded router listens.")
    connect: list[str] | None = Field(None, description="Another router to link the embedded one to (repeatable; "
                                      "a worker host: the learner host's, e.g. tcp/10.0.0.5:7447). Default: the "
                                      "compose file's router --connect (compose.worker.yaml: $HGCR_LEARNER_ROUTER), "
                                      "none for compose.yaml.")
    seed: int | None = Field(None, description="Root seed of every service (default 0).")
    engine: Engine | None = Field(None, description="The cloth's physics of every simulating service (actors, "
                                  "demonstration workers): pybullet, or mujoco (default: the compose file's, pybullet).")
    depth: int | None = Field(None, ge=1, description="Hidden layers per network (default 50).")
    width: int | None = Field(None, ge=1, description="Units per hidden layer (default 16).")
    test_every: int | None = Field(None, ge=0, description="Every N-th actor episode is a test episode.")
    compose: Path | None = Field(None, description="The compose file to plan from (default: the repository's).")
    scale: dict[str, NonNegativeInt] = Field(default_factory=dict, description="SERVICE=N replicas, as docker "
                                             "compose takes it (repeatable; over --actors / --demo-workers).")
    env: list[str] = Field(default_factory=list, description="[SERVICE:]NAME=VALUE over the compose file's "
                           "environment (repeatable; every service without SERVICE), e.g. learner:HGCR_LAMBDA_BC=5; "
                           "each flag's value is taken whole.")
    profiles: CliSuppress[tuple[str, ...]] = ()
    """Compose profiles to run as well (``real``: the robot cell's services)."""
    overwrite: bool = Field(False, description="Replace the run already in --out (else refused).")
    resume: bool = Field(False, description="Go on with the run already in --out: the learner resumes from its "
                         "checkpoints/learner.pt and the recorder adds to its logs.")
    cell: Path | None = Field(None, description="A secured cell's folder (`hgcr secure init`): the router runs its "
                              "router.json5 (TLS, users, access control) instead of listening on --listen, and "
                              "every process connects as its service's user.")
    ui: bool = Field(False, description="Also serve the run's live page and Foxglove bridge on this machine's "
                     "loopback (docs/ui.md).")
    validate_policy: bool = Field(False, alias="validate", description="Also run the validator (compose profile "
                                  "`validate`): the newest weights from the validation starts every few minutes, "
                                  "the best kept as checkpoints/validated.pt and judged on the held-out starts "
                                  "after the run beside the final policy (docs/training.md).")
    ui_port: int | None = Field(None, ge=1, le=65535, description="Port of the live page (default: compose.yaml's, "
                                "8080); the Foxglove bridge's is --env dashboard:HGCR_FOXGLOVE_PORT=….")
    until: CliSuppress[tuple[str, ...]] = ()
    """Services whose processes ending ends the run (e.g. a robot actor with a number of episodes)."""
    heldout_episodes: int = Field(50, ge=0, description="After the run, the learner's end of pre-training policy "
                                  "(checkpoints/pretrained.pt) and its final one (checkpoints/learner.pt) act from "
                                  "this many held-out starts (seeds 3000000 + j, common.tasks.starts): the run's "
                                  "headline. 0: none.")

    @field_validator("env")
    @classmethod
    def _assignments(cls, items: list[str]) -> list[str]:
        for item in items:
            env_assignment(item)
        return items

    @model_validator(mode="after")
    def _one_of_resume_and_overwrite(self) -> UpSettings:
        if self.resume and self.overwrite:
            raise ValueError("--resume and --overwrite contradict each other: pass one")
        return self


def env_assignment(item: str) -> tuple[str, str, str]:
    """``[SERVICE:]NAME=VALUE`` as (SERVICE or "*", NAME, VALUE); the service is what precedes the name's
    colon, so a value may hold colons (``learner:ZENOH_CONNECT=tcp/10.0.0.5:7447``). ValueError otherwise."""
    head, sep, value = item.partition("=")
    target, _, name = head.rpartition(":")
    if not sep or not name:
        raise ValueError(f"{item!r}: expected [SERVICE:]NAME=VALUE")
    return target or "*", name, value


def plan(c: UpSettings) -> list[Proc]:
    """The compose topology with this run's changes (see `services.supervisor.topology`)."""
    demo_service = "nmpc_demo" if c.demos == "nmpc" else "oracle_demo"
    compose = topology.load(c.compose)
    env: dict[str, dict[str, str]] = {"*": {}, "learner": {}, "actor": {}, demo_service: {}}
    for name, given in (("HGCR_TASK", c.task), ("HGCR_MODE", c.mode), ("HGCR_SEED", c.seed), ("HGCR_ENGINE", c.engine)):
        if given is not None:
            env["*"][name] = str(given)
    for name, number in (("HGCR_ALGO", c.algo), ("HGCR_DEPTH", c.depth), ("HGCR_WIDTH", c.width)):
        if number is not None:
            env["learner"][name] = str(number)
    if c.test_every is not None:
        env["actor"]["HGCR_TEST_EVERY"] = str(c.test_every)
    if c.demo_episodes is not None:
        env[demo_service]["HGCR_EPISODES"] = str(c.demo_episodes)
    scale = {}
    if c.actors is not None:
        scale["actor"] = c.actors
    if c.demos == "oracle":
        scale["nmpc_demo"] = 0
        scale["oracle_demo"] = 1 if c.demo_workers is None else c.demo_workers
    elif c.demo_workers is not None:
        scale["nmpc_demo"] = c.demo_workers
    scale |= c.scale
    if c.demo_workers is not None or c.demo_episodes is not None:
        # the learner starts once the demonstrations it can expect are in, at most 20 (one per episode)
        workers = scale.get(demo_service, 1)
        episodes = c.demo_episodes or int(compose["services"][demo_service]["environment"].get("HGCR_EPISODES", 10))
        env["learner"]["HGCR_MIN_DEMOS"] = str(max(1, min(20, workers * episodes)) if workers else 1)
    for item in c.env:  # (checked when the settings were made)
        target, name, value = env_assignment(item)
        env.setdefault(target, {})[name] = value
    if c.ui:  # served on this machine's loopback, not on every interface as inside a container
        env.setdefault("dashboard", {})["HGCR_HOST"] = "127.0.0.1"
        learner_env = compose["services"]["learner"]["environment"]
        env["dashboard"]["HGCR_ALGO"] = str(c.algo or env["learner"].get("HGCR_ALGO") or learner_env.get("HGCR_ALGO", "1"))
        for name, chosen, default in (("HGCR_MODE", c.mode, "simple"), ("HGCR_ENGINE", c.engine, "pybullet")):
            env["dashboard"][name] = str(chosen or env["learner"].get(name) or learner_env.get(name, default))
        if c.duration:
            env["dashboard"]["HGCR_DURATION"] = str(c.duration)
        if c.ui_port is not None:
            env["dashboard"]["HGCR_PORT"] = str(c.ui_port)
    profiles = ((("oracle",) if c.demos == "oracle" else ()) + (("ui",) if c.ui else ())
                + (("validate",) if c.validate_policy else ()) + tuple(c.profiles))
    endpoint = cell_endpoints(c.cell)[0] if c.cell is not None else c.listen
    procs = topology.plan(compose, endpoint=endpoint, out=c.out, run=c.run, scale=scale, profiles=profiles, env=env)
    if c.cell is not None:  # each process as its service's user
        for p in procs:
            p.env |= cell_env(c.cell, SERVICE_OF_USER.get(p.service, "operator"))
    return procs


def status_table(values: dict[str, dict[str, float]], procs: list[Proc]) -> Table:
    """One row per process: those `hgcr up` started, and any other that publishes metrics in the run
    (a robot actor attached from elsewhere). Values are each process's newest metrics."""
    t = Table(title="hgcr up", expand=False)
    for col in ("process", "state", "transitions", "episodes", "last return", "test reward", "details"):
        t.add_column(col)
    by_worker = {key.split("/", 1)[1]: (key, v) for key, v in values.items()}
    rows: list[tuple[str, str, str, dict[str, float]]] = []
    for p in procs:
        rc = p.popen.poll() if p.popen else None
        key, v = by_worker.pop(p.name, (None, {}))
        state = "running" if rc is None else f"exited {rc}"
        rows.append((p.name, state + (f" (restarted {p.restarts})" if p.restarts else ""),
                     key.split("/")[0] if key else "", v))
    for worker, (key, v) in sorted(by_worker.items()):
        rows.append((worker, "attached", key.split("/")[0], v))
    for name, state, service, v in rows:
        if service == "learner":
            t.add_row(name, state, f"{v.get('received', 0):.0f}", "", f"{v.get('mean_train_return', 0):.1f}",
                      f"{v.get('test_reward', float('nan')):.1f}",
                      f"buffer {v.get('buffer', 0):.0f} (demos {v.get('demos', 0):.0f}) · {v.get('updates', 0):.0f} "
                      f"updates · {v.get('updates_per_s', 0):.0f}/s · weights v{v.get('weights_version', 0):.0f} · "
                      f"lag {v.get('policy_lag', 0):.1f} · behind {v.get('behind', 0):.0f} · "
                      f"workers {v.get('workers', 0):.0f}" + (f" · critic {v['loss_critic']:.3g} · Q {v['q_mean']:.1f}"
                                                              if "loss_critic" in v else ""))
        elif service == "evaluator" and ("validation_mean" in v or name.startswith("validator")):
            t.add_row(name, state, "", f"{v.get('evaluations', 0):.0f}", "",
                      f"{v['validation_mean']:.1f}" if "validation_mean" in v else "-",
                      (f"validation: v{v['validation_version']:.0f} {v['validation_mean']:.1f} ± "
                       f"{v['validation_sem']:.1f}, success {100 * v['validation_success']:.0f} %"
                       if "validation_mean" in v else "validation: waiting")
                      + (f" · kept v{v['kept_version']:.0f} ({v['kept_mean']:.1f})" if "kept_version" in v else ""))
        elif service == "evaluator":
            t.add_row(name, state, "", f"{v.get('evaluations', 0):.0f}", "",
                      f"{v['heldout_mean']:.1f}" if "heldout_mean" in v else "-",
                      (f"held out: v{v['heldout_version']:.0f} {v['heldout_mean']:.1f} ± {v['heldout_sem']:.1f}, "
                       f"success {100 * v['heldout_success']:.0f} %" if "heldout_mean" in v else "held out: waiting")
                      + (f" · end of pre-training {v['pretrained_mean']:.1f}, success "
                         f"{100 * v['pretrained_success']:.0f} %" if "pretrained_mean" in v else ""))
        elif service == "recorder":
            t.add_row(name, state, f"{v.get('messages', 0):.0f} msgs", "", "", "",
                      f"{v.get('file_bytes', 0) / 1e6:.1f} MB on disk in {v.get('files', 0):.0f} file(s) "
                      f"({v.get('bytes', 0) / 1e6:.1f} MB of messages)")
        else:
            t.add_row(name, state, f"{v.get('transitions', 0):.0f}", f"{v.get('episodes', 0):.0f}",
                      f"{v.get('last_return', v.get('last_reward', 0)):.1f}",
                      f"{v.get('last_test_reward', 0):.1f}" if v.get("test_episodes") else "-",
                      f"{service} · policy v{v.get('policy_version', -1):.0f}" if service else "")
    return t


def _die_with_parent() -> None:
    """In the child, before exec: SIGTERM when `hgcr up` dies, even by SIGKILL, so no service outlives
    the run that started it (Linux; elsewhere a no-op)."""
    if sys.platform.startswith("linux"):
        import ctypes

        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG


RESTARTED_AFRESH = ("actor", "nmpc_demo", "robot_actor")
"""Workers told their restart count (``HGCR_INCARNATION``): a restarted one plays new episodes."""


def _start(p: Proc, logs: Path) -> None:
    p.log_path = logs / f"{p.name}.log"
    if p.service in RESTARTED_AFRESH:
        p.env = {**p.env, "HGCR_INCARNATION": str(p.restarts)}
    with open(p.log_path, "a") as f:  # a second run into the same folder keeps the first one's log
        f.write(f"=== {time.strftime('%Y-%m-%d %H:%M:%S')} {' '.join(p.args)}\n")
    p.popen = subprocess.Popen(p.args, env=p.env, stdout=subprocess.PIPE, stderr=open(p.log_path, "a"), text=True,
                               start_new_session=True, preexec_fn=_die_with_parent)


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


MAX_RESTARTS = 5
"""Restarts of one process in a run before `up` gives up on it (compose restarts without end)."""


def _wants_restart(p: Proc, rc: int) -> bool:
    """Whether compose's restart policy brings ``p`` back after it exited with ``rc``."""
    return p.restarts < MAX_RESTARTS and (p.restart in ("always", "unless-stopped")
                                          or (p.restart == "on-failure" and rc != 0))


def _collect(p: Proc, metrics: dict[str, dict[str, float]]) -> None:
    """Keep what an exited incarnation said: its JSON line, or for one killed before it could print
    it, its last metrics (``died``: counters up to its last report, a second or an episode behind)."""
    out = p.popen.stdout.read() if p.popen and p.popen.stdout else ""
    found = last_json(out)
    if not found:
        kind, last = next(((k.split("/")[0], v) for k, v in metrics.items() if k.rsplit("/", 1)[-1] == p.name),
                          ("", None))
        if last is not None:  # (a worker's metrics key names its source: metrics/<source>/<worker>)
            found = {**last, "died": True, **({"source": kind} if kind in keys.SOURCES else {})}
    if found:
        p.earlier.append(found)


def _alive(p: Proc, alive: set[str]) -> bool:
    """Whether ``p`` declared its liveliness token (``<kind>/<worker>``; a token means "subscribed")."""
    return any(w.rsplit("/", 1)[-1] == p.name for w in alive)


def router_links(c: UpSettings) -> list[str]:
    """What the embedded router links to: ``--connect``, else the compose file's router's."""
    return list(c.connect) if c.connect is not None else topology.router_links(topology.load(c.compose))


RUN_ENTRIES = ("checkpoints", "logs", "process-logs", "curves.png", "heldout-pretrained", "heldout-final",
               "heldout-validated", "dry_run.json", "summary.json")
"""What a run of `up` leaves in its --out (the learner's checkpoint, the recorder's logs, …)."""


def check_out(c: UpSettings) -> bool:
    """Whether ``c.out`` holds an earlier run to go on with. A folder with one is refused unless
    ``resume`` (the learner resumes from checkpoints/learner.pt, the recorder adds to the logs) or
    ``overwrite`` (its run's entries are removed first; nothing else in the folder is touched)."""
    found = [name for name in RUN_ENTRIES if (c.out / name).exists()
             and not ((c.out / name).is_dir() and not any((c.out / name).iterdir()))]
    if not found:
        return False
    if c.overwrite:
        for name in found:
            path = c.out / name
            shutil.rmtree(path) if path.is_dir() else path.unlink()
        return False
    if not c.resume:
        raise ValueError(f"{c.out} already holds a run ({', '.join(found)}): pass --resume to go on with it (the "
                         "learner resumes from checkpoints/learner.pt), --overwrite to replace it, or choose "
                         "another --out")
    return True


def up(c: UpSettings) -> dict[str, Any]:
    started = provenance()  # the code that runs: a commit made during the run is not it
    procs = plan(c)
    links = router_links(c)
    resumed = check_out(c)
    c.out.mkdir(parents=True, exist_ok=True)
    logs_before = frozenset(str(f) for f in (c.out / "logs").glob("*.mcap"))  # a resumed run's earlier part
    if resumed:
        console.log(f"[yellow]resuming the run in {c.out}[/yellow]: the learner goes on from checkpoints/learner.pt, "
                    f"the recorder adds files beside the {len(logs_before)} earlier ones; the summary counts this "
                    "part, with the earlier one under resumed_part")
    logs = c.out / "process-logs"
    logs.mkdir(exist_ok=True)
    services = list(dict.fromkeys(p.service for p in procs))  # in start order
    needed = {d for p in procs for d in p.depends_on}
    """Services others depend on (learner, recorder): the run stops if one of them exits and its restart
    policy does not bring it back."""
    if c.cell is not None:  # the cell's own configuration: TLS, its users, its access control
        router = EmbeddedRouter(config_file=Path(c.cell) / "router.json5", connect=links).start()
        ops = cell_env(c.cell, "operator")
        bus = BusSettings(connect=[ops["ZENOH_CONNECT"]], user="operator", password_file=ops["ZENOH_PASSWORD_FILE"],
                          tls_root_ca=ops["ZENOH_TLS_ROOT_CA"])
        console.log(f"secured router on {', '.join(router.endpoints)} ({c.cell})")
    else:
        router = EmbeddedRouter(c.listen, connect=links).start()
        bus = BusSettings(connect=[c.listen])
    if links:
        console.log(f"router on {', '.join(router.endpoints)}, linked to {', '.join(links)}")
    session = open_session(bus)
    status = MetricsWatcher(session, c.run)
    stop = threading.Event()
    previous = {s: signal.signal(s, lambda *_: stop.set()) for s in (signal.SIGINT, signal.SIGTERM)}
    start = time.monotonic()
    watcher = PresenceWatcher(session, c.run)
    history: list[tuple[float, dict[str, float]]] = []
    due: dict[str, float] = {}
    """Processes waiting to be restarted, and when."""
    try:
        for service in services:
            group = [p for p in procs if p.service == service]
            deps = [p for p in procs if p.service in group[0].depends_on] if group else []
            # a service starts once what it depends on is subscribed, so nothing it sends is missed
            with console.status(f"starting {service} once {', '.join(p.name for p in deps) or 'the router'} is up…"):
                if not watcher.wait_for(lambda alive: all(_alive(p, alive) for p in deps), timeout=120):  # noqa: B023
                    raise RuntimeError(f"{', '.join(p.name for p in deps if not _alive(p, watcher.alive))} did not "
                                       f"come up within 120 s; see {logs}")
            for p in group:
                _start(p, logs)
        bar = Progress(TextColumn("run {task.description}"), BarColumn(), TimeElapsedColumn(), console=console)
        job = bar.add_task(c.run, total=c.duration or None)
        with Live(Group(status_table(status.snapshot(), procs), bar), console=console, refresh_per_second=2,
                  transient=False) as live:
            while not stop.is_set():
                elapsed = time.monotonic() - start
                bar.update(job, completed=elapsed)
                snapshot = status.snapshot()
                learner = next((v for k, v in sorted(snapshot.items()) if k.startswith("learner/")), None)
                if learner and "loss_critic" in learner and (not history or history[-1][1] != learner):
                    history.append((elapsed, learner))
                live.update(Group(status_table(snapshot, procs), bar))
                if c.duration and elapsed >= c.duration:
                    break
                if c.until and all(p.popen.poll() is not None for p in procs if p.service in c.until):
                    break
                # compose's restart policy, honoured here: a worker or the learner that died comes back
                # (the learner from its checkpoint, catching up from the recorder's log)
                now = time.monotonic()
                for p in procs:
                    rc = p.popen.poll()
                    if rc is None or p.name in due or (c.until and p.service in c.until) or not _wants_restart(p, rc):
                        continue
                    due[p.name] = now + min(30.0, 2.0 ** p.restarts)
                    console.log(f"[yellow]{p.name} exited {rc}; restarting it in {due[p.name] - now:.0f} s "
                                f"(restart {p.restarts + 1} of at most {MAX_RESTARTS}; see process-logs/{p.name}.log)")
                for p in procs:
                    if p.name in due and now >= due[p.name]:
                        del due[p.name]
                        _collect(p, snapshot)
                        p.restarts += 1
                        _start(p, logs)
                if any(p.popen.poll() is not None and p.name not in due for p in procs if p.service in needed):
                    console.log("[red]a service the others depend on exited and will not be restarted; stopping "
                                "the run[/red] (see process-logs/)")
                    break
                stop.wait(0.5)
        # stop in reverse start order: workers first (they flush what they sent), then the learner, then
        # the recorder, with a pause between so the last messages of one group reach the next
        # (the page last: its final snapshot shows how every process ended)
        services = (["dashboard"] if "dashboard" in services else []) + [x for x in services if x != "dashboard"]
        for i, service in enumerate(reversed(services)):
            _stop([p for p in procs if p.service == service])
            if i + 1 < len(services):
                time.sleep(1.0 if service not in needed else 0.5)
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
    wall = time.monotonic() - start
    return summarise(c, procs, wall, history, heldout(c, procs), logs_before, started) | {"resumed": resumed}


def heldout(c: UpSettings, procs: list[Proc]) -> dict[str, Any]:
    """The run's headline once every process has stopped: the learner's policy at the end of its
    pre-training and its final one, from the same held-out starts, on every core ({} without a
    learner here, with ``heldout_episodes`` 0, or before the learner checkpointed); and the policy the
    validator chose by the validation starts, where one ran (``--profile validate``)."""
    from services.commands.evaluate import compare_heldout, heldout_line

    ckpt = c.out / "checkpoints"
    if not c.heldout_episodes or not any(p.service == "learner" for p in procs) or not (ckpt / "learner.pt").is_file():
        return {}
    validated = ckpt / "validated.pt" if any(p.service == "validator" for p in procs) else None
    console.log(f"held-out evaluation of {ckpt / 'pretrained.pt'}, {ckpt / 'learner.pt'}"
                f"{f' and {validated}' if validated is not None and validated.is_file() else ''} "
                f"({c.heldout_episodes} starts each)…")
    found = compare_heldout(ckpt / "pretrained.pt", ckpt / "learner.pt", c.out, c.heldout_episodes,
                            workers=max(1, min(4, os.cpu_count() or 1)), validated=validated)
    if found.get("final"):
        console.print(heldout_line(found))
    return found


def _test_summary(rewards: list[float], finals: list[float]) -> dict[str, Any]:
    """What the actors' test episodes say, in a few numbers: each test's return (the paper's R_j, the
    sum of its rewards) and its final reward (the last action's: the task's completion), their means
    overall and over the last ten, and the share of tests whose final reward reaches 80 (the paper's
    success)."""
    if not rewards:
        return {"episodes": 0}
    r, f = np.asarray(rewards, float), np.asarray(finals or rewards, float)
    return {"episodes": len(r), "return_mean": round(float(r.mean()), 2), "return_last_10": round(float(r[-10:].mean()), 2),
            "final_mean": round(float(f.mean()), 2), "final_last_10": round(float(f[-10:].mean()), 2),
            "final_ge_80": round(float((f >= 80).mean()), 3)}


def summarise(c: UpSettings, procs: list[Proc], wall: float,
              history: list[tuple[float, dict[str, float]]] | None = None,
              heldout: dict[str, Any] | None = None, logs_before: frozenset[str] = frozenset(),
              started: dict[str, Any] | None = None) -> dict[str, Any]:
    """The run's summary; its provenance is ``started``'s (taken when the run began), with the tree
    as it was at the end under ``finished``."""
    sent: dict[str, int] = {}
    died: set[str] = set()
    for p in procs:
        for r in p.earlier + [p.result]:  # every incarnation: what it said at its end, or its last metrics
            if r.get("source") in keys.SOURCES:
                k = keys.transitions(c.run, r["source"], p.name)
                sent[k] = sent.get(k, 0) + int(r.get("transitions", 0))
                if r.get("died"):
                    died.add(k)
    has_learner = any(p.service == "learner" for p in procs)  # not on a worker host (compose.worker.yaml)
    learner = next((p.result for p in procs if p.service == "learner"), {})
    # what the log holds, read from the files this run wrote (a recorder that crashed and came back
    # wrote two; its counters would count what the crash cut off, which the files no longer hold)
    logs_written = sorted(str(f) for f in (c.out / "logs").glob(f"{c.run}-*.mcap") if str(f) not in logs_before)
    check = log_files.verify([Path(f) for f in logs_written], decode_all=False) if logs_written else {}
    recorded = {k: v["count"] for k, v in check.get("reliable", {}).items() if keys.family(k) == "transitions"}
    # a resumed run: the learner's counters go on from its checkpoint, so what the earlier part's logs
    # hold is taken off them, and the earlier part is summarised apart
    earlier = (log_files.verify([Path(f) for f in sorted(logs_before)], decode_all=False)
               if logs_before else {})
    before = {k: v["count"] for k, v in earlier.get("reliable", {}).items() if keys.family(k) == "transitions"}
    received = {k: n - before.get(k, 0) for k, n in learner.get("received_per_sender", {}).items()
                if n - before.get(k, 0) > 0}
    result = {
        "heldout": heldout or {},
        "run": c.run, "wall_s": round(wall, 1), "processes": [p.name for p in procs], "sent": sent,
        "received": received, "recorded": recorded,
        **({"replayed": learner["replayed_per_sender"]} if learner.get("replayed_per_sender") else {}),
        **({"resumed_part": {"logs": sorted(logs_before), "transitions": before,
                             "note": "the run this one resumed: updates and weights_version count both"}}
           if logs_before else {}),
        **({"sent_at_least": sorted(died)} if died else {}),
        "updates": int(learner.get("updates", 0)), "weights_version": int(learner.get("weights_version", 0)),
        "tests": _test_summary(learner.get("test_rewards", []), learner.get("test_final_rewards", [])),
        "test_rewards": [round(float(r), 2) for r in learner.get("test_rewards", [])],
        "test_final_rewards": [round(float(r), 2) for r in learner.get("test_final_rewards", [])],
        "missing": learner.get("missing"),
        "decode_errors": learner.get("decode_errors"), "logs": logs_written,
        "log_verdict": check.get("verdict", "no log written"),
        "checkpoint": str(c.out / "checkpoints" / "learner.pt") if has_learner else None,
        "exit_codes": {p.name: (p.popen.returncode if p.popen else None) for p in procs},
        "restarts": {p.name: p.restarts for p in procs if p.restarts},
        "process_logs": str(c.out / "process-logs"),
        **({"results": {p.name: p.result for p in procs if p.service in c.until}} if c.until else {}),
        "evaluations": [e for p in procs if p.service == "evaluator" for e in p.result.get("evaluations", [])],
        **({"validations": [e for p in procs if p.service == "validator" for e in p.result.get("evaluations", [])]}
           if any(p.service == "validator" for p in procs) else {}),
        "first_test_80_s": next((round(t, 1) for t, v in history or [] if v.get("test_reward", -math.inf) >= 80), None),
        "learner_behind": int(learner.get("behind", 0)),
        "learner_updates_per_s": round(float(learner.get("updates_per_s", 0.0)), 1),
        **(started or provenance()), "finished": provenance(),
    }
    if has_learner and (result["test_rewards"] or history):  # a worker host: the learner's host draws them
        title = f"hgcr up · {learner.get('task', c.task or '')} · algo {c.algo or '1'} · {len(sent)} senders"
        result["curve_png"] = str(plot_run(result["test_rewards"], history or [], c.out / "curves.png", title))
    return result


def plot_run(rewards: list[float], history: list[tuple[float, dict[str, float]]], path: Path, title: str) -> Path:
    """Test rewards in arrival order, and the learner's losses, Q and BC activity over the run."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax, lax, qax) = plt.subplots(3, 1, figsize=(7, 8), dpi=120, gridspec_kw={"height_ratios": [2, 1, 1]})
    ax.plot(range(1, len(rewards) + 1), rewards, "o-", color="tab:red", alpha=0.7)
    ax.axhline(80, color="grey", ls=":", lw=1)
    ax.set_xlabel("test episode (in arrival order)")
    ax.set_ylabel("test reward (total)")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    if any(math.isfinite(row.get("loss_critic") or math.nan) for _, row in history):  # the learner updated
        learning_panels(lax, qax, [h[0] for h in history], [h[1] for h in history], "run time (s)")
    else:  # e.g. a dry run: the learner counts and records, and makes no updates
        for a in (lax, qax):
            a.text(0.5, 0.5, "no learner updates in this run", ha="center", va="center", transform=a.transAxes)
            a.set_axis_off()
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path
