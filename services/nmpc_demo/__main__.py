"""`python -m services.nmpc_demo` (the same as `hgcr nmpc-demo`)."""

import sys

from services.nmpc_demo.loop import run
from services.nmpc_demo.settings import NMPCDemoSettings
from services.runner import serve


def main(argv: list[str] | None = None) -> int:
    return serve("nmpc-demo", NMPCDemoSettings, run, sys.argv[1:] if argv is None else argv)


if __name__ == "__main__":
    sys.exit(main())
