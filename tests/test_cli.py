"""The `hgcr` command line as a user runs it."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import pytest
from conftest import PYTHON, REPO, refused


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
    assert bad.returncode == 2 and "--only[0]: Input should be 'bus'" in bad.stderr and "(got 'gpu')" in bad.stderr


def test_the_pipeline_benchmark_starts_its_services_with_flags_they_take(tmp_path):
    """`hgcr bench pipeline` runs a real learner and recorder; their command lines must parse under the
    services' own settings models (a yes/no setting is a bare flag: `--include-metrics false` was refused
    and the bench waited 120 s for a recorder that had exited)."""
    from common.settings import from_command_line
    from services.bench.pipeline import LEARNER_ARGS, recorder_args
    from services.learner.settings import LearnerSettings
    from services.recorder.settings import RecorderSettings

    learner, as_json = from_command_line(LearnerSettings, "hgcr learner", LEARNER_ARGS)
    assert as_json and learner.task == "flatten" and learner.min_demos == 10**9
    recorder, as_json = from_command_line(RecorderSettings, "hgcr recorder", recorder_args(tmp_path))
    assert as_json and recorder.include_metrics is False and recorder.out == tmp_path


def test_the_pipeline_benchmarks_transitions_all_differ_in_content():
    """The learner takes one transition of each content; the bench's synthetic actors reuse 256 sampled
    rows, and counted 350,113 of 360,353 sent as lost when they reused them under one episode id."""
    from itertools import islice

    from common.bus.messages import content_ids
    from services.bench.pipeline import synthetic_rows

    ids, steps = [], []  # read as they come: the 256 rows are reused (a sender encodes or packs each first)
    for r in islice(synthetic_rows("synth-0"), 3000):
        ids += content_ids(r)
        steps.append((r.step, r.done))
    assert len(set(ids)) == len(ids) == 3000
    assert steps[:11] == [(t, t == 9) for t in range(10)] + [(0, False)]


def test_the_weights_sweep_names_the_rate_where_latency_starts_to_queue():
    from services.bench.pipeline import queue_onset

    rows = [{"rate_hz": r, "p99_ms": p} for r, p in ((20, 8.0), (50, 9.5), (100, 15.9), (200, 16.5), (400, 80.0))]
    assert queue_onset(rows) == 200
    assert queue_onset(rows[:3]) is None


def test_hgcr_up_refuses_a_folder_with_a_run_unless_told_to_resume_or_overwrite(tmp_path):
    """A second `hgcr up` (or `make up`) into the same --out must not silently mix two runs."""
    from services.supervisor.up import UpSettings, check_out

    assert check_out(UpSettings(out=tmp_path)) is False  # an empty folder: a new run
    (tmp_path / "checkpoints").mkdir()
    (tmp_path / "checkpoints" / "learner.pt").write_bytes(b"x")
    (tmp_path / "logs").mkdir()
    (tmp_path / "logs" / "up-0000.mcap").write_bytes(b"x")
    (tmp_path / "notes.txt").write_text("mine")
    with pytest.raises(ValueError, match=r"already holds a run \(checkpoints, logs\): pass --resume"):
        check_out(UpSettings(out=tmp_path))
    assert check_out(UpSettings(out=tmp_path, resume=True)) is True
    assert (tmp_path / "checkpoints" / "learner.pt").is_file()
    assert check_out(UpSettings(out=tmp_path, overwrite=True)) is False
    assert not (tmp_path / "checkpoints").exists() and not (tmp_path / "logs").exists()
    assert (tmp_path / "notes.txt").read_text() == "mine"  # nothing but the run's own entries goes


def test_hgcr_up_reads_one_settings_model_and_keeps_each_list_flag_whole(tmp_path):
    """`hgcr up`'s flags come from `UpSettings`, as every service's: a repeatable flag's value arrives
    whole (a JSON list or a comma in it is the user's, not a separator), and a bad setting is refused
    naming its flag, before anything starts."""
    from common.settings import from_command_line
    from services.commands.train import TrainSettings
    from services.supervisor.up import UpSettings, plan

    s, as_json = from_command_line(UpSettings, "hgcr up", [
        "--env", 'learner:HGCR_PRELOAD=["a.mcap"]', "--env=HGCR_NOTE=a,b", "--scale", "actor=3",
        "--algo", "rainbow-ddpg", "--out", str(tmp_path), "--json"])
    assert as_json and s.env == ['learner:HGCR_PRELOAD=["a.mcap"]', "HGCR_NOTE=a,b"]
    assert (s.scale, s.algo, s.connect) == ({"actor": 3}, "8", None)
    procs = plan(s)
    (learner,) = [p for p in procs if p.service == "learner"]
    assert learner.env["HGCR_PRELOAD"] == '["a.mcap"]' and learner.env["HGCR_ALGO"] == "8"
    assert {p.env["HGCR_NOTE"] for p in procs} == {"a,b"}
    (learner,) = [p for p in plan(UpSettings(env=["learner:ZENOH_X=tcp/10.0.0.5:7447"])) if p.service == "learner"]
    assert learner.env["ZENOH_X"] == "tcp/10.0.0.5:7447"  # a value's colon is the value's
    assert sum(p.service == "actor" for p in procs) == 3
    t, _ = from_command_line(TrainSettings, "hgcr train", ["--demos", "my,demos.mcap", "--demos", "b.mcap"])
    assert t.demos == [Path("my,demos.mcap"), Path("b.mcap")]
    t, _ = from_command_line(TrainSettings, "hgcr train", ["--demos", '["a.mcap", "b,c.mcap"]'])  # a JSON list
    assert t.demos == [Path("a.mcap"), Path("b,c.mcap")]
    from services.learner.settings import LearnerSettings

    assert from_command_line(LearnerSettings, "hgcr learner", ["--await-workers", "[]"])[0].await_workers == []
    for argv, named in ((["--task", "fold"], "--task"), (["--algo", "9"], "--algo"), (["--env", "X"], "--env"),
                        (["--scale", "actor=x"], "--scale"), (["--resume", "--overwrite"], "--resume"),
                        (["--ui-port", "0"], "--ui-port"), (["--env"], "--env")):
        with pytest.raises(ValueError, match=f"hgcr up: .*{named}"):
            from_command_line(UpSettings, "hgcr up", argv)


def test_ping_is_a_routers_healthcheck(router_endpoint):
    """`hgcr ping`: exit 0 once a message goes from one client to another through the router; exit 1,
    one line naming the endpoint, when no router is there."""
    from common.bus.router import free_tcp_endpoint

    assert "router reachable" in hgcr("ping", "--connect", router_endpoint, timeout=60).stderr
    nobody = free_tcp_endpoint()
    out = subprocess.run([PYTHON, "-m", "services.cli", "ping", "--connect", nobody, "--timeout", "1"], cwd=REPO,
                         capture_output=True, text=True, timeout=60)
    errors = [line for line in out.stderr.splitlines() if line.startswith("error:")]
    assert out.returncode == 1 and len(errors) == 1 and nobody in errors[0], out.stderr


def test_a_service_refuses_settings_that_contradict_each_other_by_name():
    """Checked where the settings are, before anything starts: the demo page on a robot needs its run."""
    err = refused("demo-ui", "--gateway", "ur5e")
    assert err.startswith("error: hgcr demo-ui: --gateway needs --run") and err.count("\n") == 1, err  # one line
