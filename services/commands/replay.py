"""`hgcr replay`: republish MCAP logs onto Zenoh with their original timing (rosbag2 play as the model)."""

from __future__ import annotations

import time
from collections import defaultdict
from pathlib import Path
from typing import Any

import zenoh
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from common.bus import keys
from common.bus.config import BusSettings, close_session, open_session
from common.mcaplog.reader import LogReader
from services.output import console


def rename_run(key: str, run: str | None) -> str:
    """``hgcr/<old>/rest`` → ``hgcr/<run>/rest`` (keys outside ``hgcr/`` are kept)."""
    if run is None:
        return key
    parts = key.split("/", 2)
    if len(parts) < 3 or parts[0] != keys.ROOT:
        return key
    return f"{keys.run_prefix(run)}/{parts[2]}"


def replay(files: list[Path], topics: str = "hgcr/**", speed: float = 1.0, fast: bool = False,
           start: float = 0.0, loop: bool = False, run: str | None = None,
           session: zenoh.Session | None = None, bus: BusSettings | None = None) -> dict[str, Any]:
    for f in files:
        if not Path(f).is_file():
            raise FileNotFoundError(f"log file {f} does not exist")
    if speed <= 0:
        raise ValueError("--speed must be > 0")
    if run is not None:
        keys.run_prefix(run)  # validates the name
    counts = [LogReader(f, topics).count() for f in files]
    total = sum(c for c in counts if c is not None) if None not in counts else None  # from the summaries; a cut-off file: no total
    own = session is None
    session = session or open_session(bus)
    publishers: dict[str, zenoh.Publisher] = {}
    per_key: dict[str, int] = defaultdict(int)
    loops = 0
    wall0 = time.monotonic()
    try:
        with Progress(TextColumn("replay"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                      console=console) as bar:
            job = bar.add_task("replay", total=None if loop else total)
            while True:
                t0 = None
                w0 = time.monotonic()
                for f in files:
                    for m in LogReader(f, topics):
                        t0 = m.log_time if t0 is None else t0
                        offset = (m.log_time - t0) / 1e9
                        if offset < start:
                            continue
                        if not fast:
                            delay = w0 + (offset - start) / speed - time.monotonic()
                            if delay > 0:
                                time.sleep(delay)
                        key = rename_run(m.key, run)
                        pub = publishers.get(key)
                        if pub is None:
                            pub = publishers[key] = session.declare_publisher(
                                key, congestion_control=zenoh.CongestionControl.BLOCK,
                                reliability=zenoh.Reliability.RELIABLE)
                        pub.put(m.payload)
                        per_key[key] += 1
                        bar.advance(job)
                loops += 1
                if not loop or not per_key:  # (an empty selection would loop for ever)
                    break
    except KeyboardInterrupt:
        pass
    finally:
        for pub in publishers.values():
            pub.undeclare()
        if own:
            close_session(session)
    return {"published": sum(per_key.values()), "per_key": dict(per_key), "loops": loops,
            "wall_s": round(time.monotonic() - wall0, 3), "files": [str(f) for f in files]}
