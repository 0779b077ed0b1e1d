"""The `hgcr` command line: one subcommand per job."""

from __future__ import annotations

import logging

import typer

from services.tools.output import console, emit

app = typer.Typer(help="HGCR-DDPG cloth manipulation over Zenoh.", no_args_is_help=True,
                  add_completion=False, pretty_exceptions_enable=False)
bench = typer.Typer(help="Benchmarks; each prints one JSON object with --json.", no_args_is_help=True)
app.add_typer(bench, name="bench")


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


def main() -> None:
    app()


if __name__ == "__main__":
    main()
