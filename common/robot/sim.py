"""The simulated UR5e behind the driver interface: a cloth world (either engine) whose gripper and arm
follow moveL.

moveL drives the end effector along the line at the requested speed, one physics step of the cloth
at a time (PyBullet's 240 Hz, MuJoCo's 500 Hz), the arm's IK every `SimConfig.ik_every` steps; a
stopL from another thread ends the move at the next step. On PyBullet the arm is the world's own; on
an engine without one (MuJoCo's) the driver keeps the same UR5e in a PyBullet client of its own, so
poses, joints, reachability and the camera's view of the arm read the same on both.

grip() closes on the cloth node nearest the fingers if there is one within the grasp radius and 1 cm
of the fingers' height (the fingers then close on that node, as the simulator's primitive grasps),
and reports an empty grip otherwise.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass, field

import numpy as np

from common.sim import ur5e
from common.sim.camera import SimCamera
from common.sim.engine import ClothEngine, DrivenCloth
from common.sim.world import DOWN, ArmKinematics, ClothWorld

GRIP_REACH_Z = 0.01
"""How far below the open fingers a cloth node can be and still be grasped (m)."""
FINGER_GAP = 0.002
"""Width the fingers report when they closed on the cloth (its thickness)."""


def rotvec_to_quat(r) -> np.ndarray:
    r = np.asarray(r, float)
    angle = float(np.linalg.norm(r))
    if angle < 1e-12:
        return np.array([0.0, 0.0, 0.0, 1.0])
    return np.concatenate([r / angle * np.sin(angle / 2), [np.cos(angle / 2)]])


def quat_to_rotvec(q) -> np.ndarray:
    q = np.asarray(q, float) / np.linalg.norm(q)
    if q[3] < 0:
        q = -q
    angle = 2 * np.arccos(np.clip(q[3], -1.0, 1.0))
    s = np.sqrt(max(1 - q[3] * q[3], 0.0))
    return np.zeros(3) if s < 1e-12 else q[:3] / s * angle


@dataclass
class Board:
    """A chessboard on the flange, as a calibration target: ``inner`` (columns, rows) inner corners of
    ``square`` metres, at ``T_tcp_target`` from the tool centre point (target z out of the board)."""

    inner: tuple[int, int] = (7, 5)
    square: float = 0.025
    T_tcp_target: np.ndarray = field(default_factory=lambda: np.array(
        [[1, 0, 0, -0.27], [0, 1, 0, -0.05], [0, 0, 1, 0.0], [0, 0, 0, 1.0]]))

    def quads(self, T_base_tcp: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
        """The white board and its black squares as (corners (4, 3), colour) in the base frame."""
        cols, rows = self.inner
        T = T_base_tcp @ self.T_tcp_target
        to_base = lambda pts: np.asarray(pts, float) @ T[:3, :3].T + T[:3, 3]  # noqa: E731
        q = self.square
        out = [(to_base([[-2 * q, -2 * q, 0], [(cols + 1) * q, -2 * q, 0], [(cols + 1) * q, (rows + 1) * q, 0],
                         [-2 * q, (rows + 1) * q, 0]]), np.array([250.0, 250.0, 250.0]))]
        for i in range(-1, cols):
            for j in range(-1, rows):
                if (i + j) % 2 == 0:
                    sq = np.array([[i, j, 0], [i + 1, j, 0], [i + 1, j + 1, 0], [i, j + 1, 0]], float) * q
                    out.append((to_base(sq), np.array([10.0, 10.0, 10.0])))
        return out


class SimDriver:
    def __init__(self, world: ClothEngine, env=None, board: Board | None = None) -> None:
        """``world``: the cloth whose gripper this driver moves (an engine that is a `DrivenCloth`);
        ``env``: the `ClothEnv` the world belongs to, for `reset` (a new start state by seed);
        ``board``: a calibration chessboard on the flange, drawn in the camera's frames."""
        self.env, self.board = env, board
        self.arm: ArmKinematics  # the world's, or this driver's own (`_attach`)
        self._own_arm: ArmKinematics | None = None
        self._attach(world)
        self.camera = SimCamera.overhead(world.config)
        self._stop = threading.Event()
        self.protective_stop = False
        self.moving = False

    def _attach(self, world: ClothEngine) -> None:
        if not isinstance(world, DrivenCloth):
            raise ValueError(f"the {world.config.engine} engine's gripper cannot be driven step by step "
                             "(it is not a common.sim.engine.DrivenCloth)")
        self.world: DrivenCloth = world
        if isinstance(world, ClothWorld):
            self.arm = world.kinematics
        else:  # an engine without an arm: the UR5e beside it, at home with the gripper at its tool, as
            # PyBullet's world starts every episode
            if self._own_arm is None:
                self._own_arm = ArmKinematics.standalone()
            self._own_arm.set_joints(ur5e.HOME_Q)
            world.approach(self._own_arm.tcp_position())
            self.arm = self._own_arm

    def close(self) -> None:
        """Free the arm's own client, if this driver made one (the world is its env's to close)."""
        if self._own_arm is not None:
            self._own_arm.close()
            self._own_arm = None

    # --- motion -----------------------------------------------------------------------------------

    def moveL(self, pose: list, speed: float = 0.25, acceleration: float = 1.2,
              asynchronous: bool = False) -> bool:
        """A pose, or (as ur_rtde's overload) a path of [x, y, z, rx, ry, rz, speed, acceleration, blend]
        rows moved through as one blended motion."""
        w, c, arm = self.world, self.world.config, self.arm
        self._stop.clear()
        start = np.asarray(w.effector, float)
        last = pose[-1] if len(pose) and isinstance(pose[0], (list, tuple, np.ndarray)) else pose
        orientation = tuple(rotvec_to_quat(last[3:6]).tolist()) if len(last) >= 6 else DOWN
        if len(pose) and isinstance(pose[0], (list, tuple, np.ndarray)):  # a path: each row at its speed
            pieces, prev = [], start
            for row in pose:
                q = np.asarray(row[:3], float)
                v = float(row[6]) if len(row) > 6 else speed
                n = max(int(round(np.linalg.norm(q - prev) / max(v, 1e-6) / c.dt)), 1)
                pieces.append(prev + (q - prev) * (np.arange(1, n + 1) / n)[:, None])
                prev = q
            path = np.vstack(pieces)
        else:  # one line with a smooth start and stop
            target = np.asarray(pose[:3], float)
            count = max(int(np.linalg.norm(target - start) / max(speed, 1e-6) / c.dt), 1)
            s = np.linspace(0, 1, count + 1)[1:]
            s = s * s * (3 - 2 * s)
            path = start + (target - start) * s[:, None]
        self.moving = True
        try:
            for k, pos in enumerate(path):
                if self._stop.is_set():
                    return False
                if k % c.ik_every == 0 or k == len(path) - 1:
                    arm.ik(pos, orientation)
                w.drive(pos)
        finally:
            self.moving = False
        return True

    def stopL(self, acceleration: float = 10.0, asynchronous: bool = False) -> None:
        self._stop.set()

    def settle(self, seconds: float = 0.25) -> None:
        self.world.settle(seconds)

    def reset(self, seed: int) -> None:
        """A new episode's cloth (the env's start state for ``seed``); only a simulated cell can do this."""
        if self.env is None:
            raise RuntimeError("this SimDriver was made without its env: it cannot reset the cloth")
        self.env.reset(seed=seed)
        self._attach(self.env.world)

    def frames(self) -> tuple[np.ndarray, np.ndarray]:
        """(RGB, depth in mm) of the overhead camera, with the arm (and the board, if any) drawn."""
        w = self.world
        quads = self.board.quads(self.tcp_matrix()) if self.board is not None else None
        return self.camera.render(w.nodes(), w.faces, self.arm.arm_points(), quads)

    def tcp_matrix(self) -> np.ndarray:
        import pybullet as p

        pos, quat = self.arm.tcp_pose()
        T = np.eye(4)
        T[:3, :3] = np.asarray(p.getMatrixFromQuaternion(quat.tolist())).reshape(3, 3)
        T[:3, 3] = pos
        return T

    # --- state ------------------------------------------------------------------------------------

    def getActualTCPPose(self) -> list[float]:
        pos, quat = self.arm.tcp_pose()
        return [*pos.tolist(), *quat_to_rotvec(quat).tolist()]

    def getActualQ(self) -> list[float]:
        return self.arm.joint_positions().tolist()

    def isPoseWithinSafetyLimits(self, pose: list) -> bool:
        """Whether the simulated arm's inverse kinematics reaches ``pose``'s position with the tool down
        (within 1 cm), as ur_rtde's call of this name asks the real controller."""
        from common.sim.engine import Unreachable

        try:
            self.arm.check_reachable([np.asarray(pose[:3], float)])
        except Unreachable:
            return False
        return True

    def getInverseKinematics(self, pose: list, qnear: list | None = None) -> list[float]:
        """Joint positions that put the tool at ``pose``'s position pointing down, solved from ``qnear``
        (default: where the arm is), as ur_rtde's call of this name; the arm is left where it was."""
        arm = self.arm
        saved = arm.joint_positions()
        try:
            if qnear is not None:
                arm.set_joints(qnear)
            arm.ik(np.asarray(pose[:3], float))
            return arm.joint_positions().tolist()
        finally:
            arm.set_joints(saved)

    def isProtectiveStopped(self) -> bool:
        return self.protective_stop

    # --- gripper ----------------------------------------------------------------------------------

    def grip(self) -> bool:
        w = self.world
        fingers = self.arm.tcp_position()  # where the arm put the fingers (the held body trails it by a few mm)
        nodes = w.nodes()
        node = w.pick_node(fingers, nodes)
        if node is None or not (fingers[2] - GRIP_REACH_Z <= nodes[node, 2] <= fingers[2] + GRIP_REACH_Z):
            return False
        # the cloth between the fingers is the mesh node nearest them: the fingers close on it (as the
        # simulator's own primitive grasps), so that it travels at the tool point and lands at p_p
        w.approach(nodes[node])
        w.grasp(node)
        return True

    def release(self) -> None:
        self.world.release()

    def gripper_width(self) -> float:
        return FINGER_GAP if self.world.held else 0.0
