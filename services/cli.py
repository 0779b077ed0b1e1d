"""The `hgcr` command line: one subcommand per job."""

from __future__ import annotations

import logging
from pathlib import Path

import typer

from services.tools.output import console, emit

app = typer.Typer(help="HGCR-DDPG cloth manipulation over Zenoh.", no_args_is_help=True,
                  add_completion=False, pretty_exceptions_enable=False)
bench = typer.Typer(help="Benchmarks; each prints one JSON object with --json.", no_args_is_help=True)
sim = typer.Typer(help="The cloth simulator: scripted demonstrations.", no_args_is_help=True)
app.add_typer(bench, name="bench")
app.add_typer(sim, name="sim")

TASK_HELP = "diagonal-fold, axis-fold or flatten"


@app.callback()
def _main(verbose: bool = typer.Option(False, "--verbose", "-v", help="Debug logging.")) -> None:
    logging.basicConfig(level=logging.DEBUG if verbose else logging.INFO,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")


@bench.command("bus")
def bench_bus(
    json_out: bool = typer.Option(False, "--json", help="Print one JSON object as the last line."),
    codec_messages: int = typer.Option(50_000, help="Round trips for the codec rate."),
    bus_messages: int = typer.Option(200_000, help="Messages for the two-process bus rate."),
) -> None:
    """Codec encode+decode rate vs the two-process Zenoh rate for a flatten transition."""
    from services.tools import busbench

    with console.status("measuring codec and bus rates…"):
        result = busbench.run(codec_messages, bus_messages)
    emit(result, json_out, "bench bus")


@bench.command("sim")
def bench_sim(
    json_out: bool = typer.Option(False, "--json", help="Print one JSON object as the last line."),
    actions: int = typer.Option(10, min=1, help="Time at least this many oracle actions (whole episodes)."),
    task: str = typer.Option("diagonal-fold", help=TASK_HELP),
) -> None:
    """Simulator speed: ms per physics step and seconds per grasp-and-place action."""
    from services.tools import sim as simtools

    with console.status(f"timing {actions} oracle actions…"):
        result = simtools.bench(actions, task)
    emit(result, json_out, "bench sim")


@sim.command("oracle")
def sim_oracle(
    task: str = typer.Option("diagonal-fold", help=TASK_HELP),
    mode: str = typer.Option("simple", help="simple or challenging"),
    episodes: int = typer.Option(10, min=1),
    seed: int = typer.Option(0),
    out: Path | None = typer.Option(None, help="Write the episodes as a demonstration dataset (MCAP)."),
    run: str = typer.Option("oracle", help="Run name used in the dataset's keys."),
    json_out: bool = typer.Option(False, "--json", help="Print one JSON object as the last line."),
) -> None:
    """Roll out the scripted oracle policy and report the paper's dataset figures."""
    from common.tasks import MODES, TASKS
    from services.tools import sim as simtools

    if task not in TASKS:
        raise typer.BadParameter(f"unknown task {task!r}; expected {TASK_HELP}", param_hint="--task")
    if mode not in MODES:
        raise typer.BadParameter(f"unknown mode {mode!r}", param_hint="--mode")
    emit(simtools.oracle(task, mode, episodes, seed, out, run), json_out, "sim oracle")


def main() -> None:
    app()


if __name__ == "__main__":
    main()
