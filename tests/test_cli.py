"""The `hgcr` command line as a user runs it."""

from __future__ import annotations

import json
import subprocess

from conftest import PYTHON, REPO


def hgcr(*args, timeout=300):
    out = subprocess.run([PYTHON, "-m", "services.cli", *args], cwd=REPO, capture_output=True,
                         text=True, timeout=timeout)
    assert out.returncode == 0, out.stderr
    return out


def test_help_lists_the_commands():
    assert "bench" in hgcr("--help").stdout


def test_bench_bus_json_is_the_last_line():
    out = hgcr("bench", "bus", "--json", "--codec-messages", "2000", "--bus-messages", "20000")
    result = json.loads(out.stdout.strip().splitlines()[-1])
    assert result["bus_received"] == result["bus_sent"] == 20000
    assert result["codec_msgs_per_s"] > 0 and result["bus_msgs_per_s"] > 0
    assert result["codec_to_bus"] == round(result["codec_msgs_per_s"] / result["bus_msgs_per_s"], 3)
