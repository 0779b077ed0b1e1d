"""Zenoh session configuration from the environment (DESIGN.md "Configuration").

Precedence: ``ZENOH_CONFIG`` (a JSON5 file) is the base; ``ZENOH_MODE``, ``ZENOH_CONNECT`` and
``ZENOH_LISTEN`` (comma-separated endpoints) override it. With none of them set, a process is a client
of the embedded router at ``tcp/127.0.0.1:7447`` with multicast scouting off, so tests and the
single-machine setup never reach another interface.
"""

from __future__ import annotations

import json
import time
import logging
from pathlib import Path
from typing import Annotated, Literal

import zenoh
from pydantic import field_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict

log = logging.getLogger(__name__)

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"


class BusSettings(BaseSettings):
    """Where this process meets the bus. Read from ``ZENOH_*`` environment variables."""

    model_config = SettingsConfigDict(env_prefix="ZENOH_", extra="ignore")

    config: Path | None = None
    mode: Literal["client", "peer", "router"] | None = None
    connect: Annotated[list[str], NoDecode] = []
    listen: Annotated[list[str], NoDecode] = []

    @field_validator("connect", "listen", mode="before")
    @classmethod
    def _split(cls, value: object) -> object:
        if isinstance(value, str):
            return [part.strip() for part in value.split(",") if part.strip()]
        return value

    @classmethod
    def from_env(cls) -> "BusSettings":
        return cls()

    def zenoh_config(self) -> zenoh.Config:
        """The zenoh.Config these settings describe."""
        if self.config is not None:
            if not self.config.is_file():
                raise FileNotFoundError(f"ZENOH_CONFIG points to {self.config}, which is not a file")
            conf = zenoh.Config.from_file(str(self.config))
        else:
            conf = zenoh.Config()
            conf.insert_json5("scouting/multicast/enabled", "false")
        explicit = self.config is not None or self.connect or self.listen
        mode = self.mode or (None if self.config is not None else "client")
        if mode is not None:
            conf.insert_json5("mode", json.dumps(mode))
        connect = self.connect or ([] if explicit else [DEFAULT_ENDPOINT])
        if connect:
            conf.insert_json5("connect/endpoints", json.dumps(connect))
        if self.listen:
            conf.insert_json5("listen/endpoints", json.dumps(self.listen))
        return conf

    def describe(self) -> str:
        parts = []
        if self.config:
            parts.append(f"config={self.config}")
        parts.append(f"mode={self.mode or 'client'}")
        parts.append(f"connect={','.join(self.connect) or (DEFAULT_ENDPOINT if not self.config else '-')}")
        if self.listen:
            parts.append(f"listen={','.join(self.listen)}")
        return " ".join(parts)


def open_session(settings: BusSettings | None = None) -> zenoh.Session:
    """Open a Zenoh session as the environment (or ``settings``) says."""
    settings = settings or BusSettings.from_env()
    log.info("opening zenoh session (%s)", settings.describe())
    return zenoh.open(settings.zenoh_config())


CLOSE_GRACE_S = 1.0
"""How long `close_session` lets Zenoh drain its transmit queue."""


def close_session(session: zenoh.Session, grace: float = CLOSE_GRACE_S) -> None:
    """Close ``session`` without losing what was just put.

    ``put`` returns once Zenoh has queued a sample, and closing a session drops what is still queued
    (measured: about 5,000 of 44,000 transitions sent at full rate by two processes that closed right after
    their last put). Waiting ``grace`` seconds lets the queue drain first.
    """
    time.sleep(grace)
    session.close()
