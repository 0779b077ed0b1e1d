"""Shared fixtures: a real embedded Zenoh router on a random loopback port."""

from __future__ import annotations

import os
import sys
from pathlib import Path

# One thread per test process for torch and BLAS, as every service and grid cell runs (compose.yaml,
# `cpu_setup`): the suite runs a worker per core and starts services beside them, and small ops on
# two threads each over two busy cores wait for each other (an HTSK fit of 200 states: 48 s on two
# threads beside another busy process, 2.6 s on one). Set before numpy and torch are imported.
for _var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import pytest  # noqa: E402

from common.bus.config import BusSettings, open_session  # noqa: E402
from common.bus.router import EmbeddedRouter, free_tcp_endpoint  # noqa: E402

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture
def router_endpoint():
    """Endpoint of a fresh embedded router, closed after the test."""
    endpoint = free_tcp_endpoint()
    with EmbeddedRouter(endpoint):
        yield endpoint


@pytest.fixture
def session(router_endpoint):
    """A client session connected to the test's router."""
    s = open_session(BusSettings(connect=[router_endpoint]))
    yield s
    s.close()


@pytest.fixture
def child_env(router_endpoint):
    """Environment for a child process that should join the test's router."""
    env = dict(os.environ)
    env["ZENOH_CONNECT"] = router_endpoint
    env["PYTHONPATH"] = str(REPO) + os.pathsep + env.get("PYTHONPATH", "")
    return env


PYTHON = sys.executable


def until(predicate, timeout: float, what: str, every: float = 0.2):
    """Poll ``predicate`` every ``every`` s and return its first truthy value; fail the test naming
    ``what`` after ``timeout`` s."""
    import time

    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if value := predicate():
            return value
        time.sleep(every)
    raise AssertionError(f"timed out waiting for {what}")


def subscribed(router_endpoint: str, key: str, timeout: float = 10.0) -> None:
    """Wait until a subscription matching ``key`` has reached the router: a publisher of another
    session sees it match (a process started next then gets every message from its first)."""
    probe = open_session(BusSettings(connect=[router_endpoint]))
    try:
        pub = probe.declare_publisher(key)
        matched = lambda: pub.matching_status.matching  # type: ignore[attr-defined]  # noqa: E731  # a MatchingStatus
        until(matched, timeout, f"a subscriber of {key} at the router")
        pub.undeclare()
    finally:
        probe.close()


def refused(*args: str) -> str:
    """Run `hgcr ARGS` in this process (no interpreter to start) for a command expected to refuse
    before doing any work; return what it printed on stderr, having checked it exited with 2."""
    from typer.testing import CliRunner

    from services.cli import app

    result = CliRunner().invoke(app, list(args))
    assert result.exit_code == 2, (result.exit_code, result.output)
    return result.stderr
