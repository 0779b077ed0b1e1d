"""Plausibility gates: a perceived state that cannot be the cloth's is refused, with the reason, instead
of being sent on as s_t (a wrong state moves the arm on a lie).

Each gate compares what was measured with what a cloth of side l_s on the table can look like:

- **area**: the outline's area over l_s² (f_t) above what a flat cloth covers, or below what the task's
  cloth ever covers: the outline is then not the cloth's (a table's grain or seams, the arm);
- **extent**: the outline wider than the cloth's diagonal;
- **height**: an endpoint higher above the table than the cloth's layers reach (something that is not
  cloth over it: a block, a hand), or below the table;
- **jump**: an endpoint that moved more than a few centimetres since the last trusted frame while no
  action ran in between;

and before them those of segmentation and lifting (`common.perception.segment`): **occluded** (something
higher than the cloth's layers reach touches the outline), **depth** (a hole in the depth image under an
endpoint), **table** (the table plane seen in depth is not where calibration put it).

The limits are set against the simulator's cloth through the simulated camera
(`experiments/gate_limits.py`, docs/results/perception-gates/heights.json): a flat cloth reads f_t
1.014, a fold's corners reach 0.036 m (axis fold), flattening's octagon points 0.047 m on a crumpled
cloth whose highest node is at 0.052 m.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from common.perception.state import Perceived
from common.tasks import CLOTH_SIDE_M


class Refused(ValueError):
    """A measured state that failed a gate; ``reasons`` name each failure."""

    def __init__(self, reasons: list[str]) -> None:
        super().__init__("; ".join(reasons))
        self.reasons = list(reasons)


@dataclass
class GateLimits:
    f_max: float = 1.10
    """Largest outline area over l_s² (a flat cloth: 1.0)."""
    f_min: dict[str, float] = field(default_factory=lambda: {"fold": 0.35, "flatten": 0.08})
    """Smallest, by kind of task (a diagonal or axis fold halves the area; a crumpled cloth covers less)."""
    extent: float = 1.15
    """Widest outline, as a multiple of the cloth's diagonal √2 l_s."""
    height_max: dict[str, float] = field(default_factory=lambda: {"fold": 0.05, "flatten": 0.07})
    """Highest endpoint above the table (m), by kind of task."""
    below: float = -0.01
    """Lowest endpoint (m): below the table top by more than this is a depth error."""
    jump_m: float = 0.03
    """Farthest an endpoint may move between two frames with no action between them (m)."""


def check(seen: Perceived, task: str, limits: GateLimits | None = None, side: float = CLOTH_SIDE_M,
          previous: np.ndarray | None = None, table_z: float = 0.0) -> list[str]:
    """The reasons ``seen`` cannot be the cloth of ``task``; empty when it passes every gate.
    ``previous``: the endpoints of the last trusted frame when no action ran since (else None)."""
    lim = limits or GateLimits()
    kind = "flatten" if task == "flatten" else "fold"
    out: list[str] = list(seen.reasons)  # segmentation's and lifting's (common.perception.segment)
    if seen.f_t > lim.f_max:
        out.append(f"area: the outline covers f_t = {seen.f_t:.2f} l_s², more than a flat cloth ({lim.f_max:g}): "
                   "it is not the cloth's outline (the table's grain or seams, the arm?)")
    elif seen.f_t < lim.f_min[kind]:
        out.append(f"area: the outline covers f_t = {seen.f_t:.2f} l_s², less than this task's cloth ever does "
                   f"({lim.f_min[kind]:g})")
    xy = np.asarray(seen.outline, np.float64)
    if len(xy) >= 2:
        span = _span(xy)
        if span > lim.extent * math.sqrt(2) * side:
            out.append(f"extent: the outline spans {span:.2f} m, more than the cloth's diagonal "
                       f"({math.sqrt(2) * side:.2f} m)")
    ends = np.asarray(seen.endpoints, np.float64)
    plane = seen.segmentation.plane if seen.segmentation is not None else None
    z = plane.height(ends) if plane is not None else ends[:, 2] - table_z  # above the table seen in depth
    for i, h in enumerate(z):
        if h > lim.height_max[kind]:
            out.append(f"height: p{i + 1} is {h:.3f} m above the table, higher than the cloth's layers reach "
                       f"({lim.height_max[kind]:g} m): something that is not cloth is over it")
        elif h < lim.below:
            out.append(f"height: p{i + 1} is {-h:.3f} m below the table top: a depth error")
    if previous is not None and len(previous) == len(seen.endpoints):
        moved = np.linalg.norm(np.asarray(seen.endpoints, np.float64) - np.asarray(previous, np.float64), axis=1)
        for j in np.flatnonzero(moved > lim.jump_m):
            out.append(f"jump: p{j + 1} moved {moved[j]:.3f} m since the last trusted frame with no action in "
                       f"between (more than {lim.jump_m:g} m)")
    return out


def _span(xy: np.ndarray) -> float:
    """The largest distance between two outline points (over its convex hull's vertices)."""
    import cv2

    hull = cv2.convexHull(xy.astype(np.float32))[:, 0, :].astype(np.float64)
    d = np.linalg.norm(hull[:, None] - hull[None], axis=-1)
    return float(d.max())
