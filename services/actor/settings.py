"""Settings of `hgcr actor`: CLI flags over HGCR_* environment variables over a --config file."""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import Field

from common.sim.engine import DEFAULT_ENGINE, Engine
from common.tasks import Mode, TaskName
from common.workers import WorkerSettings


class ActorSettings(WorkerSettings):
    """`hgcr actor`: a worker acting in a cloth env (or on the robot) and streaming its transitions."""

    task: TaskName = "diagonal-fold"
    mode: Mode = "simple"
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
    episodes: int = Field(0, description="Stop after this many episodes (0: until stopped).")
    test_every: int = Field(10, description="Every N-th episode is a test episode without noise (0: never).")
    weights_timeout: float = Field(120.0, description="Seconds to wait for the first weights.")
    sim_self_collision: bool = False
    engine: Engine = Field(
        DEFAULT_ENGINE, description="sim env: the cloth's physics; mujoco: a cloth whose layers collide, for "
        "flattening (docs/sim.md). Demonstrations must come from the same engine.")

