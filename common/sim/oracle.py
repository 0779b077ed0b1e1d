"""Scripted demonstrations for the three tasks (an oracle that may look at the mesh).

- diagonal fold: corner 1 onto corner 3, then the same corner again onto where corner 3 now is;
- axis fold: corner 1 onto corner 2 and corner 4 onto corner 3, then corrections of the worse pair;
- flattening: fit the flat square to the nodes (rotation + translation) and carry the boundary node
  farthest from its fitted flat position there, a little beyond.
Every action is expressed as the paper's (p_g, δ, p_p) against the observed state.

:class:`PersonDemonstrator` varies the way the paper's human demonstrators did: where a task has
several equally good grasps it picks one by the cloth's pose, and it places with a hand's noise.
"""

from __future__ import annotations

import numpy as np

from common.sim import cloth, geometry
from common.sim.env import ClothEnv
from common.tasks import DELTA_MAX, TABLE_CENTRE

FLATTEN_OVERSHOOT = 0.02
_STEPS = np.linspace(-0.03, 0.03, 13)
GRASP_OFFSETS = sorted(((dx, dy) for dx in _STEPS for dy in _STEPS), key=lambda o: o[0] ** 2 + o[1] ** 2)
"""Candidate horizontal δ for reaching a given node, smallest first."""


def _action(p_g: int, delta: np.ndarray, p_p: np.ndarray) -> dict:
    return {"p_g": int(p_g), "delta": np.asarray(delta, np.float32), "p_p": np.asarray(p_p, np.float32)}


DIAGONAL_PAIRS = ((0, 2),)
AXIS_PAIRS = ((0, 1), (3, 2))


def oracle_action(env: ClothEnv, t: int) -> dict:
    """The scripted action for step ``t`` of the current episode."""
    if env.task == "flatten":
        return _flatten_action(env)
    return _fold_action(env, t, DIAGONAL_PAIRS if env.task == "diagonal-fold" else AXIS_PAIRS)


def _fold_action(env: ClothEnv, t: int, pairs: tuple[tuple[int, int], ...], noise: np.ndarray | None = None) -> dict:
    """Carry the corner of pair t onto its partner; after the pairs, the worse pair again."""
    ends = env.endpoints()
    if t < len(pairs):
        src, dst = pairs[t]
    else:
        src, dst = max(pairs, key=lambda pd: np.linalg.norm(ends[pd[0]] - ends[pd[1]]))
    corner = env.world.corners[src]
    p_p = np.array([ends[dst][0], ends[dst][1], 0.0])
    if noise is not None:
        p_p[:2] += noise
    return _action(src, _grasp_offset(env, src, corner), p_p)


PERSON_PLACE_SIGMA = 0.01
"""Std of a person's placement on the table (m): clicking a point in the camera image."""


class PersonDemonstrator:
    """A demonstrator whose grasp depends on the cloth's pose, as the paper's human ones did.

    - diagonal fold: corner 1 onto corner 3 or corner 3 onto corner 1 (the same fold), the first when
      the cloth is turned anticlockwise (edge p1→p2 at a positive angle), else the second;
    - axis fold: the far edge (p1, p4) onto the near one (p2, p3), or the near edge onto the far one,
      whichever keeps the folded half nearer the table's centre (by the cloth's offset along x);
    - flattening: the oracle's rule, whose grasp follows the whole mesh; the 28-d state does not show
      it (docs/training.md, "What limits flattening").
    The choice is made on the episode's first state and kept; every placement gets N(0, σ²) per axis
    on the table (σ = ``place_sigma``).
    """

    def __init__(self, seed: int = 0, place_sigma: float = PERSON_PLACE_SIGMA) -> None:
        self.rng = np.random.default_rng(seed)
        self.place_sigma = place_sigma
        self.pairs: tuple[tuple[int, int], ...] = ()

    def __call__(self, env: ClothEnv, state: np.ndarray, t: int) -> dict:
        noise = self.rng.normal(0.0, self.place_sigma, 2)
        if env.task == "flatten":
            action = _flatten_action(env)
            lo, hi = env.workspace
            action["p_p"][:2] = np.clip(action["p_p"][:2] + noise, lo[:2], hi[:2])
            return action
        if t == 0:
            self.pairs = self.choose(env.task, env.endpoints())
        return _fold_action(env, t, self.pairs, noise)

    @staticmethod
    def choose(task: str, ends: np.ndarray) -> tuple[tuple[int, int], ...]:
        """The pairs (grasped corner, target corner) this demonstrator folds for a start state."""
        if task == "diagonal-fold":
            edge = ends[1, :2] - ends[0, :2]
            return ((0, 2),) if np.arctan2(edge[1], edge[0]) >= 0 else ((2, 0),)
        centre_x = ends[:, 0].mean()
        # cloth nearer the robot than the table centre: fold the far edge over, else the near one
        return AXIS_PAIRS if centre_x > TABLE_CENTRE[0] else ((1, 0), (2, 3))


def _grasp_offset(env: ClothEnv, p_g: int, node: int) -> np.ndarray:
    """The smallest δ with which the gripper closes on ``node`` (another layer may lie over the
    endpoint itself); zero when no offset within the search grid reaches it."""
    nodes, ends = env.world.nodes(), env.endpoints()
    for dx, dy in GRASP_OFFSETS:
        delta = np.array([dx, dy, 0.0])
        if env.world.pick_node(ends[p_g] + delta, nodes) == node:
            return delta
    return np.zeros(3)


def _flatten_action(env: ClothEnv) -> dict:
    nodes = env.world.nodes()
    n, side = env.world.config.n, env.world.config.side
    flat = cloth.grid_vertices(n, side)[:, :2]
    fitted = geometry.fit_rigid(flat, nodes[:, :2])
    boundary = cloth.boundary_nodes(n)
    ends = env.endpoints()
    lo, hi = env.workspace
    best = None
    for node in boundary[np.argsort(-np.linalg.norm(nodes[boundary, :2] - fitted[boundary], axis=1))]:
        d = np.linalg.norm(ends[:, :2] - nodes[node, :2], axis=1)
        p_g = int(np.argmin(d))
        delta = nodes[node] - ends[p_g]
        # only a node the gripper would really close on (not one under another layer)
        if np.abs(delta).max() <= DELTA_MAX and env.world.pick_node(ends[p_g] + delta, nodes) == node:
            best = (node, p_g, delta)
            break
    if best is None:  # no boundary node close to an endpoint: pull the farthest endpoint itself
        p_g = int(np.argmax(np.linalg.norm(ends[:, :2] - fitted.mean(axis=0), axis=1)))
        node = int(np.argmin(np.linalg.norm(nodes - ends[p_g], axis=1)))
        best = (node, p_g, np.zeros(3))
    node, p_g, delta = best
    goal = fitted[node]
    away = goal - nodes[node, :2]
    if np.linalg.norm(away) > 1e-6:
        goal = goal + FLATTEN_OVERSHOOT * away / np.linalg.norm(away)
    goal = np.clip(goal, lo[:2], hi[:2])
    return _action(p_g, delta, np.array([goal[0], goal[1], 0.0]))

