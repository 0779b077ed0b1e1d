"""Gymnasium environments for the paper's three cloth tasks.

Observation: the state s_t of the paper (13-d for the folds: p1..p4 and f_t; 28-d for flattening:
eight octagon points, the contour centre and f_t), float32, robot base frame.
Action: ``{"p_g": int, "delta": (3,), "p_p": (3,)}``; the robot grasps at g_t = p_{p_g} + δ and places
at p_p. An action with NaN/inf, or whose grasp or placement point lies outside the table workspace,
raises ValueError naming the field, unless the env was made with ``clip_actions=True``.
Step info: ``e_t``, ``f_t``, ``advanced`` (the step significantly advanced the task: CPL adds it to
D_grasp), and ``error`` when the action could not be carried out (an arm pose the UR5e cannot reach
leaves the cloth as it was; a physics failure truncates the episode).
With ``state_source="camera"`` s_t (and so e_t, f_t and the rewards) comes from the simulated
camera's frames through `common.perception`, the real cell's pipeline; ``info["state_mesh"]`` then
holds the ground-truth state, so the gap between the two can be measured. A frame in which the
pipeline finds no cloth truncates the episode with ``error`` saying so.
"""

from __future__ import annotations

import logging
import math
import time
from typing import Any, Literal, get_args

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from common.sim import geometry
from common.sim.engine import SimConfig, SimulationError, Unreachable, make_world
from common.tasks import DELTA_MAX, MODES, task_spec, workspace_box

log = logging.getLogger(__name__)

StateSource = Literal["mesh", "camera"]
STATE_SOURCES: tuple[str, ...] = get_args(StateSource)
"""Where s_t comes from: the mesh's ground truth, or the camera pipeline on the simulated camera."""

class ClothEnv(gym.Env):
    """One cloth task in one simulated world (PyBullet's unless `SimConfig.engine` says otherwise).
    See the module docstring for spaces."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 2}

    def __init__(self, task: str = "diagonal-fold", mode: str = "simple", t_z: float = 0.01,
                 state_source: str = "mesh", pose_noise: tuple[float, float] = (0.01, math.radians(5)),
                 clip_actions: bool = False, sim: SimConfig | None = None,
                 render_mode: str | None = None, disturbances: int = 10,
                 max_actions: int | None = None, end_on_success: bool = True) -> None:
        self.spec_task = task_spec(task)
        self.end_on_success = bool(end_on_success)
        """End an episode once the task is complete (e_t ≤ 0.1, f_t ≥ 0.9), not only at t_m
        (docs/sim.md says why); False gives the literal 't_m actions always'."""
        if mode not in MODES:
            raise ValueError(f"unknown mode {mode!r}; expected one of {MODES}")
        if state_source not in STATE_SOURCES:
            raise ValueError("state_source must be 'mesh' (ground truth) or 'camera'")
        self.task, self.mode, self.t_z = task, mode, float(t_z)
        self.t_max = self.spec_task.max_actions(mode) if max_actions is None else int(max_actions)
        """Actions per episode: t_m of the mode, unless ``max_actions`` says otherwise (NMPC
        demonstrations run until their own stopping rule, with this as a cap)."""
        if self.t_max < 1:
            raise ValueError(f"max_actions must be at least 1, got {max_actions}")
        self.state_source = state_source
        self.pose_noise = pose_noise
        self.clip_actions = clip_actions
        self.disturbances = disturbances
        self.render_mode = render_mode
        self.world = make_world(sim or SimConfig.for_task(task))
        lo, hi = self.workspace = workspace_box(self.world.config.centre, self.world.config.table_half)
        self.observation_space = spaces.Box(-5.0, 5.0, (self.spec_task.state_dim,), np.float32)
        self.action_space = spaces.Dict({
            "p_g": spaces.Discrete(self.spec_task.endpoints),
            "delta": spaces.Box(-DELTA_MAX, DELTA_MAX, (3,), np.float32),
            "p_p": spaces.Box(lo, hi, dtype=np.float32),
        })
        self._state: np.ndarray | None = None
        self._t = 0
        self.last_action_seconds = 0.0
        self._perception = None
        if state_source == "camera":  # the real cell's pipeline on the simulated camera's frames
            from common.perception.camera import CameraModel
            from common.perception.state import StateBuilder
            from common.perception.tracking import EndpointTracker
            from common.sim.camera import SimCamera

            self._camera = SimCamera.overhead(self.world.config)
            cam = self._camera
            self._perception = StateBuilder(self.spec_task, CameraModel(cam.K, cam.T_base_cam, cam.width, cam.height))
            self._tracker = EndpointTracker()

    # --- state ------------------------------------------------------------------------------------

    def perceive(self, action: tuple[int, np.ndarray] | None = None) -> tuple[np.ndarray, float]:
        """(s_t, f_t) as the camera pipeline sees the current cloth (`common.perception`). Folds keep
        their corners' identities by tracking from the previous frame, the grasped one (``action`` =
        (p_g, p_p)) taking the placement point; at reset, and for flattening, endpoints are detected.
        Raises `NoCloth`, or `common.perception.gates.Refused` for a state that fails a gate."""
        assert self._perception is not None
        rgb, depth = self._camera.render(self.world.nodes(), self.world.faces)
        if action is None or self.task == "flatten":
            seen = self._perception.measure(rgb, depth)
        else:
            p_g, p_p = action
            self._tracker.update(rgb)
            self._tracker.placed(p_g, self._perception.camera.project(np.asarray(p_p)[None])[0])
            seen = self._perception.measure(rgb, depth, pixels=self._tracker.pixels)
        from common.perception import gates

        reasons = gates.check(seen, self.task)
        if reasons:  # as on the real cell: a state that fails a gate is not acted on
            raise gates.Refused(reasons)
        self._tracker.start(rgb, seen.pixels)
        return seen.state, seen.f_t

    def measure(self) -> tuple[np.ndarray, float]:
        """(state s_t, f_t) from the current cloth: the mesh's ground truth."""
        nodes = self.world.nodes()
        f_t = geometry.area_ratio(nodes, self.world.faces, self.world.config.side)
        if self.task == "flatten":
            idx = geometry.octagon(nodes[:, :2])
            endpoints = nodes[idx]
            centre = _contour_centre(nodes)
            state = np.concatenate([endpoints.ravel(), centre, [f_t]])
        else:
            endpoints = nodes[list(self.world.corners)]
            state = np.concatenate([endpoints.ravel(), [f_t]])
        return state.astype(np.float32), f_t

    def endpoints(self, state: np.ndarray | None = None) -> np.ndarray:
        """p_1..p_k of a state vector (default: the current one), shape (k, 3)."""
        state = self._state if state is None else state
        if state is None:
            raise RuntimeError("call reset() before endpoints()")
        return self.spec_task.endpoints_of(state)

    def error(self, state: np.ndarray) -> float:
        return self.spec_task.error(state)

    # --- gym API ----------------------------------------------------------------------------------

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        rng = self.np_random
        trans, rot = self.pose_noise
        self.world.reset(offset_xy=tuple(rng.uniform(-trans, trans, 2)), yaw=float(rng.uniform(-rot, rot)))
        if self.task == "flatten":
            self._disturb(rng)
        self._t = 0
        self._state, f_t = self.measure()
        info: dict[str, Any] = {"state_source": self.state_source}
        if self._perception is not None:
            info["state_mesh"] = self._state
            self._state, f_t = self.perceive()
        return self._state.copy(), info | {"e_t": self.error(self._state), "f_t": f_t}

    def _disturb(self, rng: np.random.Generator) -> None:
        """The paper's flattening start: 10 random actions, each moving a cloth point 0.1–0.2 m."""
        lo, hi = self.workspace
        for _ in range(self.disturbances):
            nodes = self.world.nodes()
            node = nodes[rng.integers(len(nodes))]
            for _ in range(20):
                angle, dist = rng.uniform(0, 2 * np.pi), rng.uniform(0.1, 0.2)
                target = node + dist * np.array([np.cos(angle), np.sin(angle), 0.0])
                if (target[:2] > lo[:2] + 0.05).all() and (target[:2] < hi[:2] - 0.05).all():
                    break
            self.world.grasp_place(node, target)

    def check_action(self, action: dict[str, Any]) -> tuple[int, np.ndarray, np.ndarray]:
        """Validate (or, with clip_actions, clip) an action; return (p_g, δ, p_p)."""
        if not isinstance(action, dict) or set(action) != {"p_g", "delta", "p_p"}:
            raise ValueError("action must be a dict with exactly `p_g`, `delta` and `p_p`")
        try:
            p_g = int(action["p_g"])
        except (TypeError, ValueError):
            raise ValueError(f"action `p_g` must be an integer, got {action['p_g']!r}") from None
        if p_g != action["p_g"] or not 0 <= p_g < self.spec_task.endpoints:
            raise ValueError(f"action `p_g` = {action['p_g']!r} is not an endpoint index "
                             f"0..{self.spec_task.endpoints - 1}")
        out = {}
        for name in ("delta", "p_p"):
            v = np.asarray(action[name], np.float64)
            if v.shape != (3,):
                raise ValueError(f"action `{name}` must have shape (3,), got {v.shape}")
            if not np.isfinite(v).all():
                raise ValueError(f"action `{name}` holds NaN or inf: {v.tolist()}")
            out[name] = v
        delta, p_p = out["delta"], out["p_p"]
        lo, hi = self.workspace
        if self.clip_actions:
            delta = np.clip(delta, -DELTA_MAX, DELTA_MAX)
            p_p = np.clip(p_p, lo, hi)
        elif (np.abs(delta) > DELTA_MAX + 1e-6).any():
            raise ValueError(f"action `delta` = {np.round(delta, 3).tolist()} exceeds ±{DELTA_MAX} m")
        elif (p_p < lo - 1e-6).any() or (p_p > hi + 1e-6).any():
            raise ValueError(f"action `p_p` = {np.round(p_p, 3).tolist()} is outside the table workspace "
                             f"{np.round(lo, 3).tolist()}..{np.round(hi, 3).tolist()}")
        return p_g, delta, p_p

    def step(self, action: dict[str, Any]):
        if self._state is None:
            raise RuntimeError("call reset() before step()")
        p_g, delta, p_p = self.check_action(action)
        g_t = self.endpoints()[p_g] + delta
        e_prev, f_prev = self.error(self._state), float(self._state[-1])
        previous = self._state
        start = time.perf_counter()
        info: dict[str, Any] = {"g_t": g_t}
        outcome = None
        try:
            outcome = self.world.grasp_place(g_t, p_p)
        except Unreachable as e:  # checked before the arm moves: the cloth is as it was
            log.warning("action skipped: %s", e)
            info["error"] = str(e)
        except SimulationError as e:
            log.warning("episode cut short: %s", e)
            info.update(error=str(e), e_t=e_prev, f_t=f_prev, advanced=False)
            self.last_action_seconds = time.perf_counter() - start
            self._t += 1
            return self._state.copy(), 0.0, False, True, info
        self._t += 1
        self._state, f_t = self.measure()
        if self._perception is not None:  # rewards from what the camera sees, as on the real cell
            from common.perception.endpoints import NoCloth
            from common.perception.gates import Refused

            info["state_mesh"] = self._state
            try:
                self._state, f_t = self.perceive((p_g, p_p))
            except (NoCloth, Refused) as e:
                self._state = previous
                info.update(error=f"perception: {e}", e_t=e_prev, f_t=f_prev, advanced=False)
                return self._state.copy(), 0.0, False, True, info
        e_t = self.error(self._state)
        done = self.spec_task.episode_done(self._t, self.t_max, e_t, f_t, self.end_on_success)
        r = self.spec_task.reward(done, e_prev, e_t, f_prev, f_t, self.t_z)
        info.update(e_t=e_t, f_t=f_t, advanced=self.spec_task.advanced(e_prev, e_t, f_prev, f_t, self.t_z))
        if outcome is not None:
            info.update(grasped_node=outcome.node, sim_steps=outcome.sim_steps, notes=outcome.notes)
        self.last_action_seconds = time.perf_counter() - start  # kept out of info: not deterministic
        return self._state.copy(), float(r), done, False, info

    def terminal_reward(self) -> float:
        """The decisive reward the current state would earn if the episode ended now."""
        assert self._state is not None
        e_t, f_t = self.error(self._state), float(self._state[-1])
        return self.spec_task.reward(True, e_t, e_t, f_t, f_t, self.t_z)

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        from common.sim.camera import SimCamera

        if not hasattr(self, "_camera"):
            self._camera = SimCamera.overhead(self.world.config)
        return self._camera.render(self.world.nodes(), self.world.faces)[0]

    def close(self) -> None:
        self.world.close()


def _contour_centre(nodes: np.ndarray) -> np.ndarray:
    """Centroid of the projected outline (convex hull) and the mean node height."""
    import cv2

    hull = cv2.convexHull(nodes[:, :2].astype(np.float32))
    m = cv2.moments(hull)
    if m["m00"] <= 1e-12:
        xy = nodes[:, :2].mean(axis=0)
    else:
        xy = np.array([m["m10"] / m["m00"], m["m01"] / m["m00"]])
    return np.array([xy[0], xy[1], nodes[:, 2].mean()])
