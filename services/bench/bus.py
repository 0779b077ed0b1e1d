"""`hgcr bench bus`: codec rate and two-process bus rate for a flatten-task transition."""

from __future__ import annotations

import multiprocessing as mp
import time
from typing import Any

import numpy as np
import zenoh

from common.bus import keys
from common.bus.config import BusSettings, open_session
from common.bus.messages import Transition, TransitionBatch, TransitionData, decode, encode
from common.bus.router import EmbeddedRouter, free_tcp_endpoint


def sample_transition(rng: np.random.Generator, seq: int = 0) -> Transition:
    """A flatten-task transition (28-d state) with random contents."""
    return Transition(
        task="flatten", episode="bench-0", step=int(seq % 10),
        state=rng.standard_normal(28).astype(np.float32), p_g=int(seq % 8),
        delta=rng.standard_normal(3).astype(np.float32), p_p=rng.standard_normal(3).astype(np.float32),
        reward=float(rng.standard_normal()), next_state=rng.standard_normal(28).astype(np.float32),
        done=False, policy_version=7, e_t=0.25, f_t=0.75, advanced=False, seq=seq,
    )


def codec_rate(n: int = 50_000, seed: int = 0) -> float:
    """Encode+decode round trips per second, one message at a time, including building it."""
    rng = np.random.default_rng(seed)
    msgs = [sample_transition(rng, i) for i in range(256)]
    start = time.perf_counter()
    for i in range(n):
        decode(encode(msgs[i & 255]), Transition)
    return n / (time.perf_counter() - start)


def batch_codec_rate(rows: int = 10, n: int = 5_000, seed: int = 0) -> float:
    """Transitions/s through build + encode + decode of `TransitionBatch` messages of ``rows`` rows
    (the rows themselves built beforehand, as a sender holds them)."""
    rng = np.random.default_rng(seed)
    msgs = [sample_transition(rng, i) for i in range(rows)]
    start = time.perf_counter()
    for _ in range(n):
        decode(encode(TransitionBatch.of(msgs)), TransitionData)
    return n * rows / (time.perf_counter() - start)


def _publisher(endpoint: str, key: str, payload: bytes, n: int, ready: Any) -> None:
    session = open_session(BusSettings(connect=[endpoint]))
    pub = session.declare_publisher(
        key, congestion_control=zenoh.CongestionControl.BLOCK, reliability=zenoh.Reliability.RELIABLE
    )
    ready.wait(30)
    put = pub.put
    for _ in range(n):
        put(payload)
    time.sleep(1.0)
    session.close()


def bus_rate(n: int = 200_000, endpoint: str | None = None, rows: int = 1) -> dict[str, Any]:
    """Messages/s of one flatten transition payload (``rows`` > 1: a batch of that many) from a publisher
    process to a subscriber process.

    The publisher is reliable and BLOCK, as transitions are; the subscriber counts samples.
    """
    endpoint = endpoint or free_tcp_endpoint()
    rng = np.random.default_rng(1)
    one = sample_transition(rng)
    payload = encode(one) if rows == 1 else encode(TransitionBatch.of([sample_transition(rng, i) for i in range(rows)]))
    key = keys.transitions("bench", "actor", "0")
    ctx = mp.get_context("spawn")
    with EmbeddedRouter(endpoint):
        result = ctx.Queue()
        ready = ctx.Event()
        sub = ctx.Process(target=_subscriber, args=(endpoint, key, n, ready, result))
        sub.start()
        pub = ctx.Process(target=_publisher, args=(endpoint, key, payload, n, ready))
        pub.start()
        got = result.get(timeout=120)
        pub.join(30)
        sub.join(30)
    got["payload_bytes"] = len(payload)
    return got


def _subscriber(endpoint: str, key: str, n: int, ready: Any, result: Any) -> None:
    session = open_session(BusSettings(connect=[endpoint]))
    state = {"count": 0, "first": 0.0, "last": 0.0}

    def on_sample(sample: zenoh.Sample) -> None:
        now = time.perf_counter()
        if state["count"] == 0:
            state["first"] = now
        state["count"] += 1
        state["last"] = now

    sub = session.declare_subscriber(key, on_sample)
    time.sleep(0.5)
    ready.set()
    deadline = time.monotonic() + 120
    while state["count"] < n and time.monotonic() < deadline:
        time.sleep(0.05)
    time.sleep(0.2)
    elapsed = max(state["last"] - state["first"], 1e-9)
    result.put({"received": state["count"], "sent": n, "bus_msgs_per_s": state["count"] / elapsed})
    sub.undeclare()
    session.close()


BATCH_ROWS = 10
"""Rows of the batches measured: a flattening episode (t_m = 10) closes its batch, so actors send ≤ 10."""


def run(n_codec: int = 50_000, n_bus: int = 200_000) -> dict[str, Any]:
    codec = codec_rate(n_codec)
    bus = bus_rate(n_bus)
    batch_codec = batch_codec_rate(BATCH_ROWS, n_codec // BATCH_ROWS)
    batch_bus = bus_rate(n_bus // BATCH_ROWS, rows=BATCH_ROWS)
    batch_bus_tps = batch_bus["bus_msgs_per_s"] * BATCH_ROWS
    return {
        "batch_rows": BATCH_ROWS,
        "codec_transitions_per_s_batched": round(batch_codec, 1),
        "bus_transitions_per_s_batched": round(batch_bus_tps, 1),
        "codec_to_bus_batched": round(batch_codec / batch_bus_tps, 3),
        "batch_payload_bytes": batch_bus["payload_bytes"],
        "codec_msgs_per_s": round(codec, 1),
        "bus_msgs_per_s": round(bus["bus_msgs_per_s"], 1),
        "codec_to_bus": round(codec / bus["bus_msgs_per_s"], 3),
        "bus_received": bus["received"],
        "bus_sent": bus["sent"],
        "payload_bytes": bus["payload_bytes"],
    }
