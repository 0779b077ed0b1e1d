"""The paper's evaluation metrics (Section IV.A–B).

R^{i,t}_avg: mean test reward of seed i in test epoch t (10 episodes);
R^t_avg = mean_i R^{i,t}_avg;  R_avg = mean_t R^t_avg;  σ^t = std_i R^{i,t}_avg;  σ_avg = mean_t σ^t;
Rank_avg / Rank_σ: ranks of the algorithms by R_avg (higher is better) and σ_avg (lower is better).
Similarity of two algorithms' curves (Section IV.B): cosine, DTW and Pearson on the R^t_avg sequences
(RCS, RDT, RPC) and on the σ^t sequences (SCS, SDT, SPC). DTW comes from dtaidistance; it is a
distance (0 for identical curves), the others are similarities.
"""

from __future__ import annotations

import numpy as np
from dtaidistance import dtw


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
    """σ^t: the spread of R^{i,t}_avg over seeds (population standard deviation)."""
    return per_seed_epoch_means(rewards).std(axis=0)


def summary(rewards: np.ndarray) -> dict[str, float]:
    return {"R_avg": float(curve(rewards).mean()), "sigma_avg": float(std_curve(rewards).mean())}


def smooth(x: np.ndarray, window: int = 3) -> np.ndarray:
    """Moving average over ``window`` points (shrinking at the ends), as the paper's curves."""
    x = np.asarray(x, np.float64)
    half = window // 2
    return np.array([x[max(0, i - half): i + half + 1].mean() for i in range(len(x))])


def rank(values: dict[str, float], higher_is_better: bool = True) -> dict[str, float]:
    """Rank 1 = best; ties share the mean of their ranks."""
    names = list(values)
    v = np.array([values[n] for n in names], np.float64)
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
