"""Start a service: parse its settings (flags over HGCR_* variables), run its loop until SIGTERM/SIGINT."""

from __future__ import annotations

import json
import logging
import os
import sys
from collections.abc import Callable
from typing import Any

from pydantic import ValidationError

from common.bus.config import init_zenoh_log
from common.bus.lifecycle import stop_on_signals
from common.settings import settings_problem

log = logging.getLogger(__name__)


def serve(name: str, settings_cls: type, run: Callable[[Any, Any], dict[str, Any]], argv: list[str]) -> int:
    """``hgcr <name> [--flag value ...] [--json]``: exit 0 after a clean stop, 2 on bad settings.
    ``HGCR_JSON=1`` is ``--json`` for a container, whose command line compose.yaml writes once."""
    as_json = "--json" in argv or os.environ.get("HGCR_JSON", "").strip().lower() in ("1", "true", "yes")
    argv = [a for a in argv if a != "--json"]
    if not logging.getLogger().handlers:
        logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        settings = settings_cls(_cli_parse_args=argv, _cli_kebab_case=True, _cli_prog_name=f"hgcr {name}",
                                _cli_exit_on_error=False)
    except (ValidationError, ValueError) as e:
        print(f"error: hgcr {name}: {settings_problem(e)}", file=sys.stderr)
        return 2
    init_zenoh_log()
    stop = stop_on_signals()
    try:
        result = run(settings, stop)
    except (TimeoutError, FileNotFoundError, ValueError, ConnectionError) as e:
        print(f"error: hgcr {name}: {e}", file=sys.stderr)
        return 1
    if as_json:
        sys.stdout.write(json.dumps(result, default=str) + "\n")
        sys.stdout.flush()
    return 0
