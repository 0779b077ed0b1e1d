"""`python -m services.robot_gateway` (also `hgcr gateway`)."""

import sys

from services.robot_gateway.loop import run
from services.robot_gateway.settings import GatewaySettings
from services.runner import serve


def main(argv: list[str] | None = None) -> int:
    return serve("gateway", GatewaySettings, run, sys.argv[1:] if argv is None else argv)


if __name__ == "__main__":
    raise SystemExit(main())
