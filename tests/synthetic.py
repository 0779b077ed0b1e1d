"""A one-step task with a known best action, for learning tests that take seconds.

Four endpoints form a square of side 0.6 m at a random offset; the state is their coordinates and a
flag (13-d like the folds). The flag says which two endpoints are good grasps (0 and 1, or 2 and 3);
the best action grasps one of them exactly (δ = 0) and places it on the opposite corner
((p_g + 2) mod 4). The demonstrator picks either good endpoint at random, so a policy that does not
condition (δ, p_p) on p_g learns the average of two placements, which is the loss-allocation
problem CPL addresses.
"""

from __future__ import annotations

import numpy as np

P_P_LOW = np.array([-1.0, -1.0, 0.0])
P_P_HIGH = np.array([1.0, 1.0, 0.15])
DELTA_MAX = 0.06
SQUARE = np.array([[-0.3, -0.3], [0.3, -0.3], [0.3, 0.3], [-0.3, 0.3]])


class PlaceTask:
    def __init__(self, actions: int = 1) -> None:
        self.rng = np.random.default_rng(0)
        self.state = np.zeros(13, np.float32)
        self.t_max, self.t = actions, 0
        """An episode is ``actions`` placements from the same state (the last one decides)."""

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        if seed is not None:
            self.rng = np.random.default_rng(seed)
        ends = np.zeros((4, 3))
        ends[:, :2] = SQUARE + self.rng.uniform(-0.2, 0.2, 2)
        flag = float(self.rng.integers(2))
        self.state = np.concatenate([ends.ravel(), [flag]]).astype(np.float32)
        self.t = 0
        return self.state.copy(), {}

    def ends(self) -> np.ndarray:
        return self.state[:12].reshape(4, 3).astype(np.float64)

    def good(self) -> np.ndarray:
        return np.array([0, 1]) if self.state[-1] > 0.5 else np.array([2, 3])

    def reward(self, action: dict) -> float:
        p_g = int(action["p_g"])
        if p_g not in self.good():
            return -50.0
        target = self.ends()[(p_g + 2) % 4]
        err = np.linalg.norm(np.asarray(action["p_p"]) - target) + np.linalg.norm(action["delta"])
        return float(max(-100.0, 100.0 - 200.0 * err))

    def step(self, action: dict):
        r = self.reward(action)
        self.t += 1
        return self.state.copy(), r, self.t >= self.t_max, False, {"advanced": r > 50.0, "e_t": 0.0, "f_t": 1.0}

    def demonstration(self, rng: np.random.Generator) -> dict:
        p_g = int(rng.choice(self.good()))
        return {"p_g": p_g, "delta": np.zeros(3, np.float32),
                "p_p": self.ends()[(p_g + 2) % 4].astype(np.float32)}


def demo_episodes(count: int, seed: int = 0) -> list[list[dict]]:
    env, rng = PlaceTask(), np.random.default_rng(seed)
    out = []
    for i in range(count):
        state, _ = env.reset(seed=10_000 + seed * 1000 + i)
        action = env.demonstration(rng)
        next_state, r, done, _, _ = env.step(action)
        out.append([{"state": state, **action, "reward": r, "next_state": next_state, "done": done}])
    return out
