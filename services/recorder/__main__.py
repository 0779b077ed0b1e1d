"""`python -m services.recorder` (the same as `hgcr recorder`)."""

import sys

from services.recorder.loop import run
from services.recorder.settings import RecorderSettings
from services.runner import serve


def main(argv: list[str] | None = None) -> int:
    return serve("recorder", RecorderSettings, run, sys.argv[1:] if argv is None else argv)


if __name__ == "__main__":
    sys.exit(main())
