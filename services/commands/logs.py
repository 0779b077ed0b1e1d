"""`hgcr log info | verify | recover`: look into MCAP logs, check them for loss, repair cut-off files."""

from __future__ import annotations

import json
from collections import defaultdict
from pathlib import Path
from typing import Any

from common.bus.keys import delivery, family
from common.bus.messages import MessageError, decode, kind_for_key, message_span, seq_span, transition_rows
from common.bus.pubsub import SeqTracker
from common.mcaplog.reader import LogReader
from common.mcaplog.writer import recover as recover_file


def _exists(path: Path) -> None:
    """Refuse, naming it, a path that is not there or is not an MCAP file (a cut-off one still is)."""
    if not Path(path).is_file():
        raise FileNotFoundError(f"log file {path} does not exist")
    LogReader(path)  # (raises ValueError for a file that is not MCAP)


def info(path: Path) -> dict[str, Any]:
    """Per-key message counts, time span, metadata, and whether the file is complete."""
    _exists(path)
    reader = LogReader(path)
    counts: dict[str, int] = defaultdict(int)
    first: int | None = None
    last: int | None = None
    total = 0
    for m in reader:
        counts[m.key] += 1
        total += 1
        first = m.log_time if first is None else min(first, m.log_time)
        last = m.log_time if last is None else max(last, m.log_time)
    return {"file": str(path), "messages": total, "channels": len(counts), "per_key": dict(sorted(counts.items())),
            "duration_s": round((last - first) / 1e9, 3) if first is not None and last is not None else 0.0, "complete": reader.complete,
            "truncation": reader.truncation, "metadata": reader.metadata}


def verify(paths: list[Path], decode_all: bool = True) -> dict[str, Any]:
    """Decode every message and check each sender's ``seq`` (per key, across the files in order);
    ``decode_all=False`` reads only each message's ``seq`` and size (`message_span`: no arrays decoded,
    no decode errors counted), which is what a run's summary needs of a large log.

    Keys are judged by how they travel (`common.bus.keys.delivery`): a gap on a reliable key
    (transitions, episodes, evaluations, robot results) is data lost and makes the verdict; a skipped
    ``seq`` on a best-effort key (acks, metrics, weights, camera, states: latest wins) is a drop by
    design, counted apart. ``ok`` is false for a reliable gap, a decode error or a cut-off file."""
    tracker = SeqTracker()
    errors: dict[str, int] = defaultdict(int)
    messages = 0
    truncated = []
    for path in paths:
        _exists(path)
        reader = LogReader(path)
        for m in reader:
            messages += 1
            kind = kind_for_key(m.key)
            if kind is None:
                continue
            if not decode_all:
                if (span := message_span(m.payload)) is not None:
                    tracker.observe(m.key, span[0], span[2], span[1])
                continue
            try:
                msg = decode(m.payload, kind)
            except MessageError:
                errors[m.key] += 1
                continue
            tracker.observe(m.key, msg.seq, seq_span(msg), msg.t)
        if reader.truncation:
            truncated.append({"file": str(path), "reason": reader.truncation})
    by_class: dict[str, dict[str, Any]] = {"reliable": {}, "best-effort": {}}
    for key, st in sorted(tracker.senders.items()):
        by_class[delivery(key)][key] = {"count": st.count, "first_seq": st.first, "last_seq": st.last,
                                        "missing": st.missing, "gaps": [list(g) for g in st.gaps],
                                        "restarts": st.restarts, "duplicates": st.duplicates, "late": st.late}
    reliable, best_effort = by_class["reliable"], by_class["best-effort"]
    gaps = sum(s["missing"] for s in reliable.values())
    lossy = sorted(k for k, s in reliable.items() if s["missing"])
    n_errors = sum(errors.values())
    ok = not gaps and not n_errors and not truncated
    if ok:
        verdict = f"lossless: {len(reliable)} reliable keys without a gap"
    else:
        why = []
        if gaps:
            why.append(f"{gaps} message{'s' if gaps != 1 else ''} missing on {len(lossy)} reliable "
                       f"key{'s' if len(lossy) != 1 else ''} ({', '.join(lossy[:3])}"
                       + (", …" if len(lossy) > 3 else "") + ")")
        if n_errors:
            why.append(f"{n_errors} message{'s' if n_errors != 1 else ''} that do not decode")
        if truncated:
            why.append(f"{len(truncated)} cut-off files (hgcr log recover repairs them)")
        verdict = "lossy: " + "; ".join(why)
    return {"files": [str(p) for p in paths], "messages": messages, "ok": ok, "verdict": verdict,
            "gaps": gaps, "lossy_keys": lossy, "reliable": reliable,
            "best_effort_missing": sum(s["missing"] for s in best_effort.values()),
            "best_effort_note": "latest-wins keys: a skipped seq there is a drop by design, not data lost",
            "best_effort": best_effort, "decode_errors": n_errors, "decode_errors_per_key": dict(errors),
            "truncated": truncated}


def recover(src: Path, dst: Path) -> dict[str, Any]:
    _exists(src)
    if Path(dst).resolve() == Path(src).resolve():
        raise ValueError("recover writes a new file: give an output path other than the input")
    return {"src": str(src), "dst": str(dst), **recover_file(src, dst)}


def export_foxglove(src: Path, dst: Path) -> dict[str, Any]:
    """Rewrite a log with JSON channels (and jsonschema) that Foxglove opens; camera frames become
    ``foxglove.CompressedImage``. Undecodable messages are skipped and counted."""
    from mcap.writer import CompressionType, Writer

    from common.mcaplog.foxglove import foxglove_message

    _exists(src)
    if Path(dst).resolve() == Path(src).resolve():
        raise ValueError("export writes a new file: give an output path other than the input")
    reader = LogReader(src)
    channels: dict[str, int] = {}
    counts: dict[str, int] = defaultdict(int)
    skipped = 0
    with open(dst, "wb") as f:
        w = Writer(f, compression=CompressionType.ZSTD)
        w.start(profile="", library="hgcr export")
        for m in reader:
            kind = kind_for_key(m.key)
            try:
                msg = decode(m.payload, kind) if kind is not None else None
            except MessageError:
                msg = None
            if msg is None:
                skipped += 1
                continue
            for one in transition_rows(msg) if family(m.key) == "transitions" else [msg]:  # a batch: one per row
                schema_name, schema, body = foxglove_message(one, m.log_time)
                if m.key not in channels:
                    sid = w.register_schema(name=schema_name, encoding="jsonschema", data=json.dumps(schema).encode())
                    channels[m.key] = w.register_channel(topic=m.key, message_encoding="json", schema_id=sid)
                w.add_message(channel_id=channels[m.key], log_time=m.log_time, publish_time=m.publish_time,
                              data=json.dumps(body).encode())
                counts[m.key] += 1
        for name, data in reader.metadata.items():
            w.add_metadata(name, data)
        w.finish()
    return {"src": str(src), "dst": str(dst), "messages": sum(counts.values()), "channels": len(channels),
            "skipped": skipped}
