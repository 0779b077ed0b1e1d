"""`python -m services.learner` (the same as `hgcr learner`)."""

import sys

from services.learner.loop import run
from services.learner.settings import LearnerSettings
from services.runner import serve


def main(argv: list[str] | None = None) -> int:
    return serve("learner", LearnerSettings, run, sys.argv[1:] if argv is None else argv)


if __name__ == "__main__":
    sys.exit(main())
