"""Settings of `hgcr gateway`: CLI flags over HGCR_* environment variables over a --config file."""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from common.robot.safety import SafetyLimits
from common.settings import Settings
from common.sim.engine import DEFAULT_ENGINE, Engine
from common.workers import default_worker

_LIMITS = SafetyLimits()


class GatewaySettings(Settings):
    run: str = "default"
    worker: str = Field(default_factory=lambda: default_worker(),
                        description="Worker id of this gateway (its liveliness token and metrics).")
    robot: str = Field("ur5e", description="Robot id: robot/<robot>/{command,result,state,stop}.")
    driver: Literal["sim", "ur5e"] = Field("sim", description="sim: a simulated cloth world with the UR5e behind "
                                           "the ur_rtde-shaped driver interface; ur5e: the real arm (ur_rtde) "
                                           "and its RG2 (Modbus TCP).")
    engine: Engine = Field(DEFAULT_ENGINE, description="sim driver: the cloth's physics (mujoco: a cloth whose "
                           "layers collide, the engine flattening learns on; docs/sim.md).")
    ur_host: str = Field("", description="ur5e driver: the robot's address (RTDE).")
    rg2_host: str = Field("", description="ur5e driver: the OnRobot Compute Box's address (Modbus TCP, port 502).")
    task: str = Field("diagonal-fold", description="The sim driver's cloth task (its start pose).")
    seed: int = Field(0, description="The sim driver's start pose.")
    box_low: tuple[float, float, float] = Field(_LIMITS.box_low, description="Workspace box, low corner (m, base frame).")
    box_high: tuple[float, float, float] = Field(_LIMITS.box_high, description="Workspace box, high corner.")
    max_speed: float = Field(_LIMITS.max_speed, description="Tool speed cap (m/s).")
    max_acceleration: float = Field(_LIMITS.max_acceleration, description="Tool acceleration cap (m/s²).")
    speed: float = Field(0.2, description="Tool speed of an action that names none (m/s).")
    command_timeout: float = Field(_LIMITS.timeout_s, description="Commands older than this are refused (s).")
    state_hz: float = Field(10.0, description="How often robot/<robot>/state is put.")
    retreat: tuple[float, float, float] | None = Field(
        (-0.15, 0.0, 0.40), description="Where the tool waits between actions, out of the camera's view (m, base "
        "frame); the default clears the simulated overhead camera: measure yours.")
    board: bool = Field(False, description="sim driver: a calibration chessboard on the flange (7×5 inner "
                        "corners, 25 mm squares), drawn in the camera's frames, for `hgcr calibrate`.")
    move_z_max: float = Field(0.5, description="Highest tool position of a plain move (calibration poses).")
    camera: str = Field("top", description="sim driver: the camera id of its frames (camera/<camera>/…).")
    camera_hz: float = Field(5.0, description="sim driver: frames per second while idle (and after every move).")
    commander: str = Field("robot", description="Liveliness kind of the commanding process (the robot actor): "
                           "when the last one leaves during a move, the gateway stops and holds.")

    def limits(self) -> SafetyLimits:
        return SafetyLimits(self.box_low, self.box_high, self.max_speed, self.max_acceleration, self.command_timeout,
                            self.move_z_max)
