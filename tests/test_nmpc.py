"""The NMPC demonstrations: spring-mass model, Ipopt problem, force-to-action mapping, closed loop."""

from __future__ import annotations

import json
import subprocess
from dataclasses import replace

import casadi as ca
import numpy as np
import pytest
from conftest import PYTHON, REPO, refused

from common.bus.messages import Transition
from common.nmpc.mapping import map_action, particle_candidates
from common.nmpc.model import CASADI, NUMPY, ModelParams, SpringMass, flat_grid
from common.nmpc.problem import NMPC, NMPCConfig, SolveError, naive_solve, square_pose, stage_cost, task_pairs
from common.tasks import workspace_box

CENTRE = np.array([-0.5, 0.0, 0.006])
WORKSPACE = workspace_box()


def flat_model(**kw) -> SpringMass:
    return SpringMass(flat_grid(6, 0.24) + CENTRE, ModelParams(table_z=CENTRE[2], **kw))


def test_flat_cloth_on_the_table_stays_at_rest_without_force():
    m = flat_model()
    x0 = m.rest.copy()
    xs, vs = m.simulate(x0, np.zeros_like(x0), np.zeros((500, 36, 3)))  # 6 s of model time
    assert np.abs(xs[-1] - x0).max() < 1e-8 and np.abs(vs[-1]).max() < 1e-6


@pytest.mark.parametrize("task", ["diagonal-fold", "axis-fold", "flatten"])
def test_each_tasks_model_is_stable_at_rest(task):
    """Spectral radius of the linearised step at rest ≤ 1 (the rigid translations sit at 1): an
    unstable mode would blow the prediction up over the horizon."""
    from common.nmpc.demo import DemoConfig

    def spectral_radius(model: SpringMass) -> float:
        X, V, U = (ca.SX.sym(name, 36, 3) for name in "xvu")
        nx, nv = model.step(CASADI, X, V, U)
        jac = ca.jacobian(ca.vertcat(ca.vec(nx), ca.vec(nv)), ca.vertcat(ca.vec(X), ca.vec(V)))
        at_rest = ca.Function("J", [X, V, U], [jac])(model.rest, np.zeros((36, 3)), np.zeros((36, 3)))
        return float(np.abs(np.linalg.eigvals(np.array(at_rest))).max())

    m = SpringMass(flat_grid(6, 0.24) + CENTRE, replace(DemoConfig.for_task(task).model, table_z=CENTRE[2]))
    assert spectral_radius(m) <= 1.0 + 1e-6  # 1 is a Jordan block: ~1e-8 of round-off
    # the diagonal fold's longer step with the default contact damping would not be
    if task == "diagonal-fold":
        assert spectral_radius(SpringMass(m.rest, replace(m.params, table_c=ModelParams().table_c))) > 1.1


def test_without_the_table_the_cloth_falls():
    m = SpringMass(flat_grid(6, 0.24) + CENTRE, ModelParams(table_z=-10.0))
    xs, _ = m.simulate(m.rest, np.zeros((36, 3)), np.zeros((50, 36, 3)))
    assert (xs[-1][:, 2] < CENTRE[2] - 0.01).all()


def test_a_pulled_particle_drags_its_neighbours_more_than_far_particles():
    m = flat_model()
    us = np.zeros((40, 36, 3))
    us[:, 0] = [-0.3, -0.3, 0.0]  # pull corner p1 outwards
    xs, _ = m.simulate(m.rest, np.zeros((36, 3)), us)
    moved = np.linalg.norm(xs[-1] - m.rest, axis=1)
    assert moved[0] > 0.05
    assert moved[1] > 1e-3 and moved[6] > 1e-3 and moved[7] > 1e-3  # its neighbours follow
    assert moved[35] < moved[7] < moved[0]  # less the farther away
    assert set(m.neighbours[0]) == {1, 6, 7}


def test_numpy_and_casadi_predictions_agree():
    m = flat_model()
    rng = np.random.default_rng(0)
    for _ in range(5):
        x = m.rest + rng.normal(0, 0.02, m.rest.shape)
        v, u = rng.normal(0, 0.2, x.shape), rng.uniform(-10, 10, x.shape)
        nx, nv = m.step(NUMPY, x, v, u)
        cx, cv = m.casadi_step(x, v, u)
        assert np.abs(nx - np.asarray(cx)).max() < 1e-9 and np.abs(nv - np.asarray(cv)).max() < 1e-9
    # and symbolically through MX, as the naive formulation uses it
    X = ca.MX.sym("x", 36, 3)
    f = ca.Function("f", [X], [m.step(CASADI, X, ca.MX(ca.DM(v)), ca.MX(ca.DM(u)))[0]])
    assert np.abs(np.asarray(f(x)) - m.step(NUMPY, x, v, u)[0]).max() < 1e-9


def test_the_task_pairs_are_the_papers():
    diag = {tuple(p) for p in task_pairs("diagonal-fold", 6, 0.24).index}
    assert (0, 35) in diag and (7, 28) in diag  # l^{1,36}, l^{8,29} of the paper (1-based)
    assert len(diag) == 15 and all(i != j for i, j in diag)
    axis = {tuple(p) for p in task_pairs("axis-fold", 6, 0.24).index}
    assert (0, 5) in axis and (7, 10) in axis and len(axis) == 18  # l^{1,6}, l^{8,11}
    flat = task_pairs("flatten", 6, 0.24)
    assert {tuple(p) for p in flat.index} == {(0, 35), (5, 30)}
    assert np.allclose(flat.l_ref, np.sqrt(2) * 0.24)


def test_the_shape_flattening_target_is_zero_only_on_a_flat_cloth():
    shape = task_pairs("flatten", 6, 0.24, flatten_target="shape")
    assert len(shape.index) == 36 * 35 // 2
    d = dict(zip(map(tuple, shape.index), shape.l_ref))
    assert d[(0, 35)] == pytest.approx(np.sqrt(2) * 0.24) and d[(0, 1)] == pytest.approx(0.048)
    flat = flat_grid(6, 0.24) + CENTRE
    assert stage_cost(flat, shape, 0.24) == pytest.approx(0.0, abs=1e-12)
    folded = flat.copy()
    folded[[2, 3], 1] = 2 * flat[8, 1] - flat[[2, 3], 1]  # the middle of the first edge folded inwards
    assert stage_cost(folded, shape, 0.24) > 1e-3
    # the paper's two diagonals cannot see that fold: both corner pairs keep their length
    assert stage_cost(folded, task_pairs("flatten", 6, 0.24), 0.24) == pytest.approx(0.0, abs=1e-12)
    with pytest.raises(ValueError, match="unknown flatten target"):
        task_pairs("flatten", 6, 0.24, flatten_target="round")
    assert len(task_pairs("flatten", 6, 0.24, flatten_target="square").index) == 0  # a cost of its own


def test_the_square_flattening_target_finds_the_pose_and_solves_faster_to_a_flat_shape():
    flat = flat_grid(6, 0.24)
    theta = 0.7
    rot = np.array([[np.cos(theta), -np.sin(theta)], [np.sin(theta), np.cos(theta)]])
    placed = flat.copy()
    placed[:, :2] = flat[:, :2] @ rot.T + CENTRE[:2]
    placed[:, 2] = CENTRE[2]
    assert square_pose(placed, flat) == pytest.approx([theta, *CENTRE], abs=1e-9)
    m = flat_model()
    assert NMPC(m, "flatten", WORKSPACE).target_cost(placed) == pytest.approx(0.0, abs=1e-12)  # any pose
    x0 = m.rest.copy()
    x0[[0, 5, 30, 35], :2] = 0.6 * x0[[0, 5, 30, 35], :2] + 0.4 * CENTRE[:2]  # corners pulled in
    shape = task_pairs("flatten", 6, 0.24, flatten_target="shape")
    assert NMPCConfig().flatten_target == "square"  # the default
    cfg = NMPCConfig(horizon=2)
    sol = NMPC(m, "flatten", WORKSPACE, cfg).solve(x0)
    slow = NMPC(m, "flatten", WORKSPACE, replace(cfg, flatten_target="shape")).solve(x0)
    assert sol.iterations < slow.iterations
    assert sol.success and np.abs(sol.u).max() <= cfg.u_max + 1e-6
    # it flattens by the pair distances' measure too, and the pose variables stay out of U* and X*
    assert sol.u.shape == (cfg.horizon, 36, 3) and sol.x.shape == (cfg.horizon + 1, 36, 3)
    assert stage_cost(sol.x[-1], shape, 0.24) < 0.5 * stage_cost(x0, shape, 0.24)
    naive = naive_solve(m, "flatten", WORKSPACE, x0, cfg)
    assert naive.status in ("Solve_Succeeded", "Solved_To_Acceptable_Level")
    assert abs(naive.cost - sol.cost) < 0.02 * sol.cost


def test_mapping_follows_the_papers_rule_on_a_hand_built_force():
    x_t = flat_grid(6, 0.24) + CENTRE
    neighbours = flat_model().neighbours
    endpoints = x_t[[0, 5, 35, 30]]
    u = np.zeros((36, 3))
    u[7] = [3.0, 0.0, 4.0]   # |u| = 5 at particle 7, next to corner p1 (particle 0)
    u[0] = [0.0, 2.0, 0.0]
    u[15] = [0.0, 0.0, 9.0]  # the largest, but too far from every endpoint to be grasped with |δ| ≤ 0.06
    x_next = x_t + 0.01 * np.arange(36)[:, None]
    m = map_action(x_t, u, x_next, endpoints, neighbours, delta_max=0.06)
    assert m.i_max == 7 and m.p_g == 0
    assert np.allclose(m.delta, x_t[7] - x_t[0]) and np.allclose(m.p_p, x_next[7])
    assert 15 not in m.candidates
    # the paper's rule without the δ bound takes particle 15, nearest endpoint p1
    m = map_action(x_t, u, x_next, endpoints, neighbours)
    assert m.i_max == 15 and np.allclose(m.p_p, x_next[15])
    assert m.p_g == int(np.argmin(np.linalg.norm(endpoints - x_t[15], axis=1)))


def test_mapping_breaks_a_mirror_tie_towards_the_first_endpoint():
    x_t = flat_grid(6, 0.24) + CENTRE
    neighbours = flat_model().neighbours
    endpoints = x_t[[0, 5, 35, 30]]
    x_next = x_t + 0.01
    for noise in (+1e-3, -1e-3):  # p3's force a hair above or below p1's, as rounding leaves them
        u = np.zeros((36, 3))
        u[0] = [3.0, 3.0, 0.0]
        u[35] = [-3.0 - noise, -3.0, 0.0]
        m = map_action(x_t, u, x_next, endpoints, neighbours, delta_max=0.06)
        assert m.i_max == 0 and m.p_g == 0
    u[35] = [-3.5, -3.5, 0.0]  # a real difference (17 %) is no tie
    assert map_action(x_t, u, x_next, endpoints, neighbours, delta_max=0.06).i_max == 35
    assert map_action(x_t, u, x_next, endpoints, neighbours, delta_max=0.06, tie_tol=0.2).i_max == 0


def test_mapping_with_a_fixed_endpoint_lets_the_forces_choose_only_among_its_particles():
    x_t = flat_grid(6, 0.24) + CENTRE
    neighbours = flat_model().neighbours
    endpoints = x_t[[0, 5, 35, 30]]
    u = np.zeros((36, 3))
    u[7] = [3.0, 0.0, 4.0]   # the largest force, next to p1
    u[34] = [0.0, 2.0, 0.0]  # next to p3 (particle 35)
    u[29] = [0.0, 1.0, 0.0]  # next to p3 too, smaller
    x_next = x_t + 0.01 * np.arange(36)[:, None]
    assert map_action(x_t, u, x_next, endpoints, neighbours, delta_max=0.06).p_g == 0
    m = map_action(x_t, u, x_next, endpoints, neighbours, delta_max=0.06, endpoint=2)
    assert m.p_g == 2 and m.i_max == 34 and 7 not in m.candidates
    assert np.allclose(m.delta, x_t[34] - x_t[35]) and np.allclose(m.p_p, x_next[34])
    with pytest.raises(ValueError, match="endpoint 4 is not one of the state's 4"):
        map_action(x_t, u, x_next, endpoints, neighbours, endpoint=4)


def test_the_support_deficit_is_how_far_each_octagon_point_lies_inside_the_flat_squares_reach():
    from common.tasks.workspace import FLAT_SUPPORT, OCTAGON_DIRECTIONS, support_deficit

    centre = np.array([-0.5, 0.1, 0.0])
    ends = centre[:2] + FLAT_SUPPORT[:, None] * OCTAGON_DIRECTIONS  # each point as far out as a flat square's
    state = np.concatenate([np.c_[ends, np.zeros(8)].ravel(), centre, [1.0]])
    assert np.allclose(support_deficit(state), 0.0, atol=1e-12)
    assert FLAT_SUPPORT[0] == pytest.approx(0.12) and FLAT_SUPPORT[1] == pytest.approx(0.12 * np.sqrt(2))
    state[3 * 5: 3 * 5 + 2] -= 0.05 * OCTAGON_DIRECTIONS[5]  # p6 pulled 5 cm towards the centre
    state[0] += 0.02  # p1 2 cm beyond the square's reach
    deficit = support_deficit(state)
    assert int(np.argmax(deficit)) == 5 and deficit[5] == pytest.approx(0.05) and deficit[0] == pytest.approx(-0.02)
    assert support_deficit(np.stack([state, state])).shape == (2, 8)


def test_the_deficit_grasp_takes_the_endpoint_the_state_picks_and_only_for_flattening():
    from common.nmpc.demo import DemoConfig, Demonstrator
    from common.sim.env import ClothEnv
    from common.tasks.workspace import support_deficit

    env = ClothEnv("flatten")
    try:
        state, _ = env.reset(seed=3)
        demo = Demonstrator(env, replace(DemoConfig.for_task("flatten"), grasp="deficit"))
        action = demo(env, state, 0)
        assert action["p_g"] == int(np.argmax(support_deficit(state)))
        assert np.abs(action["delta"]).max() <= 0.06 + 1e-6
        lo, hi = env.workspace
        assert (action["p_p"] >= lo - 1e-6).all() and (action["p_p"] <= hi + 1e-6).all()
        with pytest.raises(ValueError, match="grasp must be 'force' or 'deficit', not 'nearest'"):
            Demonstrator(env, replace(DemoConfig.for_task("flatten"), grasp="nearest"))
    finally:
        env.close()
    fold = ClothEnv("axis-fold")
    try:
        with pytest.raises(ValueError, match="rule on the flattening octagon; axis-fold has corners"):
            Demonstrator(fold, replace(DemoConfig.for_task("axis-fold"), grasp="deficit"))
    finally:
        fold.close()


def test_on_a_cloth_with_layers_the_nmpc_grasps_only_what_the_gripper_would_take():
    """On MuJoCo's cloth (layers that collide) part of the crumpled cloth lies under other layers; the
    NMPC chooses among the particles on top, so that the node the gripper closes on at g_t is the
    particle whose forces chose the action. On PyBullet's cloth every particle is graspable."""
    pytest.importorskip("mujoco")
    from common.nmpc.demo import DemoConfig, Demonstrator
    from common.sim import cloth
    from common.sim.engine import SimConfig
    from common.sim.env import ClothEnv
    from common.tasks.workspace import outward, support_deficit

    env = ClothEnv("flatten", sim=SimConfig.for_task("flatten", "mujoco"), disturbances=3)
    try:
        demo = Demonstrator(env, replace(DemoConfig.for_task("flatten"), grasp="deficit", stop=False))
        for seed in (0, 1):
            state, _ = env.reset(seed=seed)
            demo.reset()
            graspable = demo.graspable()
            assert 0 < graspable.sum() < graspable.size  # layers: some particles lie under others
            action = demo(env, state, 0)
            chosen = demo.last.mapped.i_max
            assert graspable[chosen]
            g_t = env.endpoints(state)[action["p_g"]] + action["delta"]
            assert env.world.pick_node(g_t, env.world.nodes()) == demo.index[chosen]
        # δ = 0: the gripper closes on the outline point the state picks, and the particle the forces
        # move is the one it takes there (the model particle nearest that node on the flat cloth)
        zero = Demonstrator(env, replace(DemoConfig.for_task("flatten"), grasp="deficit", stop=False,
                                         delta_rule="zero"))
        state, _ = env.reset(seed=0)
        action = zero(env, state, 0)
        assert action["p_g"] == int(np.argmax(support_deficit(state))) and not action["delta"].any()
        node = env.world.pick_node(env.endpoints(state)[action["p_g"]], env.world.nodes())
        flat_mesh = cloth.grid_vertices(env.world.config.n, env.world.config.side)[:, :2]
        flat_model = flat_grid(zero.config.model.n, env.world.config.side)[:, :2]
        assert zero.last.mapped.i_max == int(np.argmin(np.linalg.norm(flat_model - flat_mesh[node], axis=1)))
        # δ = 0 with the forces' endpoint: of the particles a gripper closing on each outline point would
        # take, the one with the largest optimal force is moved, from its own outline point
        forced = Demonstrator(env, replace(DemoConfig.for_task("flatten"), stop=False, delta_rule="zero"))
        state, _ = env.reset(seed=1)
        action = forced(env, state, 0)
        ends = env.endpoints(state)
        taken = forced.taken_particles(ends, forced.particles())
        force = np.linalg.norm(forced.last.solution.u[0][taken], axis=1)
        assert not action["delta"].any() and force[action["p_g"]] >= 0.99 * force.max()
        assert forced.last.mapped.i_max == taken[action["p_g"]]
        # between the two: the forces choose among the three points of largest deficit
        three = Demonstrator(env, replace(DemoConfig.for_task("flatten"), grasp="deficit", stop=False,
                                          delta_rule="zero", deficit_choices=3))
        state, _ = env.reset(seed=1)
        action = three(env, state, 0)
        top3 = np.argsort(-support_deficit(state))[:3]
        assert action["p_g"] in top3 and not action["delta"].any()
        taken = three.taken_particles(env.endpoints(state), three.particles())
        force = np.linalg.norm(three.last.solution.u[0][taken], axis=1)
        assert force[action["p_g"]] >= 0.99 * force[top3].max() and three.last.mapped.i_max == taken[action["p_g"]]
        assert int(np.argmax(force)) not in top3  # (on this start the restriction changes the choice)
        with pytest.raises(ValueError, match="deficit_choices > 1"):
            Demonstrator(env, replace(DemoConfig.for_task("flatten"), deficit_choices=3))
        # the forces' reach along the grasped point's own outward direction, the overshoot beyond it
        pull = Demonstrator(env, replace(DemoConfig.for_task("flatten"), grasp="deficit", stop=False,
                                         delta_rule="zero", placement="outward", overshoot=0.16))
        state, _ = env.reset(seed=1)
        action = pull(env, state, 0)
        move = action["p_p"][:2] - env.endpoints(state)[action["p_g"]][:2]
        n = outward(state, action["p_g"], 8)
        assert abs(move[0] * n[1] - move[1] * n[0]) < 1e-5 and move @ n >= 0.16 - 1e-5
        with pytest.raises(ValueError, match="placement must be"):
            Demonstrator(env, replace(DemoConfig.for_task("flatten"), placement="inward"))
        with pytest.raises(ValueError, match="delta_rule must be"):
            Demonstrator(env, replace(DemoConfig.for_task("flatten"), delta_rule="nearest"))
    finally:
        env.close()
    flat = ClothEnv("flatten")
    try:
        flat.reset(seed=3)
        assert Demonstrator(flat, DemoConfig.for_task("flatten")).graspable().all()
    finally:
        flat.close()


def test_candidates_are_the_ten_nearest_and_their_neighbours():
    x_t = flat_grid(6, 0.24)
    neighbours = flat_model().neighbours
    cand = set(particle_candidates(x_t, x_t[[0]], neighbours).tolist())
    nearest = set(np.argsort(np.linalg.norm(x_t - x_t[0], axis=1), kind="stable")[:10].tolist())
    assert nearest <= cand and cand == nearest | {j for i in nearest for j in neighbours[i]}
    assert 35 not in cand


@pytest.mark.parametrize("task", ["diagonal-fold", "axis-fold", "flatten"])
def test_nmpc_solves_within_bounds_and_lowers_the_cost(task):
    m = flat_model()
    ctl = NMPC(m, task, WORKSPACE)
    x0 = m.rest.copy()
    if task == "flatten":  # a crumpled start: corners pulled in
        x0[[0, 5, 30, 35], :2] = 0.6 * x0[[0, 5, 30, 35], :2] + 0.4 * CENTRE[:2]
    sol = ctl.solve(x0)
    assert sol.success and sol.iterations < ctl.config.max_iter
    assert np.abs(sol.u).max() <= ctl.config.u_max + 1e-6
    lo, hi = WORKSPACE
    assert (sol.x[1:, :, :2] >= lo[:2] - 1e-6).all() and (sol.x[1:, :, :2] <= hi[:2] + 1e-6).all()
    assert ctl.target_cost(sol.x[-1]) < 0.5 * ctl.target_cost(x0)
    # the predicted states are the model's own rollout of the forces
    xs, _ = m.simulate(x0, np.zeros_like(x0), sol.u)
    assert np.abs(xs - sol.x).max() < 1e-5
    warm = NMPC(m, task, WORKSPACE, NMPCConfig(warm_start=True))
    warm.solve(x0)
    again = warm.solve(x0)  # warm start: the first solution shifted by one step
    assert again.success


def test_naive_formulation_reaches_the_same_optimum():
    m = flat_model()
    cfg = NMPCConfig(horizon=2)
    ctl = NMPC(m, "diagonal-fold", WORKSPACE, cfg)
    prod = ctl.solve(m.rest)
    naive = naive_solve(m, "diagonal-fold", WORKSPACE, m.rest, cfg)
    assert naive.status in ("Solve_Succeeded", "Solved_To_Acceptable_Level")
    assert abs(naive.cost - prod.cost) < 0.02 * prod.cost


def test_ipopt_failures_raise_with_the_status():
    m = flat_model()
    ctl = NMPC(m, "diagonal-fold", WORKSPACE, NMPCConfig(max_iter=2))
    with pytest.raises(SolveError) as err:
        ctl.solve(m.rest)
    assert err.value.status == "Maximum_Iterations_Exceeded" and "Maximum_Iterations_Exceeded" in str(err.value)
    bad = m.rest.copy()
    bad[3, 0] = np.nan
    with pytest.raises(SolveError, match="invalid start state"):
        NMPC(m, "diagonal-fold", WORKSPACE).solve(bad)


@pytest.mark.slow
def test_closed_loop_folds_the_diagonal_and_discards_failed_episodes():
    from common.nmpc.demo import DemoConfig, Demonstrator, run_demo_episode
    from common.sim.env import ClothEnv

    env = ClothEnv("diagonal-fold", max_actions=15)
    try:
        demo = Demonstrator(env, DemoConfig.for_task("diagonal-fold"))
        result = run_demo_episode(env, demo, "t-0", seed=0)
        assert not result.failure and result.kept and result.final_reward >= 90
        assert result.transitions[0].p_g == 0  # p1 onto p3: the still half is held
        # the fold is one action, and it completes the task (e_t ≤ 0.1): the episode ends there
        assert len(result.transitions) == 1 and result.transitions[0].done and result.transitions[0].e_t <= 0.1
    finally:
        env.close()
    env = ClothEnv("diagonal-fold", max_actions=15, end_on_success=False)
    try:
        demo = Demonstrator(env, DemoConfig.for_task("diagonal-fold"))
        result = run_demo_episode(env, demo, "t-0", seed=0)
        # without the end on completion the NMPC has nothing worth a grasp after the fold and holds:
        # the last action puts the grasped point back where it lies
        assert len(result.transitions) == 2
        hold = result.transitions[-1]
        grasp = hold.state[3 * hold.p_g: 3 * hold.p_g + 3] + hold.delta
        assert np.linalg.norm(grasp[:2] - hold.p_p[:2]) < 0.01
        assert result.transitions[-1].done and not any(t.done for t in result.transitions[:-1])
        for t in result.transitions:
            assert Transition.of(t).record() == t  # every step passes the wire's checks and comes back whole
        assert [t.step for t in result.transitions] == list(range(len(result.transitions)))
        assert result.summary.steps == len(result.transitions) and result.summary.policy_version == -1
        failing = Demonstrator(env, replace(DemoConfig(), nmpc=replace(NMPCConfig(), max_iter=2)))
        failed = run_demo_episode(env, failing, "t-1", seed=1)
        assert failed.failure == "ipopt: Maximum_Iterations_Exceeded" and failed.summary is None
    finally:
        env.close()
    # without the stopping rule the episode runs as a test episode does: until the env ends it (t_m = 3
    # here), whatever max_steps says, with the decisive reward on its last action only
    env = ClothEnv("diagonal-fold", max_actions=3, end_on_success=False)
    try:
        demo = Demonstrator(env, replace(DemoConfig.for_task("diagonal-fold"), stop=False, max_steps=1))
        result = run_demo_episode(env, demo, "t-2", seed=0)
        assert not result.failure and [t.done for t in result.transitions] == [False, False, True]
        assert result.final_reward == pytest.approx(100.0 - 200.0 * result.transitions[-1].e_t, abs=1e-3)
    finally:
        env.close()


def test_the_teacher_takes_over_where_the_policy_left_the_cloth_and_sends_only_its_own_steps():
    """A teacher round: the policy's first action leaves the cloth unfolded (it puts p1 back where it
    lies), the NMPC folds from there; the episode's transitions are the NMPC's, numbered from the
    handover, kept by r_ts. An episode the policy completes before the handover teaches nothing."""
    from common.nmpc.demo import DemoConfig, Teacher, run_takeover_episode
    from common.sim.env import ClothEnv
    from common.sim.oracle import oracle_action

    env = ClothEnv("diagonal-fold")
    try:
        teacher = Teacher(env, DemoConfig.for_task("diagonal-fold"))

        def put_back(state: np.ndarray, t: int) -> dict:
            return {"p_g": 0, "delta": np.zeros(3, np.float32), "p_p": state[:3].astype(np.float32)}

        result = run_takeover_episode(env, teacher, put_back, "t-0", handover=1, seed=0)
        assert not result.failure and result.kept and result.final_reward >= 90
        assert [t.step for t in result.transitions] == [1] and result.transitions[0].done
        assert result.transitions[0].p_g == 0 and result.summary.steps == 1 and result.summary.policy_version == -1
        for t in result.transitions:
            assert Transition.of(t).record() == t  # every step passes the wire's checks and comes back whole
        done = run_takeover_episode(env, teacher, lambda state, t: oracle_action(env, t), "t-1", handover=1, seed=0)
        assert done.failure == "done before the handover" and not done.transitions and not done.kept
        with pytest.raises(ValueError, match="handover 0"):
            run_takeover_episode(env, teacher, put_back, "t-2", handover=0, seed=0)
    finally:
        env.close()


@pytest.mark.slow
def test_collect_writes_the_kept_episodes_and_reports_the_dataset_table(tmp_path):
    from common.bus.messages import Episode, decode
    from common.mcaplog.dataset import read_transitions
    from common.mcaplog.reader import LogReader

    out = tmp_path / "nmpc.mcap"
    proc = subprocess.run([PYTHON, "-m", "services.cli", "nmpc", "collect", "--task", "diagonal-fold",
                           "--episodes", "2", "--out", str(out), "--json"], cwd=REPO, capture_output=True,
                          text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr
    result = json.loads(proc.stdout.strip().splitlines()[-1])
    for key in ("mean_reward", "std_reward", "mean_steps", "keep_rate", "solve_s_median", "solve_s_p90"):
        assert key in result
    assert result["episodes"] == 2 and result["kept"] >= 1 and result["mean_reward"] >= result["r_ts"]
    transitions = [t for _, t in read_transitions(out)]
    episodes = [decode(m.payload, Episode) for m in LogReader(out, "hgcr/*/episodes/**")]
    assert len(episodes) == result["written"] and len(transitions) == round(result["mean_steps"] * len(episodes))
    assert all(t.policy_version == -1 for t in transitions)
    assert all(e.seed == int(e.episode.rsplit("-", 1)[1]) for e in episodes)  # episode i starts from seed 0 + i
    # the dataset says how it was made: the task's demonstration settings, in full
    reader = LogReader(out)
    for _ in reader:  # metadata records are collected as the file is read
        pass
    meta = reader.metadata["dataset"]
    config = json.loads(meta["demo_config"])
    assert meta["task"] == "diagonal-fold" and config["held"] == "still-half" and config["model"]["dt"] == 0.015


def test_a_stopped_collection_resumes_where_it_stopped(tmp_path):
    """Killed after its first episode, `hgcr nmpc collect` run again with the same settings does only
    the rest, and the dataset holds the first episode exactly as it was saved; other settings on the
    same folder are refused, naming the difference."""
    import signal
    import time

    from common.mcaplog.dataset import read_transitions

    out = tmp_path / "nmpc.mcap"
    parts = tmp_path / "nmpc.mcap.parts"
    cmd = [PYTHON, "-m", "services.cli", "nmpc", "collect", "--task", "diagonal-fold", "--out", str(out), "--json"]
    proc = subprocess.Popen(cmd + ["--episodes", "3"], cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.time() + 300
        while not (parts / "ep-000000.json").exists() and proc.poll() is None and time.time() < deadline:
            time.sleep(0.1)
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    assert (parts / "ep-000000.json").exists() and not out.exists()
    first = [t.state for _, t in read_transitions(parts / "ep-000000.mcap")]
    from services.commands.collect import CollectSettings, collect

    with pytest.raises(ValueError, match="other settings.*horizon"):  # refused before any episode runs
        collect(CollectSettings(task="diagonal-fold", episodes=2, out=out, horizon=2))
    stamp = json.loads((parts / "collect.json").read_text())
    del stamp["demo_config"]["grasp"]  # a folder a version before `DemoConfig.grasp` stopped
    (parts / "collect.json").write_text(json.dumps(stamp))
    again = subprocess.run(cmd + ["--episodes", "2"], cwd=REPO, capture_output=True, text=True, timeout=600)
    assert again.returncode == 0, again.stderr
    result = json.loads(again.stdout.strip().splitlines()[-1])
    assert result["resumed_episodes"] == 1 and result["episodes"] == 2 and not parts.exists()
    written = {}
    for _, t in read_transitions(out):
        written.setdefault(t.episode, []).append(t.state)
    if "nmpc-0-0" in written:  # kept: exactly what the killed run saved
        assert all(np.array_equal(a, b) for a, b in zip(written["nmpc-0-0"], first, strict=True))
    assert len(written) == result["written"]
    # the finished dataset is not collected over again by accident
    assert "already exists" in refused(*cmd[3:], "--episodes", "2") and not parts.exists()


@pytest.mark.slow
def test_collect_and_train_can_take_the_state_from_the_camera_pipeline(tmp_path):
    """A policy for the real cell should learn from the states its camera pipeline gives: with
    `--state-source camera` the dataset holds the perceived s_t, and training acts on perceived states."""
    from common.mcaplog.dataset import read_transitions
    from common.sim.env import ClothEnv

    out = tmp_path / "nmpc-camera.mcap"
    proc = subprocess.run([PYTHON, "-m", "services.cli", "nmpc", "collect", "--task", "diagonal-fold", "--episodes", "2",
                           "--state-source", "camera", "--out", str(out), "--json"], cwd=REPO, capture_output=True,
                          text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr
    result = json.loads(proc.stdout.strip().splitlines()[-1])
    assert result["state_source"] == "camera" and result["written"] >= 1
    first = next(t for _, t in read_transitions(out) if t.step == 0)
    env = ClothEnv("diagonal-fold", state_source="camera")
    try:
        perceived, info = env.reset(seed=int(first.episode.rsplit("-", 1)[1]))
    finally:
        env.close()
    np.testing.assert_array_equal(first.state, perceived)  # the camera's state, not the mesh's
    assert np.abs(info["state_mesh"] - perceived).max() > 1e-4
    run = tmp_path / "train"
    proc = subprocess.run([PYTHON, "-m", "services.cli", "train", "--task", "diagonal-fold", "--demos", str(out),
                           "--demo-episodes", "1", "--epochs", "0", "--pretrain-rounds", "1", "--test-episodes", "1",
                           "--state-source", "camera", "--heldout-episodes", "0", "--out", str(run), "--json"], cwd=REPO, capture_output=True,
                          text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr
    trained = json.loads((run / "result.json").read_text())
    assert trained["state_source"] == "camera" and all(np.isfinite(trained["test_rewards"]))


def test_collect_names_a_placement_it_cannot_use():
    from conftest import refused

    assert "--placement: Input should be 'forces' or 'outward' (got 'inward')" in refused(
        "nmpc", "collect", "--task", "flatten", "--placement", "inward")
    folded = refused("nmpc", "collect", "--task", "diagonal-fold", "--episodes", "1", "--placement", "outward")
    assert "placement 'outward' pulls a flattening octagon point outward" in folded
