"""Scripted demonstrations for the three tasks (an oracle that may look at the mesh).

- diagonal fold: corner 1 onto corner 3, then the same corner again onto where corner 3 now is;
- axis fold: corner 1 onto corner 2 and corner 4 onto corner 3, then corrections of the worse pair;
- flattening: fit the flat square to the nodes (rotation + translation) and carry the boundary node
  farthest from its fitted flat position there, a little beyond.
Every action is expressed as the paper's (p_g, δ, p_p) against the observed state.
"""

from __future__ import annotations

import numpy as np

from common.sim import cloth
from common.sim.env import ClothEnv
from common.tasks import DELTA_MAX

FLATTEN_OVERSHOOT = 0.02
_STEPS = np.linspace(-0.03, 0.03, 13)
GRASP_OFFSETS = sorted(((dx, dy) for dx in _STEPS for dy in _STEPS), key=lambda o: o[0] ** 2 + o[1] ** 2)
"""Candidate horizontal δ for reaching a given node, smallest first."""


def _action(p_g: int, delta: np.ndarray, p_p: np.ndarray) -> dict:
    return {"p_g": int(p_g), "delta": np.asarray(delta, np.float32), "p_p": np.asarray(p_p, np.float32)}


def oracle_action(env: ClothEnv, t: int) -> dict:
    """The scripted action for step ``t`` of the current episode."""
    ends = env.endpoints()
    if env.task == "diagonal-fold":
        src, dst = 0, 2
    elif env.task == "axis-fold":
        pairs = [(0, 1), (3, 2)]
        if t < 2:
            src, dst = pairs[t]
        else:
            src, dst = max(pairs, key=lambda pd: np.linalg.norm(ends[pd[0]] - ends[pd[1]]))
    else:
        return _flatten_action(env)
    corner = env.world.corners[src]
    return _action(src, _grasp_offset(env, src, corner), [ends[dst][0], ends[dst][1], 0.0])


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
    fitted = _fit_rigid(flat, nodes[:, :2])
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
    return _action(p_g, delta, [goal[0], goal[1], 0.0])


def _fit_rigid(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """``src`` moved by the rotation + translation that best matches ``dst`` (Kabsch in 2-D)."""
    cs, cd = src.mean(axis=0), dst.mean(axis=0)
    u, _, vt = np.linalg.svd((src - cs).T @ (dst - cd))
    r = (u @ vt).T
    if np.linalg.det(r) < 0:
        vt[-1] *= -1
        r = (u @ vt).T
    return (src - cs) @ r.T + cd
