"""The `hgcr` command line: one subcommand per job."""

from __future__ import annotations

import json
import logging
from contextlib import nullcontext
from typing import Any

import typer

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


def _tool_command(group: typer.Typer, name: str, settings_cls: type, title: str) -> None:
    """A command made from its model (a `services.commands.settings.Tool`: a tool's, a benchmark's):
    the model parses the arguments, `_run_tool` runs it, its result's verdict is the exit code."""

    def command(ctx: typer.Context) -> None:
        settings, json_out = parse_settings(settings_cls, f"hgcr {title}", ctx.args)
        shown = console.status(settings.status.format(**settings.model_dump())) if settings.status else nullcontext()
        with shown:
            result = _run_tool(settings.run, json_out, title)
        code = settings.exit_code(result)
        if code:
            raise typer.Exit(code)

    group.command(name, help=(settings_cls.__doc__ or "").split("\n\n")[0], **SERVICE)(command)


def _tool_commands() -> None:
    from services.bench.settings import BENCHES
    from services.commands import settings as tools

    commands: list[tuple[typer.Typer, str, type[tools.Tool], str]] = [
        (bench, name, cls, f"bench {name}") for name, cls in BENCHES.items()]
    commands += [
            (app, "replay", tools.ReplaySettings, "replay"), (logcmd, "info", tools.LogInfoSettings, "log info"),
            (logcmd, "verify", tools.LogVerifySettings, "log verify"),
            (logcmd, "recover", tools.LogRecoverSettings, "log recover"),
            (logcmd, "export", tools.LogExportSettings, "log export"),
            (real, "dry-run", tools.DryRunSettings, "real dry-run"),
            (app, "calibrate", tools.CalibrateSettings, "calibrate"),
            (secure, "init", tools.SecureInitSettings, "secure init"), (app, "ping", tools.PingSettings, "ping"),
            (app, "router", tools.RouterSettings, "router"),
            (real, "stop", tools.RealStopSettings, "real stop"),
            (real, "resume", tools.RealResumeSettings, "real resume"),
            (experiment, "run", tools.ExperimentRunSettings, "experiment run"),
            (experiment, "report", tools.ExperimentReportSettings, "experiment report")]
    for group, name, settings_cls, title in commands:
        _tool_command(group, name, settings_cls, title)


_tool_commands()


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
                                   s.holdout, s.reports, s.hgcr_config(s.task), s.seed), as_json, "probe")


def main() -> None:
    app()


if __name__ == "__main__":
    main()
