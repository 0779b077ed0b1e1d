"""The paper's three cloth tasks as data: state layout, endpoint counts, t_m, t_n, and their rules.

Pure Python and numpy so that the message layer, the algorithms, the learner, the NMPC workers and the
robot gateway agree on one definition without importing the simulator.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, get_args

import numpy as np

from common.tasks.rewards import T_Z, advances_task, reward, task_complete, task_completion, task_error
from common.tasks.workspace import PLACEMENT_FRAMES, ActionScale

TaskName = Literal["diagonal-fold", "axis-fold", "flatten"]
"""The paper's three tasks, as settings name them (`TASKS` holds their specs)."""
Mode = Literal["simple", "challenging"]
MODES: tuple[str, ...] = get_args(Mode)


@dataclass(frozen=True)
class TaskSpec:
    name: str
    """CLI name: ``diagonal-fold``, ``axis-fold`` or ``flatten``."""
    endpoints: int
    """k: how many endpoints p_1..p_k the state holds (4 corners, or 8 octagon points)."""
    state_dim: int
    """13 for the folds (4 corners in 3-D + f_t), 28 for flattening (8 points, centre, f_t)."""
    t_m: int
    """Maximum number of grasp-and-place actions in simple mode (challenging mode halves it)."""
    t_n: int
    """Policy updates per interaction in the paper's training (Section IV.A)."""
    lambda_bc: float | None = None
    """This task's weight of the Q-filtered BC term where it is not `HGCRConfig.lambda_bc`'s (None: that
    one), unless a run sets λ_bc itself. The paper gives no λ_bc; the axis fold's 100,000 is measured
    against 10,000 on 3 seeds in one process and in the pipeline (docs/training.md, "BC ten times
    heavier again"), where the diagonal fold's measurements keep 10,000."""

    def max_actions(self, mode: str) -> int:
        if mode == "simple":
            return self.t_m
        if mode == "challenging":
            return self.t_m // 2
        raise ValueError(f"unknown mode {mode!r}; expected one of {MODES}")

    # --- the state vector s_t: p_1..p_k (k × 3), [contour centre (3) for flattening], f_t ----------

    def endpoints_of(self, state: np.ndarray) -> np.ndarray:
        """p_1..p_k of a state vector, shape (k, 3)."""
        return np.asarray(state[: 3 * self.endpoints], np.float64).reshape(-1, 3)

    @staticmethod
    def f_of(state: np.ndarray) -> float:
        """f_t, the projected area ratio: the last entry of every task's state."""
        return float(state[-1])

    def error(self, state: np.ndarray) -> float:
        """e_t of a state vector (for flattening 1 − f_t)."""
        return task_error(self.name, self.endpoints_of(state), self.f_of(state))

    # --- rewards and D_grasp's rule ---------------------------------------------------------------

    def reward(self, done: bool, e_prev: float, e_t: float, f_prev: float, f_t: float,
               t_z: float = T_Z) -> float:
        """r(s_t, a_t): the decisive reward at the end, ±3 for a significant change, 0 otherwise."""
        return reward(self.name, done, e_prev, e_t, f_prev, f_t, t_z)

    def final_reward(self, e_t: float, f_t: float) -> float:
        """The decisive reward of an episode that ends with this e_t / f_t."""
        return reward(self.name, True, e_t, e_t, f_t, f_t)

    def advanced(self, e_prev: float, e_t: float, f_prev: float, f_t: float, t_z: float = T_Z) -> bool:
        """Whether a step significantly advanced the task (CPL adds it to D_grasp)."""
        return advances_task(self.name, e_prev, e_t, f_prev, f_t, t_z)

    def complete(self, e_t: float, f_t: float) -> bool:
        """The task is done (e_t ≤ 0.1, or f_t ≥ 0.9 for flattening)."""
        return task_complete(self.name, e_t, f_t)

    def completion(self, e_t: float, f_t: float) -> float:
        """Task completion in [0, 1] (`common.tasks.rewards.task_completion`); success is > 0.9."""
        return task_completion(self.name, e_t, f_t)

    def episode_done(self, t: int, t_max: int, e_t: float, f_t: float, end_on_success: bool = True) -> bool:
        """done of r(s_t, a_t): the task complete, or t_max actions taken (docs/sim.md: episode end)."""
        return t >= t_max or (end_on_success and self.complete(e_t, f_t))

    def action_scale(self, frame: str = "base") -> ActionScale:
        """The scale between the actor's b ∈ [−1, 1]⁶ and (δ, p_p) in metres: the workspace of the paper,
        or with ``frame="grasp"`` p_p as the grasp point's move in its own frame (docs/training.md)."""
        if frame == "grasp":
            return ActionScale.grasp_frame(self.endpoints)
        if frame != "base":
            raise ValueError(f"placement frame {frame!r}: expected one of {PLACEMENT_FRAMES}")
        return ActionScale.default()


TASKS: dict[str, TaskSpec] = {
    "diagonal-fold": TaskSpec("diagonal-fold", endpoints=4, state_dim=13, t_m=2, t_n=80),
    "axis-fold": TaskSpec("axis-fold", endpoints=4, state_dim=13, t_m=4, t_n=40, lambda_bc=100_000.0),
    "flatten": TaskSpec("flatten", endpoints=8, state_dim=28, t_m=10, t_n=20),
}
assert tuple(TASKS) == get_args(TaskName)


def task_spec(name: str) -> TaskSpec:
    """The task called ``name``, or a ValueError listing the known ones."""
    try:
        return TASKS[name]
    except KeyError:
        raise ValueError(f"unknown task {name!r}; expected one of {sorted(TASKS)}") from None
