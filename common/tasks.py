"""The paper's three cloth tasks as plain data: names, state sizes, endpoint counts, t_m.

Pure Python so that the message layer, the algorithms and the simulator agree on one table
without importing each other.
"""

from __future__ import annotations

from dataclasses import dataclass

CLOTH_SIDE_M = 0.24
"""l_s: side length of the square cloth (m)."""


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

    def max_actions(self, mode: str) -> int:
        if mode == "simple":
            return self.t_m
        if mode == "challenging":
            return self.t_m // 2
        raise ValueError(f"unknown mode {mode!r}; expected one of {MODES}")


TASKS: dict[str, TaskSpec] = {
    "diagonal-fold": TaskSpec("diagonal-fold", endpoints=4, state_dim=13, t_m=2, t_n=80),
    "axis-fold": TaskSpec("axis-fold", endpoints=4, state_dim=13, t_m=4, t_n=40),
    "flatten": TaskSpec("flatten", endpoints=8, state_dim=28, t_m=10, t_n=20),
}
MODES = ("simple", "challenging")


def task_spec(name: str) -> TaskSpec:
    """The task called ``name``, or a ValueError listing the known ones."""
    try:
        return TASKS[name]
    except KeyError:
        raise ValueError(f"unknown task {name!r}; expected one of {sorted(TASKS)}") from None
