"""`hgcr bench pipeline`: synthetic actors into a real learner's ingest path and the recorder, weights
fan-out latency, and the raw Zenoh rate of the same payload measured in the same run."""

from __future__ import annotations

import multiprocessing as mp
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from common.bus import keys
from common.bus.config import BusSettings, close_session, open_session
from common.bus.lifecycle import MetricsWatcher
from common.bus.liveliness import PresenceWatcher
from common.bus.messages import MessageError, Transition, Weights, decode, encode
from common.bus.pubsub import BatchingSender, LatestInbox, LatestSender, ReliableSender
from common.bus.router import EmbeddedRouter, free_tcp_endpoint
from services.bench.bus import bus_rate, sample_transition
from services.output import last_json

RUN = "bench"
WINDOW = 4096
"""Each synthetic actor's flow-control window (transitions ahead of the learner's ack). It caps a
sender at WINDOW / ack period (0.2 s): 500, the earlier default, held 8 senders to 20,000/s; 4096 lets
the learner's ingest, not the window, set the figure (docs/benchmarks.md)."""


def synthetic_rows(worker: str) -> Iterator[Transition]:
    """A synthetic actor's flatten transitions, in episodes of 10 (flattening's t_m): 256 sampled rows
    reused for speed, each sent under its own episode id and step, so that every one differs in
    content as an actor's do (the learner keeps one of each content and counts a repeat as replayed:
    the rows cycled under one id were taken 1,280 times per actor)."""
    rng = np.random.default_rng(abs(hash(worker)) % 2**32)
    msgs = [sample_transition(rng, i) for i in range(256)]
    n = 0
    while True:
        msg = msgs[n & 255]
        msg.episode, msg.step, msg.done = f"{worker}-{n // 10}", n % 10, n % 10 == 9
        yield msg
        n += 1


def _synthetic_actor(endpoint: str, worker: str, seconds: float, ready: Any, release: Any, out: Any,
                     batch: int = 64, run: str = RUN, source: str = "actor", limit: int = 0,
                     window: int = WINDOW) -> None:
    """Publish real flatten transitions (no simulation) as fast as the reliable sender allows, in
    episodes of 10 (flattening's t_m), packed as actors pack them (``batch`` 1: one per message), for
    ``seconds`` or until ``limit`` transitions (0: no limit)."""
    session = open_session(BusSettings(connect=[endpoint]))
    rows = synthetic_rows(worker)
    sender = ReliableSender(session, keys.transitions(run, source, worker), maxsize=4096, window=window)
    ready.wait(60)
    sender.put(next(rows))  # start once the learner acknowledges this sender, so the window applies
    packed = BatchingSender(sender, max_n=batch) if batch > 1 else sender
    first = time.monotonic() + 30
    while sender.acked is None and time.monotonic() < first:
        time.sleep(0.01)
    deadline = time.monotonic() + seconds
    n = 1
    while time.monotonic() < deadline and (not limit or n < limit):
        packed.put(next(rows))
        n += 1
    packed.flush()
    out.put((n, sender.window_lapses, sender.acked))
    # Zenoh holds a backlog (BLOCK back-pressure) that closing the session would drop: stay open until
    # the learner and the recorder report everything received
    release.wait(300)
    sender.close()
    close_session(session)


def _weights_subscribers(endpoint: str, sessions: int, count: int, ready: Any, out: Any) -> None:
    """``sessions`` subscriber sessions in one process; each records (seq, receive time − sender time)."""
    opened = [open_session(BusSettings(connect=[endpoint])) for _ in range(sessions)]
    lat: list[tuple[int, float]] = []
    subs = []
    for s in opened:
        def on_sample(sample: zenoh.Sample) -> None:
            now = time.time_ns()
            try:
                msg = decode(sample.payload.to_bytes(), Weights)
            except MessageError:
                return
            lat.append((msg.seq, (now - msg.t) / 1e6))
        subs.append(s.declare_subscriber(keys.weights(RUN), on_sample))
    ready.set()
    deadline = time.monotonic() + 60
    while len(lat) < sessions * count and time.monotonic() < deadline:
        time.sleep(0.05)
    time.sleep(0.5)
    for s in opened:
        s.close()
    out.put(lat)


def _latest_subscribers(endpoint: str, sessions: int, seconds: float, ready: Any, out: Any,
                        poll_s: float = 0.001) -> None:
    """``sessions`` subscribers that keep only the newest weights (`LatestInbox`, as actors do) and take
    them every ``poll_s``; each records (seq, take time − sender time) of what it decoded."""
    opened = [open_session(BusSettings(connect=[endpoint])) for _ in range(sessions)]
    inboxes = [LatestInbox(s, keys.weights(RUN), Weights) for s in opened]
    lat: list[tuple[int, float]] = []
    ready.set()
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        for inbox in inboxes:
            msg = inbox.take()
            if msg is not None:
                lat.append((msg.seq, (time.time_ns() - msg.t) / 1e6))
        time.sleep(poll_s)
    for inbox in inboxes:
        inbox.close()
    for s in opened:
        s.close()
    out.put(lat)


RATES_HZ = (20, 50, 100, 200, 400)
"""Weights publish rates of the sweep (the learner publishes every 20 updates: 200 updates/s is 10 Hz)."""
SWEEP_S = 2.0


def weights_sweep(session: zenoh.Session, endpoint: str, ctx: Any, subscribers: int, w: Weights) -> list[dict]:
    """Per publish rate: latency of what newest-only subscribers decode, and the share of versions
    each took (the rest were overwritten in their ring of one, never decoded)."""
    rows = []
    pub = LatestSender(session, keys.weights(RUN))
    for rate in RATES_HZ:
        ready, out = ctx.Event(), ctx.Queue()
        groups = [ctx.Process(target=_latest_subscribers, args=(endpoint, min(4, subscribers - i), SWEEP_S + 4.0,
                                                                ready, out)) for i in range(0, subscribers, 4)]
        for g in groups:
            g.start()
        ready.wait(60)
        time.sleep(1.5)
        first = pub.seq
        n = int(rate * SWEEP_S)
        t0 = time.monotonic()
        for i in range(n):
            pub.put(w)
            time.sleep(max(0.0, t0 + (i + 1) / rate - time.monotonic()))
        got = [x for _ in groups for x in out.get(timeout=60)]
        for g in groups:
            g.join(30)
        lat = np.array([ms for seq, ms in got if seq >= first + WEIGHTS_WARMUP] or [np.nan])
        rows.append({"rate_hz": rate, "p50_ms": round(float(np.percentile(lat, 50)), 2),
                     "p99_ms": round(float(np.percentile(lat, 99)), 2),
                     "taken_share": round(len([1 for seq, _ in got if seq >= first]) / (n * subscribers), 3)})
    pub.close()
    return rows


def queue_onset(rows: list[dict]) -> float | None:
    """The lowest publish rate whose p99 is more than twice the lowest rate's: where latency starts to queue."""
    base = rows[0]["p99_ms"]
    return next((r["rate_hz"] for r in rows[1:] if r["p99_ms"] > 2 * base), None)


def _weights_message() -> Weights:
    from common.algo.hgcr import HGCRDDPG
    from common.tasks import ActionScale

    agent = HGCRDDPG(1, 13, 4, ActionScale.default())
    agent.selector.add(np.zeros(13), 0)
    return Weights(version=1, task="diagonal-fold", **agent.policy_weights())


WEIGHTS_WARMUP = 10
"""Weights messages sent before the measured ones: the first puts to fresh sessions pay for route and
buffer set-up (p99 28–31 ms in the first block of a run against 13–16 ms in later ones, docs/benchmarks.md)."""


UPDATES_RUN = "bench-updates"


def updates_under_ingest(endpoint: str, ctx: Any, env: dict[str, str], tmp: Path, actors: int,
                         seconds: float) -> dict[str, Any]:
    """A learner that may update without limit (a pre-training budget it never exhausts), first on its
    own and then while ``actors`` synthetic actors stream at full speed: its updates/s in both phases
    (the median of its 2-s rate over each) show how much the bus work takes from learning."""
    session = open_session(BusSettings(connect=[endpoint]))
    metrics = MetricsWatcher(session, UPDATES_RUN)
    watcher = PresenceWatcher(session, UPDATES_RUN)
    learner = subprocess.Popen([sys.executable, "-m", "services.learner", "--run", UPDATES_RUN, "--task", "flatten",
                                "--min-demos", "64", "--pretrain-updates", str(10**9), "--json"], env=env,
                               stdout=subprocess.PIPE, stderr=open(tmp / "learner-updates.log", "w"), text=True)
    who = "learner/learner-0"

    def rates(duration: float) -> list[float]:
        out, end = [], time.monotonic() + duration
        while time.monotonic() < end:
            time.sleep(2.0)
            out.append(metrics.get(who, "updates_per_s"))
        return out

    try:
        if not watcher.wait_for(lambda a: who in a, 120):
            raise RuntimeError(f"learner did not start; see {tmp}")
        ready, release, out = ctx.Event(), ctx.Event(), ctx.Queue()
        # 100 demonstrations: ready at 64, one refit of H at 50 more (a stream of thousands would keep
        # the learner refitting H and measure that instead)
        demo = ctx.Process(target=_synthetic_actor, args=(endpoint, "synth-demo", 30.0, ready, release, out, 64,
                                                          UPDATES_RUN, "demo", 100))
        demo.start()
        ready.set()
        out.get(timeout=120)
        deadline = time.monotonic() + 60
        while metrics.get(who, "updates") < 1 and time.monotonic() < deadline:
            time.sleep(0.1)
        time.sleep(3.0)  # past the first rate window
        alone = rates(8.0)
        ready2, out2 = ctx.Event(), ctx.Queue()
        procs = [ctx.Process(target=_synthetic_actor, args=(endpoint, f"synth-{i}", seconds, ready2, release, out2,
                                                            64, UPDATES_RUN)) for i in range(actors)]
        for p in procs:
            p.start()
        time.sleep(3.0)
        received0 = metrics.get(who, "received")
        ready2.set()
        t0 = time.monotonic()
        loaded = rates(seconds)
        ingested = (metrics.get(who, "received") - received0) / (time.monotonic() - t0)
        for _ in procs:
            out2.get(timeout=120)
        release.set()
        for p in [demo, *procs]:
            p.join(30)
    finally:
        if learner.poll() is None:
            learner.send_signal(signal.SIGTERM)
        try:
            learner.communicate(timeout=60)
        except subprocess.TimeoutExpired:
            learner.kill()
        watcher.close()
        metrics.close()
        close_session(session)
    a, b = float(np.median(alone)), float(np.median(loaded[1:] or loaded))
    return {"learner_updates_per_s_alone": round(a, 1), "learner_updates_per_s_ingesting": round(b, 1),
            "learner_updates_ratio_ingesting": round(b / a, 3) if a else None,
            "learner_ingest_per_s_while_updating": round(ingested, 1)}


LEARNER_ARGS = ["--run", RUN, "--task", "flatten", "--min-demos", str(10**9), "--json"]
"""The benchmark's learner: it never trains (no demonstrations reach its minimum), so what it measures is
ingest."""


def recorder_args(out: Path) -> list[str]:
    """The benchmark's recorder: the transitions only (metrics are not what it measures)."""
    return ["--run", RUN, "--out", str(out), "--no-include-metrics", "--json"]


def _await_started(watcher: PresenceWatcher, procs: dict[str, subprocess.Popen], tmp: Path,
                   timeout: float = 120.0) -> None:
    """Until every process is alive on the bus; a process that exits first is reported at once, with
    the last line of its log (a refused flag exits 2 within a second)."""
    want = {f"{name}/{name}-0" for name in procs}
    deadline = time.monotonic() + timeout
    while not watcher.wait_for(lambda a: want <= a, 0.2):
        for name, proc in procs.items():
            if proc.poll() is not None:
                lines = (tmp / f"{name}.log").read_text().strip().splitlines() or ["(no output)"]
                raise RuntimeError(f"the benchmark's {name} exited with {proc.returncode}: {lines[-1]}")
        if time.monotonic() > deadline:
            raise RuntimeError(f"{' and '.join(procs)} did not start within {timeout:.0f} s; see {tmp}")


def run(actors: int = 8, seconds: float = 10.0, subscribers: int = 16, weights_messages: int = 100,
        batch: int = 64, window: int = WINDOW) -> dict[str, Any]:
    raw = bus_rate(100_000)
    endpoint = free_tcp_endpoint()
    ctx = mp.get_context("spawn")
    env = {k: v for k, v in os.environ.items() if not k.startswith("ZENOH_")}
    env["ZENOH_CONNECT"] = endpoint
    tmp = Path(tempfile.mkdtemp(prefix="hgcr-bench-"))
    with EmbeddedRouter(endpoint):
        session = open_session(BusSettings(connect=[endpoint]))
        metrics = MetricsWatcher(session, RUN)
        watcher = PresenceWatcher(session, RUN)
        learner = subprocess.Popen([sys.executable, "-m", "services.learner", *LEARNER_ARGS], env=env,
                                   stdout=subprocess.PIPE, stderr=open(tmp / "learner.log", "w"), text=True)
        recorder = subprocess.Popen([sys.executable, "-m", "services.recorder", *recorder_args(tmp)], env=env,
                                    stdout=subprocess.PIPE, stderr=open(tmp / "recorder.log", "w"), text=True)
        try:
            _await_started(watcher, {"learner": learner, "recorder": recorder}, tmp)
            # ingest: N synthetic actors for `seconds`
            ready, release, out = ctx.Event(), ctx.Event(), ctx.Queue()
            procs = [ctx.Process(target=_synthetic_actor,
                                 args=(endpoint, f"synth-{i}", seconds, ready, release, out, batch, RUN, "actor", 0,
                                       window))
                     for i in range(actors)]
            for p in procs:
                p.start()
            time.sleep(3.0)  # sessions open
            start = time.monotonic()
            ready.set()
            per_actor = [out.get(timeout=seconds + 120) for _ in procs]
            sent = sum(n for n, _, _ in per_actor)
            lapses = sum(lapse for _, lapse, _ in per_actor)
            deadline = time.monotonic() + 120
            t_learner = t_recorder = None
            while time.monotonic() < deadline and (t_learner is None or t_recorder is None):
                if t_learner is None and metrics.get("learner/learner-0", "received") >= sent:
                    t_learner = time.monotonic()
                recorded_now = sum(v for k, v in metrics.snapshot().get("recorder/recorder-0", {}).items()
                                   if k.startswith("count:"))  # transitions per key (a batch counts its rows)
                if t_recorder is None and recorded_now >= sent:
                    t_recorder = time.monotonic()
                time.sleep(0.05)
            release.set()
            for p in procs:
                p.join(30)
            ingest = sent / ((t_learner or time.monotonic()) - start)
            recorded = sent / ((t_recorder or time.monotonic()) - start)
            # weights fan-out: `subscribers` sessions in processes of 4
            per = 4
            ready2, out2 = ctx.Event(), ctx.Queue()
            groups = [ctx.Process(target=_weights_subscribers,
                                  args=(endpoint, min(per, subscribers - i), WEIGHTS_WARMUP + weights_messages,
                                        ready2, out2))
                      for i in range(0, subscribers, per)]
            for g in groups:
                g.start()
            ready2.wait(60)
            time.sleep(3.0)
            pub = LatestSender(session, keys.weights(RUN))
            w = _weights_message()
            for _ in range(WEIGHTS_WARMUP + weights_messages):
                pub.put(w)
                time.sleep(0.02)
            got = [x for _ in groups for x in out2.get(timeout=120)]
            lat = [ms for seq, ms in got if seq >= WEIGHTS_WARMUP]
            warmup = [ms for seq, ms in got if seq < WEIGHTS_WARMUP]
            for g in groups:
                g.join(30)
            pub.close()
            sweep = weights_sweep(session, endpoint, ctx, subscribers, w)
            learning = updates_under_ingest(endpoint, ctx, env, tmp, actors, seconds)
        finally:
            for proc in (learner, recorder):
                if proc.poll() is None:
                    proc.send_signal(signal.SIGTERM)
            results = []
            for proc in (learner, recorder):
                try:
                    o, _ = proc.communicate(timeout=60)
                except subprocess.TimeoutExpired:
                    proc.kill()
                    o, _ = proc.communicate()
                results.append(last_json(o))
            watcher.close()
            metrics.close()
            session.close()
    shutil.rmtree(tmp, ignore_errors=True)  # logs and MCAP files (40-60 MB) matter only when a step failed
    received = sum(results[0].get("received_per_sender", {}).values())
    lat_arr = np.array(lat) if lat else np.array([np.nan])
    return {
        "ingest_transitions_per_s": round(ingest, 1),
        "raw_zenoh_msgs_per_s": round(raw["bus_msgs_per_s"], 1),
        "ratio": round(ingest / raw["bus_msgs_per_s"], 4),
        "weights_latency_ms_p50": round(float(np.percentile(lat_arr, 50)), 2),
        "weights_latency_ms_p99": round(float(np.percentile(lat_arr, 99)), 2),
        "recorder_transitions_per_s": round(recorded, 1), "batch": batch,
        "actors": actors, "window": window, "window_lapses": lapses, "sent": sent, "received_by_learner": received, "lost": sent - received,
        "recorded": int(sum(v for k, v in results[1].get("per_key", {}).items() if keys.family(k) == "transitions")),
        "recorded_messages": int(results[1].get("messages", 0)), "weights_subscribers": subscribers,
        "weights_received": len(lat), "weights_bytes": len(encode(w)),
        "weights_warmup_messages": WEIGHTS_WARMUP, "weights_warmup_ms_max": round(max(warmup, default=float("nan")), 2),
        "seconds": seconds,
        "weights_newest_only": sweep, "weights_queue_onset_hz": queue_onset(sweep),
    } | learning
