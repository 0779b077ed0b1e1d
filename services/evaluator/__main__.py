"""`python -m services.evaluator` (the same as `hgcr evaluator`)."""

import sys

from services.evaluator.loop import run
from services.evaluator.settings import EvaluatorSettings
from services.runner import serve


def main(argv: list[str] | None = None) -> int:
    return serve("evaluator", EvaluatorSettings, run, sys.argv[1:] if argv is None else argv)


if __name__ == "__main__":
    sys.exit(main())
