"""The paper's evaluation metrics (Section IV.A–B).

R^{i,t}_avg: mean test reward of seed i in test epoch t (10 episodes);
R^t_avg = mean_i R^{i,t}_avg;  R_avg = mean_t R^t_avg;  σ^t = std_i R^{i,t}_avg (sample std);  σ_avg = mean_t σ^t;
Rank_avg / Rank_σ: ranks of the algorithms by R_avg (higher is better) and σ_avg (lower is better).
Similarity of two algorithms' curves (Section IV.B): cosine, DTW and Pearson on the R^t_avg sequences
(RCS, RDT, RPC) and on the σ^t sequences (SCS, SDT, SPC). DTW comes from dtaidistance; it is a
distance (0 for identical curves), the others are similarities.
"""

from __future__ import annotations

from collections.abc import Hashable, Mapping
from typing import TypedDict, TypeVar

import numpy as np
from dtaidistance import dtw

K = TypeVar("K", bound=Hashable)


def per_seed_epoch_means(rewards: np.ndarray) -> np.ndarray:
    """R^{i,t}_avg from rewards shaped (seeds, test epochs, episodes)."""
    r = np.asarray(rewards, np.float64)
    if r.ndim != 3:
        raise ValueError(f"rewards must be shaped (seeds, epochs, episodes), got {r.shape}")
    return r.mean(axis=2)


def curve(rewards: np.ndarray) -> np.ndarray:
    """R^t_avg, one value per test epoch."""
    return per_seed_epoch_means(rewards).mean(axis=0)


def std_curve(rewards: np.ndarray) -> np.ndarray:
    """σ^t: the spread of R^{i,t}_avg over seeds, the sample standard deviation (ddof 1: the seeds are a
    sample of the seeds a user could draw; the paper does not say which it used). NaN for one seed."""
    means = per_seed_epoch_means(rewards)
    if means.shape[0] < 2:
        return np.full(means.shape[1], np.nan)
    return means.std(axis=0, ddof=1)


def summary(rewards: np.ndarray) -> dict[str, float]:
    return {"R_avg": float(curve(rewards).mean()), "sigma_avg": float(std_curve(rewards).mean())}


def smooth(x: np.ndarray, window: int = 3) -> np.ndarray:
    """Moving average over ``window`` points (shrinking at the ends), as the paper's curves."""
    x = np.asarray(x, np.float64)
    half = window // 2
    return np.array([x[max(0, i - half): i + half + 1].mean() for i in range(len(x))])


def rank(values: Mapping[K, float], higher_is_better: bool = True) -> dict[K, float]:
    """Rank 1 = best; ties share the mean of their ranks."""
    names = list(values)
    v = np.array([values[n] for n in names], np.float64)
    if np.isnan(v).any():  # (σ of one seed): nothing to rank by
        return {n: float("nan") for n in names}
    key = -v if higher_is_better else v
    order = np.argsort(key, kind="stable")
    ranks = np.empty(len(v))
    ranks[order] = np.arange(1, len(v) + 1)
    for u in np.unique(key):
        tie = key == u
        ranks[tie] = ranks[tie].mean()
    return dict(zip(names, ranks.tolist()))


def cosine(a: np.ndarray, b: np.ndarray) -> float:
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    denom = np.linalg.norm(a) * np.linalg.norm(b)
    return float(a @ b / denom) if denom > 0 else 0.0


def pearson(a: np.ndarray, b: np.ndarray) -> float:
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    if a.std() == 0 or b.std() == 0:
        return 0.0
    return float(np.corrcoef(a, b)[0, 1])


def dtw_distance(a: np.ndarray, b: np.ndarray) -> float:
    return float(dtw.distance(np.asarray(a, np.float64), np.asarray(b, np.float64)))


def similarity(rewards_a: np.ndarray, rewards_b: np.ndarray) -> dict[str, float]:
    """The six measures of Section IV.B between two (seeds, epochs, episodes) reward arrays."""
    ra, rb = curve(rewards_a), curve(rewards_b)
    sa, sb = std_curve(rewards_a), std_curve(rewards_b)
    return {"RCS": cosine(ra, rb), "RDT": dtw_distance(ra, rb), "RPC": pearson(ra, rb),
            "SCS": cosine(sa, sb), "SDT": dtw_distance(sa, sb), "SPC": pearson(sa, sb)}


Outcomes = TypedDict("Outcomes", {
    "episodes": int, "mean": float, "std": float | None, "sem": float | None, "final_mean": float,
    "completion_mean": float, "success_rate": float, "success_sem": float, "completion_ge_0.6": float,
    "completion_ge_0.8": float, "steps_mean": float})
"""`outcomes`' figures (std and sem None for one start), as result files write them."""


def outcomes(returns: list[float], finals: list[float], completions: list[float],
             steps: list[int]) -> Outcomes:
    """A policy's figures over a set of starts: the mean total reward ± its standard error, and the
    paper's physical-experiment figures (final task completion, success = completion > 0.9, the shares
    with completion ≥ 0.6 and ≥ 0.8, average actions), each share with its binomial standard error."""
    from common.tasks.rewards import SUCCESS

    n = len(returns)
    if not n or not (len(finals) == len(completions) == len(steps) == n):
        raise ValueError(f"outcomes of {n} starts need as many finals, completions and steps")
    r, c = np.asarray(returns, np.float64), np.asarray(completions, np.float64)

    def share(mask: np.ndarray) -> tuple[float, float]:
        p = float(mask.mean())
        return round(p, 4), round(float(np.sqrt(p * (1 - p) / n)), 4)

    success, success_sem = share(c > SUCCESS)
    return {
        "episodes": n, "mean": round(float(r.mean()), 3),
        "std": round(float(r.std(ddof=1)), 3) if n > 1 else None,
        "sem": round(float(r.std(ddof=1) / np.sqrt(n)), 3) if n > 1 else None,
        "final_mean": round(float(np.mean(finals)), 3),
        "completion_mean": round(float(c.mean()), 4),
        "success_rate": success, "success_sem": success_sem,
        "completion_ge_0.6": share(c >= 0.6)[0], "completion_ge_0.8": share(c >= 0.8)[0],
        "steps_mean": round(float(np.mean(steps)), 2),
    }


def over_seeds(values: list[float]) -> dict[str, float | int | None]:
    """Mean and sample standard deviation (ddof 1) of one figure over training seeds."""
    v = np.asarray(values, np.float64)
    return {"seeds": len(v), "mean": round(float(v.mean()), 3) if len(v) else None,
            "std": round(float(v.std(ddof=1)), 3) if len(v) > 1 else None}
