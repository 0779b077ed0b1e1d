"""Settings of `hgcr demo-ui`: CLI flags over HGCR_* environment variables over a --config file."""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import Field

from common.settings import Settings


class DemoUISettings(Settings):

    task: Literal["diagonal-fold", "axis-fold", "flatten"] = "diagonal-fold"
    mode: Literal["simple", "challenging"] = "simple"
    host: str = Field("127.0.0.1", description="Address the page is served on (127.0.0.1: this machine only).")
    port: int = Field(8000, ge=0, le=65535, description="Port of the page.")
    out: Path | None = Field(None, description="The MCAP demonstration dataset kept episodes are appended to "
                             "(default: demos/human-<task>.mcap).")
    seed: int = Field(0, description="Seed of the first episode's start state; each next episode adds 1.")
    run: str | None = Field(None, description="Also publish kept episodes on the bus as `demo` transitions of "
                            "this run (once a learner of the run is alive).")
    worker: str = Field("human-0", description="Worker id of the dataset's (and the bus's) keys.")

    def dataset(self) -> Path:
        return self.out or Path("demos") / f"human-{self.task}.mcap"
