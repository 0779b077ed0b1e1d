"""The cloth world with real PyBullet: robot geometry, physics, camera, Gymnasium API, determinism."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pybullet as p
import pytest
from gymnasium.utils.env_checker import check_env

import common.sim
from common.sim import geometry, ur5e
from common.sim.camera import SimCamera
from common.sim.engine import ClothEngine, DrivenCloth, SimConfig, engine_record
from common.sim.env import ClothEnv
from common.sim.oracle import oracle_action
from common.sim.world import ClothWorld


def test_urdf_matches_the_dh_table(tmp_path):
    client = p.connect(p.DIRECT)
    try:
        body = p.loadURDF(str(ur5e.write_urdf(tmp_path)), useFixedBase=True, physicsClientId=client)
        flange = [j for j in range(p.getNumJoints(body, physicsClientId=client))
                  if p.getJointInfo(body, j, physicsClientId=client)[12] == b"flange"][0]
        rng = np.random.default_rng(0)
        for q in [ur5e.HOME_Q, *rng.uniform(-math.pi, math.pi, (5, 6))]:
            for j, qj in enumerate(q):
                p.resetJointState(body, j, qj, physicsClientId=client)
            got = p.getLinkState(body, flange, computeForwardKinematics=True, physicsClientId=client)[4]
            assert np.allclose(got, ur5e.dh_forward(q)[:3, 3], atol=1e-6)
    finally:
        p.disconnect(client)


@pytest.fixture(scope="module")
def world():
    w = ClothWorld(SimConfig())
    yield w
    w.close()


def test_cloth_at_rest_stays_finite_and_on_the_table_for_10_s(world):
    world.reset()
    start = world.nodes()
    world.settle(10.0)
    end = world.nodes()
    assert np.isfinite(end).all()
    assert end[:, 2].min() > -0.002 and end[:, 2].max() < 0.02
    assert np.abs(end[:, :2] - start[:, :2]).max() < 0.005


def test_grasped_node_reaches_the_lift_height_within_5_mm(world):
    world.reset()
    node = world.corners[0]
    corner = world.nodes()[node]
    world.approach(corner)
    world.grasp(node)
    target = corner + (0, 0, 0.08)
    world.move_line(target)
    world._step(48)
    assert np.linalg.norm(world.nodes()[node] - target) < 0.005
    world.release()


def test_the_mujoco_cloth_has_layers_the_grasp_takes_the_top_one_and_runs_repeat():
    """common/sim/flex.py (SimConfig.engine "mujoco"): the cloth is placed as ClothWorld places it (project node order,
    offset and yaw); after a diagonal fold corner p1 lies on the other half, above it by at least the
    contact thickness, and a grasp there takes p1, the top layer; the same action twice gives the same
    cloth."""
    pytest.importorskip("mujoco")
    from common.sim import cloth
    from common.sim.engine import make_world

    world = make_world(SimConfig.for_task("flatten", engine="mujoco"))  # flattening's arc: a clean fold
    assert isinstance(world, ClothEngine) and isinstance(world, DrivenCloth)
    folds = []
    for _ in range(2):
        world.reset(offset_xy=(0.01, -0.02), yaw=0.3)
        c, s = np.cos(0.3), np.sin(0.3)
        flat = cloth.grid_vertices(world.config.n, world.config.side)[:, :2] @ np.array([[c, s], [-s, c]])
        assert np.allclose(world.nodes()[:, :2], flat + np.asarray(world.config.centre) + (0.01, -0.02), atol=1e-6)
        p1, _, p3, _ = world.corners
        before = world.nodes()
        assert world.grasp_place(before[p1], before[p3] * (1, 1, 0)).node == p1
        folds.append(world.nodes())
    after, n = folds[0], world.config.n
    assert np.linalg.norm(after[p1, :2] - before[p3, :2]) < 0.05  # p1 lies over the p3 half
    grid = np.stack(np.divmod(np.arange(n * n), n), axis=1)  # (row, column) of every node
    apart = np.abs(grid - grid[p1]).max(axis=1) >= 2  # not p1 or its mesh neighbours
    under = np.flatnonzero(apart & (np.linalg.norm(after[:, :2] - after[p1, :2], axis=1) < world.config.grasp_radius))
    assert under.size and (after[p1, 2] - after[under, 2] > 1.5 * world.flex.radius).all()  # another layer, below
    assert world.pick_node(after[p1], after) == p1  # the top one is taken
    assert np.array_equal(folds[0], folds[1])


def test_an_unknown_engine_is_refused_by_name():
    with pytest.raises(ValueError, match="unknown engine 'bullet'; expected one of"):
        SimConfig(engine="bullet")
    with pytest.raises(ValueError, match="'bullet' is not one of pybullet, mujoco"):
        engine_record("bullet")


def test_pybullets_world_is_a_cloth_engine_and_no_sim_module_imports_another_in_a_circle(world):
    """Engines meet in common/sim/engine.py: each engine module imports it, it imports none of them
    (they load by name), so adding an engine touches no other engine's module."""
    import ast
    from pathlib import Path

    assert isinstance(world, ClothEngine) and isinstance(world, DrivenCloth)
    sim = Path(common.sim.__file__).parent
    graph = {}
    for path in sim.glob("*.py"):
        deps = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and node.module:
                names = [node.module] + [f"{node.module}.{a.name}" for a in node.names]
                deps |= {n.split(".")[2] for n in names if n.startswith("common.sim.") and n.count(".") == 2}
            elif isinstance(node, ast.Import):
                deps |= {a.name.split(".")[2] for a in node.names if a.name.startswith("common.sim.")}
        graph[path.stem] = deps - {path.stem}
    assert "world" not in graph["engine"] and "flex" not in graph["engine"] and "world" not in graph["flex"]

    def cycle_from(node, stack):
        for dep in graph.get(node, ()):
            if dep in stack:
                return stack[stack.index(dep):] + [dep]
            found = cycle_from(dep, stack + [dep])
            if found:
                return found
        return None

    cycles = [c for m in graph if (c := cycle_from(m, [m]))]
    assert not cycles, f"import circles in common/sim: {cycles}"


def test_a_pinch_holds_every_node_within_its_radius_and_lets_all_go():
    """pinch_radius 0.035 on the flat cloth (edge 0.03): the grasped node and its 4 mesh neighbours,
    not the diagonal ones (0.042 away), rise together and are all released."""
    w = ClothWorld(SimConfig(pinch_radius=0.035))
    try:
        w.reset()
        n = w.config.n
        node = (n // 2) * n + n // 2
        start = w.nodes()
        w.approach(start[node])
        w.grasp(node)
        assert w.held == 5
        w.move_line(start[node] + (0, 0, 0.06))
        w._step(48)
        rise = w.nodes()[:, 2] - start[:, 2]
        neighbours = [node, node - 1, node + 1, node - n, node + n]
        assert (rise[neighbours] > 0.05).all()
        assert rise[node - n - 1] < rise[node - n] - 0.003  # a diagonal neighbour hangs lower
        w.release()
        assert w.held == 0
    finally:
        w.close()


@pytest.fixture(scope="module")
def folded(world):
    """A diagonal fold: corner 1 onto corner 3. Returns (before, right after, 1 s after)."""
    world.reset()
    before = world.nodes()
    p1, _, p3, _ = world.corners
    world.grasp_place(before[p1], before[p3] * (1, 1, 0))
    after = world.nodes()
    world.settle(1.0)
    return before, after, world.nodes()


def test_folding_a_corner_over_barely_drags_the_far_corners(world, folded):
    before, after, _ = folded
    _, p2, p3, p4 = world.corners
    for far in (p2, p4):
        assert np.linalg.norm(after[far, :2] - before[far, :2]) < 0.02
    assert np.linalg.norm(after[world.corners[0]] - before[p3]) < 0.03


def test_the_fold_still_holds_1_s_after_release(world, folded):
    _, after, later = folded
    assert np.abs(later - after).max() < 0.01
    faces, side = world.faces, world.config.side
    assert abs(geometry.area_ratio(later, faces, side) - geometry.area_ratio(after, faces, side)) < 0.02


def test_camera_red_area_matches_the_mesh_projected_area(world):
    world.reset(offset_xy=(0.02, -0.01), yaw=0.3)
    cam = SimCamera.overhead(world.config)
    nodes = world.nodes()
    rgb, depth = cam.render(nodes, world.faces)
    red = (rgb[..., 0] > 120) & (rgb[..., 1] < 90) & (rgb[..., 2] < 90)
    height = cam.T_base_cam[2, 3] - nodes[:, 2].mean()
    image_area = red.sum() * height**2 / (cam.K[0, 0] * cam.K[1, 1])
    mesh_area = geometry.projected_area(nodes, world.faces)
    assert abs(image_area / mesh_area - 1) < 0.05
    assert depth.dtype == np.uint16 and 850 < np.median(depth[red]) < 905  # mm to the cloth


def test_projected_area_counts_overlapping_layers_once():
    faces = np.array([[0, 1, 2], [0, 2, 3], [4, 5, 6], [4, 6, 7]])
    sq = np.array([[0, 0, 0], [0.1, 0, 0], [0.1, 0.1, 0], [0, 0.1, 0.0]])
    nodes = np.concatenate([sq, sq + (0, 0, 0.01)])  # two identical layers
    assert abs(geometry.projected_area(nodes, faces) - 0.01) < 0.0005


@pytest.mark.parametrize("env_id", sorted(common.sim.ENV_IDS.values()))
def test_gymnasium_env_checker_passes(env_id):
    env = gym.make(env_id, disturbances=1) if "Flatten" in env_id else gym.make(env_id)  # (one: the checks, not the cloth)
    try:
        check_env(env.unwrapped, skip_render_check=True)
    finally:
        env.close()


def test_same_seed_same_cloth_and_same_outcome():
    outcomes = []
    for _ in range(2):
        env = ClothEnv("diagonal-fold")
        s0, _ = env.reset(seed=123)
        s1, r, done, _, info = env.step(oracle_action(env, 0))
        # the fold advances the task (CPL's D_grasp rule) and completes it: the episode ends with its reward
        assert info["advanced"] and done and r == pytest.approx(100 - 200 * info["e_t"]) and info["e_t"] <= 0.1
        outcomes.append((s0, s1, r, env.world.nodes()))
        env.close()
    (a0, a1, ra, na), (b0, b1, rb, nb) = outcomes
    assert np.array_equal(a0, b0) and np.array_equal(a1, b1) and ra == rb and np.array_equal(na, nb)
    env = ClothEnv("diagonal-fold")
    c0, _ = env.reset(seed=124)
    assert not np.array_equal(a0, c0)  # the seed moves the initial pose
    env.close()


@pytest.fixture(scope="module")
def env():
    e = ClothEnv("diagonal-fold")
    e.reset(seed=0)
    yield e
    e.close()


@pytest.mark.parametrize("action, field", [
    ({"p_g": 0, "delta": [0, 0, float("nan")], "p_p": [-0.5, 0, 0]}, "delta"),
    ({"p_g": 0, "delta": [0, 0, 0], "p_p": [-0.5, float("inf"), 0]}, "p_p"),
    ({"p_g": 0, "delta": [0, 0, 0], "p_p": [0.4, 0, 0]}, "p_p"),
    ({"p_g": 0, "delta": [0.2, 0, 0], "p_p": [-0.5, 0, 0]}, "delta"),
    ({"p_g": 4, "delta": [0, 0, 0], "p_p": [-0.5, 0, 0]}, "p_g"),
    ({"p_g": 1.5, "delta": [0, 0, 0], "p_p": [-0.5, 0, 0]}, "p_g"),
    ({"p_g": 0, "delta": [0, 0], "p_p": [-0.5, 0, 0]}, "delta"),
    ({"p_g": 0, "p_p": [-0.5, 0, 0]}, "p_g"),
])
def test_invalid_actions_raise_naming_the_field(env, action, field):
    with pytest.raises(ValueError, match=field):
        env.step(action)


def test_clip_actions_clips_instead_of_raising():
    env = ClothEnv("diagonal-fold", clip_actions=True)
    env.reset(seed=0)
    p_g, delta, p_p = env.check_action({"p_g": 0, "delta": [1, 0, 0], "p_p": [5, 5, 5]})
    lo, hi = env.workspace
    assert delta[0] == pytest.approx(0.06) and np.allclose(p_p, hi)
    env.close()


def test_states_have_the_papers_shapes():
    for task, dim in [("diagonal-fold", 13), ("axis-fold", 13), ("flatten", 28)]:
        env = ClothEnv(task, disturbances=1)
        s, info = env.reset(seed=0)
        assert s.shape == (dim,) and s.dtype == np.float32 and env.observation_space.contains(s)
        assert 0.0 < s[-1] <= 1.05 and info["state_source"] == "mesh"
        env.close()


def test_asset_folders_of_processes_that_are_gone_are_swept(tmp_path):
    """A worker killed by a signal cannot remove its hgcr-sim folder at exit; the next process removes
    folders whose pid is gone and keeps those of live processes and of other names."""
    import os
    import subprocess
    import sys

    from common.sim import world as world_module

    gone = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True,
                          text=True, check=True)
    dead = tmp_path / f"hgcr-sim-{gone.stdout.strip()}-abc"
    live = tmp_path / f"hgcr-sim-{os.getppid()}-def"
    other = tmp_path / "hgcr-sim-k3j2x1ab"
    for folder in (dead, live, other):
        folder.mkdir()
        (folder / "cloth.obj").write_text("v 0 0 0\n")
    assert world_module._sweep_orphans(str(tmp_path)) == 1
    assert not dead.exists() and live.exists() and other.exists()


def test_fit_rigid_recovers_a_rotation_and_translation_and_matches_opencvs_fit():
    """The oracle's (and the flattening study's) rigid fit: exact on a moved point set; on noisy points
    within 1 mm of OpenCV's partial-affine estimate (which also fits a scale, here 0.997), and the
    least-squares rigid fit: turning or shifting it only raises the residual."""
    import cv2

    rng = np.random.default_rng(0)
    src = rng.uniform(-0.15, 0.15, (40, 2))
    c, s = math.cos(0.7), math.sin(0.7)
    dst = src @ np.array([[c, s], [-s, c]]) + (0.4, -0.1)
    np.testing.assert_allclose(geometry.fit_rigid(src, dst), dst, atol=1e-12)
    noisy = dst + rng.normal(0, 0.003, dst.shape)
    m, _ = cv2.estimateAffinePartial2D(src, noisy, method=cv2.LMEDS)
    ours = geometry.fit_rigid(src, noisy)
    assert np.abs(ours - (src @ m[:, :2].T + m[:, 2])).max() < 1e-3
    residual = np.linalg.norm(ours - noisy)
    centre = ours.mean(axis=0)
    for turn in (-1e-3, 1e-3):
        c, s = math.cos(turn), math.sin(turn)
        assert np.linalg.norm((ours - centre) @ np.array([[c, s], [-s, c]]) + centre - noisy) > residual
    for shift in ((1e-4, 0), (0, -1e-4)):
        assert np.linalg.norm(ours + shift - noisy) > residual
