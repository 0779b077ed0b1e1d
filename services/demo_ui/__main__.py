"""`python -m services.demo_ui` (the same as `hgcr demo-ui`)."""

import sys

from services.demo_ui.loop import run
from services.demo_ui.settings import DemoUISettings
from services.runner import serve


def main(argv: list[str] | None = None) -> int:
    return serve("demo-ui", DemoUISettings, run, sys.argv[1:] if argv is None else argv)


if __name__ == "__main__":
    sys.exit(main())
