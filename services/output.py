"""How commands report: human-readable text on stderr/rich, and with --json one JSON object last."""

from __future__ import annotations

import json
import sys
from typing import Any

from rich.console import Console

console = Console(stderr=True)


def emit(result: dict[str, Any], as_json: bool, title: str = "") -> None:
    """Print ``result``: as exactly one JSON line on stdout with ``as_json``, else as a table."""
    if as_json:
        sys.stdout.write(json.dumps(result, sort_keys=False) + "\n")
        sys.stdout.flush()
        return
    from rich.table import Table

    table = Table(title=title or None, show_header=False)
    for key, value in result.items():
        table.add_row(key, f"{value:,.3f}" if isinstance(value, float) else str(value))
    Console().print(table)


def last_json(text: str | None) -> dict[str, Any]:
    """The JSON object on the last ``{``-line of a command's stdout (``--json``), or {} if none."""
    lines = [line for line in (text or "").splitlines() if line.startswith("{")]
    if not lines:
        return {}
    try:
        return json.loads(lines[-1])
    except json.JSONDecodeError:
        return {}


def error(message: str) -> None:
    """Print ``error: message`` on stderr, unwrapped and without markup (paths may hold brackets)."""
    from rich.text import Text

    console.print(Text("error: ", style="bold red") + Text(message), soft_wrap=True)
