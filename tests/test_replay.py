"""`hgcr replay`: logs back onto the bus, in order, with their timing, under a new run name."""

from __future__ import annotations

import json
import subprocess
import time

import numpy as np
from conftest import PYTHON, REPO, subscribed, until

from common.bus import keys
from common.bus.messages import Transition, encode
from common.bus.pubsub import Inbox
from common.mcaplog.writer import LogWriter
from services.commands.replay import rename_run, replay


def _log(path, n=10, spacing_s=0.1):
    t0 = time.time_ns()
    with LogWriter(path) as w:
        for i in range(n):
            s = np.zeros(13, np.float32)
            tr = Transition(task="diagonal-fold", episode=f"e{i // 2}", step=i % 2, state=s, p_g=0,
                            delta=np.zeros(3, np.float32), p_p=np.zeros(3, np.float32), reward=float(i),
                            next_state=s, done=i % 2 == 1, policy_version=-1, e_t=0.1, f_t=0.5, advanced=False, seq=i)
            w.write(keys.transitions("old", "demo", "w0"), encode(tr), log_time_ns=t0 + int(i * spacing_s * 1e9))
            w.write(keys.metrics("old", "actor", "a0"), b"\x80", log_time_ns=t0 + int(i * spacing_s * 1e9))


def test_replay_keeps_order_timing_and_renames_the_run(tmp_path, session):
    path = tmp_path / "run.mcap"
    _log(path)
    inbox = Inbox(session, keys.transitions_all("new"), kind=Transition)  # (this session's: delivered locally)
    result = replay([path], topics="hgcr/*/transitions/**", speed=3.0, run="new", session=session)
    until(lambda: inbox.received == 10, 10, "the replayed transitions")
    got = inbox.drain()
    assert result["published"] == 10 and list(result["per_key"]) == [keys.transitions("new", "demo", "w0")]
    assert [m.seq for _, m in got] == list(range(10)) and [m.reward for _, m in got] == [float(i) for i in range(10)]
    assert result["wall_s"] >= 0.9 / 3 * 0.9  # the log spans 0.9 s, played 3× faster
    inbox.close()


def test_replay_cli_start_offset_connect_and_missing_file(tmp_path, session, child_env, router_endpoint):
    """`--connect` names the router (no ZENOH_CONNECT needed); a router that is not there, and a log
    that is not there, are one line each, exit 1 and 2, without Zenoh's own log on the terminal."""
    from common.bus.router import free_tcp_endpoint

    path = tmp_path / "run.mcap"
    _log(path)
    inbox = Inbox(session, "hgcr/old/**")
    subscribed(router_endpoint, "hgcr/old/probe")  # the replay runs in another process
    env = {k: v for k, v in child_env.items() if k != "ZENOH_CONNECT"}
    out = subprocess.run([PYTHON, "-m", "services.cli", "replay", str(path), "--as-fast-as-possible",
                          "--start", "0.45", "--connect", router_endpoint, "--json"], cwd=REPO, env=env,
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    result = json.loads(out.stdout.strip().splitlines()[-1])
    assert result["published"] == 10  # 5 transitions and 5 metrics at 0.5 s and later
    until(lambda: inbox.received + inbox.decode_errors == 10, 10, "the replayed messages")
    missing = subprocess.run([PYTHON, "-m", "services.cli", "replay", str(tmp_path / "nope.mcap")], cwd=REPO,
                             env=child_env, capture_output=True, text=True, timeout=60)
    assert missing.returncode == 2 and "nope.mcap does not exist" in missing.stderr
    nobody = free_tcp_endpoint()
    unreachable = subprocess.run([PYTHON, "-m", "services.cli", "replay", str(path), "--connect", nobody], cwd=REPO,
                                 env=env | {"ZENOH_CONNECT_RETRY_S": "1"}, capture_output=True, text=True, timeout=60)
    errors = [line for line in unreachable.stderr.splitlines() if line.startswith("error:")]
    assert unreachable.returncode == 1 and len(errors) == 1 and f"connect={nobody}" in errors[0], unreachable.stderr
    assert " WARN " not in unreachable.stderr and ".rs:" not in unreachable.stderr, unreachable.stderr
    inbox.close()


def test_rename_run():
    assert rename_run("hgcr/a/transitions/actor/x", "b") == "hgcr/b/transitions/actor/x"
    assert rename_run("hgcr/a/weights", None) == "hgcr/a/weights"
    assert rename_run("other/key", "b") == "other/key"
