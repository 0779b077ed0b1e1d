"""MuJoCo's flex cloth behind `ClothWorld`'s interface: a cloth whose layers collide.

PyBullet's cloth, with self-collision off, lets crumpled layers pass through each other, and its own
self-collision explodes (docs/sim.md); flattening then depends on which of several overlapping nodes
the gripper closes on. MuJoCo's 2-d flex keeps the layers apart (they rest at twice the vertex radius),
repeats bit for bit and costs about what PyBullet's cloth does per action (docs/training.md, "What
limits flattening"). `SimConfig(engine="mujoco")` selects it. The cloth is the project's (n × n nodes,
side, mass; edges of fixed length, no bending stiffness), the primitive `ClothWorld.grasp_place`'s,
grasping the top node within `grasp_radius`. There is no arm here: the env's reachability check is
PyBullet's; the simulated robot (common/robot/sim.py) drives this cloth's gripper step by step
(`approach`, `grasp`, `drive`, `release`, as `ClothWorld`'s) and keeps its UR5e's kinematics in a
PyBullet client of its own.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, fields, replace
from typing import Any

import numpy as np

from common.sim import cloth
from common.sim.engine import GraspOutcome, SimConfig, SimulationError, arc_path, line_path


@dataclass(frozen=True)
class FlexConfig:
    """MuJoCo settings of the cloth; the defaults were stable in every run of docs/training.md."""

    radius: float = 0.003
    """Vertex radius (m): layers rest 2 × radius apart."""
    friction: float = 0.6
    """Cloth–table and cloth–cloth (cotton on a table: about 0.5). At 1.2, the value before, the
    flattening NMPC scored lower on the test starts at every overshoot tried (53.8 against 65.3 at
    the task's 0.04); the 28-d rule was within its scatter (docs/training.md)."""
    self_collision: bool = True
    dt: float = 0.002
    iterations: int = 50
    edge_damping: float = 0.01
    max_node_speed: float = 5.0
    """After settling, faster than this (m/s) is an explosion."""


SETTINGS_KEY = "flex"
"""The dataset metadata field holding the `FlexConfig` a dataset was recorded with."""
BEFORE_RECORDED = {"friction": 1.2}
"""What datasets recorded before `SETTINGS_KEY` existed ran with, where it differs from today's defaults."""


VERSION_KEY = "mujoco"
"""The dataset metadata field holding the MuJoCo version a dataset was recorded with: versions differ
in the cloth they simulate (4.2.0 crumples the same start seeds to other cloths than 4.0.0)."""
BEFORE_VERSION = "4.0.0"
"""What datasets recorded before `VERSION_KEY` existed ran on."""


def engine_version() -> str:
    """The installed MuJoCo's version."""
    import mujoco

    return mujoco.__version__


def recorded_version(metadata: dict[str, str]) -> str:
    return metadata.get(VERSION_KEY, BEFORE_VERSION)


def settings_record(flex: FlexConfig | None = None) -> str:
    """The engine's settings as a dataset records them (JSON)."""
    return json.dumps(asdict(flex or FlexConfig()), sort_keys=True)


def record(flex: FlexConfig | None = None) -> dict[str, str]:
    """What a dataset's metadata keeps of this engine: its settings (default today's) and MuJoCo's version."""
    return {SETTINGS_KEY: settings_record(flex), VERSION_KEY: engine_version()}


def check_recorded(metadata: dict[str, str], what: str) -> None:
    """ValueError unless ``what`` (a dataset, by its metadata) was recorded on the cloth this install
    simulates: the same `FlexConfig` and MuJoCo version, which decide where a seed's start lies."""
    then, now = asdict(recorded_settings(metadata)), asdict(FlexConfig())
    if then != now:
        diff = ", ".join(f"{k} {then[k]} (now {now[k]})" for k in now if then[k] != now[k])
        raise ValueError(f"{what} was recorded on a MuJoCo cloth with other settings: {diff}")
    if recorded_version(metadata) != engine_version():
        raise ValueError(f"{what} was recorded with MuJoCo {recorded_version(metadata)} and this is "
                         f"{engine_version()}, whose cloth differs from the same start: install "
                         f"mujoco=={recorded_version(metadata)}")


def recorded_settings(metadata: dict[str, str]) -> FlexConfig:
    """The `FlexConfig` a dataset of this engine was recorded with, from its metadata."""
    if SETTINGS_KEY not in metadata:
        return replace(FlexConfig(), friction=BEFORE_RECORDED["friction"])
    known = {f.name for f in fields(FlexConfig)}
    return FlexConfig(**{k: v for k, v in json.loads(metadata[SETTINGS_KEY]).items() if k in known})


def mjcf(sim: SimConfig, flex: FlexConfig) -> str:
    """The scene: a table plane, a mocap gripper, the cloth as a 2-d grid flexcomp with one inactive
    `connect` per vertex (a grasp switches one on)."""
    n, mu = sim.n, flex.friction
    connects = "\n".join(f'    <connect name="hold{k}" body1="cloth_{k}" body2="gripper" anchor="0 0 0" '
                         f'active="false" solref="0.005 1"/>' for k in range(n * n))
    return f"""<mujoco model="cloth">
  <option timestep="{flex.dt}" integrator="implicitfast" solver="Newton" iterations="{flex.iterations}"
          ls_iterations="20" cone="pyramidal"/>
  <size memory="200M"/>
  <worldbody>
    <geom name="table" type="plane" size="2 2 0.1" friction="{mu} 0.005 0.0001" condim="3" solref="0.005 1"/>
    <body name="gripper" mocap="true" pos="0 0 0.5"/>
    <flexcomp name="cloth" type="grid" dim="2" count="{n} {n} 1" spacing="{sim.edge} {sim.edge} {sim.edge}"
              pos="0 0 {flex.radius + 1e-4}" mass="{sim.mass}" radius="{flex.radius}">
      <contact selfcollide="{'auto' if flex.self_collision else 'none'}" condim="3"
               friction="{mu} 0.005 0.0001" solref="0.005 1"/>
      <edge equality="true" damping="{flex.edge_damping}" solref="0.01 1"/>
    </flexcomp>
  </worldbody>
  <equality>
{connects}
  </equality>
</mujoco>"""


class FlexClothWorld:
    """The part of `ClothWorld`'s interface that ClothEnv, the NMPC demonstrator and the rules use,
    on MuJoCo. Nodes are in the project's order (row-major from (-, -), as `cloth.grid_vertices`)."""

    def __init__(self, config: SimConfig, flex: FlexConfig = FlexConfig()) -> None:
        try:
            import mujoco
        except ImportError as e:
            raise ImportError("the mujoco engine needs the mujoco package: pip install 'mujoco>=4.0'") from e

        self.mj = mujoco
        # the paths step at MuJoCo's dt; the NMPC's table height is the cloth's rest height
        self.config = replace(config, dt=flex.dt, self_collision=flex.self_collision,
                              margin_frac=flex.radius / config.edge)
        self.flex = flex
        self.faces = cloth.grid_faces(config.n)
        self.corners = cloth.corner_nodes(config.n)
        self.model = mujoco.MjModel.from_xml_string(mjcf(self.config, flex))
        self.data: Any = None
        """MuJoCo's MjData of the current episode (a new one at each `reset`)."""
        self.steps = 0
        self._held: list[int] = []
        self._target = np.zeros(3)

    def reset(self, offset_xy: tuple[float, float] = (0.0, 0.0), yaw: float = 0.0) -> None:
        mj, m = self.mj, self.model
        self.data = d = mj.MjData(m)
        mj.mj_forward(m, d)
        first, count = int(m.flex_vertadr[0]), int(m.flex_vertnum[0])
        self._verts = slice(first, first + count)
        flat = d.flexvert_xpos[self._verts].copy()
        n, edge = self.config.n, self.config.edge
        col = np.round((flat[:, 0] - flat[:, 0].min()) / edge).astype(int)
        row = np.round((flat[:, 1] - flat[:, 1].min()) / edge).astype(int)
        self._order = np.empty(count, int)
        self._order[row * n + col] = np.arange(count)  # project index -> MuJoCo vertex
        self._bodies = m.flex_vertbodyid[self._verts][self._order]
        names = [mj.mj_id2name(m, mj.mjtObj.mjOBJ_BODY, b) for b in m.flex_vertbodyid[self._verts]]
        assert names == [f"cloth_{v}" for v in range(count)], "flexcomp names its vertex bodies cloth_<vertex>"
        self._holds = np.array([mj.mj_name2id(m, mj.mjtObj.mjOBJ_EQUALITY, f"hold{v}") for v in self._order])
        m.eq_data[self._holds, 3:6] = 0.0
        self._mocap = int(m.body_mocapid[mj.mj_name2id(m, mj.mjtObj.mjOBJ_BODY, "gripper")])
        # place the cloth: each vertex body has three slide joints (x, y, z) from its flat position
        c, s = math.cos(yaw), math.sin(yaw)
        here = flat[self._order]
        xy = here[:, :2] - here[:, :2].mean(axis=0)
        goal = xy @ np.array([[c, s], [-s, c]]) + np.asarray(self.config.centre) + np.asarray(offset_xy)
        for k, body in enumerate(self._bodies):
            q = m.jnt_qposadr[m.body_jntadr[body]]
            d.qpos[q:q + 2] += goal[k] - here[k, :2]
        mj.mj_forward(m, d)
        assert np.allclose(self.nodes()[:, :2], goal, atol=1e-9), "slide joints are not x, y, z"
        self._target = np.array([*self.config.centre, 0.5])
        self._held = []

    def nodes(self) -> np.ndarray:
        return self.data.flexvert_xpos[self._verts][self._order].copy()

    def pick_node(self, g_t: np.ndarray, nodes: np.ndarray) -> int | None:
        """Of the nodes within `grasp_radius` of g_t in the plane, the nearest of the top layer."""
        d = np.linalg.norm(nodes[:, :2] - np.asarray(g_t)[:2], axis=1)
        near = np.flatnonzero(d < self.config.grasp_radius)
        if near.size == 0:
            return None
        top = near[nodes[near, 2] >= nodes[near, 2].max() - self.flex.radius]
        return int(top[np.argmin(d[top])])

    def _step(self, path: np.ndarray | None = None, count: int = 0) -> None:
        for k in range(len(path) if path is not None else count):
            if path is not None:
                self.data.mocap_pos[self._mocap] = path[k]
            self.mj.mj_step(self.model, self.data)
        self.steps += len(path) if path is not None else count
        if path is not None:
            self._target = path[-1]

    def grasp_place(self, g_t: np.ndarray, p_p: np.ndarray) -> GraspOutcome:
        c = self.config
        g_t, p_p = np.asarray(g_t, float), np.asarray(p_p, float)
        nodes = self.nodes()
        node = self.pick_node(g_t, nodes)
        grasp = nodes[node].copy() if node is not None else np.array([g_t[0], g_t[1], self.flex.radius])
        top = nodes[np.linalg.norm(nodes[:, :2] - p_p[:2], axis=1) < 2 * c.edge, 2]
        place = np.array([p_p[0], p_p[1], max(p_p[2], (top.max() if top.size else 0.0)
                                                    + 2 * self.flex.radius + c.release_clearance)])
        start = self.steps
        outcome = GraspOutcome(node=node)
        self.data.mocap_pos[self._mocap] = grasp
        self._target = grasp
        if node is not None:
            self.data.eq_active[self._holds[node]] = 1
        else:
            outcome.notes.append("no cloth under the grasp point")
        self._step(arc_path(c, grasp, place))  # the same paths as PyBullet's primitive
        if node is not None:
            self.data.eq_active[self._holds[node]] = 0
        self._step(line_path(c, self._target, place + (0, 0, 0.05)))
        self._step(count=int(c.settle_s / self.flex.dt))
        outcome.sim_steps = self.steps - start
        self.check_physics()
        return outcome

    # The primitive's parts, for the simulated robot (common/robot/sim.py), as `ClothWorld`'s.

    def approach(self, point: np.ndarray) -> None:
        """Bring the open gripper to ``point`` (no physics steps: the cloth is at rest and untouched)."""
        self._target = np.asarray(point, float).copy()
        self.data.mocap_pos[self._mocap] = self._target

    def grasp(self, node: int, nodes: np.ndarray | None = None) -> None:
        """Close the gripper on cloth node ``node`` (its `connect` to the gripper switched on)."""
        if self._held:
            raise RuntimeError("the gripper already holds the cloth")
        self.data.eq_active[self._holds[int(node)]] = 1
        self._held = [int(node)]

    @property
    def held(self) -> int:
        """How many cloth nodes the gripper holds."""
        return len(self._held)

    def release(self) -> None:
        for node in self._held:
            self.data.eq_active[self._holds[node]] = 0
        self._held = []

    def drive(self, pos: np.ndarray) -> None:
        """One physics step with the gripper at ``pos``."""
        self._step(np.asarray(pos, float)[None])

    @property
    def effector(self) -> np.ndarray:
        """Where the gripper was last driven (a move starts there)."""
        return np.asarray(self._target, float)

    def settle(self, seconds: float) -> None:
        self._step(count=int(seconds / self.flex.dt))
        self.check_physics()

    def check_physics(self) -> None:
        now = self.nodes()
        if not np.isfinite(now).all():
            raise SimulationError("cloth node positions became NaN")
        if np.abs(now[:, :2] - np.asarray(self.config.centre)).max() > 3 * self.config.table_half:
            raise SimulationError("the cloth left the table")
        self._step(count=1)
        speed = np.linalg.norm(self.nodes() - now, axis=1).max() / self.flex.dt
        if speed > self.flex.max_node_speed:
            raise SimulationError(f"cloth nodes move at {speed:.1f} m/s after settling: exploded")

    def closest_non_neighbours(self) -> float:
        """The smallest distance (m) between two nodes more than one grid step apart."""
        n, x = self.config.n, self.nodes()
        rc = np.stack(np.divmod(np.arange(n * n), n), axis=1)
        apart = np.abs(rc[:, None] - rc[None]).max(axis=2) >= 2
        dist = np.linalg.norm(x[:, None] - x[None], axis=2)
        return float(dist[apart].min())

    def close(self) -> None:
        self.data = None
