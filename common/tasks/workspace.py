"""Where the robot may act: the placement box on the table and the grasp offset bound (robot base frame, m).

These bound the action space of every task, so the simulator, the learner's action scale, the NMPC
mapping and the robot gateway's safety box start from the same numbers.
"""

from __future__ import annotations

import numpy as np

TABLE_CENTRE: tuple[float, float] = (-0.50, 0.0)
"""Centre of the cloth at reset and of the workspace square on the table (x, y)."""
TABLE_HALF = 0.25
"""Half side of the square table workspace around `TABLE_CENTRE`."""
PLACE_Z_MAX = 0.15
"""Highest placement point above the table top (z = 0)."""
DELTA_MAX = 0.06
"""Largest offset |δ_i| of the grasp point g_t = p_{p_g} + δ from the chosen endpoint."""


def workspace_box(centre: tuple[float, float] = TABLE_CENTRE,
                  half: float = TABLE_HALF) -> tuple[np.ndarray, np.ndarray]:
    """The placement box (low, high corners) of a table square of half side ``half`` around ``centre``."""
    lo = np.array([centre[0] - half, centre[1] - half, 0.0], np.float32)
    hi = np.array([centre[0] + half, centre[1] + half, PLACE_Z_MAX], np.float32)
    return lo, hi


class ClickError(ValueError):
    """A clicked grasp or placement point that no action of the task can carry out; says why."""


def action_from_points(endpoints: np.ndarray, grasp: np.ndarray, place: np.ndarray,
                       workspace: tuple[np.ndarray, np.ndarray] | None = None,
                       delta_max: float = DELTA_MAX) -> dict:
    """The paper's action (p_g, δ, p_p) for a person's grasp and placement points (Section IV.A):
    p_g is the endpoint nearest the grasp point on the table plane, δ = grasp − p_{p_g}, p_p the
    placement point. Raises ClickError when the grasp is farther than ``delta_max`` per axis from
    every endpoint, or the placement lies outside the workspace box."""
    ends = np.asarray(endpoints, np.float64).reshape(-1, 3)
    grasp, place = np.asarray(grasp, np.float64).ravel(), np.asarray(place, np.float64).ravel()
    if grasp.shape != (3,) or place.shape != (3,) or not (np.isfinite(grasp).all() and np.isfinite(place).all()):
        raise ClickError("the grasp and placement points must be finite 3-D points")
    lo, hi = workspace if workspace is not None else workspace_box()
    if (place[:2] < lo[:2]).any() or (place[:2] > hi[:2]).any():
        raise ClickError(f"the placement ({place[0]:.3f}, {place[1]:.3f}) m lies outside the workspace "
                         f"x ∈ [{lo[0]:.2f}, {hi[0]:.2f}], y ∈ [{lo[1]:.2f}, {hi[1]:.2f}] m")
    p_g = int(np.argmin(np.linalg.norm(ends[:, :2] - grasp[:2], axis=1)))
    delta = grasp - ends[p_g]
    delta[2] = 0.0 if abs(delta[2]) > delta_max else delta[2]  # the height comes from the cloth, not the click
    if np.abs(delta[:2]).max() > delta_max:
        raise ClickError(f"the grasp point is {100 * np.linalg.norm(delta[:2]):.1f} cm from the nearest "
                         f"endpoint p{p_g + 1}: click within {100 * delta_max:.0f} cm of an endpoint")
    return {"p_g": p_g, "delta": delta.astype(np.float32),
            "p_p": np.array([place[0], place[1], max(place[2], float(lo[2]))], np.float32)}


class ActionScale:
    """b ∈ [−1, 1]⁶ ↔ (δ, p_p) in metres: δ within ±delta_max, p_p within the workspace box.

    The actor's tanh output lives in b; what travels on the bus and reaches the robot is metres."""

    def __init__(self, delta_max: float, p_p_low: np.ndarray, p_p_high: np.ndarray) -> None:
        self.delta_max = float(delta_max)
        self.low = np.concatenate([[-delta_max] * 3, p_p_low]).astype(np.float64)
        self.high = np.concatenate([[delta_max] * 3, p_p_high]).astype(np.float64)

    @classmethod
    def default(cls) -> "ActionScale":
        """The scale of the paper's workspace (`workspace_box()` and `DELTA_MAX`)."""
        return cls(DELTA_MAX, *workspace_box())

    @property
    def p_p_low(self) -> np.ndarray:
        return self.low[3:]

    @property
    def p_p_high(self) -> np.ndarray:
        return self.high[3:]

    def to_unit(self, delta: np.ndarray, p_p: np.ndarray) -> np.ndarray:
        x = np.concatenate([delta, p_p], axis=-1)
        return np.clip(2 * (x - self.low) / (self.high - self.low) - 1, -1, 1).astype(np.float32)

    def from_unit(self, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        x = self.low + (np.clip(b, -1, 1) + 1) / 2 * (self.high - self.low)
        return x[..., :3].astype(np.float32), x[..., 3:].astype(np.float32)

    def __eq__(self, other: object) -> bool:
        # to float32 precision: the scale travels on the bus as float32
        return (isinstance(other, ActionScale) and np.allclose(self.low, other.low, rtol=0, atol=1e-6)
                and np.allclose(self.high, other.high, rtol=0, atol=1e-6))

    def __repr__(self) -> str:
        return f"ActionScale(delta_max={self.delta_max}, p_p_low={self.p_p_low.tolist()}, p_p_high={self.p_p_high.tolist()})"
