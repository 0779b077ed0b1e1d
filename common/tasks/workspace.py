"""Where the robot may act: the placement box on the table and the grasp offset bound (robot base frame, m).

These bound the action space of every task, so the simulator, the learner's action scale, the NMPC
mapping and the robot gateway's safety box start from the same numbers.
"""

from __future__ import annotations

import numpy as np

from common.tasks.rewards import CLOTH_SIDE_M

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


PLACEMENT_FRAMES = ("base", "grasp")
"""Frames the actor may learn p_p in: the robot base frame (the paper's), or the grasp point's own."""
GRASP_FRAME_REACH = 0.3
"""Largest move (m) along and across the grasp frame's axes: more than the table's half side."""
OCTAGON_DIRECTIONS = np.stack([np.cos(np.arange(8) * np.pi / 4), np.sin(np.arange(8) * np.pi / 4)], axis=1)
"""The flattening state's eight endpoints are the outline's extreme points in these directions (8, 2)."""
FLAT_SUPPORT = 0.5 * CLOTH_SIDE_M * np.abs(OCTAGON_DIRECTIONS).sum(axis=1)
"""h(θ): how far the flat square, axis-aligned as at reset, reaches from its centre in each octagon
direction (l_s / 2 along the axes, l_s / √2 along the diagonals)."""


def support_deficit(state: np.ndarray) -> np.ndarray:
    """For each of a flattening state's eight octagon points, how far (m) it lies inside where the flat
    square would reach in its direction: h(θ_i) − (p_i − c) · n_i, with c the contour's centre. The
    point with the largest deficit is where the outline is most pulled in, a choice the 28-d state
    itself determines."""
    state = np.asarray(state, np.float64)
    ends, centre = state[..., :24].reshape(*state.shape[:-1], 8, 3)[..., :2], state[..., 24:26]
    return FLAT_SUPPORT - np.einsum("...ij,ij->...i", ends - centre[..., None, :], OCTAGON_DIRECTIONS)


def outward(state: np.ndarray, p_g: np.ndarray, endpoints: int) -> np.ndarray:
    """The unit direction (…, 2) pointing out of the cloth at endpoint p_g of ``state`` (…, d): for the
    flattening octagon the direction its point is extreme in, for the folds' corners the direction
    from the corners' centroid (x if the corners coincide)."""
    state, p_g = np.asarray(state, np.float64), np.asarray(p_g, np.int64)
    if endpoints == 8:
        return OCTAGON_DIRECTIONS[p_g]
    ends = state[..., :3 * endpoints].reshape(*state.shape[:-1], endpoints, 3)[..., :2]
    v = np.take_along_axis(ends, p_g[..., None, None].repeat(2, -1), axis=-2)[..., 0, :] - ends.mean(axis=-2)
    norm = np.linalg.norm(v, axis=-1, keepdims=True)
    return np.where(norm > 1e-9, v / np.maximum(norm, 1e-9), np.array([1.0, 0.0]))


class ActionScale:
    """b ∈ [−1, 1]⁶ ↔ (δ, p_p) in metres: δ within ±delta_max, p_p within [p_p_low, p_p_high].

    The actor's tanh output lives in b; what travels on the bus and reaches the robot is metres in
    the base frame. With ``frame="grasp"`` the actor's p_p is the grasp point g = p_{p_g} + δ's move
    (along ``outward``, across it, height) and [p_p_low, p_p_high] bound that move; turned back into
    the base frame it is clipped to the workspace. Converting then needs the state and p_g."""

    def __init__(self, delta_max: float, p_p_low: np.ndarray, p_p_high: np.ndarray, frame: str = "base",
                 endpoints: int | None = None) -> None:
        if frame not in PLACEMENT_FRAMES:
            raise ValueError(f"placement frame {frame!r}: expected one of {PLACEMENT_FRAMES}")
        if frame == "grasp" and endpoints not in (4, 8):
            raise ValueError(f"a grasp-frame action scale needs the state's endpoints (4 or 8), got {endpoints}")
        self.delta_max, self.frame, self.endpoints = float(delta_max), frame, endpoints
        self.low = np.concatenate([[-delta_max] * 3, p_p_low]).astype(np.float64)
        self.high = np.concatenate([[delta_max] * 3, p_p_high]).astype(np.float64)
        self.workspace = workspace_box()

    @classmethod
    def default(cls) -> ActionScale:
        """The scale of the paper's workspace (`workspace_box()` and `DELTA_MAX`)."""
        return cls(DELTA_MAX, *workspace_box())

    @classmethod
    def grasp_frame(cls, endpoints: int, reach: float = GRASP_FRAME_REACH) -> ActionScale:
        """p_p learnt as the grasp point's move of up to ``reach`` along and across `outward`."""
        lo, hi = workspace_box()
        return cls(DELTA_MAX, np.array([-reach, -reach, lo[2]]), np.array([reach, reach, hi[2]]), "grasp", endpoints)

    @property
    def p_p_low(self) -> np.ndarray:
        return self.low[3:]

    @property
    def p_p_high(self) -> np.ndarray:
        return self.high[3:]

    def _axes(self, state: np.ndarray | None, p_g: np.ndarray | int | None,
              delta: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The grasp point's (x, y) and the frame's two axes, each (…, 2)."""
        if state is None or p_g is None:
            raise ValueError("a grasp-frame action scale needs the state and p_g to convert p_p")
        k = self.endpoints
        assert k is not None  # a grasp frame's scale has them (__init__)
        state, p_g = np.asarray(state, np.float64), np.asarray(p_g)
        ends = state[..., :3 * k].reshape(*state.shape[:-1], k, 3)
        g = np.take_along_axis(ends, p_g[..., None, None].repeat(3, -1).astype(np.int64), axis=-2)[..., 0, :2]
        d = outward(state, p_g, k)
        return g + np.asarray(delta, np.float64)[..., :2], d, np.stack([-d[..., 1], d[..., 0]], axis=-1)

    def to_unit(self, delta: np.ndarray, p_p: np.ndarray, state: np.ndarray | None = None,
                p_g: np.ndarray | int | None = None) -> np.ndarray:
        """b for (δ, p_p) in metres (p_p in the base frame); rows of a batch convert at once."""
        delta, p_p = np.asarray(delta, np.float64), np.asarray(p_p, np.float64)
        if self.frame == "grasp":
            g, d, n = self._axes(state, p_g, delta)
            v = p_p[..., :2] - g
            p_p = np.stack([(v * d).sum(-1), (v * n).sum(-1), p_p[..., 2]], axis=-1)
        x = np.concatenate([delta, p_p], axis=-1)
        return np.clip(2 * (x - self.low) / (self.high - self.low) - 1, -1, 1).astype(np.float32)

    def from_unit(self, b: np.ndarray, state: np.ndarray | None = None,
                  p_g: np.ndarray | int | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(δ, p_p) in metres, p_p in the base frame, for b."""
        x = self.low + (np.clip(b, -1, 1) + 1) / 2 * (self.high - self.low)
        delta, p_p = x[..., :3], x[..., 3:]
        if self.frame == "grasp":
            g, d, n = self._axes(state, p_g, delta)
            xy = g + p_p[..., :1] * d + p_p[..., 1:2] * n
            p_p = np.clip(np.concatenate([xy, p_p[..., 2:]], axis=-1), *self.workspace)
        return delta.astype(np.float32), p_p.astype(np.float32)

    def __eq__(self, other: object) -> bool:
        # to float32 precision: the scale travels on the bus as float32
        return (isinstance(other, ActionScale) and self.frame == other.frame
                and (self.frame == "base" or self.endpoints == other.endpoints)
                and np.allclose(self.low, other.low, rtol=0, atol=1e-6)
                and np.allclose(self.high, other.high, rtol=0, atol=1e-6))

    def __repr__(self) -> str:
        frame = "" if self.frame == "base" else f", frame='grasp', endpoints={self.endpoints}"
        return (f"ActionScale(delta_max={self.delta_max}, p_p_low={self.p_p_low.tolist()}, "
                f"p_p_high={self.p_p_high.tolist()}{frame})")
