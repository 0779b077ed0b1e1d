"""The adder: turns a stream of steps into replay items with 1-step and n-step targets.

An item holds (s_i, p_g, b_i, r_i, s_{i+1}, done) for L_1s and (R_n, s_{i+m}, done_n, γ^m) for L_ns,
with R_n = Σ_{k<m} γ^k r_{i+k} and m ≤ n: the window is cut at the episode's end (then nothing is
bootstrapped) or at a gap in the step numbers (then it bootstraps from the last state it has).
Steps of many episodes may interleave (many actors); each episode keeps its own window.
"""

from __future__ import annotations

from collections import OrderedDict, deque
from dataclasses import dataclass

import numpy as np


@dataclass
class Step:
    """One environment step as the learner sees it; ``b`` = (δ, p_p) normalised to [−1, 1]⁶."""

    state: np.ndarray
    p_g: int
    b: np.ndarray
    r: float
    next_state: np.ndarray
    done: bool
    t: int
    demo: bool = False
    grasp: bool = False
    """Whether (s, p_g) belongs to D_grasp (a demonstration, or a step that advanced the task)."""


@dataclass
class Item:
    state: np.ndarray
    p_g: int
    b: np.ndarray
    r: float
    next_state: np.ndarray
    done: bool
    r_n: float
    state_n: np.ndarray
    done_n: bool
    gamma_n: float
    demo: bool
    grasp: bool


class NStepAdder:
    def __init__(self, n: int = 3, gamma: float = 0.99, max_open_episodes: int = 10_000) -> None:
        if n < 1:
            raise ValueError("n-step length must be ≥ 1")
        self.n, self.gamma, self.max_open = n, gamma, max_open_episodes
        self._open: OrderedDict[str, deque[Step]] = OrderedDict()

    def add(self, episode: str, step: Step) -> list[Item]:
        """Add a step of ``episode``; returns the items whose window is now complete."""
        out: list[Item] = []
        window = self._open.get(episode)
        if window and window[-1].t + 1 != step.t:  # lost or reordered steps: close what we have
            out += self._drain(window, terminal=False)
            window = None
        if window is None:
            window = self._open[episode] = deque()
            while len(self._open) > self.max_open:  # an episode whose end never came (crashed actor)
                _, stale = self._open.popitem(last=False)
                out += self._drain(stale, terminal=False)
        self._open.move_to_end(episode)
        window.append(step)
        if step.done:
            out += self._drain(window, terminal=True)
            del self._open[episode]
        elif len(window) == self.n:
            out.append(self._item(window))
            window.popleft()
        return out

    def state_dict(self) -> dict:
        """The open windows (episodes whose end has not come yet), for a learner checkpoint: without
        them a restarted learner would cut those episodes' n-step returns short."""
        return {"n": self.n, "gamma": self.gamma,
                "open": [(episode, list(window)) for episode, window in self._open.items()]}

    def load_state_dict(self, d: dict) -> None:
        if d["n"] != self.n or d["gamma"] != self.gamma:
            raise ValueError(f"adder checkpoint has n={d['n']}, γ={d['gamma']}; this adder n={self.n}, γ={self.gamma}")
        self._open = OrderedDict((episode, deque(window)) for episode, window in d["open"])

    def flush(self) -> list[Item]:
        """Items of every open episode, bootstrapped from their last state."""
        out: list[Item] = []
        for window in self._open.values():
            out += self._drain(window, terminal=False)
        self._open.clear()
        return out

    def _drain(self, window: deque[Step], terminal: bool) -> list[Item]:
        items = []
        while window:
            items.append(self._item(window, terminal))
            window.popleft()
        return items

    def _item(self, window: deque[Step], terminal: bool = False) -> Item:
        first, last = window[0], window[-1]
        r_n = sum(self.gamma ** k * s.r for k, s in enumerate(window))
        return Item(state=first.state, p_g=first.p_g, b=first.b, r=first.r, next_state=first.next_state,
                    done=first.done, r_n=float(r_n), state_n=last.next_state,
                    done_n=bool(last.done and terminal), gamma_n=self.gamma ** len(window),
                    demo=first.demo, grasp=first.grasp)
