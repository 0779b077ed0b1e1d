"""`python -m services.dashboard` (the same as `hgcr dashboard`)."""

import sys

from services.dashboard.loop import run
from services.dashboard.settings import DashboardSettings
from services.runner import serve


def main(argv: list[str] | None = None) -> int:
    return serve("dashboard", DashboardSettings, run, sys.argv[1:] if argv is None else argv)


if __name__ == "__main__":
    sys.exit(main())
