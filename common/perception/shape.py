"""Task completion by shape matching, as the paper scores its real runs (physical experiments).

The cloth's outline on the table is compared with the task's target shape by `cv2.matchShapes`
(Hu-moment distance, invariant to position, rotation and scale): a right isosceles triangle of legs
l_s for the diagonal fold, an l_s × l_s/2 rectangle for the axis fold, the l_s square for flattening.
The paper reports "the similarity" and calls a run successful above 0.9 without saying how the
distance d becomes a similarity; here completion = 1 − d (clipped to [0, 1]; d = 0 for the target
itself), with the I1 distance. What that metric can and cannot tell (measured, docs/perception.md): a
fold's flat start scores 0.75 (diagonal) and 0.82 (axis), folded outcomes in simulation 0.97–1.0; but
Hu moments are scale-invariant (a small square scores as flat as a large one) and close for these
shapes (a triangle scores 0.907 against the axis-fold rectangle), so the env's e_t / f_t remain the
measures to train and compare on.
"""

from __future__ import annotations

import cv2
import numpy as np

from common.tasks import CLOTH_SIDE_M
from common.tasks.rewards import SUCCESS

__all__ = ["SUCCESS", "completion", "target_shape"]


def target_shape(task: str, side: float = CLOTH_SIDE_M) -> np.ndarray:
    """The target outline (N, 2) in metres."""
    if task == "diagonal-fold":
        return np.array([[0, 0], [side, 0], [0, side]], np.float32)
    if task == "axis-fold":
        return np.array([[0, 0], [side, 0], [side, side / 2], [0, side / 2]], np.float32)
    if task == "flatten":
        return np.array([[0, 0], [side, 0], [side, side], [0, side]], np.float32)
    raise ValueError(f"unknown task {task!r}")


def completion(outline_xy: np.ndarray, task: str) -> float:
    """1 − matchShapes(outline, target) in [0, 1]; ``outline_xy``: the cloth's outline (N, 2) in metres."""
    outline = np.asarray(outline_xy, np.float32).reshape(-1, 1, 2)
    if len(outline) < 3:
        raise ValueError("an outline needs at least 3 points")
    d = cv2.matchShapes(outline, target_shape(task).reshape(-1, 1, 2), cv2.CONTOURS_MATCH_I1, 0.0)
    return float(np.clip(1.0 - d, 0.0, 1.0))
