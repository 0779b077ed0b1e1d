"""Settings of `hgcr dashboard`: CLI flags over HGCR_* environment variables over a --config file."""

from __future__ import annotations

from pydantic import Field

from common.settings import Settings


class DashboardSettings(Settings):

    run: str = Field("default", description="The run to watch: every key under hgcr/<run>/.")
    host: str = Field("127.0.0.1", description="Address the page and the Foxglove bridge are served on.")
    port: int = Field(8080, ge=0, le=65535, description="Port of the page (0: any free port).")
    foxglove_port: int = Field(8765, ge=-1, le=65535, description="Port of the Foxglove WebSocket bridge "
                               "(0: any free port, -1: no bridge).")
    refresh_s: float = Field(1.0, gt=0, description="How often an open page gets a new snapshot.")
    task: str = Field("", description="The run's task, shown on the page (`hgcr up` sets it).")
    algo: str = Field("", description="The learner's algorithm, shown on the page (`hgcr up` sets it).")
    mode: str = Field("", description="The run's mode (simple, challenging), shown on the page (`hgcr up` sets it).")
    engine: str = Field("", description="The cloth's physics (pybullet, mujoco), shown on the page (`hgcr up` sets it).")
    duration: float = Field(0.0, ge=0, description="The run's planned length (s), for the time left (0: open-ended).")
