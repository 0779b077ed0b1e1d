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


def test_bench_all_writes_one_json_file(tmp_path):
    out = hgcr("bench", "all", "--only", "perception", "--out", str(tmp_path / "bench.json"), "--json")
    result = json.loads(out.stdout.strip().splitlines()[-1])
    on_disk = json.loads((tmp_path / "bench.json").read_text())
    assert on_disk["benches"].keys() == {"perception"} and not on_disk["failed"]
    assert on_disk["benches"]["perception"]["detect_ms"] > 0 and on_disk["benches"] == result["benches"]
    assert on_disk["machine"] and on_disk["commit"]
    bad = subprocess.run([PYTHON, "-m", "services.cli", "bench", "all", "--only", "gpu"], cwd=REPO,
                         capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "'gpu' is not one of" in bad.stderr


def test_the_weights_sweep_names_the_rate_where_latency_starts_to_queue():
    from services.bench.pipeline import queue_onset

    rows = [{"rate_hz": r, "p99_ms": p} for r, p in ((20, 8.0), (50, 9.5), (100, 15.9), (200, 16.5), (400, 80.0))]
    assert queue_onset(rows) == 200
    assert queue_onset(rows[:3]) is None
