"""The PyBullet cloth world: a table, a UR5e, and a square cloth, with the grasp-and-place primitive.

Everything is in the robot base frame (metres): the table top is z = 0 and the cloth starts centred
on `SimConfig.centre`. The grasp follows the paper: soft-body anchors between the cloth node at the
grasp point and the end effector; release removes them. The end effector is a small collision-free
body held by a fixed constraint; the UR5e follows it through IK at every control step, so an action
the arm cannot reach is refused before anything moves.
"""

from __future__ import annotations

import atexit
import contextlib
import logging
import math
import os
import shutil
import sys
import tempfile
from functools import lru_cache
from pathlib import Path

import numpy as np


def _libc_flush() -> None:
    try:
        import ctypes

        ctypes.CDLL(None).fflush(None)
    except (OSError, AttributeError):  # no C library to flush (not Linux or macOS): nothing buffered there
        pass


@contextlib.contextmanager
def _quiet_c_stdout():
    """Send file descriptors 1 and 2 to /dev/null for the duration (with ``HGCR_SIM_CHATTER=1``, both
    to stderr): PyBullet's C code prints "pybullet build time: …" on stderr when imported and
    "argv[0]=" on stdout when a client connects, noise on a user's terminal that would also corrupt
    the one-JSON-line output of `--json` commands. (Python's own errors are raised after the
    descriptors are back.)"""
    sys.stdout.flush()
    sys.stderr.flush()
    saved = [os.dup(1), os.dup(2)]
    chatter = os.environ.get("HGCR_SIM_CHATTER") == "1"
    sink = os.dup(2) if chatter else os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(sink, 1)
        if not chatter:
            os.dup2(sink, 2)
        yield
    finally:
        _libc_flush()  # C's stdout buffer goes where fd 1 points now, not at exit to the terminal
        for fd, keep in zip((1, 2), saved):
            os.dup2(keep, fd)
            os.close(keep)
        os.close(sink)


with _quiet_c_stdout():
    import pybullet as p
import pybullet_data  # noqa: E402  (after pybullet, whose import prints on C's stdout)
from pybullet_utils.bullet_client import BulletClient  # noqa: E402

from common.sim import cloth, ur5e  # noqa: E402
from common.sim.engine import (  # noqa: E402
    GraspOutcome,
    SimConfig,
    SimulationError,
    Unreachable,
    arc_path,
    line_path,
)

log = logging.getLogger(__name__)



@lru_cache(maxsize=1)
def _assets() -> str:
    """A folder for the generated URDF and OBJ files, removed at exit by the process that made it
    (every worker process makes some: thousands piled up in /tmp otherwise). A process killed by a
    signal cannot remove its own; its pid is in the name, and the next process sweeps it."""
    _sweep_orphans()
    folder, owner = tempfile.mkdtemp(prefix=f"hgcr-sim-{os.getpid()}-"), os.getpid()

    def remove() -> None:  # only in the process that made it: a forked child shares the folder
        if os.getpid() == owner:
            shutil.rmtree(folder, ignore_errors=True)

    atexit.register(remove)
    return folder


@lru_cache(maxsize=1)
def _sweep_orphans(tmp: str | None = None) -> int:
    """Remove ``hgcr-sim-<pid>-*`` folders whose process is gone (once per process); returns how many."""
    removed = 0
    for path in Path(tmp or tempfile.gettempdir()).glob("hgcr-sim-*-*"):
        pid = path.name.split("-")[2]
        if not pid.isdigit() or int(pid) == os.getpid() or _alive(int(pid)):
            continue
        try:
            if path.stat().st_uid != os.getuid():
                continue
        except OSError:  # another process swept it first
            continue
        shutil.rmtree(path, ignore_errors=True)
        removed += 1
    if removed:
        log.info("removed %d simulator asset folders of processes that are gone", removed)
    return removed


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process
        return True
    return True


@lru_cache(maxsize=1)
def _arm_urdf() -> str:
    return str(ur5e.write_urdf(_assets()))


DOWN = p.getQuaternionFromEuler((math.pi, 0.0, 0.0))


class ArmKinematics:
    """The UR5e's kinematics in a PyBullet client: the tool centre point, the joints, inverse kinematics
    with the tool pointing down, reachability. The arm is collision-free and set by joint states (a
    position-controlled UR at these speeds), so it moves nothing else in its client. PyBullet's cloth
    world holds one beside its cloth; a cloth engine without an arm gets one in a client of its own
    (`standalone`), so the simulated robot reads and checks poses the same way on every engine."""

    def __init__(self, pb: BulletClient, arm: ur5e.Arm) -> None:
        self.pb, self.arm = pb, arm
        self._owned = False

    @classmethod
    def load(cls, pb: BulletClient) -> ArmKinematics:
        """Load the arm into ``pb`` at the base frame's origin, in its home pose."""
        body = pb.loadURDF(_arm_urdf(), useFixedBase=True)
        names = {pb.getJointInfo(body, j)[12].decode(): j for j in range(pb.getNumJoints(body))}
        for link in range(-1, pb.getNumJoints(body)):
            pb.setCollisionFilterGroupMask(body, link, 0, 0)  # kinematic: never touches the cloth
        arm = ur5e.Arm(body=body, joints=tuple(range(6)), tcp_link=names["tcp"], flange_link=names["flange"])
        for j, q in zip(arm.joints, ur5e.HOME_Q):
            pb.resetJointState(body, j, q)
        return cls(pb, arm)

    @classmethod
    def standalone(cls) -> ArmKinematics:
        """An arm in a PyBullet client of its own (disconnected by `close`)."""
        with _quiet_c_stdout():
            pb = BulletClient(connection_mode=p.DIRECT)
        kin = cls.load(pb)
        kin._owned = True
        return kin

    def tcp_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """(position, quaternion x, y, z, w) of the tool centre point."""
        state = self.pb.getLinkState(self.arm.body, self.arm.tcp_link, computeForwardKinematics=True)
        return np.asarray(state[4]), np.asarray(state[5])

    def tcp_position(self) -> np.ndarray:
        return np.asarray(self.pb.getLinkState(self.arm.body, self.arm.tcp_link, computeForwardKinematics=True)[4])

    def arm_points(self) -> np.ndarray:
        """World positions (M, 3) along the arm from the fingertips up to the base: what a camera above
        the table sees of it (the simulated camera draws them over the cloth)."""
        pb, arm = self.pb, self.arm
        links = [arm.tcp_link, arm.flange_link] + [j for j in reversed(arm.joints)]
        pts = [np.asarray(pb.getLinkState(arm.body, link, computeForwardKinematics=True)[4]) for link in links]
        pts.append(np.asarray(pb.getBasePositionAndOrientation(arm.body)[0]))
        return np.stack(pts)

    def joint_positions(self) -> np.ndarray:
        return np.array([self.pb.getJointState(self.arm.body, j)[0] for j in self.arm.joints])

    def set_joints(self, q) -> None:
        for j, qj in zip(self.arm.joints, q):
            self.pb.resetJointState(self.arm.body, j, qj)

    def ik(self, target: np.ndarray, orientation: tuple[float, ...] | None = None) -> float:
        """Put the arm at the IK solution for ``target`` (tool ``orientation``, a quaternion, pointing
        down by default); return the remaining tcp error (m)."""
        pb, arm = self.pb, self.arm
        orientation = DOWN if orientation is None else orientation
        err = math.inf
        for _ in range(4):  # PyBullet's IK stops early far from home; restarting from its answer converges
            q = pb.calculateInverseKinematics(arm.body, arm.tcp_link, target.tolist(), list(orientation),
                                              maxNumIterations=50, residualThreshold=1e-4)
            for j, qj in zip(arm.joints, q):
                pb.resetJointState(arm.body, j, qj)
            err = float(np.linalg.norm(self.tcp_position() - target))
            if err < 1e-3:
                break
        return err

    def check_reachable(self, points: list[np.ndarray], tol: float = 0.01) -> None:
        """`Unreachable` unless the tool reaches every point pointing down; the arm is left where it was."""
        saved = self.joint_positions()
        try:
            for pt in points:
                err = self.ik(np.asarray(pt, float))
                if err > tol:
                    raise Unreachable(f"the UR5e cannot reach {np.round(pt, 3).tolist()} "
                                      f"(IK leaves {err * 1000:.0f} mm)")
        finally:
            self.set_joints(saved)

    def close(self) -> None:
        if self._owned:
            try:
                self.pb.disconnect()
            except p.error:
                pass
            self._owned = False


class ClothWorld:
    """One PyBullet client holding the table, the arm and the cloth."""

    def __init__(self, config: SimConfig | None = None) -> None:
        self.config = config or SimConfig()
        self.faces = cloth.grid_faces(self.config.n)
        self.corners = cloth.corner_nodes(self.config.n)
        self._client: BulletClient | None = None
        self.steps = 0
        self._anchors: list[int] = []
        self._target = np.zeros(3)
        self._obj = cloth.write_obj(self.config.n, self.config.side, _assets())

    @property
    def pb(self) -> BulletClient:
        """The physics client of the current episode (a new one at each `reset`)."""
        if self._client is None:
            raise RuntimeError("the cloth world has no physics client: reset() it first (or it was closed)")
        return self._client

    # --- building ---------------------------------------------------------------------------------

    def reset(self, offset_xy: tuple[float, float] = (0.0, 0.0), yaw: float = 0.0) -> None:
        """Rebuild the world from scratch in a new physics client: `resetSimulation` alone leaves
        state behind in PyBullet's deformable solver, and the same seed then diverges."""
        c = self.config
        self.close()
        with _quiet_c_stdout():
            self._client = pb = BulletClient(connection_mode=p.DIRECT)
        pb.resetSimulation(p.RESET_USE_DEFORMABLE_WORLD)
        pb.setGravity(0, 0, -9.81)
        pb.setPhysicsEngineParameter(fixedTimeStep=c.dt, numSubSteps=0, deterministicOverlappingPairs=1)
        pb.setAdditionalSearchPath(pybullet_data.getDataPath())
        self.table = pb.loadURDF("plane.urdf")
        self.kinematics = ArmKinematics.load(pb)
        self.arm = self.kinematics.arm
        pos = (c.centre[0] + offset_xy[0], c.centre[1] + offset_xy[1], c.margin + 0.001)
        self.cloth = pb.loadSoftBody(
            str(self._obj), basePosition=pos, baseOrientation=pb.getQuaternionFromEuler((0, 0, yaw)),
            mass=c.mass, useNeoHookean=0, useBendingSprings=1, useMassSpring=1,
            springElasticStiffness=c.spring_k, springDampingStiffness=c.spring_c,
            springBendingStiffness=0.0, useSelfCollision=int(c.self_collision),
            frictionCoeff=c.friction, useFaceContact=1, collisionMargin=c.margin,
        )
        home = self.tcp_position()
        self.gripper = pb.createMultiBody(
            0.1, pb.createCollisionShape(p.GEOM_SPHERE, radius=0.004), basePosition=home
        )
        pb.setCollisionFilterGroupMask(self.gripper, -1, 0, 0)
        self._hold = pb.createConstraint(self.gripper, -1, -1, -1, p.JOINT_FIXED, (0, 0, 0),
                                         (0, 0, 0), home)
        self._target = np.asarray(home)
        self._anchors = []
        self.steps = 0
        self._step(int(0.25 / c.dt))

    # --- reading ----------------------------------------------------------------------------------

    def nodes(self) -> np.ndarray:
        """Cloth node positions (N, 3) in the base frame."""
        return np.asarray(self.pb.getMeshData(self.cloth, -1, flags=p.MESH_DATA_SIMULATION_MESH)[1])

    def tcp_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """(position, quaternion x, y, z, w) of the tool centre point."""
        return self.kinematics.tcp_pose()

    def tcp_position(self) -> np.ndarray:
        return self.kinematics.tcp_position()

    def arm_points(self) -> np.ndarray:
        return self.kinematics.arm_points()

    def joint_positions(self) -> np.ndarray:
        return self.kinematics.joint_positions()

    # --- moving -----------------------------------------------------------------------------------

    def _ik(self, target: np.ndarray, orientation: tuple[float, ...] = DOWN) -> float:
        return self.kinematics.ik(target, orientation)

    def check_reachable(self, points: list[np.ndarray], tol: float = 0.01) -> None:
        self.kinematics.check_reachable(points, tol)

    def _step(self, count: int) -> None:
        pb = self.pb
        for _ in range(count):
            pb.stepSimulation()
        self.steps += count

    def _follow(self, path: np.ndarray) -> None:
        """Drive the end effector through ``path`` (K, 3), one control step per row."""
        pb, c = self.pb, self.config
        for k, pos in enumerate(path):
            pb.changeConstraint(self._hold, pos.tolist(), maxForce=100)
            if k % c.ik_every == 0 or k == len(path) - 1:
                self._ik(pos)
            pb.stepSimulation()
        self.steps += len(path)
        if len(path):
            self._target = path[-1]

    def _line(self, start: np.ndarray, end: np.ndarray) -> np.ndarray:
        return line_path(self.config, start, end)

    def _arc(self, start: np.ndarray, end: np.ndarray) -> np.ndarray:
        return arc_path(self.config, start, end)

    def release_height(self, xy: np.ndarray, nodes: np.ndarray) -> float:
        """Lowest safe release height over ``xy``: just above the highest cloth layer there."""
        c = self.config
        near = np.linalg.norm(nodes[:, :2] - xy, axis=1) < 2 * c.edge
        top = float(nodes[near, 2].max()) if near.any() else 0.0
        return top + 2 * c.margin + c.release_clearance

    def pick_node(self, g_t: np.ndarray, nodes: np.ndarray) -> int | None:
        """The node a gripper descending on g_t closes on: of the nodes within `grasp_radius`, the
        one nearest g_t (in the upper layer, where layers are simulated)."""
        d = np.linalg.norm(nodes[:, :2] - g_t[:2], axis=1)
        near = np.flatnonzero(d < self.config.grasp_radius)
        if near.size == 0:
            return None
        if not self.config.self_collision:  # layers interpenetrate: there is no "upper" one
            return int(near[np.argmin(d[near])])
        z = nodes[near, 2]
        top = near[z >= z.max() - 2 * self.config.margin]  # the upper layer, as fingers close on it
        return int(top[np.argmin(d[top])])

    def grasp_place(self, g_t: np.ndarray, p_p: np.ndarray) -> GraspOutcome:
        """The action primitive: above g_t, descend, grasp, lift and carry to p_p, lower, release,
        move away and let the cloth settle."""
        c = self.config
        g_t, p_p = np.asarray(g_t, float), np.asarray(p_p, float)
        nodes = self.nodes()
        node = self.pick_node(g_t, nodes)
        grasp = nodes[node].copy() if node is not None else np.array([g_t[0], g_t[1], c.margin])
        place = np.array([p_p[0], p_p[1], max(p_p[2], self.release_height(p_p[:2], nodes))])
        self.check_reachable([grasp + (0, 0, 0.05), grasp, place, place + (0, 0, 0.05)])
        start_steps = self.steps
        outcome = GraspOutcome(node=node)
        self.approach(grasp)
        if node is not None:
            self.grasp(node, nodes)
        else:
            outcome.notes.append("no cloth under the grasp point")
        self.move_arc(place)
        self.release()
        self.move_line(place + (0, 0, 0.05))
        self._step(int(c.settle_s / c.dt))
        outcome.sim_steps = self.steps - start_steps
        self.check_physics()
        return outcome

    # The primitive's parts, public so that tests and the simulated robot can use them one by one.

    def approach(self, point: np.ndarray) -> None:
        """Bring the open gripper to ``point`` from above. The cloth is at rest and untouched on the
        way down, so this costs no physics steps."""
        point = np.asarray(point, float)
        self._ik(point + (0, 0, 0.05))
        self.pb.changeConstraint(self._hold, point.tolist(), maxForce=100)
        self.pb.resetBasePositionAndOrientation(self.gripper, point.tolist(), (0, 0, 0, 1))
        self._ik(point)
        self._target = point

    def grasp(self, node: int, nodes: np.ndarray | None = None) -> None:
        """Close the gripper on cloth node ``node`` (a soft-body anchor to the end effector), and
        on the nodes within `pinch_radius` of it (``nodes``: the positions they are taken from)."""
        if self._anchors:
            raise RuntimeError("the gripper already holds the cloth")
        held = [int(node)]
        if self.config.pinch_radius > 0:
            nodes = self.nodes() if nodes is None else nodes
            d = np.linalg.norm(nodes[:, :2] - nodes[node, :2], axis=1)
            held += [int(k) for k in np.flatnonzero(d < self.config.pinch_radius) if k != node]
        self._anchors = [self.pb.createSoftBodyAnchor(self.cloth, k, self.gripper, -1) for k in held]

    @property
    def held(self) -> int:
        """How many cloth nodes the gripper holds."""
        return len(self._anchors)

    def release(self) -> None:
        for anchor in self._anchors:
            self.pb.removeConstraint(anchor)
        self._anchors = []

    def drive(self, pos: np.ndarray) -> None:
        """One control step with the end effector at ``pos`` (the arm follows by the caller's IK)."""
        self.pb.changeConstraint(self._hold, pos.tolist(), maxForce=100)
        self.pb.stepSimulation()
        self.steps += 1
        self._target = pos

    @property
    def effector(self) -> np.ndarray:
        """Where the end effector was last driven (a move starts there)."""
        return np.asarray(self._target, float)

    def move_arc(self, target: np.ndarray) -> None:
        self._follow(self._arc(self._target, np.asarray(target, float)))

    def move_line(self, target: np.ndarray) -> None:
        self._follow(self._line(self._target, np.asarray(target, float)))

    @property
    def gripper_position(self) -> np.ndarray:
        return np.asarray(self.pb.getBasePositionAndOrientation(self.gripper)[0])

    def settle(self, seconds: float) -> None:
        self._step(int(seconds / self.config.dt))
        self.check_physics()

    def check_physics(self) -> None:
        """Raise SimulationError if the cloth holds NaN, left the table, or is still flying."""
        now = self.nodes()
        c = self.config
        if not np.isfinite(now).all():
            raise SimulationError("cloth node positions became NaN")
        centre = np.asarray(c.centre)
        if np.abs(now[:, :2] - centre).max() > 3 * c.table_half or now[:, 2].min() < -0.05:
            raise SimulationError("the cloth left the table")
        probe = self.nodes()
        self._step(1)
        speed = np.linalg.norm(self.nodes() - probe, axis=1).max() / c.dt
        if speed > c.max_node_speed:
            raise SimulationError(f"cloth nodes move at {speed:.0f} m/s after settling: exploded")

    def close(self) -> None:
        if self._client is not None:
            try:
                self._client.disconnect()
            except p.error:
                pass
            self._client = None


def record(settings: None = None) -> dict[str, str]:
    """PyBullet's cloth is `SimConfig`'s, whose defaults datasets have always had: nothing more."""
    if settings is not None:
        raise ValueError("PyBullet's cloth has no settings beyond SimConfig's")
    return {}


def check_recorded(metadata: dict[str, str], what: str) -> None:
    """Every dataset recorded on PyBullet's cloth is this one's (its settings are `SimConfig`'s)."""
