"""Algorithm 1's data path, written once: adder → replay (R and D_demo) → D_grasp → rate limit → update.

Two drivers feed it the same way: `hgcr train` (one env in this process, common/algo/loop.py) and the
learner service (transitions from the bus). Each step goes through :meth:`Algorithm1.add`; the
driver asks :meth:`Algorithm1.can_update` and calls :meth:`Algorithm1.update` while it may.

- Line 1 of Algorithm 1: demonstration steps go into R (as D_demo, never evicted) and into D_grasp.
- Lines 2–4: once ``min_demos`` demonstrations are in, the state normaliser and H are fitted
  (:meth:`maybe_ready`); nothing is learned before.
- Interaction: agent steps go into R; a step that advanced the task goes into D_grasp, and H is
  retrained when enough new samples came in.
- Rate limit (the paper's t_n updates per interaction, as samples per insert):
  ``updates ≤ head_start + t_n × agent steps``. ``head_start`` lets a learner run its GABC
  pre-training before any actor has sent anything; the in-process trainer interacts while it
  pre-trains and uses none.
- Targets soft-update after every update, or (``target_update = "interaction"``) once per t_n updates.
- Pre-training (GABC, λ_diff = 1, batches from D_demo only) lasts ``pretrain_updates`` updates,
  unless the driver says per update which phase it is in (the trainer counts rounds).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from common.algo.adder import NStepAdder, Step, Steps
from common.algo.hgcr import HGCRDDPG, Losses
from common.algo.replay import Batch, PrioritizedReplay

log = logging.getLogger(__name__)


@dataclass
class UpdateStats:
    """Sums over the updates since the last :meth:`reset`: what the loss and Q curves are drawn from."""

    updates: int = 0
    actor_updates: int = 0
    critic: float = 0.0
    l_1s: float = 0.0
    l_ns: float = 0.0
    q_diff: float = 0.0
    actor: float = 0.0
    l_bc: float = 0.0
    q: float = 0.0
    td: float = 0.0
    bc_active: int = 0
    """Demonstration samples on which the Q filter let BC act."""
    demo_samples: int = 0
    samples: int = 0

    def add(self, losses: Losses, batch: Batch) -> None:
        self.updates += 1
        self.critic += float(losses.critic.detach())
        self.l_1s += float(losses.l_1s.detach())
        self.l_ns += float(losses.l_ns.detach())
        self.q_diff += float(losses.q_diff.detach())
        self.td += float(losses.td_error.mean())
        if losses.q is not None:
            self.q += float(losses.q.detach())
        if losses.actor is not None:
            self.actor_updates += 1
            self.actor += float(losses.actor.detach())
            self.l_bc += float(losses.l_bc.detach()) if losses.l_bc is not None else 0.0
        self.bc_active += int(losses.bc_mask.sum())
        self.demo_samples += int(batch.demo.sum())
        self.samples += len(batch.demo)

    def means(self, reward_scale: float = 1.0) -> dict[str, float]:
        """Per-update means; ``q`` in reward units (the critics learn Q × reward_scale)."""
        n, a = max(self.updates, 1), max(self.actor_updates, 1)
        return {"loss_critic": self.critic / n, "loss_1step": self.l_1s / n, "loss_nstep": self.l_ns / n,
                "q_diff": self.q_diff / n, "loss_actor": self.actor / a, "loss_bc": self.l_bc / a,
                "q_mean": self.q / n / reward_scale, "td_error": self.td / n / reward_scale,
                "bc_active": self.bc_active / self.demo_samples if self.demo_samples else math.nan,
                "demo_share": self.demo_samples / self.samples if self.samples else math.nan}

    def reset(self) -> None:
        for name, f in self.__dataclass_fields__.items():
            setattr(self, name, f.default)


@dataclass
class Counters:
    demo_inserts: int = 0
    agent_inserts: int = 0
    grasp_refits: int = 0
    dropped_demos: int = 0
    demo_states: list[np.ndarray] = field(default_factory=list)
    """States of the demonstrations that came in before the normaliser was fitted."""


class Algorithm1:
    """The agent, its buffers and the schedule of its updates; see the module docstring."""

    def __init__(self, agent: HGCRDDPG, *, t_n: float, head_start: int = 0, pretrain_updates: int = 0,
                 min_demos: int = 1, min_size: int = 1, buffer: PrioritizedReplay | None = None,
                 seed: int = 0) -> None:
        self.agent = agent
        if buffer is None:  # (an empty one is falsy)
            buffer = PrioritizedReplay(agent.state_dim, demo_bonus=agent.cfg.demo_bonus * agent.cfg.reward_scale,
                                       demo_share_min=agent.cfg.demo_share_min, seed=seed)
        self.buffer = buffer
        self.adder = NStepAdder(agent.cfg.n_step, agent.cfg.gamma)
        self.t_n, self.head_start, self.pretrain_updates = float(t_n), int(head_start), int(pretrain_updates)
        self.min_demos, self.min_size = int(min_demos), int(min_size)
        self.ready = False
        self.n = Counters()
        self.stats = UpdateStats()

    # --- data (line 1, and every interaction) -------------------------------------------------------

    def add(self, streams: list[str], steps: list[Step] | Steps) -> None:
        """Steps, ``streams[i]`` the episode of row i (any id unique per episode and sender): one step
        of `hgcr train`'s env, or a batch from one sender as `Steps` columns, through the n-step adder
        into the buffers with one insert, then into D_grasp. How a sender batched its steps changes
        nothing: nothing in between reads the replay buffer."""
        rows = Steps.of(steps) if isinstance(steps, list) else steps
        self._store(self.adder.add_rows(streams, rows))
        demos = int(rows.demo.sum())
        self.n.demo_inserts += demos
        self.n.agent_inserts += len(rows) - demos
        # D_grasp: every demonstration; the agent's steps that advanced the task once H is fitted
        for i in np.flatnonzero(rows.demo | (rows.grasp & self.ready)).tolist():
            if not self.ready:
                self.n.demo_states.append(rows.state[i])
                self.agent.selector.add(rows.state[i], int(rows.p_g[i]), True)
            else:
                self.n.grasp_refits += self.agent.observe_grasp(rows.state[i], int(rows.p_g[i]), bool(rows.demo[i]))

    def flush(self) -> None:
        """Close every open n-step window (the end of a preload: nothing more of those episodes comes)."""
        self._store(self.adder.flush())

    def _store(self, items) -> None:
        dropped = self.buffer.add(items)
        if dropped:  # D_demo full: keep learning, say so once
            if self.n.dropped_demos == 0:
                log.warning("D_demo is full (%d items); further demonstrations are dropped", self.buffer.demos.capacity)
            self.n.dropped_demos += dropped

    def maybe_ready(self) -> bool:
        """Fit the normaliser and H once ``min_demos`` demonstrations are in (lines 2–4); True when
        this call did it."""
        if self.ready or self.n.demo_inserts < max(self.min_demos, 1):
            return False
        self.agent.fit_normalizer(np.stack(self.n.demo_states))
        self.agent.fit_grasp()
        self.ready = True
        self.n.demo_states = []
        log.info("ready: %d demonstrations, H fitted on %d samples", self.n.demo_inserts, len(self.agent.selector))
        return True

    # --- the schedule ---------------------------------------------------------------------------------

    @property
    def allowed_updates(self) -> int:
        return int(self.head_start + self.t_n * self.n.agent_inserts)

    @property
    def behind(self) -> int:
        """Updates the agent's data asks for that have not run: t_n per agent transition beyond what was
        done after the head start (the head start itself is a budget, not a debt: it does not count)."""
        return max(0, self.allowed_updates - max(self.agent.updates, self.head_start))

    @property
    def pretraining(self) -> bool:
        return self.agent.updates < self.pretrain_updates

    def can_update(self) -> bool:
        return self.ready and len(self.buffer) >= self.min_size and self.agent.updates < self.allowed_updates

    def waiting_for(self) -> str:
        """Why no update can run now ('' if one can)."""
        if not self.ready:
            return f"demonstrations ({self.n.demo_inserts}/{self.min_demos} before H is fitted)"
        if len(self.buffer) < self.min_size:
            return f"replay items ({len(self.buffer)}/{self.min_size}, --min-size)"
        if self.agent.updates >= self.allowed_updates:
            return (f"agent transitions (rate limit: {self.agent.updates} updates = {self.head_start} head start "
                    f"+ {self.t_n:g} × {self.n.agent_inserts} transitions)")
        return ""

    def update(self, pretrain: bool | None = None) -> Losses:
        """One update of Algorithm 1; ``pretrain`` (GABC on D_demo) defaults to :attr:`pretraining`."""
        pretrain = self.pretraining if pretrain is None else pretrain
        batch = self.buffer.sample(self.agent.cfg.batch, demo_only=pretrain)
        losses = self.agent.update(batch, pretrain=pretrain)
        self.buffer.update_priorities(batch.index, losses.td_error.numpy())
        self.stats.add(losses, batch)
        if self.agent.cfg.target_update == "interaction" and self.agent.updates % max(round(self.t_n), 1) == 0:
            self.agent.update_targets()  # Algorithm 1, line 25: once per interaction (t_n updates)
        return losses

    # --- checkpoints ------------------------------------------------------------------------------

    def state_dict(self) -> dict[str, Any]:
        return {"agent": self.agent.state_dict(), "buffer": self.buffer.state_dict(),
                "adder": self.adder.state_dict(), "ready": self.ready,
                "agent_inserts": self.n.agent_inserts, "demo_inserts": self.n.demo_inserts,
                "grasp_refits": self.n.grasp_refits, "demo_states": self.n.demo_states}

    def load_state_dict(self, d: dict[str, Any]) -> None:
        self.agent.load_state_dict(d["agent"])
        self.buffer.load_state_dict(d["buffer"])
        if "adder" in d:  # checkpoints from before the adder was saved have no open windows
            self.adder.load_state_dict(d["adder"])
        self.ready = bool(d["ready"])
        self.n.agent_inserts, self.n.demo_inserts = int(d["agent_inserts"]), int(d["demo_inserts"])
        self.n.grasp_refits = int(d.get("grasp_refits", 0))
        self.n.demo_states = list(d.get("demo_states", []))
