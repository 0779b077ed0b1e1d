"""H(s; θ^h): the HTSK fuzzy grasp-point selector of Section III.A.1, and D_grasp.

R rules with Gaussian membership functions exp(−(x_d − m_rd)² / (2σ_rd²)). A rule's log firing level
is H_r = Σ_d −(x_d − m_rd)² / (2σ_rd²) in plain TSK; HTSK replaces it by its mean over the D input
dimensions, H*_r = H_r / D, so that the softmax normalisation ω̄_r = exp(H*_r) / Σ exp(H*_r) does not
saturate (only one rule firing) as D grows. First-order consequents y_r = W_r [x; 1] give the logits
over the k candidate endpoints: logits = Σ_r ω̄_r y_r. Centres start at k-means centroids of the
(standardised) training states; cross-entropy, Adam (lr 0.04, batch 64, weight decay 1e-8).
"""

from __future__ import annotations

import copy
import logging
from typing import Literal

import numpy as np
import torch
from pydantic import BaseModel, ConfigDict
from torch import nn
from torch.nn import functional as F

log = logging.getLogger(__name__)


class HTSK(nn.Module):
    """First-order (H)TSK classifier; ``high_dim=False`` gives plain TSK (sum instead of mean)."""

    def __init__(self, in_dim: int, classes: int, rules: int = 8, high_dim: bool = True) -> None:
        super().__init__()
        self.in_dim, self.classes, self.rules, self.high_dim = in_dim, classes, rules, high_dim
        self.centres = nn.Parameter(torch.zeros(rules, in_dim))
        self.log_sigma = nn.Parameter(torch.zeros(rules, in_dim))
        self.consequents = nn.Parameter(torch.zeros(rules, in_dim + 1, classes))
        nn.init.normal_(self.consequents, 0.0, 0.1)

    def rule_activation(self, x: torch.Tensor) -> torch.Tensor:
        """H*_r (HTSK: mean over dimensions) or H_r (TSK: sum), shape (B, R)."""
        z = -(x[:, None, :] - self.centres) ** 2 / (2 * torch.exp(2 * self.log_sigma))
        return z.mean(dim=-1) if self.high_dim else z.sum(dim=-1)

    def firing(self, x: torch.Tensor) -> torch.Tensor:
        """Normalised firing levels ω̄_r, shape (B, R), rows sum to 1."""
        return torch.softmax(self.rule_activation(x), dim=-1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Logits over the k endpoints, shape (B, k)."""
        x1 = torch.cat([x, torch.ones_like(x[:, :1])], dim=-1)
        y = torch.einsum("bd,rdk->brk", x1, self.consequents)
        return torch.einsum("br,brk->bk", self.firing(x), y)


def kmeans(x: np.ndarray, k: int, rng: np.random.Generator, iters: int = 50) -> np.ndarray:
    """Lloyd's k-means with k-means++ seeding; returns (k, D) centroids (k ≤ len(x) rows)."""
    k = min(k, len(x))
    centres = [x[rng.integers(len(x))]]
    for _ in range(1, k):
        d2 = np.min([((x - c) ** 2).sum(axis=1) for c in centres], axis=0)
        total = d2.sum()
        centres.append(x[rng.choice(len(x), p=d2 / total)] if total > 0 else x[rng.integers(len(x))])
    c = np.array(centres)
    for _ in range(iters):
        label = ((x[:, None, :] - c[None]) ** 2).sum(-1).argmin(axis=1)
        new = np.array([x[label == j].mean(axis=0) if (label == j).any() else c[j] for j in range(k)])
        if np.allclose(new, c):
            break
        c = new
    return c


class HTSKConfig(BaseModel):
    """Hyperparameters of the grasp-point selector H and its training on D_grasp."""

    model_config = ConfigDict(extra="forbid", validate_assignment=True, use_attribute_docstrings=True)

    rules: int = 8
    lr: float = 0.04
    batch: int = 64
    weight_decay: float = 1e-8
    max_epochs: int = 300
    patience: int = 20
    """Stop ("converged") after this many epochs without a 1e-4 improvement of the training loss."""
    retrain_after: int = 50
    """Retrain once more than this many new samples have entered D_grasp."""
    refit: Literal["guarded", "scratch"] = "guarded"
    """How a retraining goes. ``scratch``: a new H from a new k-means initialisation and new input
    statistics, on all of D_grasp, each time. ``guarded``: the current H trained on, with the input
    statistics of its first fit (D_demo's), and kept only if it picks the demonstrated endpoint on
    D_demo's states at least as often as the H before it; a retraining that loses demonstrated
    choices is dropped (docs/training.md, "Why the policy fell after pre-training")."""


class GraspSelector:
    """H(s; θ^h) with its input standardisation and its training set D_grasp."""

    def __init__(self, state_dim: int, endpoints: int, config: HTSKConfig | None = None, seed: int = 0) -> None:
        self.config = config or HTSKConfig()
        self.state_dim, self.endpoints = state_dim, endpoints
        self.rng = np.random.default_rng(seed)
        self.generator = torch.Generator().manual_seed(seed)
        self.model = HTSK(state_dim, endpoints, self.config.rules)
        self.mean = np.zeros(state_dim, np.float32)
        self.std = np.ones(state_dim, np.float32)
        self.states: list[np.ndarray] = []
        self.labels: list[int] = []
        self.demo: list[bool] = []
        """Whether each sample of D_grasp is a demonstration's (the guard of a guarded refit)."""
        self.new_since_fit = 0
        self.fits = 0
        self.dropped_fits = 0
        """Guarded retrainings dropped because they chose the demonstrated endpoint less often."""

    # --- D_grasp -----------------------------------------------------------------------------------

    def add(self, state: np.ndarray, p_g: int, demo: bool = False) -> None:
        """Add (s, p_g) to D_grasp (demonstration steps, and steps that advanced the task)."""
        if not 0 <= int(p_g) < self.endpoints:
            raise ValueError(f"p_g = {p_g} is not an endpoint index 0..{self.endpoints - 1}")
        self.states.append(np.asarray(state, np.float32))
        self.labels.append(int(p_g))
        self.demo.append(bool(demo))
        self.new_since_fit += 1

    def __len__(self) -> int:
        return len(self.labels)

    @property
    def due(self) -> bool:
        return self.new_since_fit > self.config.retrain_after

    # --- training ----------------------------------------------------------------------------------

    def fit(self) -> float:
        """Train on D_grasp until the loss stops improving; returns the final training accuracy."""
        if not self.labels:
            raise ValueError("D_grasp is empty: the grasp selector needs demonstrations to train on")
        cfg = self.config
        x = np.stack(self.states)
        guarded = cfg.refit == "guarded" and self.fits > 0
        if not guarded:
            self.mean = x.mean(axis=0)
            self.std = np.maximum(x.std(axis=0), 1e-3)
        xs = torch.as_tensor((x - self.mean) / self.std, dtype=torch.float32)
        y = torch.as_tensor(self.labels)
        demo = torch.as_tensor(self.demo, dtype=torch.bool)
        before = copy.deepcopy(self.model) if guarded else None
        if not guarded:
            self.model = HTSK(self.state_dim, self.endpoints, cfg.rules)
            with torch.no_grad():
                c = kmeans(xs.numpy(), cfg.rules, self.rng)
                self.model.centres[: len(c)] = torch.as_tensor(c)
                self.model.centres[len(c):] = torch.as_tensor(c[self.rng.integers(len(c), size=cfg.rules - len(c))])
        opt = torch.optim.Adam(self.model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
        best, stale = float("inf"), 0
        for _ in range(cfg.max_epochs):
            order = torch.randperm(len(y), generator=self.generator)
            total = 0.0
            for i in range(0, len(y), cfg.batch):
                idx = order[i: i + cfg.batch]
                loss = F.cross_entropy(self.model(xs[idx]), y[idx])
                opt.zero_grad()
                loss.backward()
                opt.step()
                total += float(loss.detach()) * len(idx)
            total /= len(y)
            if total < best - 1e-4:
                best, stale = total, 0
            else:
                stale += 1
                if stale >= cfg.patience:
                    break
        self.new_since_fit = 0
        self.fits += 1
        if before is not None and bool(demo.any()):
            with torch.no_grad():
                kept = float((before(xs[demo]).argmax(dim=1) == y[demo]).float().mean())
                now = float((self.model(xs[demo]).argmax(dim=1) == y[demo]).float().mean())
            if now < kept:  # interaction must not undo what the demonstrations taught H
                self.model = before
                self.dropped_fits += 1
                log.debug("HTSK refit %d dropped: demonstrated endpoint on %.3f of D_demo's states, was %.3f",
                          self.fits, now, kept)
        with torch.no_grad():
            acc = float((self.model(xs).argmax(dim=1) == y).float().mean())
        log.debug("HTSK fit %d on %d samples: loss %.4f, accuracy %.3f", self.fits, len(y), best, acc)
        return acc

    # --- inference ---------------------------------------------------------------------------------

    def probabilities(self, states: np.ndarray) -> np.ndarray:
        x = torch.as_tensor((np.atleast_2d(states) - self.mean) / self.std, dtype=torch.float32)
        with torch.no_grad():
            return torch.softmax(self.model(x), dim=-1).numpy()

    def __call__(self, states: np.ndarray) -> np.ndarray:
        """p_g = argmax of H's distribution over endpoints, one per state row."""
        return self.probabilities(states).argmax(axis=1)

    def state_dict(self) -> dict:
        return {"model": self.model.state_dict(), "mean": self.mean, "std": self.std,
                "states": np.stack(self.states) if self.states else np.zeros((0, self.state_dim), np.float32),
                "labels": np.asarray(self.labels, np.int64), "demo": np.asarray(self.demo, bool),
                "new_since_fit": self.new_since_fit, "fits": self.fits, "dropped_fits": self.dropped_fits,
                "rng": self.rng.bit_generator.state, "generator": self.generator.get_state()}

    def load_state_dict(self, d: dict) -> None:
        self.model.load_state_dict(d["model"])
        self.mean, self.std = np.asarray(d["mean"]), np.asarray(d["std"])
        self.states = list(np.asarray(d["states"], np.float32))
        self.labels = [int(v) for v in d["labels"]]
        # snapshots from before the flag: which samples were demonstrations is not known (no guard)
        self.demo = [bool(v) for v in d.get("demo", np.zeros(len(self.labels), bool))]
        self.new_since_fit, self.fits = int(d["new_since_fit"]), int(d["fits"])
        self.dropped_fits = int(d.get("dropped_fits", 0))
        # the refits' own random streams (k-means seeds, batch order): a resumed run refits as the one
        # that did not stop (snapshots from before they were kept go on from the seed's start)
        if "rng" in d:
            self.rng.bit_generator.state = d["rng"]
            self.generator.set_state(d["generator"])
