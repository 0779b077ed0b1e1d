"""Flattening on a cloth whose layers collide: MuJoCo's flex cloth behind the ClothWorld interface.

docs/training.md ("What limits flattening") traces flattening's failure to PyBullet's cloth, whose
crumpled layers pass through each other, so that a δ off by a centimetre grasps a node of another part
of the cloth. PyBullet's own self-collision explodes (docs/sim.md). This probe asks whether another
engine's cloth, with real layers, makes the deficit NMPC's score less sensitive to δ. Each command
prints one JSON line (one core: ``taskset -c 0``, ``OMP_NUM_THREADS=1``)::

    python experiments/mujoco_cloth.py crumple --seeds 0,1,2,3,4,5,6,7
    python experiments/mujoco_cloth.py crumple --seeds 0,1,2,3 --no-self-collision
    python experiments/mujoco_cloth.py teacher --jitter 0.0 --friction 0.6
    python experiments/mujoco_cloth.py teacher --jitter 0.03 --friction 0.6
    python experiments/mujoco_cloth.py teacher --grasp any --friction 1.2
    python experiments/mujoco_cloth.py rule --jitter 0.01

- crumple: the task's start (the env's 10 random actions) on the MuJoCo cloth: f after it, seconds per
  action, the closest two vertices that are not mesh neighbours (layers resting on each other sit at
  twice the vertex radius; 0 means they pass through), and the first seed again (bit-identical?).
- teacher: the deficit-rule NMPC of ``flatten_limits.py parts`` on the reference trainer's 10 test
  starts, acting all t_m, δ moved by Gaussian noise of std ``--jitter`` (m). ``--grasp top`` lets the
  NMPC choose only particles on top of the cloth where they lie, the ones a gripper descending there
  would close on; ``any`` is its PyBullet choice.
- rule: the 28-d rule of ``flatten_limits.py rule`` (δ = 0, then the same noise).

Needs the ``mujoco`` package (in the test extras). The cloth is the project's (9 × 9 nodes, 0.24 m,
0.1 kg, edges of fixed length, no bending stiffness); the primitive is `ClothWorld.grasp_place`'s
(grasp the highest node within 2.5 cm of g_t, carry on the task's arc at 0.2 m/s, release, settle).
There is no arm: reachability is not checked.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass, replace

import numpy as np
import typer

from common.sim import cloth
from common.sim.env import DELTA_MAX, ClothEnv
from common.sim.world import GraspOutcome, SimConfig, SimulationError

app = typer.Typer(add_completion=False, pretty_exceptions_enable=False)
TEST_SEED = 1_000_000
"""The reference trainer's test starts are seeds TEST_SEED + j."""


@dataclass(frozen=True)
class FlexConfig:
    """MuJoCo settings of the cloth; the defaults were stable in every run of docs/training.md."""

    radius: float = 0.003
    """Vertex radius (m): layers rest 2 × radius apart."""
    friction: float = 1.2
    """Cloth–table and cloth–cloth."""
    self_collision: bool = True
    dt: float = 0.002
    iterations: int = 50
    edge_damping: float = 0.01
    max_node_speed: float = 5.0
    """After settling, faster than this (m/s) is an explosion."""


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
        import mujoco

        self.mj = mujoco
        self.config = replace(config, self_collision=flex.self_collision,
                              margin_frac=flex.radius / config.edge)  # the NMPC's table height
        self.flex = flex
        self.faces = cloth.grid_faces(config.n)
        self.corners = cloth.corner_nodes(config.n)
        self.model = mujoco.MjModel.from_xml_string(mjcf(self.config, flex))
        self.data = None
        self.steps = 0
        self.wall_s = 0.0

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

    def on_top(self, node: int, nodes: np.ndarray) -> bool:
        """Would a gripper descending on this node's place close on it?"""
        return self.pick_node(nodes[node], nodes) == node

    def _step(self, path: np.ndarray | None = None, count: int = 0) -> None:
        start = time.perf_counter()
        for k in range(len(path) if path is not None else count):
            if path is not None:
                self.data.mocap_pos[self._mocap] = path[k]
            self.mj.mj_step(self.model, self.data)
        self.steps += len(path) if path is not None else count
        self.wall_s += time.perf_counter() - start
        if path is not None:
            self._target = path[-1]

    def grasp_place(self, g_t: np.ndarray, p_p: np.ndarray) -> GraspOutcome:
        from common.sim.world import ClothWorld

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
        self._step(ClothWorld._arc(self, grasp, place))  # the same paths as PyBullet's primitive
        if node is not None:
            self.data.eq_active[self._holds[node]] = 0
        self._step(ClothWorld._line(self, self._target, place + (0, 0, 0.05)))
        self._step(count=int(c.settle_s / self.flex.dt))
        outcome.sim_steps = self.steps - start
        self.check_physics()
        return outcome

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


def flex_env(flex: FlexConfig, mode: str = "simple") -> ClothEnv:
    """A flattening ClothEnv whose world is the MuJoCo cloth; the paths step at MuJoCo's dt."""
    env = ClothEnv("flatten", mode)
    env.world.close()
    env.world = FlexClothWorld(replace(SimConfig.for_task("flatten"), dt=flex.dt), flex)
    return env


def _jittered(action: dict, noise: np.random.Generator, jitter: float, env: ClothEnv) -> dict:
    """δ moved by Gaussian noise (x, y) within its bound; the placement keeps its move from the grasp."""
    if jitter <= 0:
        return action
    d = np.clip(action["delta"] + np.r_[noise.normal(0.0, jitter, 2), 0.0], -DELTA_MAX, DELTA_MAX)
    lo, hi = env.workspace
    p_p = np.clip(action["p_p"] + np.r_[d[:2] - action["delta"][:2], 0.0], lo, hi)
    return dict(action, delta=d.astype(np.float32), p_p=np.r_[p_p[:2], 0.0].astype(np.float32))


def _report(runs: list, **fields) -> None:
    totals = [r.summary.ret for r in runs]
    print(json.dumps(fields | {"episodes": len(runs), "total": round(float(np.mean(totals)), 1),
                               "total_std": round(float(np.std(totals)), 1),
                               "f_t": round(float(np.mean([r.summary.f_t for r in runs])), 3),
                               "actions": round(float(np.mean([r.summary.steps for r in runs])), 2),
                               "per_episode": [round(float(t), 1) for t in totals]}))


@app.command()
def crumple(seeds: str = "0,1,2,3,4,5,6,7", self_collision: bool = True, friction: float = 1.2) -> None:
    """The flattening start on the MuJoCo cloth, seed by seed, and the first seed again."""
    env = flex_env(FlexConfig(self_collision=self_collision, friction=friction))
    rows = []
    for seed in [int(s) for s in seeds.split(",")]:
        start = time.perf_counter()
        _, info = env.reset(seed=seed)
        rows.append({"seed": seed, "f": round(info["f_t"], 3),
                     "s_per_action": round((time.perf_counter() - start) / env.disturbances, 2),
                     "closest_mm": round(1000 * env.world.closest_non_neighbours(), 1)})
    first = env.world.nodes()
    env.reset(seed=rows[-1]["seed"])
    again = float(np.abs(env.world.nodes() - first).max())
    env.close()
    print(json.dumps({"self_collision": self_collision, "friction": friction, "rows": rows,
                      "f_mean": round(float(np.mean([r["f"] for r in rows])), 3),
                      "s_per_action_mean": round(float(np.mean([r["s_per_action"] for r in rows])), 2),
                      "repeat_max_diff_m": again}))


@app.command()
def teacher(jitter: float = 0.0, friction: float = 1.2, grasp: str = "top", episodes: int = 10,
            seed: int = TEST_SEED) -> None:
    """The deficit-rule NMPC on the MuJoCo cloth (acting all t_m), δ moved by noise of std ``jitter``."""
    import common.nmpc.mapping as mapping
    from common.nmpc.demo import DemoConfig, Demonstrator
    from common.sim.rollout import run_episode

    if grasp not in ("top", "any"):
        raise typer.BadParameter("--grasp is top or any")
    env = flex_env(FlexConfig(friction=friction))
    demo = Demonstrator(env, replace(DemoConfig.for_task("flatten"), grasp="deficit", min_force=0.0))
    candidates = mapping.particle_candidates

    def on_top(x_t, endpoints, neighbours, k_nearest):  # the particles a gripper there would take
        found = candidates(x_t, endpoints, neighbours, k_nearest)
        nodes = env.world.nodes()
        keep = [j for j in found if env.world.on_top(int(demo.index[j]), nodes)]
        return np.asarray(keep, int) if keep else found

    if grasp == "top":
        mapping.particle_candidates = on_top
    noise = np.random.default_rng(seed)

    def policy(e: ClothEnv, state: np.ndarray, t: int) -> dict:
        if t == 0:
            demo.reset()
        return _jittered(demo(e, state, t), noise, jitter, e)

    try:
        runs = [run_episode(env, policy, f"mujoco-teacher-{seed + j}", seed=seed + j) for j in range(episodes)]
    finally:
        mapping.particle_candidates = candidates
        env.close()
    _report(runs, teacher="deficit NMPC", grasp=grasp, jitter=jitter, friction=friction, seed=seed)


@app.command()
def rule(jitter: float = 0.0, friction: float = 1.2, episodes: int = 10, seed: int = TEST_SEED) -> None:
    """The 28-d rule of flatten_limits.py on the MuJoCo cloth, δ = 0 moved by noise of std ``jitter``."""
    import sys
    from pathlib import Path

    from common.sim.rollout import run_episode

    sys.path.insert(0, str(Path(__file__).parent))
    from flatten_limits import rule_action

    env = flex_env(FlexConfig(friction=friction))
    noise = np.random.default_rng(seed)
    runs = [run_episode(env, lambda e, s, t: _jittered(rule_action(e, s, False, None), noise, jitter, e),
                        f"mujoco-rule-{seed + j}", seed=seed + j) for j in range(episodes)]
    env.close()
    _report(runs, teacher="28-d rule", jitter=jitter, friction=friction, seed=seed)


if __name__ == "__main__":
    app()
