"""The `hgcr` command line: one subcommand per job."""

from __future__ import annotations

import json
import logging
import os
import time
from pathlib import Path
from typing import Any

import typer
from pydantic import ValidationError

from services.output import console, emit, error

app = typer.Typer(help="HGCR-DDPG cloth manipulation over Zenoh.", no_args_is_help=True,
                  add_completion=False, pretty_exceptions_enable=False)
bench = typer.Typer(help="Benchmarks; each prints one JSON object with --json.", no_args_is_help=True)
sim = typer.Typer(help="The cloth simulator: scripted demonstrations.", no_args_is_help=True)
app.add_typer(bench, name="bench")
app.add_typer(sim, name="sim")
nmpc = typer.Typer(help="NMPC demonstrations on the spring-mass model, executed in the cloth env.",
                   no_args_is_help=True)
app.add_typer(nmpc, name="nmpc")
real = typer.Typer(help="The real-run path: a robot cell on the bus.", no_args_is_help=True)
app.add_typer(real, name="real")
secure = typer.Typer(help="A real cell's bus: TLS, user/password, access control.", no_args_is_help=True)
app.add_typer(secure, name="secure")
logcmd = typer.Typer(help="MCAP logs: inspect, verify, repair.", no_args_is_help=True)
app.add_typer(logcmd, name="log")
experiment = typer.Typer(help="The paper's experiments: a grid of training runs and its report.",
                         no_args_is_help=True)
app.add_typer(experiment, name="experiment")

TASK_HELP = "diagonal-fold, axis-fold or flatten"
ENGINE_HELP = ("The cloth's physics: pybullet, or mujoco (a cloth whose layers collide, for flattening; "
               "docs/training.md, \"What limits flattening\")")


SERVICE: dict[str, Any] = {"context_settings": {"allow_extra_args": True, "ignore_unknown_options": True},
           "add_help_option": False}
"""A command whose own settings model parses its arguments (a service's, or `parse_settings`)."""

SERVICES: set[str] = set()
"""Commands that are a service's process (`service_command`): their log (a process log, a container's)
keeps Zenoh's warnings."""
QUIET = ("matplotlib", "PIL", "httpx", "httpcore", "urllib3", "asyncio", "websockets", "uvicorn.access")
"""Third-party loggers kept to warnings unless -v."""


@app.callback()
def _main(ctx: typer.Context,
          verbose: bool = typer.Option(False, "--verbose", "-v", help="Debug logging, "
                                       "Zenoh's own log and third-party libraries' included.")) -> None:
    logging.basicConfig(level=logging.DEBUG if verbose else logging.INFO,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    if not verbose:
        for name in QUIET:
            logging.getLogger(name).setLevel(logging.WARNING)
    from common.bus.config import init_zenoh_log

    init_zenoh_log("info" if verbose else "warn" if ctx.invoked_subcommand in SERVICES else "error")


def _bench_command(name: str, settings_cls: type) -> None:
    """`hgcr bench NAME`: its settings model (`services.bench.settings`) parses the arguments."""

    def command(ctx: typer.Context) -> None:
        settings, json_out = parse_settings(settings_cls, f"hgcr bench {name}", ctx.args)
        if settings.status:
            with console.status(settings.status.format(**settings.model_dump())):
                result = settings.run()
        else:
            result = settings.run()
        emit(result, json_out, f"bench {name}")
        if result.get("failed"):  # `bench all`: a benchmark that did not finish
            raise typer.Exit(1)

    bench.command(name, help=(settings_cls.__doc__ or "").split("\n\n")[0], **SERVICE)(command)


def _bench_commands() -> None:
    from services.bench.settings import BENCHES

    for name, settings_cls in BENCHES.items():
        _bench_command(name, settings_cls)


_bench_commands()


CELL_HELP = ("A secured cell's folder (`hgcr secure init`): the router runs its router.json5 (TLS, users, access "
             "control) instead of --listen, and every process connects as its service's user.")


def parse_settings(settings_cls: type, prog: str, args: list[str]) -> tuple[Any, bool]:
    """A one-shot command's settings from its own model, as a service's (`from_command_line`), and
    whether ``--json`` was given; bad settings are one line naming the flag, and exit 2."""
    from common.settings import from_command_line

    try:
        return from_command_line(settings_cls, prog, args)
    except ValueError as e:
        error(str(e))
        raise typer.Exit(2) from None


@app.command("train", **SERVICE)
def train_cmd(ctx: typer.Context) -> None:
    """Algorithm 1 in one process against the cloth env; tests after pre-training blocks and epochs,
    then the held-out evaluation of the end of pre-training's and the final policy. Every setting and
    hyperparameter is a flag (`hgcr train --help`); --json prints one JSON object as the last line."""
    from services.commands import train as trainer

    settings, as_json = parse_settings(trainer.TrainSettings, "hgcr train", ctx.args)
    _run_tool(lambda: trainer.run(settings), as_json, "train")


@app.command("up", **SERVICE)
def up_cmd(ctx: typer.Context) -> None:
    """The whole system on this machine, planned from compose.yaml: embedded router, recorder, learner,
    workers; every setting is a flag (`hgcr up --help`); --json prints one JSON object as the last line."""
    from services.supervisor.up import UpSettings, up

    settings, json_out = parse_settings(UpSettings, "hgcr up", ctx.args)
    if settings.ui:
        console.print(f"live page: http://127.0.0.1:{settings.ui_port or 8080}/ · Foxglove bridge: "
                      "ws://127.0.0.1:8765 (docs/ui.md)")
    try:
        result = up(settings)
    except (FileNotFoundError, ValueError) as e:
        error(str(e))
        raise typer.Exit(2) from None
    except RuntimeError as e:
        error(str(e))
        raise typer.Exit(1) from None
    out = settings.out
    summary = out / "summary.json"
    summary.write_text(json.dumps(result, indent=1, default=str) + "\n")
    console.print(f"logs: {', '.join(result['logs']) or '-'} · checkpoint: {result['checkpoint'] or '-'} · "
                  f"curves: {result.get('curve_png', '-')} · process logs: {result['process_logs']} · "
                  f"the whole summary: {summary}")
    if json_out:
        emit(result, True)
    else:  # the lists of every test's reward and every evaluation are in summary.json
        emit({k: v for k, v in result.items() if k not in UP_LISTS}, False, "up")
        console.print("tests: return = the sum of an episode's rewards (the paper's R_j), final = its last "
                      "action's reward (how complete the task ended; ≥ 80 counted as success here; held out: "
                      "success = final completion > 0.9)")


UP_LISTS = ("test_rewards", "test_final_rewards", "evaluations")
"""`hgcr up`'s per-test and per-evaluation lists: in summary.json and --json, not in the terminal table."""


@app.command("replay")
def replay_cmd(
    files: list[Path] = typer.Argument(..., help="MCAP logs, played in the order given."),
    topics: str = typer.Option("hgcr/**", help="Zenoh key expression of the channels to play."),
    speed: float = typer.Option(1.0, help="Playback rate (2 = twice as fast)."),
    as_fast_as_possible: bool = typer.Option(False, "--as-fast-as-possible", help="Ignore the log's timing."),
    start: float = typer.Option(0.0, min=0, help="Skip the first S seconds of the log."),
    loop: bool = typer.Option(False, "--loop", help="Play again from the start until Ctrl-C."),
    run: str | None = typer.Option(None, help="Publish under hgcr/<run>/ instead of the recorded run."),
    connect: list[str] = typer.Option([], "--connect", help="Router endpoint(s) to publish to, e.g. "
                                      "tcp/10.0.0.5:7447 (default: ZENOH_CONNECT, else tcp/127.0.0.1:7447)."),
    json_out: bool = typer.Option(False, "--json", help="Print one JSON object as the last line."),
) -> None:
    """Republish MCAP logs onto Zenoh with their original timing (reliable, blocking publishers)."""
    from common.bus.config import BusSettings
    from services.commands import replay as player

    bus = BusSettings.from_env()
    if connect:
        bus = bus.model_copy(update={"connect": list(connect)})
    _run_tool(lambda: player.replay(files, topics, speed, as_fast_as_possible, start, loop, run, bus=bus),
              json_out, "replay")


@logcmd.command("info")
def log_info(file: Path = typer.Argument(..., help="An MCAP log."),
             json_out: bool = typer.Option(False, "--json", help="Print one JSON object as the last line.")) -> None:
    """Messages per key, time span, metadata, and whether the file is complete."""
    from services.commands import logs

    _run_tool(lambda: logs.info(file), json_out, "log info")


@logcmd.command("verify")
def log_verify(files: list[Path] = typer.Argument(..., help="MCAP logs of one run, in order."),
               json_out: bool = typer.Option(False, "--json", help="Print one JSON object as the last line.")) -> None:
    """Check every sender's seq: gaps on reliable keys (transitions, episodes) are the verdict and exit 1;
    skipped seqs on best-effort keys (acks, metrics, weights) are drops by design, reported apart."""
    from services.commands import logs

    if not _run_tool(lambda: logs.verify(files), json_out, "log verify")["ok"]:
        raise typer.Exit(1)


@logcmd.command("recover")
def log_recover(src: Path = typer.Argument(..., help="A cut-off MCAP log (its writer was killed)."),
                dst: Path = typer.Argument(..., help="Where the repaired, complete file goes."),
                json_out: bool = typer.Option(False, "--json", help="Print one JSON object as the last line.")) -> None:
    """Rewrite every readable message of a cut-off log into a complete MCAP file."""
    from services.commands import logs

    _run_tool(lambda: logs.recover(src, dst), json_out, "log recover")


@logcmd.command("export")
def log_export(src: Path = typer.Argument(..., help="An MCAP log of this project (msgpack channels)."),
               foxglove: Path = typer.Option(..., "--foxglove", help="Write a Foxglove-readable MCAP here."),
               json_out: bool = typer.Option(False, "--json", help="Print one JSON object as the last line.")) -> None:
    """JSON channels with jsonschema (Foxglove cannot decode msgpack); camera frames as foxglove.CompressedImage."""
    from services.commands import logs

    _run_tool(lambda: logs.export_foxglove(src, foxglove), json_out, "log export")


@real.command("dry-run")
def real_dry_run(
    checkpoint: Path = typer.Option(..., help="A policy checkpoint (hgcr train's checkpoint.pt, or learner.pt)."),
    task: str = typer.Option("diagonal-fold", help=TASK_HELP),
    episodes: int = typer.Option(5, min=1, help="Robot episodes (each a test episode)."),
    seed: int = typer.Option(0, help="Root seed of the start states."),
    out: Path = typer.Option(Path("runs/dry-run"), help="Logs, process logs, dry_run.json."),
    listen: str = typer.Option("tcp/127.0.0.1:7447", help="Where the embedded router listens."),
    noise_floor: float = typer.Option(0.0, min=0.0, max=0.05, help="σ (m): also run the plain env with this "
                                      "noise on the endpoints the policy sees, to show how far single "
                                      "episodes move for millimetres of state error alone."),
    cell: Path | None = typer.Option(None, help=CELL_HELP),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace the run already in --out (else refused)."),
    json_out: bool = typer.Option(False, "--json", help="Print one JSON object as the last line."),
) -> None:
    """The whole real path with the simulated UR5e (gateway → camera → perception → robot actor), then the
    same policy in the plain env on the same start states: rewards side by side, transitions counted."""
    from services.commands import dryrun

    _check_task(task)
    _run_tool(lambda: dryrun.dry_run(checkpoint, task, episodes, out, seed, listen, noise_floor, cell, overwrite), json_out,
              "real dry-run")


@app.command("router")
def router_cmd(
    listen: list[str] = typer.Option(["tcp/0.0.0.0:7447"], help="Endpoints to listen on (repeat it)."),
    config: Path | None = typer.Option(None, help="A full router configuration (JSON5), e.g. a secured cell's "
                                       "router.json5 from `hgcr secure init` (TLS, users, access control); its "
                                       "listeners replace --listen."),
    connect: list[str] = typer.Option([], help="Other routers to link to (retried while this one runs)."),
) -> None:
    """The project's Zenoh router (the same one `hgcr up` embeds), until SIGTERM or Ctrl-C."""
    from common.bus.lifecycle import stop_on_signals
    from common.bus.router import EmbeddedRouter

    stop = stop_on_signals()
    try:
        router = EmbeddedRouter(listen, config_file=config, connect=connect).start()
    except RuntimeError as e:
        error(str(e))
        raise typer.Exit(2) from None
    console.print(f"router listening on {', '.join(router.endpoints)}" + (f" ({config})" if config else ""))
    try:
        stop.wait()
    finally:
        router.close()


@app.command("ping")
def ping_cmd(
    connect: list[str] = typer.Option([], "--connect", help="Router endpoint(s) (default: ZENOH_CONNECT, else "
                                      "tcp/127.0.0.1:7447)."),
    timeout: float = typer.Option(3.0, min=0.0, help="Seconds to keep trying."),
) -> None:
    """Exit 0 when a message goes from one client session to another through the router, else 1
    naming why: a healthcheck the project's image holds (compose.yaml's `router` service run
    from this image instead of eclipse/zenoh's, which has wget and the REST plugin)."""
    import threading

    from common.bus.config import BusSettings, close_session, open_session

    bus = BusSettings.from_env().model_copy(update={"connect_retry_s": timeout, "mode": "client",
                                                    **({"connect": list(connect)} if connect else {})})
    try:  # two clients: a message from one reaches the other only through the router
        sender, receiver = open_session(bus), open_session(bus)
    except ConnectionError as e:
        error(str(e))
        raise typer.Exit(1) from None
    back = threading.Event()
    key = f"hgcr/@ping/{os.getpid()}"
    sub = receiver.declare_subscriber(key, lambda sample: back.set())
    deadline = time.monotonic() + max(timeout, 0.5)
    while not back.is_set() and time.monotonic() < deadline:
        sender.put(key, b"ping")
        back.wait(0.1)
    sub.undeclare()
    for session in (sender, receiver):
        close_session(session, grace=0.0)
    if not back.is_set():
        error(f"the router at {bus.describe()} accepted the sessions but routed nothing between them "
              f"within {timeout:.0f} s")
        raise typer.Exit(1)
    console.print(f"router reachable ({bus.describe()})")


@real.command("stop")
def real_stop(
    robot: str = typer.Option("ur5e", help="The robot id (robot/<robot>/stop)."),
    run: str = typer.Option("default", help="The run the gateway is on."),
    reason: str = typer.Option("operator", help="Why: logged by the gateway and named in every refusal."),
    json_out: bool = typer.Option(False, "--json", help="Print one JSON object as the last line."),
) -> None:
    """Stop the robot: the running move ends, nothing admitted starts, and the stop latches."""
    from common.bus import keys
    from common.bus.config import close_session, open_session
    from common.bus.messages import RobotStop, encode

    session = open_session()
    try:
        session.put(keys.robot(run, robot, "stop"), encode(RobotStop(robot=robot, reason=reason)))
    finally:
        close_session(session)
    emit({"robot": robot, "stop": reason}, json_out, "real stop")


@real.command("resume")
def real_resume(
    robot: str = typer.Option("ur5e", help="The robot id."),
    run: str = typer.Option("default", help="The run the gateway is on."),
    json_out: bool = typer.Option(False, "--json", help="Print one JSON object as the last line."),
) -> None:
    """Clear a latched stop, on behalf of the commander that holds the robot's lease (the gripper opens
    where it is); refused while no one holds it. On a secured cell only the operator and robot-actor
    users may."""
    import json as _json

    from common.bus import keys
    from common.bus.config import close_session, open_session
    from common.robot.lease import LeaseError, ask

    session = open_session()
    try:
        info = _json.loads(ask(session, keys.robot(run, robot, "lease")))
        if not info.get("holder"):
            raise LeaseError("no commander holds the robot's lease: start the robot actor (it takes the lease), "
                             "then resume" + (f" (latched: {info['latched']})" if info.get("latched") else ""))
        result = _json.loads(ask(session, keys.robot(run, robot, "resume"), f"holder={info['holder']}"))
    except LeaseError as e:
        error(str(e))
        raise typer.Exit(2) from None
    finally:
        close_session(session)
    emit({"robot": robot, "holder": info["holder"], "was": result.get("was")}, json_out, "real resume")


@app.command("calibrate")
def calibrate_cmd(
    out: Path = typer.Option(..., help="Where the camera pose file goes (read by `hgcr perception --camera-pose`)."),
    run: str = typer.Option("default", help="The run the gateway and the camera are on."),
    robot: str = typer.Option("ur5e", help="The gateway's robot id."),
    camera: str = typer.Option("top", help="The camera id (camera/<camera>/… on the bus)."),
    poses: int = typer.Option(12, min=3, help="Calibration poses."),
    centre: tuple[float, float, float] = typer.Option((-0.35, 0.0, 0.35), help="Where the poses are centred (m)."),
    tilt: float = typer.Option(0.6, min=0.05, help="Largest tilt of a pose from tool-down (rad)."),
    inner: tuple[int, int] = typer.Option((7, 5), help="Inner corners of the chessboard (columns rows)."),
    square: float = typer.Option(0.025, min=0.001, help="Side of a chessboard square (m)."),
    json_out: bool = typer.Option(False, "--json", help="Print one JSON object as the last line."),
) -> None:
    """Eye-to-hand calibration: the robot shows the board on its flange to the camera from several poses;
    cv2.calibrateHandEye gives the camera's pose in the robot base frame, with its residual."""
    from services.commands import calibrate as cal

    def go():
        try:
            return cal.calibrate(run, robot, camera, out, poses, centre, tilt, inner, square)
        except RuntimeError as e:
            raise ValueError(str(e)) from None

    _run_tool(go, json_out, "calibrate")


@secure.command("init")
def secure_init(
    folder: Path = typer.Argument(..., help="A new, empty folder for the cell's keys and configuration."),
    host: list[str] = typer.Option(["localhost", "127.0.0.1"], "--host",
                                   help="Names and addresses the router is reached at (certificate names)."),
    port: int = typer.Option(7448, help="The router's TLS port."),
    json_out: bool = typer.Option(False, "--json", help="Print one JSON object as the last line."),
) -> None:
    """A CA, the router's certificate, a password per service user, and a router configuration that
    admits only those users and lets only the learner put weights and only the robot actor command the robot."""
    from services.commands import secure as cell

    _run_tool(lambda: cell.init(folder, host, port), json_out, "secure init")


def _run_tool(fn, json_out: bool, title: str) -> dict:
    """Run a one-shot tool and print its result; a bad path or value is one line and exit 2, an
    unreachable router exit 1. Returns the result."""
    try:
        result = fn()
    except (FileNotFoundError, ValueError) as e:
        error(str(e))
        raise typer.Exit(2) from None
    except ConnectionError as e:  # (the router cannot be reached: named with its endpoints)
        error(str(e))
        raise typer.Exit(1) from None
    emit(result, json_out, title)
    return result




def service_command(name: str, at_a_terminal: bool = False):
    """Register a service's command: its own settings model parses the arguments (`hgcr NAME --help`).
    ``at_a_terminal``: one a user runs in a terminal (the demo page), which keeps Zenoh's log quiet."""
    if not at_a_terminal:
        SERVICES.add(name)
    return app.command(name, **SERVICE)


@service_command("actor")
def actor_cmd(ctx: typer.Context) -> None:
    """Service: a cloth env acting with the learner's weights (or the oracle); `hgcr actor --help`."""
    from services.actor.__main__ import main as service

    raise typer.Exit(service(ctx.args))


@service_command("evaluator")
def evaluator_cmd(ctx: typer.Context) -> None:
    """Service: the learner's policy from the held-out starts while a run goes on; `hgcr evaluator --help`."""
    from services.evaluator.__main__ import main as service

    raise typer.Exit(service(ctx.args))


@service_command("learner")
def learner_cmd(ctx: typer.Context) -> None:
    """Service: ingest transitions, run HGCR-DDPG, publish weights; `hgcr learner --help`."""
    from services.learner.__main__ import main as service

    raise typer.Exit(service(ctx.args))


@service_command("gateway")
def gateway_cmd(ctx: typer.Context) -> None:
    """Service: the robot gateway (validated commands → grasp-and-place on a driver); `hgcr gateway --help`."""
    from services.robot_gateway.__main__ import main as service

    raise typer.Exit(service(ctx.args))


@service_command("perception")
def perception_cmd(ctx: typer.Context) -> None:
    """Service: camera frames → the task's state s_t on perception/<cam>/state; `hgcr perception --help`."""
    from services.perception.__main__ import main as service

    raise typer.Exit(service(ctx.args))


@service_command("demo-ui", at_a_terminal=True)
def demo_ui_cmd(ctx: typer.Context) -> None:
    """Service: a web page to demonstrate by clicking grasp and placement points; `hgcr demo-ui --help`."""
    from services.demo_ui.__main__ import main as service

    raise typer.Exit(service(ctx.args))


@service_command("dashboard")
def dashboard_cmd(ctx: typer.Context) -> None:
    """Service: a live web page of a run, and a Foxglove WebSocket bridge; `hgcr dashboard --help`."""
    from services.dashboard.__main__ import main as service

    raise typer.Exit(service(ctx.args))


@service_command("nmpc-demo")
def nmpc_demo_cmd(ctx: typer.Context) -> None:
    """Service: NMPC demonstrations streamed to the learner (source demo); `hgcr nmpc-demo --help`."""
    from services.nmpc_demo.__main__ import main as service

    raise typer.Exit(service(ctx.args))


@nmpc.command("collect", **SERVICE)
def nmpc_collect(ctx: typer.Context) -> None:
    """Algorithm 2 without the bus: the paper's dataset table for the kept episodes. The episode
    settings are `hgcr nmpc-demo`'s (`hgcr nmpc collect --help`); --json: one JSON line."""
    from services.commands import collect as nmpctools

    settings, as_json = parse_settings(nmpctools.CollectSettings, "hgcr nmpc collect", ctx.args)
    _run_tool(lambda: nmpctools.collect(settings), as_json, "nmpc collect")


@service_command("recorder")
def recorder_cmd(ctx: typer.Context) -> None:
    """Service: write every message of a run to rotating MCAP files; `hgcr recorder --help`."""
    from services.recorder.__main__ import main as service

    raise typer.Exit(service(ctx.args))


def _check_task(task: str) -> None:
    from common.tasks import TASKS

    if task not in TASKS:
        raise typer.BadParameter(f"unknown task {task!r}; expected {TASK_HELP}", param_hint="--task")


def _check_flatten_target(flatten_target: str | None) -> None:
    from common.nmpc.problem import as_flatten_target

    if flatten_target is not None:
        try:
            as_flatten_target(flatten_target)
        except ValueError as e:
            raise typer.BadParameter(str(e), param_hint="--flatten-target") from None


def _scripted(ctx: typer.Context, style: str) -> None:
    from services.commands import oracle as simtools

    s, as_json = parse_settings(simtools.ScriptedSettings, f"hgcr sim {style}", ctx.args)
    _run_tool(lambda: simtools.oracle(s.task, s.mode, s.episodes, s.seed, s.out, s.run or style, style, s.overwrite),
              as_json, f"sim {style}")


@sim.command("oracle", **SERVICE)
def sim_oracle(ctx: typer.Context) -> None:
    """Roll out the scripted oracle policy and report the paper's dataset figures (`--help`; --json)."""
    _scripted(ctx, "oracle")


@sim.command("person", **SERVICE)
def sim_person(ctx: typer.Context) -> None:
    """A person-like demonstrator: grasps chosen by the cloth's pose, placements with a hand's noise."""
    _scripted(ctx, "person")


@app.command("eval", **SERVICE)
def eval_cmd(ctx: typer.Context) -> None:
    """A checkpoint's greedy policy from starts it was never tested on: mean total reward ± standard
    error (the best test of `hgcr train` is a maximum over many tests of the same starts). `hgcr eval
    --help`; --json prints one JSON object, with every start's figures, as the last line."""
    from services.commands import evaluate as evaluator

    s, as_json = parse_settings(evaluator.EvalSettings, "hgcr eval", ctx.args)

    def run() -> dict[str, Any]:
        result = evaluator.evaluate(s.checkpoint, s.episodes, s.first_seed(), s.mode, s.engine, s.state_source,
                                    s.task, s.out, s.workers)
        return result if as_json else {k: v for k, v in result.items() if not isinstance(v, list)}

    _run_tool(run, as_json, "eval")


@app.command("probe", **SERVICE)
def probe_cmd(ctx: typer.Context) -> None:
    """Pre-train on a dataset without the simulator and measure how well μ and H reproduce it,
    on its own episodes and on held-out ones, per step index (`hgcr probe --help`; --json: one JSON line)."""
    from services.commands import probe as prober
    from services.commands import train as trainer

    s, as_json = parse_settings(prober.ProbeSettings, "hgcr probe", ctx.args)
    _run_tool(lambda: prober.probe(s.task, trainer.load_demos(s.demos, s.task, s.demo_episodes), s.algo, s.updates,
                                   s.holdout, s.reports, s.hgcr_config(), s.seed), as_json, "probe")


@experiment.command("run")
def experiment_run(
    grid: Path = typer.Argument(..., help="Grid file (YAML): protocol, demonstrations, blocks of cells."),
    out: Path = typer.Option(..., "--out", help="Results folder; rerun with the same one to resume."),
    workers: int | None = typer.Option(None, min=1, help="Cells at once (default: one per CPU core)."),
    json_out: bool = typer.Option(False, "--json", help="Print one JSON object as the last line."),
) -> None:
    """Run every unfinished cell of a grid through the reference trainer; resumes where it stopped."""
    from services.experiment import runner

    try:
        result = runner.run(grid, out, workers)
    except (FileNotFoundError, ValueError, RuntimeError, ValidationError) as e:
        error(str(e))
        raise typer.Exit(2) from None
    emit(result, json_out, "experiment run")
    if result["failed"]:
        raise typer.Exit(1)


@experiment.command("report")
def experiment_report(
    out: Path = typer.Argument(..., help="A grid's results folder (`hgcr experiment run --out`)."),
    mixed: bool = typer.Option(False, "--mixed", help="Build it from cells of several commits or settings "
                               "(refused otherwise); the report then names them."),
    json_out: bool = typer.Option(False, "--json", help="Print one JSON object as the last line."),
) -> None:
    """Rebuild report.md (tables, global table, source comparison, reward curves) from DIR alone."""
    from services.experiment import report

    try:
        result = report.report(out, mixed=mixed)
    except (FileNotFoundError, ValueError) as e:
        error(str(e))
        raise typer.Exit(2) from None
    emit(result, json_out, "experiment report")


def main() -> None:
    app()


if __name__ == "__main__":
    main()
