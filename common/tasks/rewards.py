"""The paper's task errors e_t and rewards r(s_t, a_t) (Section II, eqs. for e_t and r)."""

from __future__ import annotations

import math

import numpy as np

CLOTH_SIDE_M = 0.24
"""l_s: side length of the square cloth (m)."""
T_Z = 0.01
"""t_z: the smallest change of e_t (or f_t) that counts as a significant step (±3 reward, D_grasp)."""
E_COMPLETE = 0.1
"""A fold is complete at e_t ≤ 0.1 (the paper's end condition of a demonstration round)."""
F_COMPLETE = 0.9
"""Flattening is complete at f_t ≥ 0.9 (the same; also the physical experiments' success rule)."""


def diagonal_fold_error(p: np.ndarray, f_t: float, l_s: float = CLOTH_SIDE_M) -> float:
    """e_t = ‖p1 − p3‖ + |√2 l_s − ‖p2 − p4‖| + |f_t − 0.5|."""
    return float(np.linalg.norm(p[0] - p[2]) + abs(math.sqrt(2) * l_s - np.linalg.norm(p[1] - p[3]))
                 + abs(f_t - 0.5))


def axis_fold_error(p: np.ndarray, f_t: float, l_s: float = CLOTH_SIDE_M) -> float:
    """e_t = ‖p1 − p2‖ + ‖p3 − p4‖ + |l_s − ‖p1 − p3‖| + |l_s − ‖p2 − p4‖| + |f_t − 0.5|."""
    return float(np.linalg.norm(p[0] - p[1]) + np.linalg.norm(p[2] - p[3])
                 + abs(l_s - np.linalg.norm(p[0] - p[2])) + abs(l_s - np.linalg.norm(p[1] - p[3]))
                 + abs(f_t - 0.5))


def task_error(task: str, endpoints: np.ndarray, f_t: float) -> float:
    """e_t for a fold; for flattening the paper uses f_t directly and e_t is defined as 1 − f_t."""
    if task == "diagonal-fold":
        return diagonal_fold_error(endpoints, f_t)
    if task == "axis-fold":
        return axis_fold_error(endpoints, f_t)
    if task == "flatten":
        return 1.0 - f_t
    raise ValueError(f"unknown task {task!r}")


def reward(task: str, done: bool, e_prev: float, e_t: float, f_prev: float, f_t: float,
           t_z: float = T_Z) -> float:
    """r(s_t, a_t): the decisive reward at the end, ±3 for a significant change, 0 otherwise."""
    if task == "flatten":
        if done:
            return 200.0 * f_t - 100.0
        progress = f_t - f_prev
    else:
        if done:
            return -200.0 * e_t + 100.0
        progress = e_prev - e_t
    if progress > t_z:
        return 3.0
    if -progress > t_z:
        return -3.0
    return 0.0


def advances_task(task: str, e_prev: float, e_t: float, f_prev: float, f_t: float, t_z: float = T_Z) -> bool:
    """Whether a step belongs in D_grasp (CPL): e_{t−1} − e_t > t_z, or f_t − f_{t−1} > t_z."""
    return (f_t - f_prev > t_z) if task == "flatten" else (e_prev - e_t > t_z)


def task_complete(task: str, e_t: float, f_t: float) -> bool:
    """Whether the task is done: e_t ≤ 0.1 for the folds, f_t ≥ 0.9 for flattening."""
    return f_t >= F_COMPLETE if task == "flatten" else e_t <= E_COMPLETE


SUCCESS = 0.9
"""Final task completion above which an episode counts as a success (the paper's physical experiments)."""


def task_completion(task: str, e_t: float, f_t: float) -> float:
    """Task completion in [0, 1]: f_t for flattening, 1 − e_t for the folds (clipped). The paper's
    success, final completion > 0.9, is then f_t > 0.9 or e_t < 0.1: the end condition of its
    demonstration rounds, and a final reward above 80. (The paper's real cell scores completion by
    shape matching, `common.perception.shape`, whose limits in telling the tasks apart docs/perception.md
    measures; the env's e_t / f_t are the exact figures a simulator has.)"""
    c = f_t if task == "flatten" else 1.0 - e_t
    return float(min(1.0, max(0.0, c)))
