"""`python -m services.perception` (also `hgcr perception`)."""

import sys

from services.perception.loop import run
from services.perception.settings import PerceptionSettings
from services.runner import serve


def main(argv: list[str] | None = None) -> int:
    return serve("perception", PerceptionSettings, run, sys.argv[1:] if argv is None else argv)


if __name__ == "__main__":
    raise SystemExit(main())
