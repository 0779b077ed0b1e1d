"""Zenoh session configuration from the environment (docs/architecture.md, "Zenoh sessions").

Precedence: ``ZENOH_CONFIG`` (a JSON5 file) is the base; ``ZENOH_MODE``, ``ZENOH_CONNECT`` and
``ZENOH_LISTEN`` (comma-separated endpoints) override it. With none of them set, a process is a client
of the embedded router at ``tcp/127.0.0.1:7447`` with multicast scouting off, so tests and the
single-machine setup never reach another interface.
"""

from __future__ import annotations

import json
import logging
import re
import time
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
    user: str | None = None
    """``ZENOH_USER``: the user this process authenticates as (a real cell's router admits only its users)."""
    password_file: Path | None = None
    """``ZENOH_PASSWORD_FILE``: the file holding that user's password (never the password itself)."""
    tls_root_ca: Path | None = None
    """``ZENOH_TLS_ROOT_CA``: the CA certificate the router's TLS certificate is checked against."""
    connect_retry_s: float = 120.0
    """``ZENOH_CONNECT_RETRY_S``: how long a client keeps trying to reach its router at start (a router
    that comes up after its clients, as compose may start them); 0 fails at once."""

    @field_validator("connect", "listen", mode="before")
    @classmethod
    def _split(cls, value: object) -> object:
        if isinstance(value, str):
            return [part.strip() for part in value.split(",") if part.strip()]
        return value

    @classmethod
    def from_env(cls) -> BusSettings:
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
        if self.user or self.password_file:
            if not (self.user and self.password_file):
                raise ValueError("ZENOH_USER and ZENOH_PASSWORD_FILE go together")
            if not self.password_file.is_file():
                raise ValueError(f"ZENOH_PASSWORD_FILE {self.password_file} does not exist")
            password = self.password_file.read_text().strip()
            if not password:
                raise ValueError(f"ZENOH_PASSWORD_FILE {self.password_file} is empty")
            conf.insert_json5("transport/auth/usrpwd", json.dumps({"user": self.user, "password": password}))
        if self.tls_root_ca is not None:
            if not self.tls_root_ca.is_file():
                raise ValueError(f"ZENOH_TLS_ROOT_CA {self.tls_root_ca} does not exist")
            conf.insert_json5("transport/link/tls/root_ca_certificate", json.dumps(str(self.tls_root_ca)))
        return conf

    def describe(self) -> str:
        parts = []
        if self.config:
            parts.append(f"config={self.config}")
        parts.append(f"mode={self.mode or 'client'}")
        parts.append(f"connect={','.join(self.connect) or (DEFAULT_ENDPOINT if not self.config else '-')}")
        if self.listen:
            parts.append(f"listen={','.join(self.listen)}")
        if self.user:
            parts.append(f"user={self.user}")
        return " ".join(parts)


def init_zenoh_log(level: str = "warn") -> None:
    """Zenoh's own log from ``RUST_LOG`` (e.g. ``RUST_LOG=zenoh=info``), else at ``level``: a
    service's log keeps warnings (a transport closed under load, a refused connection); a command at a
    terminal passes "error", since it says in its own words what went wrong."""
    try:
        zenoh.init_log_from_env_or(level)
    except Exception:  # already initialised in this process
        log.debug("zenoh log already initialised", exc_info=True)


def _zenoh_error(e: Exception) -> str:
    """Zenoh's error text without the Rust source locations it appends (`` at /root/.cargo/…``)."""
    return re.sub(r"\s+at /\S+\.rs:\d+\.?", "", str(e)).strip()


def open_session(settings: BusSettings | None = None) -> zenoh.Session:
    """Open a Zenoh session as the environment (or ``settings``) says.

    A client whose router is not up yet retries every second for ``connect_retry_s`` seconds, saying
    so every 10 s, then raises ConnectionError naming the endpoints it tried."""
    settings = settings or BusSettings.from_env()
    log.info("opening zenoh session (%s)", settings.describe())
    deadline = time.monotonic() + settings.connect_retry_s
    attempt = 0
    while True:
        try:
            return zenoh.open(settings.zenoh_config())
        except zenoh.ZError as raised:
            e = _zenoh_error(raised)
            attempt += 1
            if time.monotonic() >= deadline:
                raise ConnectionError(f"cannot reach the Zenoh router ({settings.describe()}) after "
                                      f"{settings.connect_retry_s:.0f} s: {e}; is it running, and is "
                                      "the endpoint (ZENOH_CONNECT, or --connect) right?") from None
            if attempt == 1 or attempt % 10 == 0:
                log.warning("the Zenoh router is not reachable yet (%s): %s; retrying every 1 s for up to %.0f s",
                            settings.describe(), e, max(0.0, deadline - time.monotonic()))
            time.sleep(1.0)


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
