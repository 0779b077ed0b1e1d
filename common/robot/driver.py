"""The driver interface: the part of the ur_rtde API (RTDEControlInterface / RTDEReceiveInterface) the
gateway's motion needs, plus the gripper. The simulated UR5e and the real one implement the same
calls, so the gateway's motion code is one code path for both.

Poses are ur_rtde's: [x, y, z, rx, ry, rz], metres and an axis-angle rotation, robot base frame.
"""

from __future__ import annotations

from typing import Protocol

TOOL_DOWN = (3.141592653589793, 0.0, 0.0)
"""The tool pointing straight down (rotation of π about x), as the paper's top grasps are made."""


class ProtectiveStop(RuntimeError):
    """The robot controller stopped the arm (a collision, a joint limit): it must be recovered on the
    teach pendant (or with `unlockProtectiveStop` after the cause is cleared) before it moves again."""


class RobotDriver(Protocol):
    def moveL(self, pose: list, speed: float = 0.25, acceleration: float = 1.2,
              asynchronous: bool = False) -> bool:
        """Move the tool along a straight line to ``pose``, or through a blended path (ur_rtde's
        overload: rows of [x, y, z, rx, ry, rz, speed, acceleration, blend]); False if stopped."""

    def stopL(self, acceleration: float = 10.0, asynchronous: bool = False) -> None:
        """Decelerate a running moveL to a stop (callable from another thread)."""

    def getActualTCPPose(self) -> list[float]: ...

    def getActualQ(self) -> list[float]: ...

    def isProtectiveStopped(self) -> bool: ...

    def isPoseWithinSafetyLimits(self, pose: list) -> bool:
        """Whether the arm can reach ``pose`` within its safety limits (the controller's IK); the gateway
        refuses a command with a waypoint it cannot reach before anything moves."""

    def grip(self) -> bool:
        """Close the gripper; True if it holds something (it did not close completely)."""

    def release(self) -> None: ...

    def gripper_width(self) -> float:
        """Opening between the fingers (m)."""
