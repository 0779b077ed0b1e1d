"""`python -m services.actor` (the same as `hgcr actor`)."""

import sys

from services.actor.loop import run
from services.actor.settings import ActorSettings
from services.runner import serve


def main(argv: list[str] | None = None) -> int:
    return serve("actor", ActorSettings, run, sys.argv[1:] if argv is None else argv)


if __name__ == "__main__":
    sys.exit(main())
