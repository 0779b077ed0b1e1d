"""The real UR5e behind the driver interface: `ur_rtde` (RTDEControlInterface / RTDEReceiveInterface)
for the arm, the RG2 over Modbus TCP for the gripper.

The gateway's motion calls go through unchanged (moveL with a pose or a blended path, stopL,
getActualTCPPose, getActualQ); a protective stop is reported by `isProtectiveStopped` and answered
with the recovery to follow, never retried automatically.
"""

from __future__ import annotations

import logging
from typing import Any

from common.robot.driver import ProtectiveStop
from common.robot.rg2 import RG2

log = logging.getLogger(__name__)


class UR5eDriver:
    def __init__(self, host: str, gripper: RG2 | None = None, gripper_host: str | None = None,
                 control: Any = None, receive: Any = None, grip_force_n: float = 20.0) -> None:
        """``control`` / ``receive``: the RTDE interfaces, made from ``host`` unless given."""
        if control is None or receive is None:
            import rtde_control
            import rtde_receive

            try:
                control = control or rtde_control.RTDEControlInterface(host)
                receive = receive or rtde_receive.RTDEReceiveInterface(host)
            except RuntimeError as e:
                raise ConnectionError(f"cannot reach the UR5e's RTDE interface at {host}: {e}; is the robot on, in "
                                      "remote control mode, and is this host allowed in its network settings?") from None
        self.control, self.receive = control, receive
        self.gripper = gripper if gripper is not None else (RG2(gripper_host) if gripper_host else None)
        self.grip_force_n = grip_force_n

    def moveL(self, pose: list, speed: float = 0.25, acceleration: float = 1.2, asynchronous: bool = False) -> bool:
        if self.isProtectiveStopped():
            raise ProtectiveStop("the UR5e is in a protective stop: clear the cause, then unlock it on the teach "
                                 "pendant before sending commands again")
        if len(pose) and isinstance(pose[0], (list, tuple)):
            done = self.control.moveL([list(map(float, row)) for row in pose], asynchronous)
        else:
            done = self.control.moveL(list(map(float, pose)), float(speed), float(acceleration), asynchronous)
        return bool(done) and not self.isProtectiveStopped()

    def stopL(self, acceleration: float = 10.0, asynchronous: bool = False) -> None:
        self.control.stopL(float(acceleration), asynchronous)

    def getActualTCPPose(self) -> list[float]:
        return list(self.receive.getActualTCPPose())

    def getActualQ(self) -> list[float]:
        return list(self.receive.getActualQ())

    def isProtectiveStopped(self) -> bool:
        return bool(self.receive.isProtectiveStopped())

    def getInverseKinematics(self, pose: list, qnear: list | None = None) -> list[float]:
        """The controller's IK solution for ``pose`` nearest ``qnear`` (ur_rtde's)."""
        pose = list(map(float, pose))
        return list(self.control.getInverseKinematics(pose, list(map(float, qnear))) if qnear is not None
                    else self.control.getInverseKinematics(pose))

    def isPoseWithinSafetyLimits(self, pose: list) -> bool:
        """The controller's own check: inverse kinematics and the safety configuration (joint limits,
        planes) for ``pose``."""
        return bool(self.control.isPoseWithinSafetyLimits(list(map(float, pose))))

    def grip(self) -> bool:
        if self.gripper is None:
            raise RuntimeError("no gripper configured (gripper_host)")
        return self.gripper.grip(self.grip_force_n)

    def release(self) -> None:
        if self.gripper is not None:
            self.gripper.open()

    def gripper_width(self) -> float:
        return self.gripper.status().width_m if self.gripper is not None else 0.0

    def close(self) -> None:
        for closer in (getattr(self.control, "stopScript", None), getattr(self.control, "disconnect", None),
                       getattr(self.receive, "disconnect", None)):
            if closer is not None:
                try:
                    closer()
                except RuntimeError:
                    log.debug("close failed", exc_info=True)
        if self.gripper is not None:
            self.gripper.close()
