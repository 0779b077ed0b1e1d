"""Settings of `hgcr recorder`: CLI flags over HGCR_* environment variables over a --config file."""

from __future__ import annotations

from pathlib import Path

from pydantic import Field

from common.settings import Settings


class RecorderSettings(Settings):

    run: str = "default"
    worker: str = "recorder-0"
    out: Path = Field(Path("logs"), description="Folder for the MCAP files (<run>-<start time>-<worker>-NNNN.mcap, never overwritten).")
    rotate_mb: float = Field(256.0, description="Start a new file once the current one reaches this size.")
    flush_every: float = Field(2.0, description="Seconds between chunk flushes: a reader of the live file "
                               "(a learner catching up) is at most this far behind.")
    alive_wait: float = Field(12.0, description="Seconds to wait for an earlier recorder of this --worker to be "
                              "gone (a crashed one's liveliness token lasts until the router's lease ends) before "
                              "refusing to start beside it.")
    include_metrics: bool = Field(True, description="Record metrics/** too.")
    config_json: str = Field("", description="Run configuration (JSON) stored as MCAP metadata.")
