"""The same HGCR-DDPG losses as a plain per-module loop: one ``nn.Sequential`` per network and one
forward call per term. It is the baseline of ``hgcr bench learner`` and the reference the tests
compare the batched implementation against; training uses :mod:`common.algo.hgcr`.
"""

from __future__ import annotations

import torch
from torch.nn import functional as F

from common.algo.hgcr import HGCRDDPG, Losses, bc_filter
from common.algo.networks import soft_update


class NaiveHGCR:
    """Separate actor, target actor, Q_1, Q_2, Q'_1, Q'_2 modules, initialised from an agent."""

    def __init__(self, agent: HGCRDDPG) -> None:
        self.agent = agent
        self.actor = agent.actor.member(0)
        self.actor_target = agent.actor_target.member(0)
        self.critics = [agent.critic.member(i) for i in range(2)]
        self.critic_targets = [agent.critic_target.member(i) for i in range(2)]
        c = agent.cfg
        self.actor_opt = torch.optim.Adam(self.actor.parameters(), lr=c.actor_lr)
        self.critic_opts = [torch.optim.Adam(q.parameters(), lr=c.critic_lr) for q in self.critics]
        self.updates = 0

    def _mu(self, net, s, p_g):
        a = self.agent
        return torch.tanh(net(torch.cat([s, a.onehot(p_g)], -1) if a.variant.cpl else s))

    def _q(self, net, s, p_g, b):
        return net(self.agent.critic_in(s, p_g, b)).squeeze(-1)

    def critic_losses(self, t: dict[str, torch.Tensor], pretrain: bool) -> Losses:
        a, c = self.agent, self.agent.cfg
        lambda_diff = c.reward_scale * c.lambda_diff * a.diff_weight(pretrain) if a.variant.gabc else 0.0
        n = len(t["r"])
        s1, sn = t["s_next"][:n], t["s_next"][n:]
        g1, gn = t["p_g_next"][:n], t["p_g_next"][n:]
        with torch.no_grad():
            b1 = (self._mu(self.actor_target, s1, g1) + t["noise"][:n]).clamp(-1, 1)
            bn = (self._mu(self.actor_target, sn, gn) + t["noise"][n:]).clamp(-1, 1)
            q1 = torch.min(self._q(self.critic_targets[0], s1, g1, b1), self._q(self.critic_targets[1], s1, g1, b1))
            qn = torch.min(self._q(self.critic_targets[0], sn, gn, bn), self._q(self.critic_targets[1], sn, gn, bn))
            y_1s = c.reward_scale * t["r"] + c.gamma * (1 - t["done"]) * q1
            y_ns = c.reward_scale * t["r_n"] + t["gamma_n"] * (1 - t["done_n"]) * qn
            w = self._mu(self.actor, t["s"], t["p_g"])
        demo = t["demo"].float()
        l_1s = l_ns = q_diff = torch.zeros(())
        q_as, q_ws = [], []
        for q in self.critics:
            q_a = self._q(q, t["s"], t["p_g"], t["b"])
            q_w = self._q(q, t["s"], t["p_g"], w)
            q_as.append(q_a)
            q_ws.append(q_w)
            l_1s = l_1s + (t["weight"] * (q_a - y_1s) ** 2).mean()
            l_ns = l_ns + (t["weight"] * (q_a - y_ns) ** 2).mean()
            q_diff = q_diff + (F.relu(c.reward_scale * c.q_margin - (q_a - q_w)) * demo).sum() / demo.sum().clamp(min=1)
        critic = c.lambda_1step * l_1s + c.lambda_nstep * l_ns + lambda_diff * q_diff
        td = ((q_as[0].detach() - y_1s).abs() + (q_as[1].detach() - y_1s).abs()) / 2
        bc_mask = bc_filter(q_as[0], q_ws[0], t["demo"], c.bc_on_ties, a.filter_margin(pretrain))
        return Losses(l_1s, l_ns, q_diff, critic, td, bc_mask)

    def actor_loss(self, t: dict[str, torch.Tensor], bc_mask: torch.Tensor):
        b_pi = self._mu(self.actor, t["s"], t["p_g"])
        q = self._q(self.critics[0], t["s"], t["p_g"], b_pi)
        if self.agent.cfg.actor_q == "min":
            q = torch.minimum(q, self._q(self.critics[1], t["s"], t["p_g"], b_pi))
        l_bc = (((b_pi - t["b"]) ** 2).sum(dim=1) * bc_mask.float()).mean()
        c = self.agent.cfg
        return -q.mean() + c.reward_scale * c.lambda_bc * l_bc, l_bc

    def update(self, t: dict[str, torch.Tensor], pretrain: bool = False) -> Losses:
        out = self.critic_losses(t, pretrain)
        for opt in self.critic_opts:
            opt.zero_grad()
        out.critic.backward()
        for opt in self.critic_opts:
            opt.step()
        self.updates += 1
        if self.updates % self.agent.cfg.policy_delay == 0:
            out.actor, out.l_bc = self.actor_loss(t, out.bc_mask)
            self.actor_opt.zero_grad()
            out.actor.backward()
            self.actor_opt.step()
            if self.agent.cfg.target_update == "update":
                soft_update(self.actor_target, self.actor, self.agent.cfg.tau)
        if self.agent.cfg.target_update == "update":
            for q, qt in zip(self.critics, self.critic_targets):
                soft_update(qt, q, self.agent.cfg.tau)
        return out
