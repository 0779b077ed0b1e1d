"""The distributed pipeline with real processes, a real router and real MCAP files."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import threading
import time
import warnings
from pathlib import Path

import httpx
import msgpack
import numpy as np
import pytest
from conftest import PYTHON, REPO, until

from common.bus import keys
from common.bus.liveliness import PresenceWatcher
from common.bus.messages import Episode, Transition, decode, encode
from common.bus.pubsub import ReliableSender
from common.bus.router import free_tcp_endpoint
from common.mcaplog.reader import LogReader
from common.net import free_port


def hgcr(*args, env=None, timeout=600):
    return subprocess.run([PYTHON, "-m", "services.cli", *args], cwd=REPO, capture_output=True, text=True,
                          timeout=timeout, env=env)


def last_json(out: str) -> dict:
    return json.loads(out.strip().splitlines()[-1])


def demo_transition(i: int, task: str = "diagonal-fold") -> Transition:
    rng = np.random.default_rng(i)
    s = np.concatenate([rng.uniform(-0.6, -0.4, 12), [1.0]]).astype(np.float32)
    return Transition(task=task, episode=f"demo-{i // 2}", step=i % 2, state=s, p_g=0,
                      delta=np.zeros(3, np.float32), p_p=np.array([-0.5, 0.0, 0.0], np.float32), reward=50.0,
                      next_state=s, done=i % 2 == 1, policy_version=-1, e_t=0.5, f_t=0.9, advanced=False)


@pytest.mark.slow
def test_up_delivers_and_records_every_transition(tmp_path):
    """`hgcr up --ui`: lossless from senders to learner and log; meanwhile the live page, in a real
    browser, shows the weights version and the transition counts advance, and a Foxglove-protocol
    client receives transitions that decode with the schema the bridge advertised."""
    ui_port, fox_port = free_port(), free_port()
    cmd = [PYTHON, "-m", "services.cli", "up", "--actors", "2", "--demo-workers", "1", "--demo-episodes", "5",
           "--duration", "150", "--depth", "4", "--listen", free_tcp_endpoint(), "--run", "lossless",
           "--out", str(tmp_path), "--ui", "--ui-port", str(ui_port),
           "--env", f"dashboard:HGCR_FOXGLOVE_PORT={fox_port}", "--env", "evaluator:HGCR_EPISODES=1",
           "--env", "learner:HGCR_PRETRAIN_UPDATES=400",  # (of M_p = 3,200: the page waits for its end)
           "--heldout-episodes", "1", "--json"]  # one start: evaluated in process
    stdout, stderr = tmp_path / "up.out", tmp_path / "up.err"  # files: a full pipe would stall the run
    with open(stdout, "w") as o, open(stderr, "w") as e:
        proc = subprocess.Popen(cmd, cwd=REPO, stdout=o, stderr=e, text=True)
    try:
        found = {}

        def foxglove_then_ctrl_c() -> None:  # the checks of a running run done: stop it as a user does
            found.update(_foxglove_transition(f"ws://127.0.0.1:{fox_port}"))
            proc.send_signal(signal.SIGINT)

        live = _watch_live_page(f"http://127.0.0.1:{ui_port}/", tmp_path, during=foxglove_then_ctrl_c)
        transition = found
        proc.wait(timeout=600)
    finally:
        if proc.poll() is None:  # a failed check: stop the run as Ctrl-C does, so its services stop too
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(timeout=120)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
    out, err = stdout.read_text(), stderr.read_text()
    assert proc.returncode == 0, err[-3000:]
    result = last_json(out)
    assert set(result["exit_codes"].values()) == {0}, result["exit_codes"]
    assert len(result["sent"]) == 3 and all(n > 0 for n in result["sent"].values())
    assert result["sent"] == result["received"] == result["recorded"]
    assert result["missing"] == 0 and result["decode_errors"] == 0
    assert result["updates"] > 0 and result["weights_version"] > 1 and result["test_rewards"]
    verify = hgcr("log", "verify", *result["logs"], "--json")
    v = last_json(verify.stdout)
    assert v["gaps"] == 0 and v["decode_errors"] == 0
    for key, n in result["sent"].items():
        assert v["reliable"][key]["first_seq"] == 0 and v["reliable"][key]["last_seq"] == n - 1
    assert (tmp_path / "curves.png").is_file() and (tmp_path / "checkpoints" / "learner.pt").is_file()
    # the headline: the learner's end of pre-training policy and its final one, from the same held-out starts
    heldout = result["heldout"]
    assert (tmp_path / "checkpoints" / "pretrained.pt").is_file() and heldout["seed"] == 3_000_000
    assert heldout["pretrained"]["episodes"] == heldout["final"]["episodes"] == 1
    assert json.loads((tmp_path / "heldout-final" / "eval.json").read_text())["mean"] == heldout["final"]["mean"]
    assert result["commit"] and result["machine"]
    assert result["finished"]["commit"] == result["commit"]  # taken at the start and again at the end
    first = [e for e in result["evaluations"] if e["label"] == "pretrained"]  # the evaluator's, as the run went on
    assert first and first[0]["episodes"] == 1 and first[0]["split"] == "heldout"
    if live is not None:  # what the page showed is what the run did
        (w0, r0), (w1, r1) = live
        assert 0 < w0 < w1 <= result["weights_version"] and 0 < r0 < r1 <= sum(result["received"].values())
    assert transition["kind"] == "transition" and transition["task"] == "diagonal-fold"
    assert len(transition["state"]) == 13 and transition["seq"] < max(result["sent"].values())


def _number(page, selector: str) -> float:
    text = page.locator(selector).inner_text()
    return float(text) if text not in ("", "–") else 0.0


def _watch_live_page(url: str, tmp_path: Path, during=lambda: None):
    """(weights version, transitions received) twice, as the page showed them while the run went on;
    None (and a warning) where no Chromium can be had. ``during`` runs while the page is open and the
    run goes on; then the page is watched to the run's end, where it must show how each process ended."""
    from browser import NO_CHROMIUM, browser_page, chromium_path, screenshot

    deadline = time.monotonic() + 60
    while True:  # the dashboard starts with the run
        try:
            if httpx.get(url + "api/snapshot", timeout=2).status_code == 200:
                break
        except httpx.HTTPError:
            pass
        assert time.monotonic() < deadline, f"the live page {url} did not come up"
        time.sleep(0.5)
    if chromium_path() is None:
        warnings.warn(f"live page not checked in a browser: {NO_CHROMIUM}", stacklevel=2)
        during()
        return None
    with browser_page() as page:
        page.goto(url)
        page.wait_for_function("Number(document.getElementById('weights').textContent) > 1", timeout=90_000)
        first = (_number(page, "#weights"), _number(page, "#received"))
        page.wait_for_function(f"Number(document.getElementById('weights').textContent) > {first[0]} && "
                               f"Number(document.getElementById('received').textContent) > {first[1]}", timeout=60_000)
        page.wait_for_function("document.querySelectorAll('#senders tbody tr').length >= 3", timeout=30_000)
        page.wait_for_function("document.querySelectorAll('#heldout tbody tr').length >= 1", timeout=60_000)
        assert "end of pre-training" in page.locator("#heldout tbody").inner_text()
        header = page.locator("#run").inner_text()  # what runs, and how long is left
        assert "diagonal-fold" in header and "algorithm 1" in header and "s left" in header, header
        assert "simple" in header and "pybullet" in header, header
        assert "end of pre-training" in page.locator("#verdict").inner_text()  # the answer to "is it learning?"
        second = (_number(page, "#weights"), _number(page, "#received"))
        screenshot(page, tmp_path, "ui-live.png")
        during()
        # the run ends: the page's last snapshot says how each process ended, then it says it has ended
        page.wait_for_function("!document.getElementById('ended').hidden", timeout=240_000)
        assert "s left" not in page.locator("#run").inner_text() and "ended" in page.locator("#run").inner_text()
        states = page.locator("#processes tbody").inner_text()
        assert "running" not in states and "lost" not in states and "finished (exit 0)" in states, states
        screenshot(page, tmp_path, "ui-live-ended.png")
        assert not page.js_errors, page.js_errors
    return first, second


def _foxglove_transition(url: str, timeout: float = 60.0) -> dict:
    """Subscribe, as a Foxglove client does, to an actor's transition channel of the live bridge;
    return the first message, checked against the schema the server advertised for it."""
    import struct

    import jsonschema
    from websockets.sync.client import connect
    from websockets.typing import Subprotocol

    with connect(url, subprotocols=[Subprotocol("foxglove.sdk.v1")], open_timeout=10) as ws:
        deadline = time.monotonic() + timeout
        channel = None
        while channel is None:
            msg = ws.recv(timeout=max(0.1, deadline - time.monotonic()))
            if isinstance(msg, str) and json.loads(msg)["op"] == "advertise":
                channel = next((c for c in json.loads(msg)["channels"] if "/transitions/actor/" in c["topic"]), None)
        assert channel["encoding"] == "json" and channel["schemaName"] == "hgcr.transition"
        ws.send(json.dumps({"op": "subscribe", "subscriptions": [{"id": 7, "channelId": channel["id"]}]}))
        while True:
            msg = ws.recv(timeout=max(0.1, deadline - time.monotonic()))
            if isinstance(msg, bytes) and msg[0] == 1:
                sub_id, _log_time = struct.unpack_from("<IQ", msg, 1)
                assert sub_id == 7
                body = json.loads(msg[13:])
                jsonschema.validate(body, json.loads(channel["schema"]))
                return body


def _start_learner(child_env, run, *extra):
    return subprocess.Popen([PYTHON, "-m", "services.learner", "--run", run, "--depth", "2", "--json", *extra],
                            cwd=REPO, env=child_env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _stop(*procs) -> list[tuple[str, str]]:
    """SIGTERM to every process, then each one's (stdout, stderr) as `_finish` gives them."""
    for proc in procs:
        proc.send_signal(signal.SIGTERM)
    return [_finish(proc) for proc in procs]


def _finish(proc, timeout=120):
    """communicate(), killing the process if it does not end in time (no stray learners)."""
    try:
        return proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.communicate()
        raise


def _wait_for(session, run, worker, timeout=60):
    watcher = PresenceWatcher(session, run)
    try:
        assert watcher.wait_for(lambda alive: worker in alive, timeout), f"{worker} did not come up"
    finally:
        watcher.close()


def test_learner_counts_bad_payloads_and_keeps_every_good_one(session, child_env):
    run = "bad"
    proc = _start_learner(child_env, run, "--min-demos", "4")
    latest, sub = _metrics(session, run)
    try:
        _wait_for(session, run, "learner/learner-0")
        key = keys.transitions(run, "demo", "w0")
        good = ReliableSender(session, key)
        good_tr = demo_transition(0)
        wrong_version = msgpack.unpackb(encode(good_tr))
        wrong_version["v"] = 99
        nan_reward = msgpack.unpackb(encode(good_tr))
        nan_reward["reward"] = float("nan")
        wrong_shape = msgpack.unpackb(encode(good_tr))
        wrong_shape["state"]["shape"] = [5]
        bad = [b"\x00\xffgarbage", msgpack.packb(wrong_version), msgpack.packb(nan_reward),
               msgpack.packb(wrong_shape), b""]
        for i in range(10):
            good.put(demo_transition(i))
            good.flush()
            session.put(key, bad[i % len(bad)])
            session.put(keys.episodes(run, "demo", "w0"), b"not an episode")
        good.close()
        until(lambda: _learner(latest).get("received") == 10 and _learner(latest).get("decode_errors") == 20, 60,
              f"the learner's count of 10 transitions and 20 bad messages (now {_learner(latest)})")
        assert proc.poll() is None  # still running
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=60)
        assert proc.returncode == 0, err[-2000:]
        result = last_json(out)
        assert result["received_per_sender"] == {key: 10}
        assert result["decode_errors"] == 20 and result["missing"] == 0
        assert "bad message" in err and "`reward`" in err
    finally:
        if proc.poll() is None:
            proc.kill()


def test_learner_takes_batches_and_reports_a_gap_a_duplicate_and_a_malformed_one(session, child_env):
    """Batched transitions into a real learner: a resent batch counts as duplicates, a skipped range as
    missing, a batch with a malformed array as one decode error; every other row is ingested."""
    from common.bus.messages import TransitionBatch

    run = "batches"
    proc = _start_learner(child_env, run, "--min-demos", "4")
    latest, sub = _metrics(session, run)
    try:
        _wait_for(session, run, "learner/learner-0")
        key = keys.transitions(run, "demo", "w0")

        def batch(first: int, n: int, t: int) -> TransitionBatch:
            b = TransitionBatch.of([demo_transition(i) for i in range(first, first + n)])
            b.seq, b.t = first, t
            return b

        now = time.time_ns()
        b1 = encode(batch(0, 10, now))
        bad = msgpack.unpackb(encode(batch(30, 4, now + 3)))
        bad["state"]["shape"] = [4, 12]
        for payload in (b1, b1, encode(batch(15, 5, now + 1)), msgpack.packb(bad), encode(batch(20, 10, now + 2))):
            session.put(key, payload)
            time.sleep(0.05)
        until(lambda: _learner(latest).get("received") == 25 and _learner(latest).get("decode_errors") == 1, 60,
              f"the learner's count of 25 rows and 1 malformed batch (now {_learner(latest)})")
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=60)
        assert proc.returncode == 0, err[-2000:]
        result = last_json(out)
        assert result["received_per_sender"] == {key: 25}
        assert result["duplicates"] == 10 and result["missing"] == 5 and result["decode_errors"] == 1
        assert "5 transition(s) missing before seq 15" in err and "`$.state`" in err
    finally:
        if proc.poll() is None:
            proc.kill()


def test_learner_refuses_the_transitions_of_a_worker_on_another_engine(session, child_env, tmp_path):
    """Workers announce the engine they simulate; a learner trains on one. A worker on another cloth,
    announced before the learner started (found by query) or after (by subscription), has its
    transitions refused and named in the log, while a worker on the learner's engine goes on."""
    from common.bus.lifecycle import ConfigAnnouncement

    run = "engines"
    early = ConfigAnnouncement(session, run, "demo", "w-early", {"engine": "mujoco"})
    proc = _start_learner(child_env, run, "--min-demos", "4")
    latest, sub = _metrics(session, run)
    try:
        _wait_for(session, run, "learner/learner-0")
        late = ConfigAnnouncement(session, run, "demo", "w-late", {"engine": "mujoco"})
        same = ConfigAnnouncement(session, run, "demo", "w-same", {"engine": "pybullet"})
        until(lambda: _learner(latest).get("foreign_workers") == 2, 60,
              f"the learner to know both workers on another engine (now {_learner(latest)})")
        for worker in ("w-early", "w-late", "w-same"):
            sender = ReliableSender(session, keys.transitions(run, "demo", worker))
            for i in range(4):
                sender.put(demo_transition(i))
            sender.flush()
            sender.close()
        until(lambda: _learner(latest).get("received") == 4 and _learner(latest).get("rejected") == 8, 60,
              f"the learner's count of 4 taken and 8 refused (now {_learner(latest)})")
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=60)
        assert proc.returncode == 0, err[-2000:]
        result = last_json(out)
        assert result["received_per_sender"] == {keys.transitions(run, "demo", "w-same"): 4}
        assert result["foreign_engine"] == 8 and result["rejected"] == 8
        assert "demo/w-early simulates the mujoco cloth" in err and "demo/w-late simulates the mujoco cloth" in err
        for a in (early, late, same):
            a.close()
    finally:
        if proc.poll() is None:
            proc.kill()
    # a dataset names its engine: preloading one of another engine is refused at start
    from services.learner.loop import Learner
    from services.learner.settings import LearnerSettings

    dataset = REPO / "tests/data/mujoco-nmpc-flatten.mcap"
    with pytest.raises(ValueError, match="recorded on the mujoco cloth .* HGCR_ENGINE=mujoco"):
        Learner(LearnerSettings(task="flatten", depth=2)).preload([dataset])
    assert Learner(LearnerSettings(task="flatten", depth=2, engine="mujoco")).preload([dataset]) > 0
    # a recorder's log keeps each worker's announcement as metadata: caught-up transitions are checked too
    from common.mcaplog.writer import LogWriter

    log_dir = tmp_path / "logs"
    log_dir.mkdir()
    with LogWriter(log_dir / "engines-0000.mcap", metadata={"run": {"run": run}}) as w:
        for worker, engine in (("w-gone", "mujoco"), ("w-same", "pybullet")):
            w.add_metadata(f"config/demo/{worker}", {"engine": json.dumps(engine)})
            for i in range(4):
                tr = demo_transition(i)
                tr.seq = i
                w.write(keys.transitions(run, "demo", worker), encode(tr))
    learner = Learner(LearnerSettings(task="diagonal-fold", depth=2, run=run))
    assert learner.catch_up([log_dir]) == 4 and learner.foreign == 4
    assert dict(learner.received) == {keys.transitions(run, "demo", "w-same"): 4}


def test_the_evaluator_scores_the_end_of_pretraining_on_the_held_out_starts(session, child_env, tmp_path):
    """The live held-out figure: once the learner's pre-training has ended, the evaluator acts with
    those weights from the held-out starts and publishes what `hgcr eval` of the learner's
    pretrained.pt gives on the same starts; none of its episodes reaches the learner's buffers. The
    validator beside it (the same service on the validation starts) keeps the weights it scored, and
    `hgcr eval` of the kept file gives its figure again."""
    from common.bus.messages import Evaluation, decode
    from common.mcaplog.dataset import DatasetWriter

    demos = tmp_path / "demos.mcap"
    with DatasetWriter(demos, run="offline", source="demo", worker="w0") as w:
        for i in range(8):
            w.add(demo_transition(i))
    ckpt = tmp_path / "ckpt"
    got: list[Evaluation] = []
    sub = session.declare_subscriber(keys.evaluations_all("heldout"),
                                     lambda sample: got.append(decode(sample.payload.to_bytes(), Evaluation)))
    learner = _start_learner(child_env, "heldout", "--preload", str(demos), "--checkpoint-dir", str(ckpt),
                             "--min-demos", "4", "--min-size", "4", "--pretrain-updates", "30", "--publish-every", "7")
    evaluators = [subprocess.Popen([PYTHON, "-m", "services.evaluator", "--run", "heldout", "--episodes", "2",
                                    "--every", "600", "--poll", "0.5", *extra, "--json"], cwd=REPO, env=child_env,
                                   stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
                  for extra in ((), ("--worker", "validator-0", "--split", "validation",
                                     "--keep", str(ckpt / "validated.pt")))]
    try:
        until(lambda: {e.split for e in got} == {"heldout", "validation"}, 180,
              "the held-out and the validation evaluations of the end of pre-training")
    finally:
        (e_out, e_err), (v_out, v_err), (l_out, l_err) = _stop(*evaluators, learner)
        sub.undeclare()
    assert [p.returncode for p in (*evaluators, learner)] == [0, 0, 0], e_err[-2000:] + v_err[-2000:] + l_err[-2000:]
    ev = next(e for e in got if e.split == "heldout")
    assert ev.label == "pretrained" and ev.updates == 30 and ev.seed == 3_000_000
    assert ev.episodes == 2 and 0 <= ev.success_rate <= 1
    assert last_json(e_out)["evaluations"][0]["mean"] == ev.mean
    assert last_json(l_out)["received"] == 8  # the preload alone: evaluation episodes are not training data
    offline = json.loads(hgcr("eval", str(ckpt / "pretrained.pt"), "--split", "heldout", "--episodes", "2",
                              "--json").stdout.splitlines()[-1])
    assert offline["mean"] == pytest.approx(ev.mean, abs=1e-3) and offline["success_rate"] == ev.success_rate
    val = next(e for e in got if e.split == "validation")
    assert val.label == "pretrained" and val.seed == 2_000_000
    v = last_json(v_out)
    assert v["split"] == "validation" and v["kept_version"] == val.policy_version
    chosen = json.loads((ckpt / "validated.json").read_text())
    assert chosen["policy_version"] == val.policy_version and chosen["mean"] == val.mean
    kept = json.loads(hgcr("eval", str(ckpt / "validated.pt"), "--split", "validation", "--episodes", "2",
                           "--json").stdout.splitlines()[-1])
    assert kept["mean"] == pytest.approx(val.mean, abs=1e-3) and kept["mode"] == "simple"
    # after a run (`hgcr up --validate`): the kept policy on the held-out starts beside the final one
    from services.commands.evaluate import compare_heldout

    found = compare_heldout(ckpt / "pretrained.pt", ckpt / "learner.pt", tmp_path / "run", 2,
                            validated=ckpt / "validated.pt")
    assert found["validated"]["version"] == val.policy_version and found["validated"]["chosen_by"]["split"] == "validation"
    assert found["validated"]["mean"] == pytest.approx(ev.mean, abs=1e-3)  # the same weights, the same starts
    assert found["validated_gain"]["mean"] == pytest.approx(found["validated"]["mean"] - found["pretrained"]["mean"], abs=2e-3)
    assert (tmp_path / "run" / "heldout-validated" / "eval.json").is_file()


def test_the_nmpc_worker_teaches_from_the_learners_policy_and_the_learner_takes_its_steps(session, child_env, tmp_path):
    """`hgcr nmpc-demo --teach`: with the learner's weights the policy acts first, the NMPC finishes,
    and what reaches the learner on the demo key is the NMPC's part (step ≥ 1) of kept episodes."""
    from common.bus.messages import TransitionData, transition_rows
    from common.mcaplog.dataset import DatasetWriter

    demos = tmp_path / "demos.mcap"
    with DatasetWriter(demos, run="offline", source="demo", worker="w0") as w:
        for i in range(8):
            w.add(demo_transition(i))
    rows: list[Transition] = []
    sub = session.declare_subscriber(keys.transitions("teach", "demo", "teacher-0"), lambda sample: rows.extend(
        transition_rows(decode(sample.payload.to_bytes(), TransitionData))))
    latest, metrics = _metrics(session, "teach")
    learner = _start_learner(child_env, "teach", "--preload", str(demos), "--min-demos", "4", "--min-size", "4",
                             "--pretrain-updates", "10", "--publish-every", "5")
    worker = subprocess.Popen([PYTHON, "-m", "services.nmpc_demo", "--run", "teach", "--task", "diagonal-fold",
                               "--teach", "--episodes", "0", "--worker", "teacher-0", "--json"], cwd=REPO,
                              env=child_env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    w_out = w_err = l_out = l_err = ""
    try:
        until(lambda: rows, 300, "the NMPC's steps of a taught episode on the demo key")
        (w_out, w_err), = _stop(worker)  # the worker first: what it sent is then all there is to take
        counts = last_json(w_out)
        # the learner has taken them (its count holds the 8 preloaded demonstrations too)
        until(lambda: _learner(latest).get("received", 0) >= 8 + counts["transitions"], 60,
              f"the learner's count of 8 + {counts['transitions']} transitions (now {_learner(latest)})")
    finally:
        (l_out, l_err), = _stop(learner)
        if worker.poll() is None:
            _stop(worker)
        sub.undeclare()
        metrics.undeclare()
    assert worker.returncode == 0 and learner.returncode == 0, w_err[-2000:] + l_err[-2000:]
    assert counts["taught"] >= 1 and counts["kept"] >= 1 and counts["episodes"] == counts["taught"]
    assert all(r.step >= 1 and r.policy_version == -1 for r in rows)  # never the policy's own first action
    assert "teaches from weights version" in w_err
    received = last_json(l_out)["received_per_sender"]
    assert received[keys.transitions("teach", "demo", "teacher-0")] == counts["transitions"]


def test_learner_resumes_from_its_checkpoint(session, child_env, tmp_path):
    from common.mcaplog.dataset import DatasetWriter

    demos = tmp_path / "demos.mcap"
    with DatasetWriter(demos, run="offline", source="demo", worker="w0") as w:
        for i in range(8):
            w.add(demo_transition(i))
    ckpt = tmp_path / "ckpt"
    args = ("--preload", str(demos), "--checkpoint-dir", str(ckpt), "--min-demos", "4", "--min-size", "4",
            "--publish-every", "10")
    first = _start_learner(child_env, "resume", *args, "--max-updates", "30")
    out, err = _finish(first)
    assert first.returncode == 0, err[-2000:]
    a = last_json(out)
    assert a["updates"] == 30 and a["demos"] == 8 and (ckpt / "learner.pt").is_file()
    second = _start_learner(child_env, "resume", *args, "--max-updates", "50")
    out, err = _finish(second)
    assert second.returncode == 0, err[-2000:]
    b = last_json(out)
    assert "resumed from" in err and "preload skipped" in err
    assert b["updates"] == 50 and b["weights_version"] > a["weights_version"]
    assert b["demos"] == a["demos"] and b["buffer"] == a["buffer"]  # restored, not loaded twice


def test_recorder_killed_with_sigkill_leaves_a_readable_log_that_recover_completes(session, child_env, tmp_path):
    run = "rec"
    proc = subprocess.Popen([PYTHON, "-m", "services.recorder", "--run", run, "--out", str(tmp_path)], cwd=REPO,
                            env=child_env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    latest, sub = _metrics(session, run)
    try:
        _wait_for(session, run, "recorder/recorder-0")
        sender = ReliableSender(session, keys.transitions(run, "actor", "a0"))
        for i in range(4000):  # flatten-sized transitions: several 256 KiB chunks
            tr = demo_transition(i)
            sender.put(tr)
        sender.close()
        _recorded(latest, keys.transitions(run, "actor", "a0"), 4000)  # all in the writer, not all on disk
    finally:
        sub.undeclare()
        proc.kill()  # SIGKILL: no footer, no summary
        proc.wait(30)
    (path,) = tmp_path.glob("rec-*.mcap")
    reader = LogReader(path)
    seqs = [m for m in reader]
    assert len(seqs) > 1000 and not reader.complete
    fixed = tmp_path / "fixed.mcap"
    out = hgcr("log", "recover", str(path), str(fixed), "--json")
    assert out.returncode == 0, out.stderr
    assert last_json(out.stdout)["messages"] == len(seqs)
    info = last_json(hgcr("log", "info", str(fixed), "--json").stdout)
    assert info["complete"] and info["messages"] == len(seqs)
    v = last_json(hgcr("log", "verify", str(fixed), "--json").stdout)
    assert v["gaps"] == 0 and v["reliable"][keys.transitions(run, "actor", "a0")]["first_seq"] == 0


def test_the_learner_refuses_a_transition_whose_content_it_already_holds(tmp_path):
    """A restarted demonstration worker replays its seeds: the same transitions again, with a new seq
    and time. The learner counts them as replayed and keeps D_demo as it was, in a batch and alone,
    and across its own checkpoint; the same states under another episode id are new data."""
    from common.bus.messages import TransitionBatch
    from services.learner.loop import Learner
    from services.learner.settings import LearnerSettings

    key = keys.transitions("replay", "demo", "w0")

    def batch(first: int, t: int, episode: str = "w0-0") -> TransitionBatch:
        b = TransitionBatch.of([demo_transition(i) for i in range(4)])
        b.episode = [episode] * 4
        b.seq, b.t = first, t
        return b

    learner = Learner(LearnerSettings(task="diagonal-fold", depth=2, run="replay"))
    learner.ingest(key, batch(0, 1))
    assert learner.buffer.demo_count > 0 and learner.received[key] == 4
    held = learner.buffer.demo_count
    learner.ingest(key, batch(0, 2))  # the worker restarted: seq from 0 again, a later t, the same content
    one = demo_transition(2)
    one.episode, one.seq, one.t = "w0-0", 4, 3
    learner.ingest(key, one)  # alone, on the single-transition path
    assert learner.replayed == 5 and learner.received[key] == 4 and learner.buffer.demo_count == held
    learner.checkpoint(tmp_path / "learner.pt")
    again = Learner(LearnerSettings(task="diagonal-fold", depth=2, run="replay"))
    again.restore(tmp_path / "learner.pt")
    again.ingest(key, batch(0, 4))
    assert again.replayed == 4 and again.buffer.demo_count == held
    again.ingest(key, batch(4, 5, episode="w0-1"))  # another episode: new data
    assert again.received[key] == 8 and again.buffer.demo_count > held


def test_the_learner_takes_a_late_transition_that_fills_a_gap(tmp_path):
    """A restarted recorder's or learner's history query is answered after live samples: a batch comes
    after the next one. The learner ingests it (it is not a duplicate), the gap it left closes, and so it
    does after the learner's own checkpoint; the same rows again are duplicates."""
    from common.bus.messages import TransitionBatch
    from services.learner.loop import Learner
    from services.learner.settings import LearnerSettings

    key = keys.transitions("late", "demo", "w0")

    def batch(first: int, t: int) -> TransitionBatch:
        b = TransitionBatch.of([demo_transition(i) for i in range(first, first + 4)])
        b.seq, b.t = first, t
        return b

    learner = Learner(LearnerSettings(task="diagonal-fold", depth=2, run="late"))
    learner.ingest(key, batch(0, 1))
    learner.ingest(key, batch(8, 3))
    assert learner.seq.missing == 4 and learner.received[key] == 8
    learner.checkpoint(tmp_path / "learner.pt")
    again = Learner(LearnerSettings(task="diagonal-fold", depth=2, run="late"))
    again.restore(tmp_path / "learner.pt")
    for one in (again, learner):
        one.ingest(key, batch(4, 2))  # late
        assert one.received[key] == 12 and one.seq.missing == 0 and one.duplicates == 0
        one.ingest(key, batch(4, 2))
        assert one.received[key] == 12 and one.duplicates == 4 and one.replayed == 0


def test_a_recorder_killed_mid_run_comes_back_and_the_log_misses_nothing(session, child_env, tmp_path):
    """SIGKILL the recorder while a sender streams to a learner-like subscriber (so the key stays
    matched and nothing waits for the recorder): restarted while the sender goes on sending, it
    repairs the file it was cut off in, gets what it missed from the sender's cache (the live messages
    that come in before the cache's reply wait for it), skips what its first file holds, and the
    folder's logs hold every transition once (`hgcr log verify`: lossless)."""
    run, key = "reckill", keys.transitions("reckill", "actor", "a0")
    live = session.declare_subscriber(key, lambda sample: None)  # the learner's part: the key stays matched
    cmd = [PYTHON, "-m", "services.recorder", "--run", run, "--out", str(tmp_path), "--json", "--flush-every", "0.5"]

    def start():
        proc = subprocess.Popen(cmd, cwd=REPO, env=child_env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        _wait_for(session, run, "recorder/recorder-0")
        return proc

    sender = ReliableSender(session, key)
    proc = start()
    try:
        for i in range(500):
            sender.put(demo_transition(i))
        assert sender.flush()
        until(lambda: any(m.key == key for m in LogReader(next(tmp_path.glob("reckill-*.mcap")))), 30,
              "the recorder's first flush")
        for i in range(500, 600):
            sender.put(demo_transition(i))
        assert sender.flush()
        proc.kill()  # mid-chunk: what it had not flushed is cut off
        proc.wait(30)
        for i in range(600, 900):  # nobody records these
            sender.put(demo_transition(i))
        assert sender.flush()

        def stream() -> None:  # and the sender goes on while the recorder comes back, as an actor does:
            for i in range(900, 1200):  # one message at a time, each handed to Zenoh before the next
                sender.put(demo_transition(i))
                assert sender.flush(10)

        streaming = threading.Thread(target=stream)
        streaming.start()
        proc = start()
        streaming.join()
        sender.close()
        until(lambda: sum(1 for m in LogReader(max(tmp_path.glob("reckill-*.mcap"))) if m.key == key) >= 1, 30,
              "the restarted recorder's first flush")
    finally:
        proc.send_signal(signal.SIGTERM)
        out, err = _finish(proc, 60)
        live.undeclare()
    assert proc.returncode == 0, err[-2000:]
    got = last_json(out)
    assert len(got["repaired"]) == 1 and got["adopted"] > 0, got
    files = sorted(tmp_path.glob("reckill-*.mcap"))
    assert len(files) == 2
    v = last_json(hgcr("log", "verify", *map(str, files), "--json").stdout)
    assert v["ok"] and not v["truncated"], v["verdict"]  # the cut-off file was repaired
    assert v["reliable"][key]["count"] == 1200 and v["reliable"][key]["duplicates"] == 0, v["reliable"]
    assert v["reliable"][key]["first_seq"] == 0 and v["reliable"][key]["last_seq"] == 1199


def test_the_recorder_asks_the_senders_caches_for_a_message_it_did_not_get(session, tmp_path):
    """A sample Zenoh never hands the recorder (zenoh.ext's AdvancedSubscriber can drop one it held back
    when a newer one comes first) leaves a ``seq`` gap: the recorder asks the sender's cache for it and
    the log ends whole; a gap the cache no longer holds is named, not papered over."""
    from services.recorder.loop import Recorder
    from services.recorder.settings import RecorderSettings

    run = "gapfill"
    whole, short = keys.episodes(run, "actor", "a0"), keys.episodes(run, "actor", "a1")
    recorder = Recorder(RecorderSettings(run=run, out=tmp_path))
    recorder.GRACE_S = recorder.ASK_EVERY_S = 0.0

    def lossy(sample) -> None:  # Zenoh's delivery without seq 5 of each key
        if decode(sample.payload.to_bytes(), Episode).seq != 5:
            recorder.on_sample(sample)

    sub = session.declare_subscriber(keys.run_all(run), lossy)
    senders = {whole: ReliableSender(session, whole), short: ReliableSender(session, short, cache=4)}
    for sender in senders.values():
        for i in range(20):
            sender.put(Episode(task="axis-fold", mode="simple", episode=f"e{i}", steps=1, ret=0.0, success=False,
                               e_t=0.0, f_t=0.0, policy_version=0))
        assert sender.flush()
    until(lambda: recorder.arrived[whole] == 19 and recorder.arrived[short] == 19, 10, "19 of 20 of each key")
    assert recorder.open_gaps(whole) == [(5, 5)] and recorder.open_gaps(short) == [(5, 5)]

    def repaired() -> bool:
        recorder.repair(session, time.monotonic())
        return not recorder.gaps

    until(repaired, 20, "the gaps filled or given up")
    sub.undeclare()
    for sender in senders.values():
        sender.close()
    recorder.close()
    assert recorder.open_gaps(whole) == [] and recorder.arrived[whole] == 20  # from the cache
    assert recorder.unrepaired == {short: [(5, 5)]}  # its cache of 4 no longer held it
    assert recorder.asked == 1 + Recorder.TRIES
    seqs = sorted(decode(m.payload, Episode).seq for m in LogReader(recorder.files[0]) if m.key == whole)
    assert seqs == list(range(20))
    v = last_json(hgcr("log", "verify", str(recorder.files[0]), "--json").stdout)
    assert not v["ok"] and v["reliable"][short]["missing"] == 1 and v["reliable"][whole]["missing"] == 0, v
    again = Recorder(RecorderSettings(run=run, out=tmp_path))  # restarted: what its earlier file misses is asked for too
    again.close()
    assert set(again.gaps) == {short} and again.open_gaps(short) == [(5, 5)]


def test_a_restarted_recorder_never_overwrites_its_earlier_logs(session, child_env, tmp_path):
    """Same run, same folder, restarted at once (same second, as compose's `restart` would): each start
    gets new files, the earlier ones stay byte for byte, and every file names the run's settings."""
    import hashlib

    from common.bus.lifecycle import ConfigAnnouncement

    run = "again"
    config = ConfigAnnouncement(session, run, "learner", "l0", {"lambda_bc": 10.0, "seed": 3})
    sender = ReliableSender(session, keys.transitions(run, "actor", "a0"))
    latest, sub = _metrics(session, run)
    files: dict[Path, str] = {}
    for start in range(3):
        proc = subprocess.Popen([PYTHON, "-m", "services.recorder", "--run", run, "--out", str(tmp_path), "--json"],
                                cwd=REPO, env=child_env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        try:
            _wait_for(session, run, "recorder/recorder-0")
            for i in range(50):
                sender.put(demo_transition(100 * start + i))
            _recorded(latest, keys.transitions(run, "actor", "a0"), 50)  # this start's recorder has them
        finally:
            latest.clear()  # (the next start's recorder counts from 0)
            proc.send_signal(signal.SIGTERM)
            out, err = _finish(proc, 60)
        assert proc.returncode == 0, err[-2000:]
        (new,) = [Path(f) for f in last_json(out)["files"]]
        assert new not in files
        for old, digest in files.items():  # the earlier logs are untouched
            assert hashlib.sha256(old.read_bytes()).hexdigest() == digest
        files[new] = hashlib.sha256(new.read_bytes()).hexdigest()
    sender.close()
    config.close()
    sub.undeclare()
    assert sorted(files) == sorted(tmp_path.glob("again-*.mcap"))
    for path in files:
        reader = LogReader(path)
        assert sum(1 for _ in reader) >= 50 and reader.complete
        assert json.loads(reader.metadata["config/learner/l0"]["lambda_bc"]) == 10.0
        assert json.loads(reader.metadata["config/learner/l0"]["seed"]) == 3


def test_the_recorder_logs_a_resend_once_and_a_restarted_senders_new_stream_again(session, child_env, tmp_path):
    """After a cut link a sender sends its unacknowledged transitions again; the log keeps each once.
    A sender that restarts counts from 0 again with newer times: that is new data, and is kept."""
    from common.bus.messages import TransitionBatch

    run, key = "resend", keys.transitions("resend", "actor", "a0")

    def batch(first: int, n: int, t: int) -> bytes:
        b = TransitionBatch.of([demo_transition(first + i) for i in range(n)])
        b.seq, b.t = first, t
        return encode(b)

    proc = subprocess.Popen([PYTHON, "-m", "services.recorder", "--run", run, "--out", str(tmp_path), "--json"],
                            cwd=REPO, env=child_env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    latest, sub = _metrics(session, run)
    try:
        _wait_for(session, run, "recorder/recorder-0")
        t0 = time.time_ns()
        for payload in (batch(0, 5, t0), batch(5, 5, t0 + 1),  # seq 0–9
                        batch(5, 5, t0 + 1),  # 5–9 again: a resend
                        batch(0, 4, t0 + 2)):  # the sender restarted: 0–3 anew
            session.put(key, payload)  # (one session, one key: the router keeps their order)
        _recorded(latest, key, 14)  # 0–9 and the restarted 0–3; the resend is not written again
    finally:
        sub.undeclare()
        proc.send_signal(signal.SIGTERM)
        out, err = _finish(proc, 60)
    assert proc.returncode == 0, err[-2000:]
    got = last_json(out)
    assert got["per_key"][key] == 14 and got["duplicates"] == 5, got
    (path,) = got["files"]
    assert sum(1 for m in LogReader(Path(path)) if m.key == key) == 3


def _recorded(latest: dict, key: str, n: int, timeout: float = 60) -> None:
    """Wait until the running recorder's metrics count ``n`` transitions written on ``key`` (a stopped
    one's last metrics, ``finished`` 1, do not count)."""
    def done() -> bool:
        values = latest.get("recorder/recorder-0", {})
        return not values.get("finished", 0) and values.get(f"count:{key}", 0) >= n

    until(done, timeout, f"the recorder to count {n} transitions on {key}", every=0.05)


def _learner(latest: dict) -> dict:
    return latest.get("learner/learner-0", {})


def _metrics(session, run):
    from common.bus.messages import Metrics, decode

    latest = {}

    def on_sample(sample):
        try:
            m = decode(sample.payload.to_bytes(), Metrics)
        except Exception:
            return
        latest[f"{m.service}/{m.worker}"] = m.values

    return latest, session.declare_subscriber(keys.metrics_all(run), on_sample)


@pytest.mark.slow
def test_actor_killed_mid_episode_then_restarted(session, child_env, tmp_path):
    from common.mcaplog.dataset import DatasetWriter

    run = "crash"
    demos = tmp_path / "demos.mcap"
    with DatasetWriter(demos, run="offline", source="demo", worker="w0") as w:
        for i in range(8):
            w.add(demo_transition(i))
    learner = _start_learner(child_env, run, "--preload", str(demos), "--min-demos", "4", "--min-size", "4")
    latest, sub = _metrics(session, run)

    def actor():
        return subprocess.Popen([PYTHON, "-m", "services.actor", "--run", run, "--worker", "a", "--test-every", "0",
                                 "--json"], cwd=REPO, env=child_env, stdout=subprocess.PIPE,
                                stderr=subprocess.PIPE, text=True)

    other = subprocess.Popen([PYTHON, "-m", "services.actor", "--run", run, "--worker", "b", "--test-every", "0"],
                             cwd=REPO, env=child_env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    first = actor()
    try:
        until(lambda: latest.get("actor/a", {}).get("transitions", 0) >= 3, 120, "actor a's transitions")
        first.kill()  # SIGKILL mid-episode (an episode is 2 actions; it is in the middle of one most of the time)
        first.wait(10)
        before = latest["learner/learner-0"]["updates"]
        until(lambda: latest["learner/learner-0"]["workers"] == 2, 30, "the learner to see actor a leave")
        until(lambda: latest["learner/learner-0"]["updates"] > before, 60, "the learner to keep learning")
        version = latest["learner/learner-0"]["weights_version"]
        latest.pop("actor/a")  # from now on, only the restarted actor's metrics
        second = actor()
        until(lambda: latest.get("actor/a", {}).get("episodes", 0) >= 2, 120, "the restarted actor's episodes")
        assert latest["actor/a"]["policy_version"] >= version  # it fetched the newest weights
        second.send_signal(signal.SIGTERM)
        out, err = second.communicate(timeout=60)
        assert second.returncode == 0, err[-2000:]
    finally:
        for p in (first, other):
            if p.poll() is None:
                p.kill()
        other.wait(10)
        learner.send_signal(signal.SIGTERM)
        out, err = learner.communicate(timeout=60)
        sub.undeclare()
    assert learner.returncode == 0, err[-2000:]
    assert "worker actor/a left" in err and "worker actor/a joined (join #2)" in err
    result = last_json(out)
    assert result["received_per_sender"][keys.transitions(run, "actor", "a")] >= 5


def test_restarted_learner_catches_up_from_the_recorders_log(session, child_env, tmp_path):
    run = "catchup"
    logs, ckpt = tmp_path / "logs", tmp_path / "ckpt"
    recorder = subprocess.Popen([PYTHON, "-m", "services.recorder", "--run", run, "--out", str(logs),
                                 "--flush-every", "0.5"], cwd=REPO, env=child_env, stdout=subprocess.DEVNULL,
                                stderr=subprocess.DEVNULL)
    args = ("--checkpoint-dir", str(ckpt), "--min-demos", "1000", "--catch-up", str(logs), "--catch-up-wait", "1.5")
    key = keys.transitions(run, "demo", "w0")
    try:
        _wait_for(session, run, "recorder/recorder-0")
        first = _start_learner(child_env, run, *args)
        _wait_for(session, run, "learner/learner-0")
        time.sleep(2.0)  # past its catch-up
        sender = ReliableSender(session, key)
        for i in range(20):
            sender.put(demo_transition(i))
        sender.flush()
        time.sleep(1.0)
        first.send_signal(signal.SIGTERM)
        a = last_json(_finish(first)[0])
        assert a["received_per_sender"] == {key: 20}
        for i in range(20, 50):  # while no learner is up
            sender.put(demo_transition(i))
        sender.flush()
        time.sleep(1.5)  # the recorder flushes them
        second = _start_learner(child_env, run, *args)
        _wait_for(session, run, "learner/learner-0")
        time.sleep(2.5)
        for i in range(50, 60):  # live again
            sender.put(demo_transition(i))
        sender.close()
        time.sleep(1.0)
        second.send_signal(signal.SIGTERM)
        out, err = _finish(second)
        b = last_json(out)
        assert "caught up 30 transitions" in err
        assert b["received_per_sender"] == {key: 60} and b["missing"] == 0 and b["duplicates"] >= 20
        assert b["demos"] == 60  # the buffers hold every transition exactly once
    finally:
        recorder.send_signal(signal.SIGTERM)
        recorder.wait(30)


def test_actor_skips_bad_weights_and_acts_with_good_ones(session, child_env):
    from common.algo.hgcr import HGCRDDPG, HGCRConfig
    from common.bus.messages import Weights
    from common.bus.pubsub import Inbox
    from common.tasks import task_spec

    run = "badweights"
    agent = HGCRDDPG(1, 13, 4, task_spec("diagonal-fold").action_scale(), HGCRConfig(depth=2))
    agent.selector.add(np.zeros(13), 0)
    agent.fit_grasp()
    w = agent.policy_weights()
    good = Weights(version=3, task="diagonal-fold", **w)
    misshapen = Weights(version=9, task="diagonal-fold",
                        **(w | {"actor": {k: v[..., :1] if v.ndim else v for k, v in w["actor"].items()}}))
    transitions = Inbox(session, keys.transitions_all(run), kind=Transition)
    episodes = Inbox(session, keys.episodes_all(run))  # a receiver for every key the actor sends on
    proc = subprocess.Popen([PYTHON, "-m", "services.actor", "--run", run, "--worker", "a", "--episodes", "4",
                             "--test-every", "0", "--await-workers", "[]", "--json"], cwd=REPO, env=child_env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        _wait_for(session, run, "actor/a")
        time.sleep(1.0)
        for payload in (b"junk", msgpack.packb({"v": 1, "kind": "weights"}), encode(good)):
            session.put(keys.weights(run), payload)
            time.sleep(0.3)
        time.sleep(1.0)
        session.put(keys.weights(run), encode(misshapen))  # arrives mid-run: rejected, v3 kept
        out, err = _finish(proc, 180)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err[-2000:]
    result = last_json(out)
    assert result["episodes"] == 4 and result["policy_version"] == 3
    assert result["weights_decode_errors"] == 2 and result["weights_rejected"] == 1
    assert "rejected" in err and {m.policy_version for _, m in transitions.drain()} == {3}
    transitions.close()
    episodes.close()


def test_actor_without_a_learner_says_so_and_exits(child_env):
    out = subprocess.run([PYTHON, "-m", "services.actor", "--run", "nolearner", "--weights-timeout", "2"], cwd=REPO,
                         env=child_env, capture_output=True, text=True, timeout=120)
    assert out.returncode == 1
    assert "no weights on hgcr/nolearner/weights after 2 s" in out.stderr and "learner" in out.stderr


def _pid_of(worker: str, run: str) -> int | None:
    """The pid of the service process running as HGCR_WORKER=``worker`` in ``run`` (from /proc)."""
    for proc in Path("/proc").iterdir():
        if not proc.name.isdigit():
            continue
        try:
            env = (proc / "environ").read_bytes().split(b"\0")
        except OSError:
            continue
        if f"HGCR_WORKER={worker}".encode() in env and f"HGCR_RUN={run}".encode() in env:
            return int(proc.name)
    return None


def test_up_restarts_a_killed_actor_learner_and_recorder_and_loses_nothing(tmp_path):
    """compose's `restart: on-failure`, honoured by `hgcr up`: an actor, the learner and the recorder
    killed with SIGKILL mid-run come back; the learner resumes from its checkpoint (its updates go on
    from where the checkpoint had them), the recorder repairs its cut-off file and gets what it missed
    from the senders' caches, the restarted actor plays new episodes, and the run ends as a run does:
    every process exiting 0, the learner holding exactly what the log holds, the log without a gap."""
    run = f"supervised{os.getpid()}"  # (its processes are found by run name: one of its own)
    cmd = [PYTHON, "-m", "services.cli", "up", "--actors", "1", "--demo-workers", "1", "--demos", "oracle",
           "--demo-episodes", "5", "--duration", "150", "--depth", "2", "--width", "16",
           "--listen", free_tcp_endpoint(), "--run", run, "--out", str(tmp_path), "--heldout-episodes", "0",
           "--env", "learner:HGCR_CHECKPOINT_EVERY=2", "--env", "learner:HGCR_PRETRAIN_UPDATES=400",
           "--scale", "evaluator=0", "--json"]
    stdout, stderr = tmp_path / "up.out", tmp_path / "up.err"
    with open(stdout, "w") as o, open(stderr, "w") as e:
        proc = subprocess.Popen(cmd, cwd=REPO, stdout=o, stderr=e, text=True)
    try:
        ckpt = tmp_path / "checkpoints" / "learner.pt"
        until(lambda: ckpt.is_file() and _pid_of("actor-0", run), timeout=120, what="the learner's first checkpoint")
        first_actor = _pid_of("actor-0", run)
        os.kill(first_actor, signal.SIGKILL)
        until(lambda: (_pid_of("actor-0", run) or first_actor) != first_actor, timeout=30, what="the actor back")
        learner_log = tmp_path / "process-logs" / "learner-0.log"
        until(lambda: "pre-training done" in learner_log.read_text(), timeout=90, what="the learner's pre-training")
        first_learner, written = _pid_of("learner-0", run), ckpt.stat().st_mtime
        until(lambda: ckpt.stat().st_mtime > written + 2.5, timeout=30, what="a checkpoint with updates")
        os.kill(first_learner, signal.SIGKILL)
        until(lambda: (_pid_of("learner-0", run) or first_learner) != first_learner, timeout=30,
              what="the learner back")
        first_recorder = _pid_of("recorder-0", run)
        os.kill(first_recorder, signal.SIGKILL)
        until(lambda: (_pid_of("recorder-0", run) or first_recorder) != first_recorder, timeout=30,
              what="the recorder back")
        recorder_log = tmp_path / "process-logs" / "recorder-0.log"
        until(lambda: "repaired" in recorder_log.read_text() and learner_log.read_text().count("caught up") >= 2,
              timeout=60, what="the recorder's repair and the learner's catch-up")

        def restarted_actor_recorded() -> bool:  # an episode of the restarted actor in the restarted recorder's log
            files = sorted((tmp_path / "logs").glob("*.mcap"))
            return len(files) == 2 and any(
                decode(m.payload, Episode).episode.startswith("actor-0.r1-")
                for m in LogReader(files[-1], keys.episodes(run, "actor", "actor-0"), live=True))

        until(restarted_actor_recorded, timeout=90, what="an episode of the restarted actor in the new log")
        proc.send_signal(signal.SIGINT)  # everything is back: stop as a user does
        proc.wait(timeout=300)
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            proc.wait(timeout=120)
    out, err = stdout.read_text(), stderr.read_text()
    assert proc.returncode == 0, err[-3000:]
    result = last_json(out)
    assert result["restarts"] == {"actor-0": 1, "learner-0": 1, "recorder-0": 1}, result["restarts"]
    assert set(result["exit_codes"].values()) == {0}, result["exit_codes"]
    learner_log = (tmp_path / "process-logs" / "learner-0.log").read_text()
    assert "resumed from" in learner_log and "caught up" in learner_log
    assert result["updates"] > 0 and result["weights_version"] > 0 and result["missing"] == 0
    # nothing lost: the learner got what the log holds, and the log holds every seq of every stream
    assert result["received"] == result["recorded"] and result["log_verdict"].startswith("lossless"), result
    actor = keys.transitions(run, "actor", "actor-0")
    # (a killed incarnation's count is its last metrics, if it lived to put one: at most what it sent)
    assert set(result.get("sent_at_least", [])) <= {actor} and result["sent"][actor] <= result["received"][actor]
    assert all(n == result["received"][k] for k, n in result["sent"].items() if k != actor)
    # the restarted actor played new episodes (new ids, new starts), not the first one's again
    ids = [decode(m.payload, Episode).episode for f in result["logs"] for m in LogReader(Path(f))
           if m.key == keys.episodes(run, "actor", "actor-0")]
    assert len(ids) == len(set(ids)) and any(i.startswith("actor-0.r1-") for i in ids), ids
