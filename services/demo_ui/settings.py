"""Settings of `hgcr demo-ui`: CLI flags over HGCR_* environment variables over a --config file."""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import Field, model_validator

from common.settings import Settings
from common.tasks import Mode, TaskName


class DemoUISettings(Settings):

    task: TaskName = "diagonal-fold"
    mode: Mode = "simple"
    host: str = Field("127.0.0.1", description="Address the page is served on (127.0.0.1: this machine only).")
    port: int = Field(8000, ge=0, le=65535, description="Port of the page.")
    out: Path | None = Field(None, description="The MCAP demonstration dataset kept episodes are appended to "
                             "(default: demos/human-<task>.mcap).")
    seed: int = Field(0, description="Seed of the first episode's start state; each next episode adds 1.")
    run: str | None = Field(None, description="Also publish kept episodes on the bus as `demo` transitions of "
                            "this run (once a learner of the run is alive).")
    worker: str = Field("human-0", description="Worker id of the dataset's (and the bus's) keys.")
    gateway: str | None = Field(None, description="Act on this robot through its gateway (robot id, e.g. ur5e) "
                                "instead of in the simulator; needs --run, the cell's run.")
    camera: str = Field("top", description="With --gateway: the camera whose frames (camera/<cam>/…) the page shows "
                        "and whose perception states the episode reads.")
    reset: Literal["sim", "operator"] = Field("sim", description="With --gateway: put the cloth back through the "
                                              "sim driver's reset, or wait --reset-wait s for the operator.")
    reset_wait: float = Field(30.0, ge=0, description="With --gateway --reset operator: seconds to wait.")

    @model_validator(mode="after")
    def _gateway_needs_run(self) -> DemoUISettings:
        if self.gateway and not self.run:
            raise ValueError("--gateway needs --run: the run the robot's gateway and perception serve")
        return self

    def dataset(self) -> Path:
        return self.out or Path("demos") / f"human-{self.task}.mcap"
