"""The adder: turns a stream of steps into replay items with 1-step and n-step targets.

An item holds (s_i, p_g, b_i, r_i, s_{i+1}, done) for L_1s and (R_n, s_{i+m}, done_n, γ^m) for L_ns,
with R_n = Σ_{k<m} γ^k r_{i+k} and m ≤ n: the window is cut at the episode's end (then nothing is
bootstrapped) or at a gap in the step numbers (then it bootstraps from the last state it has).
Steps of many episodes may interleave (many actors); each episode keeps its own window.

Steps go through `NStepAdder.add_rows` as columns (one step, or a `TransitionBatch` from one sender):
the same items, in the same order, however they were batched, computed with one numpy pass per run
of consecutive steps of an episode; `NStepAdder._item` is the per-window rule it matches.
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
class Steps:
    """Consecutive steps as columns (row i is one `Step`); ``r`` is float64 as the learner receives it."""

    state: np.ndarray
    p_g: np.ndarray
    b: np.ndarray
    r: np.ndarray
    next_state: np.ndarray
    done: np.ndarray
    t: np.ndarray
    demo: np.ndarray
    grasp: np.ndarray

    def __len__(self) -> int:
        return len(self.t)

    @classmethod
    def of(cls, steps: list[Step]) -> Steps:
        col = lambda name, dtype=None: np.array([getattr(s, name) for s in steps], dtype)  # noqa: E731
        return cls(col("state"), col("p_g", np.int64), col("b"), col("r", np.float64), col("next_state"),
                   col("done", bool), col("t", np.int64), col("demo", bool), col("grasp", bool))

    def row(self, i: int) -> Step:
        return Step(self.state[i], int(self.p_g[i]), self.b[i], float(self.r[i]), self.next_state[i],
                    bool(self.done[i]), int(self.t[i]), bool(self.demo[i]), bool(self.grasp[i]))


_STEP_FIELDS = tuple(Steps.__dataclass_fields__)
ITEM_FIELDS = ("state", "p_g", "b", "r", "next_state", "done", "r_n", "state_n", "done_n", "gamma_n",
               "demo", "grasp")
Columns = dict[str, np.ndarray]
"""Items as columns, one array per name of `ITEM_FIELDS` (what the replay stores take)."""


def item_columns(items: list[Item]) -> Columns:
    return {name: np.asarray([getattr(it, name) for it in items]) for name in ITEM_FIELDS}


def concat_columns(parts: list[Columns]) -> Columns | None:
    parts = [p for p in parts if len(p["r"])]
    if not parts:
        return None
    if len(parts) == 1:
        return parts[0]
    return {name: np.concatenate([p[name] for p in parts]) for name in ITEM_FIELDS}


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
        self._gamma_k = np.array([gamma ** k for k in range(n + 1)])  # γ^k as `_item` computes it

    def add_rows(self, streams: list[str], steps: Steps) -> Columns | None:
        """Steps as columns (``streams[i]`` is row i's episode; one step is a batch of one): the items
        whose window is now complete, as columns in the order the steps completed them (the same
        however the steps were batched), or None when no window completed."""
        n = len(steps)
        if n == 0:
            return None
        t, done = steps.t, steps.done
        # runs: rows of one episode with consecutive step numbers, a done row ending its run
        cut = [0] + [i for i in range(1, n) if streams[i] != streams[i - 1] or t[i] != t[i - 1] + 1
                     or done[i - 1]] + [n]
        out: list[Columns] = []
        for lo, hi in zip(cut[:-1], cut[1:]):
            out += self._add_run(streams[lo], steps, lo, hi)
        return concat_columns(out)

    def _add_run(self, episode: str, s: Steps, lo: int, hi: int) -> list[Columns]:
        """Rows lo … hi − 1: one episode, consecutive steps, done at most on the last."""
        out: list[Columns] = []
        window = self._open.get(episode)
        if window and window[-1].t + 1 != s.t[lo]:
            out.append(item_columns(self._drain(window, terminal=False)))
            window = None
        if window is None:
            window = self._open[episode] = deque()
            while len(self._open) > self.max_open:
                _, stale = self._open.popitem(last=False)
                out.append(item_columns(self._drain(stale, terminal=False)))
        self._open.move_to_end(episode)
        n, w = self.n, len(window)
        if w:  # the open window's steps, then the run's rows
            head = Steps.of(list(window))
            rows = Steps(*(np.concatenate([getattr(head, f), getattr(s, f)[lo:hi]]) for f in _STEP_FIELDS))
        elif lo == 0 and hi == len(s):
            rows = s
        else:
            rows = Steps(*(getattr(s, f)[lo:hi] for f in _STEP_FIELDS))
        m = len(rows)
        terminal = bool(rows.done[-1])
        # an item at every position whose window is complete: all of them at the episode's end (windows
        # cut there, L = min(n, m − p)), else those with n steps ahead; the rest stays open
        emitted = m if terminal else max(0, m - n + 1)
        if emitted:
            # R_n = Σ_{k<L} γ^k r_{p+k}, summed in the order `_item` sums; past the episode's end r is 0
            r = np.concatenate([rows.r, np.zeros(n)]) if terminal else rows.r
            r_n = r[:emitted].copy()
            for k in range(1, n):
                r_n += self._gamma_k[k] * r[k:k + emitted]
            length = np.minimum(n, m - np.arange(emitted)) if terminal else np.full(emitted, n)
            last = np.arange(emitted) + length - 1
            out.append({"state": rows.state[:emitted], "p_g": rows.p_g[:emitted], "b": rows.b[:emitted],
                        "r": rows.r[:emitted], "next_state": rows.next_state[:emitted], "done": rows.done[:emitted],
                        "r_n": r_n, "state_n": rows.next_state[last], "done_n": (last == m - 1) & terminal,
                        "gamma_n": self._gamma_k[length], "demo": rows.demo[:emitted], "grasp": rows.grasp[:emitted]})
        if terminal:
            del self._open[episode]
        else:
            window.clear()
            window.extend(rows.row(i) for i in range(max(0, m - n + 1), m))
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
