"""Settings of `hgcr recorder`: CLI flags or HGCR_* environment variables."""

from __future__ import annotations

from pathlib import Path

from pydantic import Field
from pydantic_settings import BaseSettings, SettingsConfigDict


class RecorderSettings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="HGCR_", extra="ignore")

    run: str = "default"
    ident: str = "recorder-0"
    out: Path = Field(Path("logs"), description="Folder for the MCAP files (<run>-NNNN.mcap).")
    rotate_mb: float = Field(256.0, description="Start a new file once the current one reaches this size.")
    flush_every: float = Field(2.0, description="Seconds between chunk flushes: a reader of the live file "
                               "(a learner catching up) is at most this far behind.")
    include_metrics: bool = Field(True, description="Record metrics/** too.")
    config_json: str = Field("", description="Run configuration (JSON) stored as MCAP metadata.")
