"""HGCR-DDPG pieces on hand-computed numbers, the two update implementations against each other,
and a learning test on a synthetic task."""

from __future__ import annotations

import math
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from common.algo import metrics
from common.algo.adder import Item, NStepAdder, Step, Steps
from common.algo.core import Algorithm1
from common.algo.hgcr import HGCRDDPG, HGCRConfig, bc_filter, bc_loss, q_diff, td_target
from common.algo.htsk import HTSK, GraspSelector
from common.algo.naive import NaiveHGCR
from common.algo.networks import EnsembleMLP, mlp
from common.algo.replay import PrioritizedReplay
from common.algo.variants import ALGORITHMS, variant
from common.tasks import ActionScale

sys.path.insert(0, str(Path(__file__).parent))
from synthetic import DELTA_MAX, P_P_HIGH, P_P_LOW, PlaceTask, demo_episodes  # noqa: E402

SCALE = ActionScale(DELTA_MAX, P_P_LOW, P_P_HIGH)


def _step(t, r, done=False, demo=False):
    return Step(np.full(2, t, np.float32), 0, np.zeros(6, np.float32), r, np.full(2, t + 1, np.float32),
                done, t, demo=demo)


def _add(adder: NStepAdder, episode: str, step: Step) -> list[SimpleNamespace]:
    """One step through the adder (a batch of one), its completed items one object per row."""
    cols = adder.add_rows([episode], Steps.of([step]))
    return [] if cols is None else [SimpleNamespace(**{k: v[i] for k, v in cols.items()}) for i in range(len(cols["r"]))]


# --- n-step targets ------------------------------------------------------------------------------

def test_n_step_return_is_cut_at_a_terminal_inside_the_window():
    adder = NStepAdder(n=3, gamma=0.5)
    items = []
    for t, r in enumerate([1.0, 2.0]):
        items += _add(adder, "ep", _step(t, r))
    assert items == []  # window not full yet
    items += _add(adder, "ep", _step(2, 4.0, done=True))
    assert len(items) == 3
    first, second, last = items
    assert first.r_n == pytest.approx(1 + 0.5 * 2 + 0.25 * 4) and first.gamma_n == pytest.approx(0.125)
    assert first.done_n and first.state_n[0] == 3 and not first.done
    assert second.r_n == pytest.approx(2 + 0.5 * 4) and second.gamma_n == pytest.approx(0.25) and second.done_n
    assert last.r_n == pytest.approx(4.0) and last.done and last.done_n
    # y_ns = R_n + γ^m (1 − done_n) Q' : nothing is bootstrapped past the terminal
    y = td_target(torch.tensor([first.r_n]), torch.tensor([first.gamma_n]), torch.tensor([1.0]), torch.tensor([99.0]))
    assert float(y) == pytest.approx(first.r_n)


def test_full_window_bootstraps_and_gaps_close_windows():
    adder = NStepAdder(n=2, gamma=0.9)
    assert _add(adder, "a", _step(0, 1.0)) == []
    (item,) = _add(adder, "a", _step(1, 1.0))
    assert item.r_n == pytest.approx(1.9) and not item.done_n and item.gamma_n == pytest.approx(0.81)
    assert item.state_n[0] == 2
    # step 3 after step 1: step 2 was lost; the pending window is closed without crossing the gap
    out = _add(adder, "a", _step(3, 5.0))
    assert len(out) == 1 and out[0].r_n == pytest.approx(1.0) and out[0].state_n[0] == 2 and not out[0].done_n
    assert len(adder.flush()) == 1


def test_adder_checkpoint_keeps_open_windows(tmp_path):
    """A learner restarted from a checkpoint completes the n-step returns of episodes in flight."""
    rewards = [1.0, 2.0, 4.0, 8.0]
    whole = NStepAdder(n=3, gamma=0.5)
    expected = [it for t, r in enumerate(rewards) for it in _add(whole, "ep", _step(t, r, done=t == 3))]
    first = NStepAdder(n=3, gamma=0.5)
    got = [it for t, r in enumerate(rewards[:2]) for it in _add(first, "ep", _step(t, r))]
    torch.save(first.state_dict(), tmp_path / "adder.pt")
    second = NStepAdder(n=3, gamma=0.5)
    second.load_state_dict(torch.load(tmp_path / "adder.pt", weights_only=False))
    got += [it for t, r in list(enumerate(rewards))[2:] for it in _add(second, "ep", _step(t, r, done=t == 3))]
    assert [(i.r_n, i.gamma_n, i.done_n) for i in got] == [(i.r_n, i.gamma_n, i.done_n) for i in expected]
    assert got[0].r_n == pytest.approx(1 + 0.5 * 2 + 0.25 * 4)
    with pytest.raises(ValueError, match="n=3"):
        NStepAdder(n=2, gamma=0.5).load_state_dict(first.state_dict())


def test_min_over_twin_target_critics():
    agent = HGCRDDPG(1, 13, 4, SCALE, HGCRConfig(depth=1, width=8, reward_scale=1.0, target_noise=0.0))
    with torch.no_grad():  # Q'_1 ≡ 3, Q'_2 ≡ 5 whatever the input
        for w in agent.critic_target.weights:
            w.zero_()
        agent.critic_target.biases[-1][0].fill_(3.0)
        agent.critic_target.biases[-1][1].fill_(5.0)
    buf = PrioritizedReplay(13)
    buf.add([Item(np.zeros(13), 1, np.zeros(6), 2.0, np.zeros(13), False, 10.0, np.zeros(13), False, 0.25,
                  demo=True, grasp=True)])
    agent.selector.add(np.zeros(13), 1)
    agent.fit_grasp()
    t = agent.tensors(buf.sample(1))
    losses = agent.critic_losses(t, pretrain=False)
    q = agent.critic(agent.critic_in(t["s"], t["p_g"], t["b"]).expand(2, -1, -1)).squeeze(-1)[:, 0].detach()
    y_1s, y_ns = 2.0 + 0.99 * 3.0, 10.0 + 0.25 * 3.0
    assert float(losses.l_1s.detach()) == pytest.approx(float(((q - y_1s) ** 2).sum()), rel=1e-5)
    assert float(losses.l_ns.detach()) == pytest.approx(float(((q - y_ns) ** 2).sum()), rel=1e-5)


# --- GABC and the Q filter -------------------------------------------------------------------------

def test_q_diff_at_and_around_the_margin():
    demo = torch.tensor([True, True, True, False])
    q_w = torch.zeros(1, 4)
    q_a = torch.tensor([[100.0, 99.0, 150.0, -500.0]])  # exactly at, 1 below, above; not a demo
    # per-sample max(0, 100 − (Q_a − Q_w)) = 0, 1, 0; the non-demonstration is ignored; mean over 3 demos
    assert float(q_diff(q_a, q_w, demo, 100.0)) == pytest.approx(1 / 3)
    assert float(q_diff(q_a, q_w, torch.zeros(4, dtype=torch.bool), 100.0)) == 0.0
    # gradient raises Q(s, a) and lowers Q(s, w) where the margin is not met
    q_a.requires_grad_(True)
    q_w.requires_grad_(True)
    q_diff(q_a, q_w, demo, 100.0).backward()
    assert q_a.grad[0, 1] < 0 and q_w.grad[0, 1] > 0 and q_a.grad[0, 0] == 0 and q_a.grad[0, 3] == 0


def test_bc_filter_direction():
    demo = torch.tensor([True, True, False])
    q_a = torch.tensor([2.0, 1.0, 5.0])
    q_w = torch.tensor([1.0, 2.0, 0.0])
    # BC only where the demonstration's action is rated above the actor's, and only for demos
    assert bc_filter(q_a, q_w, demo).tolist() == [True, False, False]
    b_pi, b = torch.zeros(3, 6), torch.ones(3, 6)
    assert float(bc_loss(b_pi, b, bc_filter(q_a, q_w, demo))) == pytest.approx(6 / 3)
    assert float(bc_loss(b_pi, b, bc_filter(q_w, q_a, demo))) == pytest.approx(6 / 3)  # the other demo
    assert float(bc_loss(b_pi, b, torch.zeros(3, dtype=torch.bool))) == 0.0
    # a critic constant in the action (its units dead) rates both alike: the paper's filter drops BC,
    # `bc_on_ties` keeps it
    tie = torch.tensor([3.0, 3.0, 3.0])
    assert bc_filter(tie, tie, demo).tolist() == [False, False, False]
    assert bc_filter(tie, tie, demo, ties=True).tolist() == [True, True, False]
    # with a margin BC stays unless the actor's action is rated higher by more than it
    assert bc_filter(q_a, q_w, demo, margin=0.5).tolist() == [True, False, False]
    assert bc_filter(q_a, q_w, demo, margin=1.5).tolist() == [True, True, False]


def test_the_bc_margin_acts_after_pre_training_only():
    agent, buf = _agent_and_batch(bc_margin=1e6)  # a margin no preference of these critics reaches
    t = agent.tensors(buf.sample(64))
    strict = agent.critic_losses(t, pretrain=True).bc_mask
    assert strict.sum() < t["demo"].sum()  # in pre-training the paper's filter drops some
    after = agent.critic_losses(t, pretrain=False).bc_mask
    assert torch.equal(after, t["demo"])  # after it BC applies to every demonstration
    plain, _ = _agent_and_batch()
    assert torch.equal(plain.critic_losses(t, pretrain=False).bc_mask, strict)


# --- prioritised replay ----------------------------------------------------------------------------

def _item(i, demo=False):
    return Item(np.full(3, i, np.float32), 0, np.zeros(6), float(i), np.zeros(3), True, 0.0, np.zeros(3), True,
                1.0, demo, demo)


def test_per_weights_at_most_one_and_demonstrations_never_evicted():
    buf = PrioritizedReplay(3, capacity=16, demo_capacity=4, seed=1)
    for i in range(4):
        buf.add([_item(1000 + i, demo=True)])
    for i in range(100):  # the agent ring wraps around six times
        buf.add([_item(i)])
    assert len(buf) == 20 and buf.demo_count == 4
    batch = buf.sample(64)
    assert (batch.weight <= 1.0 + 1e-6).all() and batch.weight.max() == pytest.approx(1.0)
    buf.update_priorities(batch.index, np.random.default_rng(0).uniform(0, 10, 64))
    seen = set()
    for _ in range(50):
        seen |= set(buf.sample(64).state[:, 0].astype(int).tolist())
    assert {1000, 1001, 1002, 1003} <= seen  # all demonstrations still there
    assert not seen & set(range(84))  # evicted agent items are gone
    assert buf.add([_item(2000, demo=True)]) == 1  # D_demo full: dropped, counted by the caller
    assert buf.demo_count == 4
    demo_only = buf.sample(32, demo_only=True)
    assert demo_only.demo.all()


def test_priorities_shape_sampling():
    buf = PrioritizedReplay(3, capacity=8, demo_capacity=1, alpha=1.0, eps=0.0, seed=0)
    for i in range(8):
        buf.add([_item(i)])
    buf.update_priorities(np.arange(1, 9), np.array([0, 0, 0, 0, 0, 0, 0, 1.0]))
    assert set(buf.sample(32).state[:, 0].astype(int)) == {7}


def test_the_demonstration_bonus_sets_d_demos_share_of_the_batches():
    """`demo_bonus` (reward units) reaches the buffer scaled as the TD errors are, and a larger one keeps
    more of every batch on D_demo once agent data outnumber the demonstrations."""
    def share(bonus: float) -> float:
        agent = HGCRDDPG(1, 3, 4, SCALE, HGCRConfig(depth=1, width=8, demo_bonus=bonus), seed=0)
        buf = Algorithm1(agent, t_n=1).buffer
        assert buf.demo_bonus == pytest.approx(bonus * agent.cfg.reward_scale)
        for i in range(10):
            buf.add([_item(1000 + i, demo=True)])
        for i in range(90):
            buf.add([_item(i)])
        batch = buf.sample(1000)
        buf.update_priorities(batch.index, np.full(1000, 0.1))  # every item's |TD error| alike
        return float(np.mean([buf.sample(256).demo.mean() for _ in range(20)]))

    none, default, large = share(0.0), share(100.0), share(1000.0)
    assert none == pytest.approx(0.1, abs=0.03)  # no bonus: D_demo's share of the items
    assert none < default < large and large > 0.5


def test_a_least_demo_share_holds_d_demos_part_of_the_batches_with_correct_is_weights():
    """`demo_share_min` raises D_demo's part of the draw to that share where R outweighs it, leaves it
    alone where D_demo already has more, and weights each item by its raised probability."""
    agent = HGCRDDPG(1, 3, 4, SCALE, HGCRConfig(depth=1, width=8, demo_bonus=0.0, demo_share_min=0.4), seed=0)
    buf = Algorithm1(agent, t_n=1).buffer
    for i in range(10):
        buf.add([_item(1000 + i, demo=True)])
    for i in range(90):
        buf.add([_item(i)])
    batch = buf.sample(4000)
    assert batch.demo.mean() == pytest.approx(0.4, abs=0.02)  # 0.1 without the floor (the test above)
    # equal priorities: a demonstration's P is 0.4 / 10, an agent item's 0.6 / 90, w ∝ (N P)^-β, max 1
    p_demo, p_agent = 0.4 / 10, 0.6 / 90
    assert batch.weight[~batch.demo] == pytest.approx(1.0)
    assert batch.weight[batch.demo] == pytest.approx((p_agent / p_demo) ** buf.beta)
    flooded = PrioritizedReplay(3, demo_share_min=0.05, seed=0)  # D_demo already above the floor: unchanged
    plain = PrioritizedReplay(3, seed=0)
    for b in (flooded, plain):
        for i in range(10):
            b.add([_item(1000 + i, demo=True)])
        for i in range(90):
            b.add([_item(i)])
    one, two = flooded.sample(64), plain.sample(64)
    assert (one.index == two.index).all() and np.allclose(one.weight, two.weight)
    with pytest.raises(ValueError, match="demo_share_min 1.0 must be in"):
        PrioritizedReplay(3, demo_share_min=1.0)


# --- HTSK ------------------------------------------------------------------------------------------

def test_htsk_one_rule_fires_fully_and_mean_is_sum_over_d():
    torch.manual_seed(0)
    x = torch.randn(5, 7)
    one = HTSK(7, 3, rules=1)
    assert torch.allclose(one.firing(x), torch.ones(5, 1))
    h, tsk = HTSK(7, 3, rules=4), HTSK(7, 3, rules=4, high_dim=False)
    tsk.load_state_dict(h.state_dict())
    with torch.no_grad():
        h.centres.normal_()
        tsk.centres.copy_(h.centres)
    assert torch.allclose(h.rule_activation(x), tsk.rule_activation(x) / 7)


def test_htsk_does_not_saturate_in_high_dimension_where_tsk_does():
    torch.manual_seed(0)
    d = 1000
    x = torch.randn(32, d)
    h, tsk = HTSK(d, 4, rules=8), HTSK(d, 4, rules=8, high_dim=False)
    with torch.no_grad():
        h.centres.normal_()
        tsk.centres.copy_(h.centres)
    tsk_top = tsk.firing(x).max(dim=1).values
    htsk_top = h.firing(x).max(dim=1).values
    assert tsk_top.mean() > 0.95 and (tsk_top > 0.99).float().mean() > 0.6  # one rule takes (almost) all
    assert (htsk_top < 0.5).all()  # HTSK keeps several rules active


def test_grasp_selector_learns_a_separable_rule_and_round_trips():
    rng = np.random.default_rng(0)
    sel = GraspSelector(13, 4, seed=0)
    for _ in range(200):
        s = rng.normal(size=13)
        sel.add(s, int(s[0] > 0) + 2 * int(s[1] > 0))
    assert sel.fit() > 0.9
    x = rng.normal(size=(200, 13))
    acc = (sel(x) == (x[:, 0] > 0) + 2 * (x[:, 1] > 0)).mean()
    assert acc > 0.75  # chance is 0.25
    other = GraspSelector(13, 4, seed=5)
    other.load_state_dict(sel.state_dict())
    assert (other(x) == sel(x)).all()
    with pytest.raises(ValueError, match="p_g = 4"):
        sel.add(x[0], 4)
    assert not GraspSelector(13, 4).labels
    with pytest.raises(ValueError, match="D_grasp is empty"):
        GraspSelector(13, 4).fit()


def test_a_guarded_refit_never_loses_the_demonstrated_grasps_that_a_refit_from_scratch_loses():
    """Interaction adds steps that advanced the task with other grasps than the demonstrations': a
    guarded refit keeps H's demonstrated choices (or drops the refit); one from scratch trades them."""
    from common.algo.htsk import HTSKConfig

    rng = np.random.default_rng(0)
    x = rng.normal(size=(200, 13))
    y = (x[:, 0] > 0).astype(int) + 2 * (x[:, 1] > 0).astype(int)
    demo_accuracy = {}
    for refit in ("guarded", "scratch"):
        sel = GraspSelector(13, 4, HTSKConfig(refit=refit, patience=5), seed=0)
        for s, label in zip(x, y):
            sel.add(s, int(label), demo=True)
        sel.fit()
        first = float((sel(x) == y).mean())
        for s, label in zip(x[:120], y[:120]):  # near the demonstrated states, the other endpoint of each pair
            sel.add(s + rng.normal(0, 0.01, 13), int(label) ^ 1)
        assert sel.due
        sel.fit()
        demo_accuracy[refit] = (first, float((sel(x) == y).mean()))
        if refit == "guarded":
            copy = GraspSelector(13, 4, HTSKConfig(refit=refit), seed=1)
            copy.load_state_dict(sel.state_dict())
            assert copy.demo == sel.demo and sum(copy.demo) == 200 and (copy(x) == sel(x)).all()
    (g0, g1), (s0, s1) = demo_accuracy["guarded"], demo_accuracy["scratch"]
    assert g1 >= g0 > 0.9
    assert s1 < s0 - 0.05, demo_accuracy  # what the guard prevents


# --- networks and the two update implementations ---------------------------------------------------

def test_paper_network_size_and_signal_through_50_layers():
    net = mlp(19, 6)  # 13-d state + 4 endpoints → (δ, p_p)
    n = sum(p.numel() for p in net.parameters())
    assert 13_000 < n < 15_000  # "about 14k parameters"
    torch.manual_seed(0)
    x = torch.randn(256, 19)
    he = mlp(19, 6)
    default = torch.nn.Sequential(*[m for a, b in zip([19] + [16] * 50, [16] * 51)
                                    for m in (torch.nn.Linear(a, b), torch.nn.ReLU())], torch.nn.Linear(16, 6))
    assert default(x).std(dim=0).max() == 0  # PyTorch's default init: the output is constant
    assert he(x).std(dim=0).max() > 1e-4  # He init: it still depends on the input after 50 layers


def test_ensemble_matches_its_members_and_autograd():
    torch.manual_seed(0)
    e = EnsembleMLP(2, 11, 1, 16, 10).double()
    x = torch.randn(2, 32, 11, dtype=torch.float64, requires_grad=True)
    members = [e.member(i).double() for i in range(2)]
    y = e(x)
    for i, m in enumerate(members):
        assert torch.allclose(y[i], m(x[i]))
    assert torch.autograd.gradcheck(lambda inp: e(inp), (x[:, :4].detach().requires_grad_(True),))
    grads = torch.autograd.grad(y.sum(), [x, *e.parameters()])
    ref = torch.autograd.grad(sum(m(x[i]).sum() for i, m in enumerate(members)), [x])
    assert torch.allclose(grads[0], ref[0])


def test_a_checkpoint_of_the_per_layer_layout_loads_and_resumes():
    """A checkpoint written before the networks were stored fused (one tensor per layer, one Adam entry
    per tensor: a committed grid cell's) loads into the agent, moments included, and into a Policy, and
    both act alike; the agent's own state_dict keeps that per-layer layout."""
    from common.algo.policy import Policy
    from common.tasks import task_spec

    path = Path(__file__).resolve().parent / "data/checkpoint-per-layer.pt"
    saved = torch.load(path, weights_only=False)["agent"]
    assert len(saved["actor_opt"]["state"]) == 104 and "weights.51" in saved["actor"]
    spec = task_spec("diagonal-fold")
    agent = HGCRDDPG(saved["variant"], saved["state_dim"], saved["k"], spec.action_scale(), HGCRConfig(**saved["config"]))
    agent.load_state_dict(saved)
    moments = agent.actor_opt.state[agent.actor.w_h]["exp_avg"]
    assert torch.equal(moments[7], saved["actor_opt"]["state"][8]["exp_avg"])  # hidden layer 8 of 52
    assert torch.equal(agent.actor.weights[8], saved["actor"]["weights.8"])
    assert set(agent.state_dict()["actor"]) == set(saved["actor"])
    policy = Policy.from_checkpoint(path, "diagonal-fold")
    state = np.random.default_rng(0).normal(size=spec.state_dim).astype(np.float32)
    assert np.array_equal(policy.act(state, explore=False)["p_p"], agent.act(state, explore=False)["p_p"])
    buf = PrioritizedReplay(spec.state_dim, seed=0)
    rng = np.random.default_rng(0)
    for _ in range(64):
        buf.add([Item(rng.normal(size=spec.state_dim), 0, rng.uniform(-1, 1, 6), 1.0, rng.normal(size=spec.state_dim),
                      False, 1.0, rng.normal(size=spec.state_dim), False, 0.97, True, True)])
    for _ in range(2):  # an update with the converted moments (a critic step, then the actor's too)
        assert math.isfinite(float(agent.update(buf.sample(16)).critic.detach()))


def _agent_and_batch(algo=1, negative_slope=0.0, **config):
    rng = np.random.default_rng(0)
    agent = HGCRDDPG(algo, 13, 4, SCALE, HGCRConfig(depth=6, width=16, negative_slope=negative_slope, **config), seed=0)
    buf = PrioritizedReplay(13, seed=0)
    for i in range(256):
        buf.add([Item(rng.normal(size=13), int(rng.integers(4)), rng.uniform(-1, 1, 6), float(rng.normal(0, 50)),
                      rng.normal(size=13), bool(rng.random() < 0.5), float(rng.normal(0, 50)), rng.normal(size=13),
                      bool(rng.random() < 0.5), 0.97, i < 64, i < 64)])
        if i < 64:
            agent.selector.add(rng.normal(size=13), int(rng.integers(4)))
    agent.fit_grasp()
    return agent, buf


@pytest.mark.parametrize("algo, slope, actor_q, norm, critic", [(a, 0.0, "q1", False, None) for a in range(1, 9)]
                         + [(1, 0.1, "q1", False, None), (8, 0.1, "q1", False, None), (1, 0.0, "min", False, None),
                            (8, 0.0, "min", False, None), (1, 0.0, "q1", True, None), (1, 0.1, "q1", True, None),
                            (1, 0.0, "q1", False, (32, 2)), (8, 0.0, "min", False, (32, 2))])
def test_batched_and_naive_updates_compute_the_same_losses(algo, slope, actor_q, norm, critic):
    """The batched update (one pass for both critics, gradients written out) against autograd through
    PyTorch's own layers (`NaiveHGCR`: nn.ReLU, or nn.LeakyReLU with a negative slope; μ climbing Q_1
    or the twins' minimum; critics with nn.LayerNorm before each activation; critics of their own
    width and depth)."""
    width, depth = critic or (None, None)
    agent, buf = _agent_and_batch(algo, slope, critic_norm=norm, critic_width=width, critic_depth=depth)
    if critic:
        assert agent.critic.w_h.shape[0] == depth and agent.critic.w_h.shape[-1] == width != agent.actor.w_h.shape[-1]
    assert agent.critic.layer_norm is agent.critic_target.layer_norm is norm and not agent.actor.layer_norm
    agent.cfg.actor_q = actor_q
    naive = NaiveHGCR(agent)
    t = agent.tensors(buf.sample(64))
    for pretrain in (True, False):
        fast, slow = agent.critic_losses(t, pretrain), naive.critic_losses(t, pretrain)
        for name in ("l_1s", "l_ns", "q_diff", "critic", "td_error"):
            assert torch.allclose(getattr(fast, name), getattr(slow, name), rtol=1e-4, atol=1e-5), name
        assert torch.equal(fast.bc_mask, slow.bc_mask)
        a_fast, bc_fast = agent.actor_loss(t, fast.bc_mask)
        a_slow, bc_slow = naive.actor_loss(t, slow.bc_mask)
        assert torch.allclose(a_fast, a_slow, rtol=1e-4) and torch.allclose(bc_fast, bc_slow, rtol=1e-4)
    assert fast.q_diff > 0  # the batch has demonstrations and an untrained critic misses the margin
    # after one update each, both implementations hold the same networks
    agent.cfg.policy_delay = naive.agent.cfg.policy_delay = 1
    agent.update_from_tensors(t, pretrain=True)
    naive.update(t, pretrain=True)
    assert torch.allclose(agent.critic(agent.critic_in(t["s"], t["p_g"], t["b"]).expand(2, -1, -1))[0].squeeze(-1),
                          naive._q(naive.critics[0], t["s"], t["p_g"], t["b"]), rtol=1e-4, atol=1e-5)
    assert torch.allclose(agent.policy(t["s"], t["p_g"]), naive._mu(naive.actor, t["s"], t["p_g"]), atol=1e-5)


def test_a_normalised_critic_comes_back_from_its_checkpoint_normalised():
    agent, buf = _agent_and_batch(critic_norm=True)
    for _ in range(3):
        agent.update(buf.sample(64), pretrain=True)
    t = agent.tensors(buf.sample(64))
    other = HGCRDDPG(1, 13, 4, SCALE, HGCRConfig(**agent.state_dict()["config"]), seed=9)
    other.load_state_dict(agent.state_dict())
    assert other.critic.layer_norm and other.critic_target.layer_norm
    x = agent.critic_in(t["s"], t["p_g"], t["b"])
    assert torch.equal(agent.critic(x), other.critic(x))
    plain = HGCRDDPG(1, 13, 4, SCALE, HGCRConfig(depth=6, width=16), seed=9)
    with pytest.raises(ValueError, match="critic_norm=True; this agent has False"):  # the same tensors: the
        plain.load_state_dict(agent.state_dict())  # normalisation has no parameters, so shapes cannot tell


def test_checkpoint_round_trip_gives_the_same_policy():
    agent, buf = _agent_and_batch()
    for _ in range(3):
        agent.update(buf.sample(64), pretrain=True)
    other = HGCRDDPG(1, 13, 4, SCALE, HGCRConfig(depth=6, width=16), seed=9)
    other.load_state_dict(agent.state_dict())
    s = np.random.default_rng(3).normal(size=13).astype(np.float32)
    a, b = agent.act(s, explore=False), other.act(s, explore=False)
    assert a["p_g"] == b["p_g"] and np.allclose(a["p_p"], b["p_p"]) and np.allclose(a["delta"], b["delta"])
    with pytest.raises(ValueError, match="checkpoint is for algorithm 1"):
        HGCRDDPG(8, 13, 4, SCALE, HGCRConfig(depth=6, width=16)).load_state_dict(agent.state_dict())
    # one hidden layer: the fused Adam state has as many entries as the per-layer layout of old
    # checkpoints, and is still taken as it is (it was re-fused into the wrong shapes and corrupted memory)
    one = HGCRDDPG(1, 13, 4, SCALE, HGCRConfig(depth=1, width=8), seed=1)
    for _ in range(2):
        one.update(buf.sample(64), pretrain=True)
    again = HGCRDDPG(1, 13, 4, SCALE, HGCRConfig(depth=1, width=8), seed=2)
    again.load_state_dict(one.state_dict())
    for opt in ("actor_opt", "critic_opt"):
        for x, y in zip(getattr(one, opt).state.values(), getattr(again, opt).state.values()):
            assert torch.equal(x["exp_avg"], y["exp_avg"])
    again.update(buf.sample(64), pretrain=True)


def test_the_actor_learning_rate_halves_per_halflife_after_pre_training_and_resumes_where_it_was():
    agent, buf = _agent_and_batch()
    agent.cfg.actor_lr_halflife = 10
    lr = lambda a: a.actor_opt.param_groups[0]["lr"]  # noqa: E731
    for _ in range(6):
        agent.update(buf.sample(64), pretrain=True)
    assert lr(agent) == agent.cfg.actor_lr and agent.interaction_updates == 0  # pre-training keeps it
    for _ in range(20):
        agent.update(buf.sample(64))
    assert lr(agent) == pytest.approx(agent.cfg.actor_lr * 0.25)  # the last actor step was the 20th update
    other = HGCRDDPG(1, 13, 4, SCALE, HGCRConfig(depth=6, width=16, actor_lr_halflife=10), seed=9)
    other.load_state_dict(agent.state_dict())
    for a in (agent, other):
        a.update(buf.sample(64))
        a.update(buf.sample(64))
    assert other.interaction_updates == 22 and lr(other) == pytest.approx(lr(agent))
    assert lr(agent) == pytest.approx(agent.cfg.actor_lr * 0.5 ** 2.2)
    plain, _ = _agent_and_batch()  # the paper's constant rate by default
    for _ in range(4):
        plain.update(buf.sample(64))
    assert lr(plain) == plain.cfg.actor_lr


def test_q_diff_hands_over_linearly_after_pre_training_when_asked_and_at_once_by_default():
    agent, buf = _agent_and_batch(lambda_diff_handover=10)
    s = agent.cfg.reward_scale

    def critic_terms(a, pretrain):
        out = a.critic_losses(a.tensors(buf.sample(64)), pretrain)
        return float(out.critic), float(out.l_1s + out.l_ns), float(out.q_diff)

    for _ in range(3):
        agent.update(buf.sample(64), pretrain=True)
    total, td, diff = critic_terms(agent, pretrain=True)
    assert diff > 0 and total == pytest.approx(td + s * diff, rel=1e-5)  # pre-training: the full λ_diff
    for k in range(1, 13):
        agent.update(buf.sample(64))
        assert agent.diff_weight(False) == pytest.approx(max(0.0, 1 - k / 10))
    for _ in range(4):
        agent.update(buf.sample(64))
    agent.interaction_updates = 4  # 6 updates left of the ramp
    total, td, diff = critic_terms(agent, pretrain=False)
    assert total == pytest.approx(td + s * 0.6 * diff, rel=1e-5)
    plain, _ = _agent_and_batch()  # the paper's Algorithm 1: Q_diff gone with the first interaction update
    plain.update(buf.sample(64))
    total, td, _ = critic_terms(plain, pretrain=False)
    assert plain.diff_weight(False) == 0.0 and total == pytest.approx(td, rel=1e-5)
    no_gabc, _ = _agent_and_batch(algo=8, lambda_diff_handover=10)  # Rainbow-DDPG has no Q_diff at all
    total, td, _ = critic_terms(no_gabc, pretrain=True)
    assert total == pytest.approx(td, rel=1e-5)


def test_actions_are_always_inside_the_action_space():
    agent, _ = _agent_and_batch()
    rng = np.random.default_rng(1)
    for _ in range(50):
        a = agent.act(rng.normal(0, 100, 13).astype(np.float32), explore=True)
        assert 0 <= a["p_g"] < 4 and np.abs(a["delta"]).max() <= DELTA_MAX + 1e-6
        assert (a["p_p"] >= P_P_LOW - 1e-6).all() and (a["p_p"] <= P_P_HIGH + 1e-6).all()


def test_grasp_epsilon_tries_other_endpoints_while_exploring_only():
    """ε of the actions explore another endpoint than H's; tests and a policy always take H's."""
    state = np.random.default_rng(1).normal(0, 1, 13).astype(np.float32)
    greedy, _ = _agent_and_batch()
    h = greedy.act(state, explore=True)["p_g"]
    agent, _ = _agent_and_batch(grasp_epsilon=0.5)
    explored = [agent.act(state, explore=True)["p_g"] for _ in range(400)]
    assert {agent.act(state, explore=False)["p_g"] for _ in range(20)} == {h}
    other = np.mean([g != h for g in explored])  # 0.5 × 3/4 of the draws land elsewhere
    assert 0.3 < other < 0.45 and set(explored) == {0, 1, 2, 3}, other
    # the actors' policy explores the same way, from the weights on the bus or from a checkpoint
    from common.algo.policy import Policy

    msg = _weights_message(agent)  # (through the wire codec)
    assert msg.grasp_epsilon == 0.5 and _weights_message(greedy).grasp_epsilon is None  # (0 stays off the wire)
    checkpoint = {"agent": agent.state_dict(), "task": "diagonal-fold"}
    for policy in (Policy.from_weights(msg, seed=3), Policy.from_checkpoint_data(checkpoint, "ckpt.pt", seed=3)):
        drawn = [policy.act(state, explore=True)["p_g"] for _ in range(400)]
        assert 0.3 < np.mean([g != h for g in drawn]) < 0.45
        assert {policy.act(state, explore=False)["p_g"] for _ in range(20)} == {h}
    from common.bus.messages import Weights, encode

    with pytest.raises(ValueError, match="grasp_epsilon"):  # a bad one is refused by name, at the edge
        encode(Weights(version=3, task="diagonal-fold", **(agent.policy_weights() | {"grasp_epsilon": 1.5})))


# --- the eight algorithms --------------------------------------------------------------------------

def test_eight_algorithms_by_number_and_name():
    assert sorted(ALGORITHMS) == list(range(1, 9))
    assert variant(1).name == "hgcr-ddpg" and variant("8").name == "rainbow-ddpg"
    assert variant("Rainbow-DDPG+CPL+Uniform").code == 5
    v1, v8 = variant(1), variant(8)
    assert (v1.gabc, v1.cpl, v1.grasp) == (True, True, "htsk") and (v8.gabc, v8.cpl, v8.grasp) == (False, False, "neural")
    with pytest.raises(ValueError, match="unknown algorithm 9"):
        variant(9)
    for code in ALGORITHMS:  # every variant builds and updates
        agent, buf = _agent_and_batch(code)
        agent.update(buf.sample(64), pretrain=True)
        agent.update(buf.sample(64), pretrain=False)


@pytest.mark.slow
def test_algorithm_1_beats_algorithm_8_on_the_synthetic_task():
    from common.algo.loop import Schedule, train

    torch.set_num_threads(1)
    finals = {}
    schedule = Schedule(pretrain_rounds=20, epochs=1, rounds_per_epoch=20, updates_per_step=40, test_episodes=40)
    for algo in (1, 8):
        scores = []
        for seed in (0, 1):
            agent = HGCRDDPG(algo, 13, 4, SCALE, HGCRConfig(depth=2, width=32, actor_lr=1e-3), seed=seed)
            log = train(agent, PlaceTask(), PlaceTask(), demo_episodes(20, seed), schedule, seed=seed)
            scores.append(max(t.mean for t in log.tests[1:]))
        finals[algo] = float(np.mean(scores))
    assert finals[1] > finals[8] + 10, finals


class Advancing(PlaceTask):
    """Every step advances the task: each enters D_grasp, and H refits as often as its config says."""

    def step(self, action: dict):
        state, r, done, truncated, info = super().step(action)
        return state, r, done, truncated, {**info, "advanced": True}


def test_a_run_resumed_from_a_snapshot_is_the_run_that_did_not_stop():
    """`train(resume=snapshot)` goes on update for update: stopped after its first epoch (a snapshot
    through a file, as `hgcr train --resume` keeps it) and resumed with one epoch more, a run gives the
    same tests, weights and buffers as one that ran both epochs at once, H's refits after the stop
    included (they draw from H's own random streams)."""
    import io

    from common.algo.htsk import HTSKConfig
    from common.algo.loop import Schedule, train

    torch.set_num_threads(1)
    cfg = HGCRConfig(depth=1, width=8, htsk=HTSKConfig(retrain_after=1, refit="scratch"))

    demos = demo_episodes(6, 0)

    def schedule(epochs: int) -> Schedule:
        return Schedule(pretrain_rounds=2, pretrain_test_every=1, epochs=epochs, rounds_per_epoch=3,
                        updates_per_step=4, test_episodes=3)

    def agent() -> HGCRDDPG:
        return HGCRDDPG(1, 13, 4, SCALE, cfg, seed=5)

    whole_agent = agent()
    whole = train(whole_agent, Advancing(), Advancing(), demos, schedule(2), seed=5)
    snaps: list[dict] = []
    first = train(agent(), Advancing(), Advancing(), demos, schedule(1), seed=5, on_snapshot=snaps.append)
    assert [s["round"] for s in snaps] == [t.round for t in first.tests] == [0, 1, 2, 5]
    buf = io.BytesIO()
    torch.save(snaps[-1], buf)
    buf.seek(0)
    torch.manual_seed(123)  # the process that resumes starts with other global random states
    np.random.seed(123)
    resumed_agent = agent()
    resumed = train(resumed_agent, Advancing(), Advancing(), demos, schedule(2), seed=5,
                    resume=torch.load(buf, weights_only=False))
    assert [t.round for t in resumed.tests] == [t.round for t in whole.tests] == [0, 1, 2, 5, 8]
    assert [t.returns for t in resumed.tests] == [t.returns for t in whole.tests]
    assert resumed.updates == whole.updates and resumed.train_rewards == whole.train_rewards
    assert resumed.grasp_refits == whole.grasp_refits > first.grasp_refits > 0  # H refitted after the stop too
    assert torch.equal(whole_agent.selector.model.centres, resumed_agent.selector.model.centres)
    for name in ("actor", "critic"):
        for a, b in zip(getattr(whole_agent, name).state_dict().values(),
                        getattr(resumed_agent, name).state_dict().values()):
            assert torch.equal(a, b)


def test_teacher_rounds_take_over_from_the_agent_and_keep_only_what_reaches_r_ts():
    """Every K-th interaction round (never in pre-training) the teacher finishes the episode after
    1 … t_m − 1 of the agent's actions; its steps go into D_demo when the episode's final reward
    reaches its r_ts, and are the agent's own experience (rate limit included) when not."""
    from common.algo.loop import Schedule, train

    torch.set_num_threads(1)

    class Scripted:  # the synthetic task's demonstrator, as a Teacher
        max_actions = 3

        def __init__(self, env: PlaceTask, r_ts: float) -> None:
            self.env, self.r_ts, self.rng = env, r_ts, np.random.default_rng(0)
            self.begun = 0
            self.steps: list[int] = []

        def begin(self) -> None:
            self.begun += 1

        def __call__(self, state: np.ndarray, t: int) -> dict:
            self.steps.append(t)
            return self.env.demonstration(self.rng)

    schedule = Schedule(pretrain_rounds=2, pretrain_test_every=1, epochs=2, rounds_per_epoch=4, updates_per_step=2,
                        test_episodes=1, teacher_every=2)
    demos = demo_episodes(6, 0)
    with pytest.raises(ValueError, match="no teacher"):
        train(HGCRDDPG(1, 13, 4, SCALE, HGCRConfig(depth=1, width=8)), PlaceTask(3), PlaceTask(3), demos, schedule)
    inserts = {}
    for r_ts in (-math.inf, math.inf):
        env, buffer = PlaceTask(3), PrioritizedReplay(13, seed=0)
        teacher = Scripted(env, r_ts)
        agent = HGCRDDPG(1, 13, 4, SCALE, HGCRConfig(depth=1, width=8), seed=0)
        log = train(agent, env, PlaceTask(3), demos, schedule, buffer=buffer, teacher=teacher)
        assert teacher.begun == log.teacher_rounds == 4  # interaction rounds 2, 4, 6, 8 of 8
        assert teacher.steps and set(teacher.steps) <= {1, 2} and log.teacher_steps == len(teacher.steps)
        kept = log.teacher_steps if r_ts < 0 else 0
        assert log.teacher_kept == (4 if r_ts < 0 else 0)
        assert buffer.demos.count == len(demos) + kept  # (one step per synthetic demonstration)
        assert len(buffer) == len(demos) + (2 + 8) * 3  # every step of every round is in R, once
        inserts[r_ts] = log.updates
    # steps not kept are agent steps: t_n updates each
    assert inserts[math.inf] - inserts[-math.inf] == schedule.updates_per_step * log.teacher_steps


# --- metrics ---------------------------------------------------------------------------------------

def test_metrics_on_hand_numbers():
    # 2 seeds × 3 test epochs × 2 episodes
    r = np.array([[[10, 20], [30, 30], [50, 70]],
                  [[20, 30], [50, 50], [60, 60]]], float)
    assert metrics.curve(r).tolist() == [20.0, 40.0, 60.0]
    # the sample std over seeds (seed means 15/25, 30/50, 60/60)
    assert metrics.std_curve(r) == pytest.approx([50 ** 0.5, 200 ** 0.5, 0.0])
    assert metrics.summary(r) == pytest.approx({"R_avg": 40.0, "sigma_avg": 50 ** 0.5})
    assert np.isnan(metrics.std_curve(r[:1])).all()  # one seed has no spread to measure
    assert metrics.rank({"a": 1.0, "b": 3.0, "c": 3.0}) == {"a": 3.0, "b": 1.5, "c": 1.5}
    assert metrics.rank({"a": 1.0, "b": 3.0}, higher_is_better=False) == {"a": 1.0, "b": 2.0}
    same = metrics.similarity(r, r)
    assert same["RCS"] == pytest.approx(1) and same["RDT"] == 0 and same["RPC"] == pytest.approx(1)
    shifted = metrics.similarity(r, r + 5)
    assert shifted["RPC"] == pytest.approx(1) and shifted["RDT"] > 0 and shifted["SDT"] == 0
    assert metrics.cosine([1, 0], [0, 1]) == 0 and metrics.pearson([1, 2, 3], [3, 2, 1]) == pytest.approx(-1)
    assert metrics.smooth(np.array([0.0, 3.0, 6.0])).tolist() == [1.5, 3.0, 4.5]
    assert math.isclose(metrics.dtw_distance([0, 1, 2], [0, 1, 1, 2]), 0.0)


def _weights_message(agent: HGCRDDPG, version: int = 3):
    """The learner's weights message for ``agent``, through the wire codec."""
    from common.bus.messages import Weights, decode, encode

    return decode(encode(Weights(version=version, task="diagonal-fold", **agent.policy_weights())), Weights)


@pytest.mark.parametrize("algo", [1, 4, 5, 8])
def test_a_policy_from_weights_acts_as_the_agent_did(algo):
    from common.algo.policy import Policy

    agent, buf = _agent_and_batch(algo)
    agent.fit_normalizer(np.random.default_rng(2).normal(1, 3, (50, 13)))
    for _ in range(2):
        agent.update(buf.sample(64), pretrain=True)
    w = agent.policy_weights()
    assert all(v.dtype == np.float32 for v in {**w["actor"], **w["selector"]}.values())
    msg = _weights_message(agent)
    policy = Policy.from_weights(msg, seed=5)
    assert policy.version == 3 and policy.scale == agent.scale and policy.task == "diagonal-fold"
    s = np.random.default_rng(3).normal(size=(5, 13)).astype(np.float32)
    if algo in (1, 8):  # deterministic grasp rules: the same choice and the same action
        assert (policy.select_grasp(s) == agent.select_grasp(s)).all()
        for row in s:
            a, b = agent.act(row, explore=False), policy.act(row, explore=False)
            assert a["p_g"] == b["p_g"] and np.allclose(a["p_p"], b["p_p"]) and np.allclose(a["delta"], b["delta"])
    elif algo == 4:  # random selection draws from D_grasp's labels: the same set, not the same draws
        assert sorted(policy.labels) == sorted(agent.selector.labels)
    for row in s:  # exploration stays inside the action space
        a = policy.act(row, explore=True)
        assert 0 <= a["p_g"] < 4 and np.abs(a["delta"]).max() <= DELTA_MAX + 1e-6
    # exploration draws are reproducible from the seed
    first, again = Policy.from_weights(msg, seed=5), Policy.from_weights(msg, seed=5)
    assert all(np.array_equal(first.act(r, explore=True)["p_p"], again.act(r, explore=True)["p_p"]) for r in s)


@pytest.mark.parametrize("algo", [1, 8])
def test_a_leaky_agents_policy_acts_as_the_agent_did_through_weights_and_checkpoints(tmp_path, algo):
    """The negative slope travels with the weights and the checkpoint; a policy of the other
    activation does not take them (the same tensors through ReLU would act otherwise, silently)."""
    import torch

    from common.algo.policy import Policy

    agent, buf = _agent_and_batch(algo, negative_slope=0.2)
    agent.fit_normalizer(np.random.default_rng(2).normal(1, 3, (50, 13)))
    agent.update(buf.sample(64), pretrain=True)
    msg = _weights_message(agent)
    assert msg.negative_slope == 0.2
    torch.save({"agent": agent.state_dict(), "task": "diagonal-fold"}, tmp_path / "checkpoint.pt")
    s = np.random.default_rng(4).normal(size=(4, 13)).astype(np.float32)
    for policy in (Policy.from_weights(msg), Policy.from_checkpoint(tmp_path / "checkpoint.pt")):
        assert policy.actor.negative_slope == 0.2
        for row in s:
            a, b = agent.act(row, explore=False), policy.act(row, explore=False)
            assert a["p_g"] == b["p_g"] and np.allclose(a["p_p"], b["p_p"], atol=1e-6)
            assert np.allclose(a["delta"], b["delta"], atol=1e-6)
    relu_msg = _weights_message(_agent_and_batch(algo)[0])
    relu = Policy.from_weights(relu_msg)
    assert not relu.fits(msg)
    import msgspec

    from common.bus.messages import encode as wire

    # a ReLU policy's message is the one before the field (receivers of then read it); a leaky one is not
    assert "negative_slope" not in msgspec.msgpack.decode(wire(relu_msg))
    assert msgspec.msgpack.decode(wire(msg))["negative_slope"] == 0.2
    with pytest.raises(ValueError, match="negative slope 0.2"):
        relu.load_weights(msg)
    from common.bus.messages import Weights, decode, encode

    with pytest.raises(ValueError, match="negative_slope"):
        decode(encode(Weights(version=1, task="diagonal-fold", **(agent.policy_weights() | {"negative_slope": 1.0}))),
               Weights)


def test_a_policy_refuses_bad_weights_and_keeps_the_last_good_ones():
    from common.algo.policy import Policy

    agent, _ = _agent_and_batch(1)
    msg = _weights_message(agent)
    policy = Policy.from_weights(msg)
    before = policy.act(np.zeros(13, np.float32))
    broken = _weights_message(agent, version=4)
    broken.actor.pop("state_std")
    with pytest.raises(ValueError, match="state_std"):
        policy.load_weights(broken)
    misshapen = _weights_message(agent, version=5)
    name = next(k for k in misshapen.selector if k.startswith("htsk."))
    misshapen.selector[name] = np.zeros((1, 1), np.float32)
    with pytest.raises(ValueError, match=name):
        policy.load_weights(misshapen)
    other = HGCRDDPG(1, 13, 4, SCALE, HGCRConfig(depth=3, width=16))
    assert not policy.fits(_weights_message(other))
    with pytest.raises(ValueError, match="3×16"):
        policy.load_weights(_weights_message(other))
    after = policy.act(np.zeros(13, np.float32))
    assert policy.version == 3 and np.array_equal(before["p_p"], after["p_p"])
    with pytest.raises(ValueError, match="13 finite numbers"):
        policy.act(np.full(13, np.nan, np.float32))


def test_with_an_actor_average_the_policy_is_the_average_and_mu_explores(tmp_path):
    """``actor_average`` τ̄: pre-training keeps no average; from interaction's first actor step μ̄
    starts as μ and moves as (1 − τ̄) μ̄ + τ̄ μ after each actor step; tests, weights, checkpoints
    (resumed too) and their policies act with μ̄, exploration with μ. Off, nothing of it exists."""
    import copy

    import torch

    from common.algo.policy import Policy

    agent, buf = _agent_and_batch(1, actor_average=0.25)
    agent.fit_normalizer(np.random.default_rng(2).normal(1, 3, (50, 13)))
    for _ in range(4):
        agent.update(buf.sample(64), pretrain=True)
    assert agent.actor_avg is None and "actor_avg" not in agent.state_dict()
    agent.update(buf.sample(64))  # (policy_delay 2: no actor step at update 5)
    assert agent.actor_avg is None
    agent.update(buf.sample(64))  # interaction's first actor step
    assert agent.actor_avg is not None
    for a, b in zip(agent.actor_avg.parameters(), agent.actor.parameters()):
        assert torch.equal(a, b) and not a.requires_grad
    before = copy.deepcopy(agent.actor_avg.state_dict())
    agent.update(buf.sample(64))
    agent.update(buf.sample(64))
    for name, value in agent.actor_avg.state_dict().items():
        assert torch.allclose(value, 0.75 * before[name] + 0.25 * agent.actor.state_dict()[name], atol=1e-6)
    assert not all(torch.equal(a, b) for a, b in zip(agent.actor_avg.parameters(), agent.actor.parameters()))
    s = np.random.default_rng(4).normal(size=(6, 13)).astype(np.float32)
    plain = copy.deepcopy(agent)
    plain.actor_avg = None  # the same agent acting with μ
    assert any(not np.allclose(agent.act(r, explore=False)["p_p"], plain.act(r, explore=False)["p_p"]) for r in s)
    agent.rng, plain.rng = np.random.default_rng(9), np.random.default_rng(9)
    assert all(np.array_equal(agent.act(r, explore=True)["p_p"], plain.act(r, explore=True)["p_p"]) for r in s)
    torch.save({"agent": agent.state_dict(), "task": "diagonal-fold"}, tmp_path / "checkpoint.pt")
    resumed = _agent_and_batch(1, actor_average=0.25)[0]
    resumed.load_state_dict(torch.load(tmp_path / "checkpoint.pt", weights_only=False)["agent"])
    for policy in (Policy.from_weights(_weights_message(agent)), Policy.from_checkpoint(tmp_path / "checkpoint.pt"),
                   resumed):
        for row in s:
            a, b = agent.act(row, explore=False), policy.act(row, explore=False)
            assert a["p_g"] == b["p_g"] and np.allclose(a["p_p"], b["p_p"], atol=1e-6)
    off = _agent_and_batch(1)[0]
    for _ in range(4):
        off.update(buf.sample(64))
    assert off.actor_avg is None and "actor_avg" not in off.state_dict()


def test_an_anchored_actor_is_pulled_back_to_its_pre_trained_weights(tmp_path):
    """``actor_anchor`` κ: pre-training is untouched; from interaction's first actor step μ's weights
    move as Adam's step, then θ ← θ − lr κ (θ − θ_pre) with θ_pre the μ of that step; the pull keeps
    μ nearer θ_pre than the same updates without it, θ_pre survives a checkpoint, and off, it does not exist."""
    import copy

    import torch

    def distance(agent, pre):
        return sum(float((p.detach() - q).square().sum()) for p, q in zip(agent.actor.parameters(), pre)) ** 0.5

    free, buf = _agent_and_batch(1)
    anchored = _agent_and_batch(1, actor_anchor=100.0)[0]  # lr 1e-3: a pull of 0.1 of the way back per step
    batches = [buf.sample(64) for _ in range(46)]
    for agent in (free, anchored):
        for b in batches[:4]:
            agent.update(b, pretrain=True)
    assert anchored.actor_pre is None and "actor_pre" not in anchored.state_dict()
    for name, value in anchored.actor.state_dict().items():  # pre-training the same, update for update
        assert torch.equal(value, free.actor.state_dict()[name])
    pre = [p.detach().clone() for p in anchored.actor.parameters()]
    for agent in (free, anchored):
        agent.update(batches[4])  # (policy_delay 2: no actor step at update 5)
    assert anchored.actor_pre is None
    stepped = copy.deepcopy(anchored)
    stepped.cfg = stepped.cfg.model_copy(update={"actor_anchor": 0.0})
    stepped.update(batches[5])  # the step without the pull
    for agent in (free, anchored):
        agent.update(batches[5])  # interaction's first actor step
    assert anchored.actor_pre is not None and all(torch.equal(a, b) for a, b in zip(anchored.actor_pre, pre))
    for a, s, p0 in zip(anchored.actor.parameters(), stepped.actor.parameters(), pre):
        assert torch.allclose(a, s - 0.1 * (s - p0), atol=1e-7)
    for b in batches[6:]:
        for agent in (free, anchored):
            agent.update(b)
    assert distance(anchored, pre) < 0.6 * distance(free, pre)  # (20 actor steps: a steady push gets 0.44 of the way)
    torch.save({"agent": anchored.state_dict(), "task": "diagonal-fold"}, tmp_path / "checkpoint.pt")
    resumed = _agent_and_batch(1, actor_anchor=100.0)[0]
    resumed.load_state_dict(torch.load(tmp_path / "checkpoint.pt", weights_only=False)["agent"])
    assert resumed.actor_pre is not None and all(torch.equal(a, b) for a, b in zip(resumed.actor_pre, pre))
    assert free.actor_pre is None and "actor_pre" not in free.state_dict()


def test_a_policy_from_a_checkpoint_acts_as_the_agent_did(tmp_path):
    import torch

    from common.algo.policy import Policy

    agent, buf = _agent_and_batch(1)
    agent.fit_normalizer(np.random.default_rng(2).normal(1, 3, (50, 13)))
    agent.update(buf.sample(64), pretrain=True)
    torch.save({"agent": agent.state_dict(), "task": "diagonal-fold"}, tmp_path / "checkpoint.pt")
    policy = Policy.from_checkpoint(tmp_path / "checkpoint.pt")
    s = np.random.default_rng(4).normal(size=(4, 13)).astype(np.float32)
    for row in s:
        a, b = agent.act(row, explore=False), policy.act(row, explore=False)
        assert a["p_g"] == b["p_g"] and np.allclose(a["p_p"], b["p_p"]) and np.allclose(a["delta"], b["delta"])
    torch.save({"agent": agent.state_dict()}, tmp_path / "untitled.pt")
    with pytest.raises(ValueError, match="does not name its task"):
        Policy.from_checkpoint(tmp_path / "untitled.pt")
    with pytest.raises(ValueError, match="not for flatten"):
        Policy.from_checkpoint(tmp_path / "untitled.pt", task="flatten")
    with pytest.raises(FileNotFoundError):
        Policy.from_checkpoint(tmp_path / "missing.pt")


def test_kept_weights_load_as_the_policy_they_were_and_bad_ones_are_refused_by_name(tmp_path):
    """The validator's validated.pt (`save_weights`): `load_policy` gives the policy of the weights it
    holds, as an actor's --checkpoint and `hgcr eval` read it; a foreign task, weights that do not
    decode and a settings pair that would judge by the held-out starts are refused, each by name."""
    from pydantic import ValidationError

    from common.policy_holder import load_policy, save_weights
    from services.evaluator.settings import EvaluatorSettings

    agent, buf = _agent_and_batch(1)
    agent.fit_normalizer(np.random.default_rng(2).normal(1, 3, (50, 13)))
    agent.update(buf.sample(64), pretrain=True)
    msg = _weights_message(agent, version=7)
    save_weights(tmp_path / "validated.pt", msg, mode="simple", engine="pybullet", state_source="mesh")
    policy = load_policy(tmp_path / "validated.pt")
    assert policy.version == 7 and policy.task == "diagonal-fold"
    for row in np.random.default_rng(4).normal(size=(4, 13)).astype(np.float32):
        a, b = agent.act(row, explore=False), policy.act(row, explore=False)
        assert a["p_g"] == b["p_g"] and np.allclose(a["p_p"], b["p_p"]) and np.allclose(a["delta"], b["delta"])
    with pytest.raises(ValueError, match="for diagonal-fold, not for flatten"):
        load_policy(tmp_path / "validated.pt", task="flatten")
    torch.save({"weights": b"\x01not a message", "task": "diagonal-fold"}, tmp_path / "bad.pt")
    with pytest.raises(ValueError, match="bad.pt holds weights that do not decode"):
        load_policy(tmp_path / "bad.pt")
    torch.save({"agent": agent.state_dict(), "task": "diagonal-fold"}, tmp_path / "checkpoint.pt")
    assert load_policy(tmp_path / "checkpoint.pt").version == agent.version  # a trainer's checkpoint as before
    with pytest.raises(ValidationError, match="only the validation starts may do"):
        EvaluatorSettings(keep=tmp_path / "kept.pt")
    assert EvaluatorSettings(keep=tmp_path / "kept.pt", split="validation").keep == tmp_path / "kept.pt"
    # a restarted validator (or a resumed run) goes on from what it kept: replaced only by a better mean
    import json

    from services.evaluator.loop import kept_before

    s = EvaluatorSettings(keep=tmp_path / "validated.pt", split="validation", task="diagonal-fold")
    assert kept_before(s) is None  # the file, but no evaluation beside it
    (tmp_path / "validated.json").write_text(json.dumps({"task": "diagonal-fold", "split": "validation",
                                                          "mean": 91.5, "policy_version": 7}))
    assert kept_before(s)["mean"] == 91.5
    assert kept_before(s.model_copy(update={"task": "axis-fold"})) is None  # another run's


def test_sum_tree_single_and_batched_updates_agree():
    from common.algo.replay import SumTree

    rng = np.random.default_rng(0)
    a, b = SumTree(37), SumTree(37)
    idx, val = rng.integers(0, 37, 200), rng.uniform(0, 5, 200)
    for i, v in zip(idx, val):
        a.update(np.array([i]), np.array([v]))
    last = {int(i): v for i, v in zip(idx, val)}
    b.update(np.array(list(last)), np.array(list(last.values())))
    assert np.allclose(a.tree, b.tree) and a.total == pytest.approx(sum(last.values()))
    u = np.linspace(0, a.total, 50, endpoint=False)
    assert (a.find(u) == b.find(u)).all()


def test_hyperparameters_come_from_flags_over_environment_over_a_file(tmp_path, monkeypatch):
    """One settings model for `hgcr train` and the learner: flags > HGCR_* > --config file > defaults,
    the grasp selector's table included; a bad file or name is refused with its name."""
    from common.algo.settings import AlgoSettings

    (tmp_path / "algo.toml").write_text("lambda_bc = 2.0\nwidth = 8\n[htsk]\nrules = 4\npatience = 5\n")
    monkeypatch.setenv("HGCR_WIDTH", "12")
    monkeypatch.setenv("HGCR_HTSK__RULES", "6")
    flags = ["--config", str(tmp_path / "algo.toml"), "--htsk.patience", "7", "--gamma", "0.9"]
    cfg = AlgoSettings(_cli_parse_args=flags, _cli_kebab_case=True, _cli_exit_on_error=False).hgcr_config()
    assert isinstance(cfg, HGCRConfig)
    assert (cfg.lambda_bc, cfg.width, cfg.gamma) == (2.0, 12, 0.9)  # file, environment, flag
    assert (cfg.htsk.rules, cfg.htsk.patience, cfg.htsk.lr) == (6, 7, 0.04)  # environment, flag, default
    (tmp_path / "bad.toml").write_text("lambda_bc = 2.0\nlamda_bc = 3.0\n")
    with pytest.raises(ValueError, match="lamda_bc"):
        AlgoSettings(config=tmp_path / "bad.toml")
    with pytest.raises(ValueError, match="does not exist"):
        AlgoSettings(config=tmp_path / "missing.toml")
    with pytest.raises(ValueError, match="lamda-bc"):
        AlgoSettings(_cli_parse_args=["--lamda-bc", "3"], _cli_kebab_case=True, _cli_exit_on_error=False)


def test_a_task_with_its_own_lambda_bc_trains_with_it_unless_the_run_sets_one(tmp_path, monkeypatch):
    """The axis fold's λ_bc is its own (`TaskSpec.lambda_bc`); a flag, a variable or a file that sets
    λ_bc wins, even at the algorithm's default value; a task without one takes `HGCRConfig`'s."""
    from common.algo.settings import AlgoSettings
    from common.tasks import task_spec

    def lam(task, flags=()):
        return AlgoSettings(_cli_parse_args=list(flags), _cli_kebab_case=True,
                            _cli_exit_on_error=False).hgcr_config(task).lambda_bc

    axis = task_spec("axis-fold").lambda_bc
    assert axis is not None and axis != HGCRConfig().lambda_bc
    assert (lam("axis-fold"), lam("diagonal-fold"), lam("flatten"), lam(None)) == (axis, *[HGCRConfig().lambda_bc] * 3)
    assert lam("axis-fold", ["--lambda-bc", str(HGCRConfig().lambda_bc)]) == HGCRConfig().lambda_bc
    (tmp_path / "algo.toml").write_text("lambda_bc = 2.0\n")
    assert lam("axis-fold", ["--config", str(tmp_path / "algo.toml")]) == 2.0
    monkeypatch.setenv("HGCR_LAMBDA_BC", "3")
    assert lam("axis-fold") == 3.0


def test_adding_a_batch_of_steps_fills_the_buffers_as_adding_them_one_by_one():
    """`Algorithm1.add` takes steps one at a time (`hgcr train`, a single transition) or as a sender's
    batch (columns through the n-step adder, one buffer insert): buffers, sum trees, D_grasp, counters
    and open n-step windows end up exactly alike however the steps were batched — with episodes
    interleaved, steps missing (gaps), more open episodes than the adder keeps, demonstrations
    overflowing a small D_demo, and an agent ring that wraps."""

    rng = np.random.default_rng(3)
    steps, streams = [], []
    next_t, lost, open_eps, most_open = [0] * 6, 0, set(), 0
    for _ in range(90):
        ep = int(rng.integers(0, 6))
        demo = ep < 2
        skip = int(rng.random() < 0.1)  # now and then a step lost on the way
        next_t[ep] += 1 + skip
        lost += skip
        t = next_t[ep] - 1
        steps.append(Step(rng.standard_normal(13).astype(np.float32), int(rng.integers(0, 4)),
                          rng.uniform(-1, 1, 6).astype(np.float32), float(rng.standard_normal()),
                          rng.standard_normal(13).astype(np.float32), bool(rng.random() < 0.15), t, demo=demo,
                          grasp=demo or bool(rng.random() < 0.5)))
        streams.append(f"e{ep}")
        open_eps.discard(ep) if steps[-1].done else open_eps.add(ep)
        most_open = max(most_open, len(open_eps))
    assert lost > 0 and most_open > 4  # the case covers gaps and closing the oldest window

    def core() -> Algorithm1:
        agent = HGCRDDPG(1, 13, 4, SCALE, HGCRConfig(depth=1, width=8), seed=0)
        c = Algorithm1(agent, t_n=2, buffer=PrioritizedReplay(13, capacity=16, demo_capacity=6, seed=0))
        c.adder.max_open = 4  # six episodes interleave: the oldest open window is closed now and then
        return c

    one, many = core(), core()
    for stream, step in zip(streams, steps):
        one.add([stream], [step])
    for lo in range(0, len(steps), 7):  # batches of 7 rows
        many.add(streams[lo:lo + 7], steps[lo:lo + 7])
    for a, b in ((one.buffer.demos, many.buffer.demos), (one.buffer.agent, many.buffer.agent)):
        assert (a.count, a.cursor) == (b.count, b.cursor)
        np.testing.assert_array_equal(a.tree.tree, b.tree.tree)
        for name in a.data:
            np.testing.assert_array_equal(a.data[name], b.data[name], err_msg=name)
    assert one.buffer.added == many.buffer.added and one.n.dropped_demos > 0
    np.testing.assert_array_equal(np.stack(one.n.demo_states), np.stack(many.n.demo_states))
    one.n.demo_states = many.n.demo_states = []
    assert one.n == many.n
    assert one.buffer.agent.count == 16 and len(one.agent.selector) == len(many.agent.selector)
    assert [(e, [s.t for s in w]) for e, w in one.adder._open.items()] == \
        [(e, [s.t for s in w]) for e, w in many.adder._open.items()]


def test_behind_counts_what_the_agents_transitions_ask_for_not_the_head_start():
    """`behind` (the learner's metric and hgcr up's summary): t_n updates per agent transition not yet
    done; a pre-training head start still to run is a budget, not a debt."""

    agent = HGCRDDPG(1, 13, 4, SCALE, HGCRConfig(depth=1, width=8), seed=0)
    core = Algorithm1(agent, t_n=10, head_start=100)
    assert core.allowed_updates == 100 and core.behind == 0  # nothing sent yet: not behind
    core.n.agent_inserts = 3
    agent.updates = 40  # pre-training under way: the 30 the transitions ask for are still owed
    assert core.behind == 30
    agent.updates = 110  # past the head start: 10 of the 30 done
    assert core.behind == 20 and core.allowed_updates - agent.updates == 20
    agent.updates = 130
    assert core.behind == 0


def _flatten_states(n: int, seed: int = 0) -> np.ndarray:
    """Flattening states (8 endpoints, centre, f) of a cloth lying on the table."""
    rng = np.random.default_rng(seed)
    ends = rng.uniform([-0.62, -0.12, 0.0], [-0.38, 0.12, 0.03], (n, 9, 3)).reshape(n, 27)
    return np.concatenate([ends, rng.uniform(0.1, 0.9, (n, 1))], axis=1).astype(np.float32)


def test_a_grasp_frame_scale_converts_rows_and_single_actions_alike_and_needs_the_state():
    from common.tasks import task_spec

    scale = task_spec("flatten").action_scale("grasp")
    rng = np.random.default_rng(1)
    s, p_g = _flatten_states(40), rng.integers(0, 8, 40)
    delta = rng.uniform(-DELTA_MAX, DELTA_MAX, (40, 3))
    p_p = np.c_[rng.uniform([-0.65, -0.15], [-0.35, 0.15], (40, 2)), rng.uniform(0, 0.1, 40)]
    b = scale.to_unit(delta, p_p, s, p_g)
    assert b.shape == (40, 6) and np.abs(b).max() <= 1
    d2, p2 = scale.from_unit(b, s, p_g)
    assert np.allclose(p2, p_p, atol=1e-5) and np.allclose(d2, delta, atol=1e-6)
    for i in range(5):
        assert np.allclose(scale.to_unit(delta[i], p_p[i], s[i], int(p_g[i])), b[i], atol=1e-6)
    # the first axis points out of the cloth at the endpoint: a move along it is a pull outward
    along = scale.to_unit(np.zeros(3), np.r_[s[0, :2] + [0.1, 0.0], 0.0], s[0], 0)
    assert along[3] > 0 and abs(along[4] - scale.to_unit(np.zeros(3), np.r_[s[0, :2], 0.0], s[0], 0)[4]) < 1e-6
    # what comes back is inside the workspace, whatever the actor asks for
    lo, hi = scale.workspace
    _, far = scale.from_unit(np.ones((40, 6)), s, p_g)
    assert (far >= lo - 1e-6).all() and (far <= hi + 1e-6).all()
    with pytest.raises(ValueError, match="needs the state and p_g"):
        scale.to_unit(delta[0], p_p[0])
    with pytest.raises(ValueError, match="placement frame 'robot'"):
        task_spec("flatten").action_scale("robot")
    assert scale != task_spec("flatten").action_scale() and scale == task_spec("flatten").action_scale("grasp")
    # the folds' corners: the direction from their centroid, the same round trip
    fold = task_spec("axis-fold").action_scale("grasp")
    corners = np.array([[-0.62, -0.12, 0], [-0.38, -0.12, 0], [-0.38, 0.12, 0], [-0.62, 0.12, 0]], np.float32)
    s4 = np.r_[corners.ravel(), 1.0].astype(np.float32)
    b4 = fold.to_unit(np.zeros(3), np.array([-0.66, -0.16, 0.0]), s4, 0)  # corner 1 pulled outward
    assert b4[3] > 0 and abs(b4[4] - fold.to_unit(np.zeros(3), corners[0], s4, 0)[4]) < 1e-6
    assert np.allclose(fold.from_unit(b4, s4, 0)[1], [-0.66, -0.16, 0.0], atol=1e-5)


def test_a_grasp_frame_agent_acts_in_the_base_frame_through_weights_and_checkpoints(tmp_path):
    from common.algo.loop import demo_steps
    from common.algo.policy import Policy
    from common.bus.messages import Weights, decode, encode
    from common.tasks import task_spec

    spec = task_spec("flatten")
    config = HGCRConfig(depth=2, width=16, placement_frame="grasp")
    with pytest.raises(ValueError, match="placement_frame"):
        HGCRDDPG(1, 28, 8, spec.action_scale(), config)
    agent = HGCRDDPG(1, 28, 8, spec.action_scale("grasp"), config, seed=0)
    s = _flatten_states(12, seed=3)
    agent.fit_normalizer(s)
    demo = [[{"state": s[i], "p_g": i % 8, "delta": np.zeros(3, np.float32),
              "p_p": np.r_[s[i, 3 * (i % 8):3 * (i % 8) + 2] + 0.05, 0.0].astype(np.float32), "reward": 3.0,
              "next_state": s[i + 1], "done": False} for i in range(6)]]
    steps = demo_steps(agent, demo)  # D_demo holds the move in the grasp frame, not the base-frame point
    for (_, st), tr in zip(steps, demo[0]):
        assert np.allclose(agent.scale.from_unit(st.b, tr["state"], tr["p_g"])[1], tr["p_p"], atol=1e-5)
        assert not np.allclose(st.b, task_spec("flatten").action_scale().to_unit(tr["delta"], tr["p_p"]))
    msg = decode(encode(Weights(version=1, task="flatten", **agent.policy_weights())), Weights)
    assert msg.placement_frame == "grasp"
    torch.save({"agent": agent.state_dict(), "task": "flatten"}, tmp_path / "checkpoint.pt")
    lo, hi = spec.action_scale().p_p_low, spec.action_scale().p_p_high
    for policy in (Policy.from_weights(msg), Policy.from_checkpoint(tmp_path / "checkpoint.pt")):
        assert policy.scale == agent.scale
        for row in s:
            a, b = agent.act(row, explore=False), policy.act(row, explore=False)
            assert a["p_g"] == b["p_g"] and np.allclose(a["p_p"], b["p_p"], atol=1e-6)
            assert (b["p_p"] >= lo - 1e-6).all() and (b["p_p"] <= hi + 1e-6).all()
    base = HGCRDDPG(1, 28, 8, spec.action_scale(), HGCRConfig(depth=2, width=16))
    assert not Policy.from_weights(msg).fits(decode(encode(Weights(version=1, task="flatten",
                                                                   **base.policy_weights())), Weights))
    wire = encode(Weights(version=1, task="flatten", **agent.policy_weights()))
    assert wire.count(b"grasp") == 1
    with pytest.raises(ValueError, match="placement_frame"):  # a receiver names what is wrong
        decode(wire.replace(b"grasp", b"table"), Weights)
