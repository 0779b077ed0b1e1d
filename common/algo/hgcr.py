"""HGCR-DDPG (Section III.A, Algorithm 1) and its ablation variants, in one readable place.

Policy (CPL):   p_g = H(s; θ^h),   (δ, p_p) = μ(s, p_g; θ^μ) + N(0, σ²)
Critic:         Q(s, a; θ^q), a = (p_g, δ, p_p), twin critics Q_1, Q_2 and their targets Q'_1, Q'_2
Targets:        w'      = (H(s'), μ'(s', H(s')))
                y_1s    = r_i + γ min_j Q'_j(s_{i+1}, w'_{i+1})
                y_ns    = Σ_{k<n} γ^k r_{i+k} + γ^n min_j Q'_j(s_{i+n}, w'_{i+n})   (cut at episode ends)
Critic loss:    L = λ_1step L_1s + λ_nstep L_ns + λ_diff Q_diff
GABC:           Q_diff = max(0, 100 − (Q(s_i, a_i) − Q(s_i, w_i))),  w_i = (p_g,i, μ(s_i, p_g,i)),
                on demonstration samples; λ_diff = 1 during pre-training, 0 after
Actor loss:     −Q_1(s_i, (p_g,i, μ(s_i, p_g,i))) + λ_bc L_bc
Q-filtered BC:  L_bc = ‖μ(s_i, p_g,i) − b_i‖²  where Q(s_i, a_i) > Q(s_i, w_i) and (s_i, a_i) ∈ D_demo
Rainbow-DDPG:   prioritised replay with importance weights, n-step returns, twin critics, delayed
                actor updates, target policy smoothing.

Actions are handled in normalised form b = (δ, p_p) ∈ [−1, 1]⁶ (tanh output), mapped to metres by
:class:`common.tasks.ActionScale`; states are standardised with statistics of D_demo.

Units: the critics learn Q̃ = s·Q (s = ``reward_scale``), which scales the TD terms by s², Q_diff and
−Q by s. The λ's are the paper's, on losses in reward units, so the code weighs the scaled terms
to keep the paper's balance (s² L_Critic and s × the actor loss; Adam does not see a constant factor):
                L̃_Critic = λ_1step L̃_1s + λ_nstep L̃_ns + s λ_diff Q̃_diff
                L̃_actor  = −Q̃_1 + s λ_bc L_bc
The update evaluates both critics on both inputs in one batched pass (EnsembleMLP) and does not use
autograd: each loss term's gradient with respect to the critics' outputs is written out beside the
term (L_1s, L_ns: 2 w_i (Q − y) / n; Q_diff: ∓λ_diff where its hinge is active), and the actor's goes
back through Q_1's action input, the BC term and tanh; the stacks then back-propagate them in one call
each (`EnsembleMLP.record` / `backprop`). Autograd's engine cost more per update than the networks'
arithmetic (docs/benchmarks.md, "Learner update"). The plain per-module loop of the same losses, on
autograd, is in ``common/algo/naive.py``: the benchmark's baseline and what the tests check the
update's losses and resulting networks against.
"""

from __future__ import annotations

import copy
import logging
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
import torch
from pydantic import BaseModel, ConfigDict, Field
from torch import nn
from torch.nn import functional as F

from common.algo.htsk import GraspSelector, HTSKConfig
from common.algo.networks import EnsembleMLP, fuse_adam_state, mlp, soft_update
from common.algo.replay import Batch
from common.algo.variants import Variant, variant
from common.tasks import ActionScale

log = logging.getLogger(__name__)


class HGCRConfig(BaseModel):
    """The algorithm's hyperparameters (the paper's, where it gives them; docs/training.md).

    Services and `hgcr train` read them through `common.algo.settings.AlgoSettings` (flags,
    ``HGCR_*`` variables, a settings file); the algorithm code takes this plain model."""

    model_config = ConfigDict(extra="forbid", validate_assignment=True, use_attribute_docstrings=True)

    gamma: float = 0.99
    n_step: int = 3
    tau: float = 0.005
    """Soft-update rate of the targets (at every ``target_update``)."""
    target_update: Literal["update", "interaction"] = "update"
    """When the targets move: after every update (TD3), or once per interaction, i.e. after each
    t_n updates (Algorithm 1, line 25); docs/training.md has both measured."""
    actor_lr: float = 1e-3
    """The paper gives none; with 1e-4, 3,200 pre-training updates on 100 NMPC axis-fold episodes left
    μ 9–13 cm from the demonstrated placements of the third action, with 1e-3 1–3 cm, also on held-out
    episodes (`hgcr probe`, docs/training.md)."""
    actor_lr_halflife: float | None = None
    """Updates after pre-training over which μ's learning rate halves (None: constant, as the paper,
    which gives no schedule). Over the paper's 30 epochs the actor goes on drifting after 15 with a
    constant rate, and the final policy is wherever the drift leaves it (docs/training.md, "At the
    paper's 30 epochs"); a decaying rate lets it settle. Pre-training is not affected."""
    critic_lr: float = 1e-3
    grasp_lr: float = 1e-3
    """Learning rate of the neural grasp head (variants without CPL)."""
    width: int = 16
    depth: int = 50
    critic_width: int | None = Field(None, ge=1)
    critic_depth: int | None = Field(None, ge=1)
    """The twin critics' hidden layers when not μ's ``width`` × ``depth`` (None: the same, the paper's
    50 × 16 for every network). The 50-layer critic's TD error grows from 0.8 at the end of
    pre-training to about 23 over fifteen epochs on the axis fold: a question of whether the critic
    can fit what interaction brings, asked without changing μ. Measured at 2 × 64 on 3 seeds of the
    axis fold: the TD error grows the same, the final policies lower (86.9 ± 1.5, 75 ± 3 % against
    89.9 ± 3.7, 84 ± 5 %); so μ's (docs/training.md, "H never retrained, random endpoints, a critic
    that fits")."""
    negative_slope: float = Field(0.0, ge=0.0, lt=1.0)
    """The hidden layers' activation: ReLU at 0 (the paper names the layers, 50 × 16, and not their
    activation), else a leaky ReLU max(a, slope · a) in μ, the critics and the neural grasp head. A
    ReLU critic of this depth dies for stretches of a run (every unit of a layer at zero on the test
    states: docs/training.md, "A dead critic"); a leaky unit always passes gradient. Measured at 0.01 on
    3 seeds of both folds ("Leaky-ReLU networks"): it removes that collapse on the diagonal fold at the
    same final figures, and on the axis fold pre-trains better and can still fall; so ReLU stays."""
    critic_norm: bool = False
    """Layer normalisation (no gain or bias) before every hidden activation of the twin critics and
    their targets, not of μ: each layer's units are centred per input, so no layer of the 50-deep stack
    dies whole, and the critic's values off the data stay bounded by its last layer's weights (the
    offline-to-online finding that normalised critics do not over-rate actions they were not shown).
    The paper names no normalisation. Measured on 3 seeds of the axis fold (docs/training.md,
    "Normalised critics"): the normalised critic rates μ's action above the demonstrated one on ever
    more of D_demo (BC share 0.5 → 0.05) and two seeds collapse for good; so off, the plain stacks."""
    batch: int = 64
    lambda_1step: float = 1.0
    lambda_nstep: float = 1.0
    lambda_bc: float = 10000.0
    """Weight of the Q-filtered BC term against −Q in reward units (BC on normalised actions b); the
    paper gives no value (docs/training.md, "Why the policy fell after pre-training", has the
    measurements behind this one; 1,000 before). A task may have its own (`TaskSpec.lambda_bc`: the
    axis fold's 100,000), which the settings of a run for that task give unless they set λ_bc."""
    bc_margin: float = Field(0.0, ge=0.0)
    """After pre-training, BC applies to a demonstration unless Q_1 rates μ's action above it by more
    than this (reward units; 0: the paper's strict filter, in pre-training always). The axis fold's
    drift follows Q_1 preferring μ's placements by 0.03–0.34 (docs/training.md, "A dead critic"), on
    which the strict filter drops BC. Measured at 1 on 3 seeds of each fold: on the axis fold the dips
    postponed, not gone, and a lower mean final policy; on the diagonal fold 82.6 / 80 % against the
    strict filter's 90.5 / 97 % (docs/training.md, "… a margin on the filter")."""
    bc_on_ties: bool = False
    """Keep BC where the critic values the demonstrated action and the actor's alike (Q(s_i, a_i) ≥
    Q(s_i, w_i)) instead of the paper's strict filter (>). They differ only where Q_1 is constant in
    the action, as the 50-layer ReLU stack's Q_1 becomes for stretches of a run (every unit of a
    layer dead): there the strict filter drops BC everywhere and the actor drifts on Adam's momentum.
    Measured on 3 seeds of both folds it removes that collapse and does not raise the final policy's
    held-out figures, so the default is the paper's (docs/training.md, "A dead critic")."""
    actor_q: Literal["q1", "min"] = "q1"
    """What μ climbs: Q_1 (TD3's rule, which the paper's one critic Q(s, a; θ^q) leaves open), or
    min(Q_1, Q_2), the twin critics' lower estimate, which an actor cannot exploit where only one of
    them is wrong. The Q filter stays Q_1's either way. Measured on 3 seeds of the axis fold (docs/training.md,
    "μ climbing the twins' minimum"): lower final figures than Q_1's, the dips as before; so Q_1."""
    actor_average: float = 0.0
    """τ̄ of the policy's average μ̄ ← (1 − τ̄) μ̄ + τ̄ μ after every actor step of interaction (μ̄ starts
    as the end of pre-training's μ). With τ̄ > 0 the policy a run yields is μ̄: tests, held-out
    evaluations, a checkpoint's policy and the weights actors get; exploration in `act` stays μ's.
    0: off (the paper's, whose policy is μ). docs/training.md, "The policy as an average of μ"."""
    actor_anchor: float = Field(0.0, ge=0.0)
    """κ of a pull of μ's weights toward the end of pre-training's, θ ← θ − lr κ (θ − θ_pre) after every
    actor step of interaction (decoupled from Adam's scaling, as AdamW's decay is towards 0; θ_pre is μ
    at interaction's first actor step). With Adam's steps of about lr each, weights that the losses push
    one way and then another (a random walk) stay within about √(lr / 2κ) of θ_pre, and a direction the
    losses keep pushing still moves by up to about 1/κ: what interaction consistently improves is kept,
    the drift between basins that the average of μ showed is damped. 0: off (the paper's μ).
    Measured at κ = 1 on 3 seeds of the axis fold: μ's weights end within 4–6 % of the pre-trained ones
    (the free μ's 26–28 %), the tests fall as deep, and the final policies are lower (70.7 ± 21.5, 64 ±
    18 % against 89.9 ± 3.7, 84 ± 5 %); so off (docs/training.md, "μ anchored to its pre-trained weights")."""
    lambda_diff: float = 1.0
    """Weight of GABC's Q_diff during pre-training, in reward units as the paper's λ_diff = 1 (0 after)."""
    lambda_diff_handover: float = Field(0.0, ge=0.0)
    """Updates after pre-training over which λ_diff falls linearly to 0 (0: at once, the paper's
    Algorithm 1). The switch at the end of pre-training moves λ_diff, the batches' source and the
    exploration at one update; a handover was to keep the critic rating the demonstrated actions above
    μ's while R fills. Measured over 20,000 updates on 3 axis-fold seeds: lower final figures and
    deeper dips, as μ moves off the actions Q_diff lowers (docs/training.md, "Handing Q_diff over")."""
    q_margin: float = 100.0
    """The 100 of Q_diff, in reward units."""
    demo_bonus: float = 100.0
    """ε_D of prioritised replay: what a demonstration's priority gets on top of its |TD error|, in
    reward units (scaled by ``reward_scale`` in the buffer, where the TD errors are scaled). It sets
    D_demo's share of the batches once interaction data outnumber the demonstrations; the paper gives
    no value (docs/training.md has the share measured)."""
    demo_share_min: float = 0.0
    """The least share of each batch drawn from D_demo once interaction data outnumber it (0: none,
    the paper's prioritised replay alone, where the share falls as R grows). docs/training.md, "The
    same in the pipeline", has it measured where the actors' data swamp D_demo."""
    reward_scale: float = 0.01
    """s: the critics learn Q × s (rewards and the Q_diff margin scaled alike) to keep the networks'
    outputs near 1; the loss weights compensate, so the λ's keep the paper's meaning."""
    policy_delay: int = 2
    target_noise: float = 0.1
    target_noise_clip: float = 0.2
    explore_sigma: float = 0.05
    """σ of the exploration noise N(0, σ²), in normalised action units; the paper gives none (0.1
    before; docs/training.md, "Why the policy fell after pre-training")."""
    grasp_epsilon: float = Field(0.0, ge=0.0, le=1.0)
    """With exploration, the chance that an action grasps an endpoint drawn uniformly instead of H's
    choice (0: always H's, the paper's CPL as written). H is trained on D_grasp, the steps that
    advanced the task; with the greedy H alone those hold only the endpoints H already picks, so on
    the states interaction reaches beyond the demonstrations H cannot learn another endpoint.
    (Drawing from H's own distribution would not: on one axis-fold run's D_grasp its top probability is ≥ 0.998
    on 95 % of the states.) Measured at 0.1 on 3 seeds of the axis fold: lower final figures (69.3 ± 21.5,
    65 ± 13 % against 89.9 ± 3.7, 84 ± 5 %), a random endpoint that advances the fold a little being a
    D_grasp label all the same; so off (docs/training.md, "H never retrained, random endpoints, a
    critic that fits")."""
    placement_frame: Literal["base", "grasp"] = "base"
    """The frame μ learns p_p in: the robot base frame (the paper's), or the grasp point's own, along
    and across the direction out of the cloth at its endpoint (`ActionScale.grasp_frame`); actions on
    the bus are in the base frame either way. docs/training.md has both measured on flattening."""
    htsk: HTSKConfig = Field(default_factory=HTSKConfig)


LATER_DEFAULTS: dict[str, Any] = {"placement_frame": "base", "demo_bonus": 100.0, "demo_share_min": 0.0,
                                  "bc_on_ties": False, "actor_lr_halflife": None, "negative_slope": 0.0, "actor_q": "q1",
                                  "actor_average": 0.0, "htsk.refit": "scratch", "lambda_diff_handover": 0.0,
                                  "bc_margin": 0.0, "critic_norm": False, "grasp_epsilon": 0.0,
                                  "critic_width": None, "critic_depth": None, "actor_anchor": 0.0}
"""Hyperparameters added after runs were made, at the value that does what the code did before they
existed (``htsk.NAME`` for the grasp selector's)."""


def comparable(config: dict[str, Any]) -> dict[str, Any]:
    """A config dump without the `LATER_DEFAULTS` fields at their earlier behaviour: what decides
    whether a run (a grid's cell, a stopped `hgcr train`) made before a field existed is the same run."""
    out = {k: v for k, v in config.items() if k not in LATER_DEFAULTS or LATER_DEFAULTS[k] != v}
    if isinstance(out.get("htsk"), dict):
        out["htsk"] = {k: v for k, v in out["htsk"].items()
                       if f"htsk.{k}" not in LATER_DEFAULTS or LATER_DEFAULTS[f"htsk.{k}"] != v}
    return out


@dataclass
class Losses:
    """Every term of one update, for logging and for comparing implementations."""

    l_1s: torch.Tensor
    l_ns: torch.Tensor
    q_diff: torch.Tensor
    critic: torch.Tensor
    td_error: torch.Tensor
    bc_mask: torch.Tensor
    actor: torch.Tensor | None = None
    l_bc: torch.Tensor | None = None
    grasp_ce: torch.Tensor | None = None
    q: torch.Tensor | None = None
    """Mean Q_1(s_i, a_i) of the batch, in the critic's (scaled) units."""
    grad_q: torch.Tensor | None = field(default=None, repr=False)
    """∂L_Critic/∂Q for Q_j(s_i, a_i) then Q_j(s_i, w_i): (2 critics, 2n, 1)."""
    record: Any = field(default=None, repr=False)
    """The critics' recorded pass that ``grad_q`` goes back through (`EnsembleMLP.record`)."""


def td_target(r: torch.Tensor, discount: torch.Tensor | float, done: torch.Tensor,
              q_next: torch.Tensor) -> torch.Tensor:
    """y = r + γ^m (1 − done) min_j Q'_j(s', w'): ``q_next`` is already the min over the twin targets."""
    return r + discount * (1 - done) * q_next


def q_diff(q_a: torch.Tensor, q_w: torch.Tensor, demo: torch.Tensor, margin: float) -> torch.Tensor:
    """GABC: mean over demonstration samples of max(0, margin − (Q(s, a) − Q(s, w))), summed over
    the critics (rows of q_a / q_w)."""
    d = demo.float()
    return (F.relu(margin - (q_a - q_w)) * d).sum(dim=-1).div(d.sum().clamp(min=1)).sum()


def bc_filter(q_a: torch.Tensor, q_w: torch.Tensor, demo: torch.Tensor, ties: bool = False,
              margin: float = 0.0) -> torch.Tensor:
    """Where the BC term applies: demonstrations whose action the critic rates above the actor's,
    Q(s_i, a_i) > Q(s_i, w_i) (values of Q_1), or as high with ``ties`` (`HGCRConfig.bc_on_ties`);
    with ``margin`` (critic units) unless the actor's is rated higher by more than it."""
    q_a = q_a.detach() + margin
    return demo & ((q_a >= q_w.detach()) if ties else (q_a > q_w.detach()))


def bc_loss(b_pi: torch.Tensor, b: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """L_bc = ‖μ(s_i, p_g,i) − b_i‖² on the filtered samples, averaged over the batch."""
    return (((b_pi - b) ** 2).sum(dim=1) * mask.float()).mean()


class HGCRDDPG:
    """One of the eight algorithms; holds H, μ, μ', Q_1, Q_2, Q'_1, Q'_2 and their optimisers."""

    def __init__(self, algo: int | str | Variant, state_dim: int, endpoints: int, scale: ActionScale,
                 config: HGCRConfig | None = None, seed: int = 0) -> None:
        self.variant = algo if isinstance(algo, Variant) else variant(algo)
        self.cfg = config or HGCRConfig()
        if scale.frame != self.cfg.placement_frame:
            raise ValueError(f"the action scale's p_p is in the {scale.frame} frame, the config's placement_frame "
                             f"is {self.cfg.placement_frame!r}: build the scale with "
                             f"task_spec(task).action_scale(config.placement_frame)")
        self.state_dim, self.k, self.scale = state_dim, endpoints, scale
        self.rng = np.random.default_rng(seed)
        torch.manual_seed(seed)
        self.generator = torch.Generator().manual_seed(seed)
        c = self.cfg
        actor_in = state_dim + (endpoints if self.variant.cpl else 0)
        self.actor = EnsembleMLP(1, actor_in, 6, c.width, c.depth, c.negative_slope)
        self.actor_target = copy.deepcopy(self.actor)
        self.critic = EnsembleMLP(2, state_dim + endpoints + 6, 1, c.critic_width or c.width,
                                  c.critic_depth or c.depth, c.negative_slope, layer_norm=c.critic_norm)
        self.critic_target = copy.deepcopy(self.critic)
        for p in list(self.actor_target.parameters()) + list(self.critic_target.parameters()):
            p.requires_grad_(False)
        self.actor_avg: EnsembleMLP | None = None
        """μ̄ with ``actor_average`` > 0, from the first actor step of interaction; None before and without."""
        self.actor_pre: list[torch.Tensor] | None = None
        """θ_pre of ``actor_anchor`` > 0: μ's weights at the first actor step of interaction; None before and without."""
        # fused Adam: one kernel for all ~100 parameter tensors instead of ~10 small ops each
        self.actor_opt = torch.optim.Adam(self.actor.parameters(), lr=c.actor_lr, fused=True)
        self.critic_opt = torch.optim.Adam(self.critic.parameters(), lr=c.critic_lr, fused=True)
        self.selector = GraspSelector(state_dim, endpoints, c.htsk, seed=seed)  # holds D_grasp
        self.grasp_net: nn.Module | None = None
        if self.variant.grasp == "neural":
            self.grasp_net = mlp(state_dim, endpoints, c.width, c.depth, c.negative_slope)
            self.grasp_opt = torch.optim.Adam(self.grasp_net.parameters(), lr=c.grasp_lr, fused=True)
        self.mean = np.zeros(state_dim, np.float32)
        self.std = np.ones(state_dim, np.float32)
        self._eye = torch.eye(endpoints)  # one-hot rows by indexing: F.one_hot's checks cost more than the update's products
        self.updates = 0
        self.interaction_updates = 0  # updates after pre-training: what actor_lr_halflife counts
        self.version = 0
        """The policy version actors act with: transitions carry it, so a learner can tell how old the
        policy behind each one was. Moved on by `next_version` only."""

    def next_version(self) -> int:
        """A new policy version: the weights as they are now are what acts next (the reference trainer's
        next action, the learner's next weights message)."""
        self.version += 1
        return self.version

    # --- data ---------------------------------------------------------------------------------------

    def fit_normalizer(self, states: np.ndarray) -> None:
        """Standardise inputs with the statistics of D_demo (fixed afterwards)."""
        states = np.asarray(states, np.float64)
        self.mean = states.mean(axis=0).astype(np.float32)
        self.std = np.maximum(states.std(axis=0), 1e-2).astype(np.float32)

    def norm(self, s: np.ndarray) -> torch.Tensor:
        return torch.as_tensor((np.asarray(s, np.float32) - self.mean) / self.std)

    def onehot(self, p_g: np.ndarray | torch.Tensor) -> torch.Tensor:
        return F.one_hot(torch.as_tensor(p_g, dtype=torch.int64), self.k).float()

    def observe_grasp(self, state: np.ndarray, p_g: int, demo: bool = False) -> bool:
        """Add (s, p_g) to D_grasp; retrain H when more than 50 new samples came in (returns whether)."""
        self.selector.add(state, p_g, demo)
        if self.variant.grasp == "htsk" and self.selector.due:
            self.selector.fit()
            return True
        return False

    def fit_grasp(self) -> None:
        """Train H on D_grasp until it converges (Algorithm 1, lines 2–4)."""
        if self.variant.grasp == "htsk":
            self.selector.fit()

    # --- acting -------------------------------------------------------------------------------------

    def select_grasp(self, states: np.ndarray) -> np.ndarray:
        """p_g for each state row, by the variant's rule."""
        states = np.atleast_2d(states)
        rule = self.variant.grasp
        if rule == "htsk":
            return self.selector(states)
        if rule == "uniform":
            return self.rng.integers(self.k, size=len(states))
        if rule == "random":
            labels = self.selector.labels
            if not labels:
                return self.rng.integers(self.k, size=len(states))
            return np.asarray(labels)[self.rng.integers(len(labels), size=len(states))]
        assert self.grasp_net is not None
        with torch.no_grad():
            return self.grasp_net(self.norm(states)).argmax(dim=1).numpy()

    def _actor_in(self, s: torch.Tensor, p_g: torch.Tensor) -> torch.Tensor:
        return torch.cat([s, self.onehot(p_g)], dim=-1) if self.variant.cpl else s

    def policy(self, s: torch.Tensor, p_g: torch.Tensor, target: bool = False) -> torch.Tensor:
        """μ(s, p_g) (or μ' with ``target``), in [−1, 1]⁶."""
        return self._mu(self._actor_in(s, p_g), target)

    def _mu(self, mu_in: torch.Tensor, target: bool = False) -> torch.Tensor:
        """μ (or μ') on its input rows, (s, onehot(p_g)) for CPL and s otherwise."""
        return torch.tanh((self.actor_target if target else self.actor)(mu_in)[0])

    @property
    def acting_actor(self) -> EnsembleMLP:
        """The policy's μ: μ̄ where ``actor_average`` keeps one, else μ."""
        return self.actor_avg if self.actor_avg is not None else self.actor

    def act(self, state: np.ndarray, explore: bool = True) -> dict[str, Any]:
        """An env action {p_g, delta, p_p} for one state; ``explore`` adds N(0, σ²) to μ's output."""
        p_g = int(self.select_grasp(state[None])[0])
        if explore and self.cfg.grasp_epsilon and self.rng.random() < self.cfg.grasp_epsilon:
            p_g = int(self.rng.integers(self.k))
        with torch.no_grad():
            mu_in = self._actor_in(self.norm(state[None]), torch.tensor([p_g]))
            b = torch.tanh((self.actor if explore else self.acting_actor)(mu_in)[0])[0].numpy()
        if explore:
            b = np.clip(b + self.rng.normal(0.0, self.cfg.explore_sigma, 6), -1, 1)
        delta, p_p = self.scale.from_unit(b, state, p_g)
        return {"p_g": p_g, "delta": delta, "p_p": p_p}

    # --- learning -----------------------------------------------------------------------------------

    def tensors(self, batch: Batch) -> dict[str, torch.Tensor]:
        """The batch as tensors, with the target grasp choice H(s') and the smoothing noise drawn."""
        n = len(batch.r)
        nxt = np.concatenate([batch.next_state, batch.state_n])
        c = self.cfg
        noise = (torch.randn(2 * n, 6, generator=self.generator) * c.target_noise).clamp(
            -c.target_noise_clip, c.target_noise_clip)
        s, s_next = self.norm(batch.state), self.norm(nxt)
        p_g, p_g_next = torch.as_tensor(batch.p_g), torch.as_tensor(self.select_grasp(nxt))
        # the inputs every pass of the update shares, built once: (s, onehot(p_g)) and μ's input
        sg, sg_next = torch.cat([s, self._eye[p_g]], -1), torch.cat([s_next, self._eye[p_g_next]], -1)
        b = torch.as_tensor(batch.b)
        # the 1-step and n-step targets side by side (2n): rewards in critic units, discounts, ends,
        # and each squared error's weight in λ_1step L_1s + λ_nstep L_ns (PER weight / batch)
        r_1n = np.concatenate([batch.r, batch.r_n]).astype(np.float32) * np.float32(c.reward_scale)
        gamma_1n = np.concatenate([np.full(n, c.gamma, np.float32), batch.gamma_n]).astype(np.float32)
        done_1n = np.concatenate([batch.done, batch.done_n]).astype(np.float32)
        td_coef = np.concatenate([c.lambda_1step * batch.weight, c.lambda_nstep * batch.weight]).astype(np.float32) / n
        return {
            "s": s, "p_g": p_g, "b": b, "sg": sg, "sg_next": sg_next, "sgb": torch.cat([sg, b], -1),
            "r_1n": torch.from_numpy(r_1n), "gamma_1n": torch.from_numpy(gamma_1n),
            "done_1n": torch.from_numpy(done_1n), "td_coef": torch.from_numpy(td_coef),
            "mu_in": sg if self.variant.cpl else s, "mu_in_next": sg_next if self.variant.cpl else s_next,
            "r": torch.as_tensor(batch.r), "done": torch.as_tensor(batch.done, dtype=torch.float32),
            "r_n": torch.as_tensor(batch.r_n), "done_n": torch.as_tensor(batch.done_n, dtype=torch.float32),
            "gamma_n": torch.as_tensor(batch.gamma_n), "s_next": s_next, "p_g_next": p_g_next, "noise": noise,
            "demo": torch.as_tensor(batch.demo), "grasp": torch.as_tensor(batch.grasp),
            "demo_w": torch.from_numpy((batch.demo / max(int(batch.demo.sum()), 1)).astype(np.float32)),
            "weight": torch.as_tensor(batch.weight),
        }

    def critic_in(self, s: torch.Tensor, p_g: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        return torch.cat([s, self.onehot(p_g), b], dim=-1)

    def critic_losses(self, t: dict[str, torch.Tensor], pretrain: bool,
                      b_pi: torch.Tensor | None = None) -> Losses:
        """L_Critic and, written out beside each term, its gradient with respect to the critics'
        outputs (``Losses.grad_q``, with the recorded pass it goes back through): the update
        back-propagates it without autograd, whose engine costs more than these networks' arithmetic.
        ``b_pi`` = μ(s_i, p_g,i) if the caller already has it (the actor step reuses it)."""
        c, n = self.cfg, len(t["r"])
        # λ_diff in reward units on the scaled Q̃_diff (module docstring: units)
        lambda_diff = c.reward_scale * c.lambda_diff * self.diff_weight(pretrain) if self.variant.gabc else 0.0
        margin = c.reward_scale * c.q_margin
        with torch.no_grad():
            # w' = (H(s'), μ'(s', H(s'))) for s_{i+1} and s_{i+n} in one pass; min over Q'_1, Q'_2
            b_next = (self._mu(t["mu_in_next"], target=True) + t["noise"]).clamp(-1, 1)
            q_next = self.critic_target(torch.cat([t["sg_next"], b_next], -1)).squeeze(-1).min(dim=0).values
            y = td_target(t["r_1n"], t["gamma_1n"], t["done_1n"], q_next)  # [y_1s, y_ns]
            w = self._mu(t["mu_in"]) if b_pi is None else b_pi.detach()  # w_i = (p_g,i, μ(s_i, p_g,i))
            # Q_j(s_i, a_i) and Q_j(s_i, w_i) for both critics in one pass: shape (2 critics, 2n)
            q, record = self.critic.record(torch.cat([t["sgb"], torch.cat([t["sg"], w], -1)]))
            q = q.squeeze(-1)
            q_a, q_w = q[:, :n], q[:, n:]
            # λ_1step L_1s + λ_nstep L_ns: each critic's Q(s_i, a_i) against [y_1s, y_ns], PER-weighted
            err = q_a.repeat(1, 2) - y
            l_td = (err.square() * t["td_coef"]).sum()
            g_a = 2 * (err * t["td_coef"]).view(2, 2, n).sum(dim=1)  # ∂/∂Q_j(s_i, a_i)
            # GABC's Q_diff: its hinge is active where Q(s_i, a_i) − Q(s_i, w_i) < margin, on demonstrations
            l_diff = q_diff(q_a, q_w, t["demo"], margin)
            g_diff = lambda_diff * (margin - (q_a - q_w) > 0) * t["demo_w"]  # −∂/∂Q(s_i, a_i) = ∂/∂Q(s_i, w_i)
            grad_q = torch.cat([g_a - g_diff, g_diff], dim=1).unsqueeze(-1)
            sq = err.square() * t["weight"].repeat(2) / n  # the terms apart, for the logs
            l_1s, l_ns = sq[:, :n].sum(), sq[:, n:].sum()
            td = err[:, :n].abs().mean(dim=0)
        return Losses(l_1s, l_ns, l_diff, l_td + lambda_diff * l_diff, td, bc_filter(q_a[0], q_w[0], t["demo"], c.bc_on_ties, self.filter_margin(pretrain)),
                      q=q_a[0].mean(), grad_q=grad_q, record=record)

    def diff_weight(self, pretrain: bool) -> float:
        """Q_diff's share of λ_diff at this update: 1 in pre-training, then 0 or the handover's ramp."""
        if pretrain:
            return 1.0
        ramp = self.cfg.lambda_diff_handover
        return max(0.0, 1.0 - self.interaction_updates / ramp) if ramp > 0 else 0.0

    def filter_margin(self, pretrain: bool) -> float:
        """The Q filter's margin at this update, in critic units: none in pre-training, then `bc_margin`."""
        return 0.0 if pretrain else self.cfg.reward_scale * self.cfg.bc_margin

    def actor_loss(self, t: dict[str, torch.Tensor], bc_mask: torch.Tensor,
                   b_pi: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """−Q(s, (p_g, μ(s, p_g))) + λ_bc · Q-filtered BC, Q = Q_1 or min(Q_1, Q_2) (`actor_q`);
        returns (loss, L_bc)."""
        return self._actor_terms(t, bc_mask, self._mu(t["mu_in"]) if b_pi is None else b_pi)[:2]

    def _actor_terms(self, t: dict[str, torch.Tensor], bc_mask: torch.Tensor, b_pi: torch.Tensor):
        with torch.no_grad():
            both = self.cfg.actor_q == "min"
            q, record = self.critic.record(torch.cat([t["sg"], b_pi], -1), members=2 if both else 1)
            l_bc = bc_loss(b_pi, t["b"], bc_mask)
            q_pi = q.min(dim=0).values if both else q[0]
            return -q_pi.mean() + self.cfg.reward_scale * self.cfg.lambda_bc * l_bc, l_bc, (record, q)

    def _actor_step(self, t: dict[str, torch.Tensor], bc_mask: torch.Tensor, b_pi: torch.Tensor,
                    mu_record) -> tuple[torch.Tensor, torch.Tensor]:
        """The actor's loss and step: ∂L/∂b back through Q's action input (Q_1's, or each row's lower
        critic's) and the BC term, then through tanh and μ (the critics only pass the gradient on;
        their input gradient is summed over the members, which read one input)."""
        loss, l_bc, (q_record, q) = self._actor_terms(t, bc_mask, b_pi)
        n, c = len(b_pi), self.cfg
        g_q = torch.full((1, n, 1), -1.0 / n)  # ∂(−mean Q_1)/∂Q_1
        if c.actor_q == "min":  # ∂(−mean min Q)/∂Q_e: at each row, the member that is the lower
            g_q = torch.zeros_like(q).scatter_(0, q.argmin(dim=0, keepdim=True), -1.0 / n)
        gx, _ = self.critic.backprop(q_record, g_q, need_x=True, need_w=False)
        self.critic.release(q_record)
        assert gx is not None  # need_x
        g_b = gx[:, -6:] + (2 * c.reward_scale * c.lambda_bc / n) * bc_mask.unsqueeze(1) * (b_pi - t["b"])
        self.actor.backprop(mu_record, (g_b * (1 - b_pi.square())).unsqueeze(0), need_x=False, need_w=True,
                            into_grad=True)
        self.actor.release(mu_record)
        if c.actor_lr_halflife:
            self.actor_opt.param_groups[0]["lr"] = c.actor_lr * 0.5 ** (self.interaction_updates / c.actor_lr_halflife)
        self.actor_opt.step()
        return loss, l_bc

    def grasp_loss(self, t: dict[str, torch.Tensor]) -> torch.Tensor:
        """Cross-entropy of the neural grasp head on the batch's D_grasp samples (Rainbow-DDPG)."""
        assert self.grasp_net is not None
        mask = t["grasp"].float()
        ce = F.cross_entropy(self.grasp_net(t["s"]), t["p_g"], reduction="none")
        return (ce * mask).sum() / mask.sum().clamp(min=1)

    def update(self, batch: Batch, pretrain: bool = False) -> Losses:
        """One update of the critics (and, every policy_delay updates, of μ and the grasp head)."""
        return self.update_from_tensors(self.tensors(batch), pretrain)

    def update_from_tensors(self, t: dict[str, torch.Tensor], pretrain: bool = False) -> Losses:
        self.updates += 1
        if not pretrain:
            self.interaction_updates += 1
        actor_step = self.updates % self.cfg.policy_delay == 0
        # μ(s_i, p_g,i) once: w_i of the critic loss and the actor's action (the actor does not
        # change between the two)
        b_pi = mu_record = None
        if actor_step:
            pre, mu_record = self.actor.record(t["mu_in"])
            b_pi = torch.tanh(pre[0])
        out = self.critic_losses(t, pretrain, b_pi)
        assert out.record is not None and out.grad_q is not None  # critic_losses records its pass
        self.critic.backprop(out.record, out.grad_q, need_x=False, need_w=True, into_grad=True)
        self.critic.release(out.record)
        out.record = out.grad_q = None
        self.critic_opt.step()
        if b_pi is not None:  # an actor step
            anchored = self.cfg.actor_anchor > 0 and not pretrain
            if anchored and self.actor_pre is None:  # interaction's first actor step: the pre-trained μ
                self.actor_pre = [p.detach().clone() for p in self.actor.parameters()]
            out.actor, out.l_bc = self._actor_step(t, out.bc_mask, b_pi, mu_record)
            if anchored:
                assert self.actor_pre is not None
                pull = self.actor_opt.param_groups[0]["lr"] * self.cfg.actor_anchor
                with torch.no_grad():
                    torch._foreach_lerp_(list(self.actor.parameters()), self.actor_pre, min(pull, 1.0))
            if self.cfg.target_update == "update":
                soft_update(self.actor_target, self.actor, self.cfg.tau)
            if self.cfg.actor_average > 0 and not pretrain:
                if self.actor_avg is None:  # interaction's first actor step: from the pre-trained μ's successor
                    self.actor_avg = copy.deepcopy(self.actor).requires_grad_(False)
                else:
                    soft_update(self.actor_avg, self.actor, self.cfg.actor_average)
        if self.grasp_net is not None and bool(t["grasp"].any()):
            out.grasp_ce = self.grasp_loss(t)
            self.grasp_opt.zero_grad(set_to_none=True)
            out.grasp_ce.backward()
            self.grasp_opt.step()
        if self.cfg.target_update == "update":
            soft_update(self.critic_target, self.critic, self.cfg.tau)
        return out

    def update_targets(self) -> None:
        """Soft-update μ', Q'_1 and Q'_2 (the driver calls it once per interaction when
        ``target_update = "interaction"``)."""
        soft_update(self.actor_target, self.actor, self.cfg.tau)
        soft_update(self.critic_target, self.critic, self.cfg.tau)

    # --- policy weights (what actors need to act) ----------------------------------------------------

    def policy_weights(self) -> dict[str, Any]:
        """Everything an actor needs to reproduce :meth:`act` (`common.algo.policy.Policy`), as the
        fields of a ``Weights`` message other than ``version`` and ``task``: ``actor`` and ``selector``
        (name → float32 arrays: μ with the state standardisation, and H), the network shape, σ, the
        action scale and the update count."""
        actor = {f"mu.{k}": v.detach().numpy().astype(np.float32) for k, v in self.acting_actor.state_dict().items()}
        actor["state_mean"], actor["state_std"] = self.mean.astype(np.float32), self.std.astype(np.float32)
        rule = self.variant.grasp
        selector: dict[str, np.ndarray] = {}
        if rule == "htsk":
            selector = {f"htsk.{k}": v.detach().numpy().astype(np.float32)
                        for k, v in self.selector.model.state_dict().items()}
            selector["mean"] = np.asarray(self.selector.mean, np.float32)
            selector["std"] = np.asarray(self.selector.std, np.float32)
        elif rule == "random":
            selector["labels"] = np.asarray(self.selector.labels, np.float32)
        elif rule == "neural":
            assert self.grasp_net is not None
            selector = {f"net.{k}": v.detach().numpy().astype(np.float32) for k, v in self.grasp_net.state_dict().items()}
        c, scale = self.cfg, self.scale
        return {"algo": str(self.variant.code), "actor": actor, "selector": selector, "depth": c.depth,
                "width": c.width, "negative_slope": c.negative_slope, "explore_sigma": c.explore_sigma,
                "grasp_epsilon": c.grasp_epsilon, "delta_max": scale.delta_max,
                "p_p_low": scale.p_p_low.astype(np.float32), "p_p_high": scale.p_p_high.astype(np.float32),
                "placement_frame": scale.frame, "updates": self.updates}

    # --- checkpoints --------------------------------------------------------------------------------

    def state_dict(self) -> dict[str, Any]:
        d = {"variant": self.variant.code, "config": self.cfg.model_dump(), "state_dim": self.state_dim,
             "k": self.k, "scale": {"delta_max": self.scale.delta_max, "p_p_low": self.scale.p_p_low.tolist(),
                                    "p_p_high": self.scale.p_p_high.tolist(), "frame": self.scale.frame},
             "actor": self.actor.state_dict(), "actor_target": self.actor_target.state_dict(),
             "critic": self.critic.state_dict(), "critic_target": self.critic_target.state_dict(),
             "actor_opt": self.actor_opt.state_dict(), "critic_opt": self.critic_opt.state_dict(),
             "selector": self.selector.state_dict(), "mean": self.mean, "std": self.std,
             "updates": self.updates, "interaction_updates": self.interaction_updates, "version": self.version, "rng": self.rng.bit_generator.state,
             "generator": self.generator.get_state()}
        if self.grasp_net is not None:
            d["grasp_net"] = self.grasp_net.state_dict()
            d["grasp_opt"] = self.grasp_opt.state_dict()
        if self.actor_avg is not None:
            d["actor_avg"] = self.actor_avg.state_dict()
        if self.actor_pre is not None:
            d["actor_pre"] = [p.clone() for p in self.actor_pre]
        return d

    def load_state_dict(self, d: dict[str, Any]) -> None:
        if d["variant"] != self.variant.code or d["state_dim"] != self.state_dim or d["k"] != self.k:
            raise ValueError(f"checkpoint is for algorithm {d['variant']} with state_dim {d['state_dim']}, "
                             f"k {d['k']}; this agent is {self.variant.code}, {self.state_dim}, {self.k}")
        saved = d.get("config", {})
        for key in ("negative_slope", "critic_norm"):  # what the weights mean, beyond their shapes
            theirs, ours = saved.get(key, LATER_DEFAULTS[key]), getattr(self.cfg, key)
            if theirs != ours:
                raise ValueError(f"checkpoint's networks were trained with {key}={theirs}; this agent has {ours}")
        for name in ("actor", "actor_target", "critic", "critic_target"):
            getattr(self, name).load_state_dict(d[name])
        for name, depth in (("actor_opt", self.cfg.depth), ("critic_opt", self.cfg.critic_depth or self.cfg.depth)):
            # (earlier versions kept one Adam entry per layer tensor)
            getattr(self, name).load_state_dict(fuse_adam_state(d[name], depth))
        if self.grasp_net is not None:
            self.grasp_net.load_state_dict(d["grasp_net"])
            self.grasp_opt.load_state_dict(d["grasp_opt"])
        self.selector.load_state_dict(d["selector"])
        self.actor_avg = None
        if "actor_avg" in d:
            self.actor_avg = copy.deepcopy(self.actor).requires_grad_(False)
            self.actor_avg.load_state_dict(d["actor_avg"])
        self.actor_pre = [p.clone() for p in d["actor_pre"]] if "actor_pre" in d else None
        self.mean, self.std = np.asarray(d["mean"]), np.asarray(d["std"])
        self.updates, self.version = int(d["updates"]), int(d["version"])
        self.interaction_updates = int(d.get("interaction_updates", 0))  # not kept before actor_lr_halflife
        self.rng.bit_generator.state = d["rng"]
        self.generator.set_state(d["generator"])
