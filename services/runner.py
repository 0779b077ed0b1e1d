"""Start a service: parse its settings (flags over HGCR_* variables), run its loop until SIGTERM/SIGINT."""

from __future__ import annotations

import json
import logging
import os
import sys
from collections.abc import Callable
from typing import Any

from pydantic_settings import BaseSettings

from common.bus.config import init_zenoh_log
from common.bus.lifecycle import stop_on_signals
from common.settings import from_command_line

log = logging.getLogger(__name__)


def serve(name: str, settings_cls: type[BaseSettings], run: Callable[[Any, Any], dict[str, Any]], argv: list[str]) -> int:
    """``hgcr <name> [--flag value ...] [--json]``: exit 0 after a clean stop, 2 on bad settings.
    ``HGCR_JSON=1`` is ``--json`` for a container, whose command line compose.yaml writes once."""
    if not logging.getLogger().handlers:
        logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        settings, as_json = from_command_line(settings_cls, f"hgcr {name}", argv)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    as_json = as_json or os.environ.get("HGCR_JSON", "").strip().lower() in ("1", "true", "yes")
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
