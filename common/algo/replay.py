"""Prioritised replay with a protected demonstration store (Rainbow-DDPG's buffer).

Two stores share one sampling distribution P(i) = p_i^α / Σ_j p_j^α:
- D_demo: demonstration items, never evicted (adding beyond its capacity raises);
- agent items: a ring that overwrites its oldest item when full.
Priorities are |TD error| + ε, plus a bonus for demonstrations; new items get the largest priority
seen so far. Importance weights w_i = (N·P(i))^(−β) / max_batch w are ≤ 1.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from common.algo.adder import ITEM_FIELDS, Columns, Item, item_columns

FIELDS = ITEM_FIELDS


@dataclass
class Batch:
    """A sampled batch: numpy arrays named as in :class:`~common.algo.adder.Item`, plus where the
    items live (``index``) and their importance weights."""

    state: np.ndarray
    p_g: np.ndarray
    b: np.ndarray
    r: np.ndarray
    next_state: np.ndarray
    done: np.ndarray
    r_n: np.ndarray
    state_n: np.ndarray
    done_n: np.ndarray
    gamma_n: np.ndarray
    demo: np.ndarray
    grasp: np.ndarray
    index: np.ndarray
    weight: np.ndarray


class SumTree:
    """Binary sum tree over ``capacity`` leaves with vectorised update and prefix-sum search."""

    def __init__(self, capacity: int) -> None:
        self.size = 1
        while self.size < capacity:
            self.size *= 2
        self.tree = np.zeros(2 * self.size)

    def update(self, idx: np.ndarray, value: np.ndarray) -> None:
        idx, value = np.asarray(idx), np.asarray(value, np.float64)
        if idx.size == 1:  # one insert: a plain walk up is ~50× faster than the vectorised path
            t, i = self.tree, int(idx.reshape(-1)[0]) + self.size
            t[i] = float(value.reshape(-1)[0])
            i //= 2
            while i >= 1:
                t[i] = t[2 * i] + t[2 * i + 1]
                i //= 2
            return
        leaves = idx + self.size
        self.tree[leaves] = value
        up = np.unique(leaves // 2)
        while up[0] >= 1:
            self.tree[up] = self.tree[2 * up] + self.tree[2 * up + 1]
            if up[0] == 1:
                break
            up = np.unique(up // 2)

    def set_run(self, start: int, values: np.ndarray) -> None:
        """Leaves ``start`` … ``start + len(values) − 1`` set to ``values``; their parents are a
        contiguous run on every level, so each level is one slice sum (no index sorting)."""
        t = self.tree
        lo = start + self.size
        hi = lo + len(values) - 1
        t[lo:hi + 1] = values
        while lo > 1 and hi > lo:
            lo, hi = lo // 2, hi // 2
            t[lo:hi + 1] = t[2 * lo:2 * hi + 2:2] + t[2 * lo + 1:2 * hi + 2:2]
        if lo > 1:  # one node per level from here: a plain walk up is cheaper than slices
            i = lo // 2
            while i >= 1:
                t[i] = t[2 * i] + t[2 * i + 1]
                i //= 2

    @property
    def total(self) -> float:
        return float(self.tree[1])

    def leaves(self, idx: np.ndarray) -> np.ndarray:
        return self.tree[np.asarray(idx) + self.size]

    def find(self, u: np.ndarray) -> np.ndarray:
        """Leaf index whose prefix-sum interval holds each u in [0, total)."""
        i = np.ones(len(u), dtype=np.int64)
        u = np.array(u, dtype=np.float64)
        while i[0] < self.size:
            left = self.tree[2 * i]
            go_right = u >= left
            u = np.where(go_right, u - left, u)
            i = 2 * i + go_right
        return i - self.size


class _Store:
    def __init__(self, capacity: int, state_dim: int) -> None:
        self.capacity = capacity
        self.data: dict[str, np.ndarray] = {
            "state": np.zeros((capacity, state_dim), np.float32), "p_g": np.zeros(capacity, np.int64),
            "b": np.zeros((capacity, 6), np.float32), "r": np.zeros(capacity, np.float32),
            "next_state": np.zeros((capacity, state_dim), np.float32), "done": np.zeros(capacity, bool),
            "r_n": np.zeros(capacity, np.float32), "state_n": np.zeros((capacity, state_dim), np.float32),
            "done_n": np.zeros(capacity, bool), "gamma_n": np.zeros(capacity, np.float32),
            "demo": np.zeros(capacity, bool), "grasp": np.zeros(capacity, bool),
        }
        self.tree = SumTree(capacity)
        self.count = 0
        self.cursor = 0

    def put(self, cols: Columns, priority: float) -> None:
        """Items given as columns, one numpy pass per field and one tree update, in order (of more items
        than the ring holds, the last ones stay)."""
        n = len(cols["r"])
        if n == 0:
            return
        skip = max(0, n - self.capacity)  # overwritten within this call anyway
        start, m = (self.cursor + skip) % self.capacity, n - skip
        first = min(m, self.capacity - start)  # the run up to the ring's end, then the rest from 0
        for name in FIELDS:
            col = cols[name][skip:] if skip else cols[name]
            self.data[name][start:start + first] = col[:first]
            if m > first:
                self.data[name][:m - first] = col[first:]
        self.tree.set_run(start, np.full(first, priority))
        if m > first:
            self.tree.set_run(0, np.full(m - first, priority))
        self.cursor = (self.cursor + n) % self.capacity
        self.count = min(self.count + n, self.capacity)


class PrioritizedReplay:
    """The replay buffer R (agent data) and D_demo in one prioritised distribution."""

    def __init__(self, state_dim: int, capacity: int = 100_000, demo_capacity: int = 20_000,
                 alpha: float = 0.6, beta: float = 0.4, eps: float = 1e-3, demo_bonus: float = 1.0,
                 demo_share_min: float = 0.0, seed: int = 0) -> None:
        if not 0.0 <= demo_share_min < 1.0:
            raise ValueError(f"demo_share_min {demo_share_min} must be in [0, 1)")
        self.alpha, self.beta, self.eps, self.demo_bonus = alpha, beta, eps, demo_bonus
        self.demo_share_min = demo_share_min
        self.demos = _Store(demo_capacity, state_dim)
        self.agent = _Store(capacity, state_dim)
        self.rng = np.random.default_rng(seed)
        self.max_priority = 1.0
        self.added = 0

    def __len__(self) -> int:
        return self.demos.count + self.agent.count

    @property
    def demo_count(self) -> int:
        return self.demos.count

    def add(self, items: list[Item] | Columns | None) -> int:
        """Store items (a list, or `Columns`: the adder's output for a batch of transitions), in order:
        demonstrations go to D_demo, which never evicts, the rest to R. Returns how many
        demonstrations did not fit in a full D_demo: they are dropped (the caller counts and says so)."""
        if not items:
            return 0
        cols = item_columns(items) if isinstance(items, list) else items
        demo = cols["demo"]
        self.added += len(demo)
        room = self.demos.capacity - self.demos.count
        if demo.any():
            demos = {k: v[demo][:room] for k, v in cols.items()}
            agent = {k: v[~demo] for k, v in cols.items()}
        else:
            demos, agent = None, cols
        if demos is not None:
            self.demos.put(demos, (self.max_priority + self.demo_bonus) ** self.alpha)
        self.agent.put(agent, self.max_priority ** self.alpha)
        return max(0, int(demo.sum()) - room)

    def sample(self, n: int, demo_only: bool = False) -> Batch:
        """n items drawn with P(i) ∝ p_i^α (from D_demo alone during pre-training). With
        ``demo_share_min`` D_demo's mass is raised, where it is below that share of the whole, to that
        share; within D_demo and within R the draw stays ∝ p_i^α, and the IS weights use the raised P(i)."""
        d_raw = self.demos.tree.total
        a_total = 0.0 if demo_only else self.agent.tree.total
        d_total = d_raw
        if self.demo_share_min and d_raw > 0 and a_total > 0 and d_raw < self.demo_share_min * (d_raw + a_total):
            d_total = self.demo_share_min / (1.0 - self.demo_share_min) * a_total
        d_scale = d_total / d_raw if d_raw > 0 else 1.0
        total = d_total + a_total
        if total <= 0:
            raise ValueError("cannot sample: " + ("D_demo is empty" if demo_only else "the buffer is empty"))
        u = (np.arange(n) + self.rng.random(n)) * (total / n)  # stratified, as in PER
        u = np.minimum(u, np.nextafter(total, 0))
        in_demo = u < d_total
        # global index: demos 0..demo_cap-1, agent items demo_cap..
        index = np.empty(n, np.int64)
        prob = np.empty(n)
        parts = {}
        if in_demo.any():
            leaf = self.demos.tree.find(np.minimum(u[in_demo] / d_scale, np.nextafter(d_raw, 0)))
            leaf = np.minimum(leaf, self.demos.count - 1)
            index[in_demo] = leaf
            prob[in_demo] = self.demos.tree.leaves(leaf) * d_scale / total
            parts["demo"] = (in_demo, self.demos, leaf)
        if (~in_demo).any():
            leaf = self.agent.tree.find(np.clip(u[~in_demo] - d_total, 0, np.nextafter(a_total, 0)))
            leaf = np.minimum(leaf, self.agent.count - 1)
            index[~in_demo] = leaf + self.demos.capacity
            prob[~in_demo] = self.agent.tree.leaves(leaf) / total
            parts["agent"] = (~in_demo, self.agent, leaf)
        size = self.demos.count + (0 if demo_only else self.agent.count)
        w = (size * np.maximum(prob, 1e-12)) ** (-self.beta)
        w = (w / w.max()).astype(np.float32)
        out = {}
        for name in FIELDS:
            first = next(iter(parts.values()))[1].data[name]
            arr = np.empty((n,) + first.shape[1:], first.dtype)
            for mask, store, leaf in parts.values():
                arr[mask] = store.data[name][leaf]
            out[name] = arr
        return Batch(**out, index=index, weight=w)

    def update_priorities(self, index: np.ndarray, td_error: np.ndarray) -> None:
        """p_i = |δ_i| + ε (+ the demonstration bonus), as priorities^α in the trees."""
        p = np.abs(np.asarray(td_error, np.float64)) + self.eps
        self.max_priority = max(self.max_priority, float(p.max()))
        demo = index < self.demos.capacity
        if demo.any():
            self.demos.tree.update(index[demo], (p[demo] + self.demo_bonus) ** self.alpha)
        if (~demo).any():
            self.agent.tree.update(index[~demo] - self.demos.capacity, p[~demo] ** self.alpha)

    def state_dict(self) -> dict:
        return {"demos": _store_state(self.demos), "agent": _store_state(self.agent),
                "max_priority": self.max_priority, "added": self.added, "rng": self.rng.bit_generator.state}

    def load_state_dict(self, d: dict) -> None:
        _load_store(self.demos, d["demos"])
        _load_store(self.agent, d["agent"])
        self.max_priority, self.added = float(d["max_priority"]), int(d["added"])
        self.rng.bit_generator.state = d["rng"]


def _store_state(s: _Store) -> dict:
    return {"data": {k: v[: s.count].copy() if s.count < s.capacity else v.copy() for k, v in s.data.items()},
            "tree": s.tree.tree.copy(), "count": s.count, "cursor": s.cursor}


def _load_store(s: _Store, d: dict) -> None:
    if len(d["tree"]) != len(s.tree.tree):
        raise ValueError("checkpoint buffer capacity differs from this buffer's")
    for k, v in d["data"].items():
        s.data[k][: len(v)] = v
    s.tree.tree[:] = d["tree"]
    s.count, s.cursor = int(d["count"]), int(d["cursor"])
