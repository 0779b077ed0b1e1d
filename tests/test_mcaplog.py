"""MCAP logs of bus messages: exact round trips, key filters, metadata, and files cut off by a crash."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest
from mcap.reader import make_reader

from common.bus import keys
from common.bus.messages import Metrics, Transition, decode, encode
from common.mcaplog import LogReader, LogWriter, read_messages, recover


def transition(i: int) -> bytes:
    rng = np.random.default_rng(i)  # incompressible content, so chunks fill up
    return encode(Transition(
        task="flatten", episode=f"e{i // 10}", step=i % 10, state=rng.random(28, np.float32), p_g=i % 8,
        delta=np.zeros(3, np.float32), p_p=np.zeros(3, np.float32), reward=float(i),
        next_state=rng.random(28, np.float32), done=False, policy_version=0, e_t=0.0, f_t=0.5, advanced=False, seq=i))


def write_log(path, n=3000, chunk_size=16 * 1024):
    written = []
    with LogWriter(path, metadata={"run": {"task": "flatten", "seed": "7"}}, chunk_size=chunk_size) as w:
        for i in range(n):
            key = keys.transitions("r", "actor", str(i % 3))
            payload = transition(i)
            w.write(key, payload, log_time_ns=1_000 + i)
            written.append((key, payload))
            if i % 100 == 0:
                m = encode(Metrics(service="actor", worker="0", values={"i": float(i)}))
                w.write(keys.metrics("r", "actor", "0"), m, log_time_ns=1_000 + i)
                written.append((keys.metrics("r", "actor", "0"), m))
    return written


def test_round_trip_is_byte_exact_in_log_order(tmp_path):
    path = tmp_path / "run.mcap"
    written = write_log(path)
    reader = LogReader(path)
    got = [(m.key, m.payload) for m in reader]
    assert got == written
    assert reader.complete and reader.truncation is None
    assert reader.metadata == {"run": {"task": "flatten", "seed": "7"}}


def test_file_is_standard_mcap_with_zstd_chunks_and_a_channel_per_key(tmp_path):
    path = tmp_path / "run.mcap"
    write_log(path, n=300)
    with open(path, "rb") as f:
        r = make_reader(f)
        summary = r.get_summary()
        topics = {c.topic for c in summary.channels.values()}
        assert topics == {keys.transitions("r", "actor", str(i)) for i in range(3)} | {keys.metrics("r", "actor", "0")}
        assert {c.message_encoding for c in summary.channels.values()} == {"msgpack"}
        assert {ci.compression for ci in summary.chunk_indexes} == {"zstd"}
        schema = next(s for s in summary.schemas.values() if s.name == "hgcr.transition")
        assert schema.encoding == "jsonschema" and "next_state" in json.loads(schema.data)["$defs"]["Transition"]["properties"]
        assert sum(1 for _ in r.iter_messages()) == 303


def test_key_expression_filter(tmp_path):
    path = tmp_path / "run.mcap"
    write_log(path, n=300)
    only = list(read_messages(path, keys.transitions("r", "actor", "1")))
    assert len(only) == 100 and {m.key for m in only} == {keys.transitions("r", "actor", "1")}
    assert len(list(read_messages([path, path], "hgcr/r/metrics/**"))) == 6


@pytest.mark.parametrize("cut", [0.35, 0.8, 0.999])
def test_truncated_file_reads_up_to_its_last_complete_chunk_and_recovers(tmp_path, cut):
    whole = tmp_path / "whole.mcap"
    written = write_log(whole)
    size = os.path.getsize(whole)
    broken = tmp_path / "broken.mcap"
    with open(whole, "rb") as f, open(broken, "wb") as g:
        g.write(f.read(int(size * cut)))
    reader = LogReader(broken)
    got = [(m.key, m.payload) for m in reader]
    assert reader.truncation is not None and not reader.complete
    assert got == written[: len(got)]  # a prefix, nothing corrupted
    assert len(got) > 0.9 * cut * len(written) - 300  # lost at most about one chunk (~200 messages)
    fixed = tmp_path / "fixed.mcap"
    report = recover(broken, fixed)
    assert report["truncated"] and report["messages"] == len(got)
    again = LogReader(fixed)
    assert [(m.key, m.payload) for m in again] == got and again.complete
    assert again.metadata.get("run", {}) in ({}, {"task": "flatten", "seed": "7"})
    for m in LogReader(fixed, "hgcr/r/transitions/**"):
        decode(m.payload, Transition)


def test_missing_file_is_a_clear_error(tmp_path):
    with pytest.raises(FileNotFoundError, match="nothing.mcap"):
        LogReader(tmp_path / "nothing.mcap")


def test_a_file_that_is_not_mcap_is_refused_and_an_empty_one_reads_as_empty(tmp_path):
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"this is not mcap at all")
    with pytest.raises(ValueError, match="junk.mcap is not an MCAP log"):
        LogReader(junk)
    empty = tmp_path / "new.mcap"  # (a writer has just created it)
    empty.write_bytes(b"")
    reader = LogReader(empty)
    assert list(reader) == [] and reader.truncation


def test_append_episode_grows_a_dataset_across_sessions_and_refuses_another_task(tmp_path):
    """The demo page appends each kept episode: a second session into the same file carries on its seq
    (`hgcr log verify` finds no gap), and a file of another task is refused untouched."""
    from common.mcaplog.dataset import append_episode, read_transitions
    from common.records import EpisodeRecord, TransitionRecord
    from services.commands.logs import verify

    def episode(i: int, task: str = "diagonal-fold"):
        s = np.full(13, 0.1 * i, np.float32)
        trs = [TransitionRecord(task=task, episode=f"h-{i}", step=k, state=s, p_g=0, delta=np.zeros(3, np.float32),
                          p_p=np.array([-0.5, 0.0, 0.0], np.float32), reward=90.0 if k else 3.0, next_state=s,
                          done=bool(k), policy_version=-1, e_t=0.05, f_t=0.5, advanced=True) for k in range(2)]
        return trs, EpisodeRecord(task=task, mode="simple", episode=f"h-{i}", steps=2, ret=93.0, success=True,
                                  e_t=0.05, f_t=0.5, policy_version=-1)

    path = tmp_path / "human.mcap"
    assert append_episode(path, *episode(0), run="human", worker="w", metadata={"task": "diagonal-fold"}) == 2
    assert append_episode(path, *episode(1), run="human", worker="w", metadata={"task": "diagonal-fold"}) == 4
    assert [tr.episode for _, tr in read_transitions(path)] == ["h-0", "h-0", "h-1", "h-1"]
    v = verify([path])
    assert v["gaps"] == 0 and v["decode_errors"] == 0
    assert v["ok"] and v["reliable"]["hgcr/human/transitions/demo/w"]["last_seq"] == 3
    before = path.read_bytes()
    with pytest.raises(ValueError, match="holds diagonal-fold episodes"):
        append_episode(path, *episode(2, "axis-fold"), run="human", worker="w")
    assert path.read_bytes() == before and [p.name for p in tmp_path.iterdir()] == ["human.mcap"]


def test_verify_judges_reliable_keys_and_reports_best_effort_drops_apart(tmp_path):
    """A skipped ack (latest wins, dropped on congestion by design) leaves a log lossless and
    `hgcr log verify` exits 0; one missing transition is a loss: named in the verdict, exit 1."""
    import subprocess
    import sys

    from common.bus.messages import Ack

    def log(path, skip_transition: bool) -> None:
        with LogWriter(path) as w:
            for i in range(10):
                if not (skip_transition and i == 5):
                    w.write(keys.transitions("r", "actor", "0"), transition(i), log_time_ns=1_000 + 2 * i)
                if i != 3:  # ack 3 dropped
                    w.write(keys.acks("r", "actor", "0"), encode(Ack(receiver="learner-0", ingested=i, seq=i)),
                            log_time_ns=1_001 + 2 * i)

    def verify(path):
        done = subprocess.run([sys.executable, "-m", "services.cli", "log", "verify", str(path), "--json"],
                              capture_output=True, text=True, timeout=120)
        return done.returncode, json.loads(done.stdout.strip().splitlines()[-1])

    log(tmp_path / "ok.mcap", skip_transition=False)
    rc, v = verify(tmp_path / "ok.mcap")
    assert rc == 0 and v["ok"] and v["gaps"] == 0 and v["verdict"].startswith("lossless")
    assert v["best_effort_missing"] == 1 and v["best_effort"][keys.acks("r", "actor", "0")]["gaps"] == [[3, 3]]
    assert list(v["reliable"]) == [keys.transitions("r", "actor", "0")]

    with LogWriter(tmp_path / "late.mcap") as w:  # 0, 1, 3, 2: late, not lost (a cache's history after live)
        for i in (0, 1, 3, 2):
            w.write(keys.transitions("r", "actor", "0"), transition(i), log_time_ns=1_000 + i)
    rc, v = verify(tmp_path / "late.mcap")
    assert rc == 0 and v["ok"] and v["reliable"][keys.transitions("r", "actor", "0")]["late"] == 1, v

    log(tmp_path / "lossy.mcap", skip_transition=True)
    rc, v = verify(tmp_path / "lossy.mcap")
    assert rc == 1 and not v["ok"] and v["gaps"] == 1 and v["lossy_keys"] == [keys.transitions("r", "actor", "0")]
    assert "1 message missing on 1 reliable key (hgcr/r/transitions/actor/0)" in v["verdict"]
