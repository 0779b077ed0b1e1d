"""Settings of `hgcr actor`: CLI flags over HGCR_* environment variables over a --config file."""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import Field

from common.settings import Settings
from common.sim.engine import DEFAULT_ENGINE, Engine
from common.workers import default_incarnation, default_worker


class ActorSettings(Settings):

    run: str = "default"
    task: str = "diagonal-fold"
    mode: Literal["simple", "challenging"] = "simple"
    worker: str = Field(default_factory=lambda: default_worker(),
                        description="Worker id: the last part of this actor's keys (default: host name and pid).")
    policy: Literal["learned", "oracle", "checkpoint"] = Field(
        "learned", description="learned: the learner's weights; oracle: scripted demonstrations (source demo); "
        "checkpoint: a fixed policy from --checkpoint (evaluation).")
    checkpoint: Path | None = Field(None, description="checkpoint policy: a checkpoint of `hgcr train` or the learner.")
    env: Literal["sim", "robot"] = Field("sim", description="sim: a PyBullet cloth env in this process; robot: "
                                         "actions to the gateway of --robot, states from perception of --camera "
                                         "(source robot).")
    robot: str = Field("ur5e", description="robot env: the gateway's robot id.")
    camera: str = Field("top", description="robot env: the perception service's camera id.")
    reset: Literal["sim", "operator"] = Field("sim", description="robot env: how a new episode's cloth is laid "
                                              "out: by the sim driver (robot/<robot>/reset), or by a person.")
    reset_wait: float = Field(30.0, description="robot env, operator reset: seconds to lay out the cloth.")
    refused_wait: float = Field(5.0, gt=0, description="robot env: seconds to hold before trying again after "
                                "the gateway refused an action (a latched stop, the lease): nothing moved.")
    seed: int = Field(0, description="Root seed; episode seeds derive from it and the worker id.")
    incarnation: int = Field(default_factory=lambda data: default_incarnation(data["worker"]), ge=0,
                             description="Restarts of this worker so far: `hgcr up` sets it when it restarts one; "
                             "for the default worker id, the starts of that id counted in the temporary folder "
                             "(a container restarted in place keeps both); else 0. Episode ids and seeds then derive from "
                             "<worker>.r<N>, so a restarted worker does not replay the episodes it played before.")
    episodes: int = Field(0, description="Stop after this many episodes (0: until stopped).")
    test_every: int = Field(10, description="Every N-th episode is a test episode without noise (0: never).")
    window: int = Field(1000, description="Transitions that may be ahead of the learner's last ack.")
    batch: int = Field(64, ge=1, le=4096, description="Most transitions in one message: a batch goes out at an "
                       "episode's end, when full, or --batch-delay s after its first transition (1: one per message).")
    batch_delay: float = Field(0.05, gt=0, description="Longest a transition waits in an open batch (s).")
    await_workers: list[str] = Field(["learner"], description="Worker kinds that must be alive before the "
                                     "first transition goes out (nothing is sent into an empty bus).")
    weights_timeout: float = Field(120.0, description="Seconds to wait for the first weights.")
    sim_self_collision: bool = False
    engine: Engine = Field(
        DEFAULT_ENGINE, description="sim env: the cloth's physics; mujoco: a cloth whose layers collide, for "
        "flattening (docs/sim.md). Demonstrations must come from the same engine.")

