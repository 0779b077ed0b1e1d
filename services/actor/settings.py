"""Settings of `hgcr actor`: CLI flags over HGCR_* environment variables over a --config file."""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from common.settings import Settings
from common.workers import default_worker


class ActorSettings(Settings):

    run: str = "default"
    task: str = "diagonal-fold"
    mode: Literal["simple", "challenging"] = "simple"
    worker: str = Field(default_factory=lambda: default_worker(),
                        description="Worker id: the last part of this actor's keys (default: host name and pid).")
    policy: Literal["learned", "oracle"] = Field(
        "learned", description="learned: the learner's weights; oracle: scripted demonstrations (source demo).")
    seed: int = Field(0, description="Root seed; episode seeds derive from it and the worker id.")
    episodes: int = Field(0, description="Stop after this many episodes (0: until stopped).")
    test_every: int = Field(10, description="Every N-th episode is a test episode without noise (0: never).")
    window: int = Field(1000, description="Transitions that may be ahead of the learner's last ack.")
    await_workers: list[str] = Field(["learner"], description="Worker kinds that must be alive before the "
                                     "first transition goes out (nothing is sent into an empty bus).")
    weights_timeout: float = Field(120.0, description="Seconds to wait for the first weights.")
    sim_self_collision: bool = False

