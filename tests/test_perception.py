"""The camera pipeline (common/perception) on real simulated frames: PyBullet cloth, the sim camera."""

from __future__ import annotations

import math
import time
from itertools import combinations

import cv2
import numpy as np
import pytest

from common.perception.camera import CameraModel
from common.perception.endpoints import MMDVS_EXHAUSTIVE, NoCloth, detect, mmdvs
from common.perception.shape import SUCCESS, completion, target_shape
from common.perception.state import StateBuilder
from common.perception.tracking import EndpointTracker
from common.sim.camera import SimCamera
from common.sim.env import ClothEnv
from common.sim.oracle import oracle_action


def _pipeline(env: ClothEnv) -> tuple[SimCamera, StateBuilder]:
    cam = SimCamera.overhead(env.world.config)
    return cam, StateBuilder(env.spec_task, CameraModel(cam.K, cam.T_base_cam, cam.width, cam.height))


def _true_outline(nodes: np.ndarray, faces: np.ndarray, res: float = 2000.0) -> np.ndarray:
    """The mesh's outline projected on the table (x, y), from a 0.5 mm raster of its triangles."""
    xy = nodes[:, :2]
    lo = xy.min(axis=0) - 0.01
    size = np.ceil((xy.max(axis=0) + 0.01 - lo) * res).astype(int) + 1
    img = np.zeros((size[1], size[0]), np.uint8)
    for tri in np.round((xy - lo) * res).astype(np.int32)[faces]:
        cv2.fillConvexPoly(img, tri, 1)
    contours, _ = cv2.findContours(img, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    return max(contours, key=cv2.contourArea)[:, 0, :] / res + lo


def test_flat_cloth_corners_and_area_match_the_mesh_at_random_poses():
    env = ClothEnv("diagonal-fold", pose_noise=(0.03, math.radians(20)))
    cam, builder = _pipeline(env)
    errors, areas = [], []
    try:
        for seed in range(6):
            state, info = env.reset(seed=seed)
            seen = builder.measure(*cam.render(env.world.nodes(), env.world.faces))
            errors += list(np.linalg.norm(seen.endpoints - env.endpoints(state), axis=1))  # same numbering
            areas.append(abs(seen.f_t - info["f_t"]))
            assert seen.state.shape == (13,) and seen.state[-1] == pytest.approx(seen.f_t)
    finally:
        env.close()
    assert np.median(errors) < 0.005 and max(errors) < 0.01, np.round(errors, 4)
    assert max(areas) < 0.03, areas


def test_crumpled_cloth_octagon_points_lie_on_its_true_contour():
    env = ClothEnv("flatten")
    cam, builder = _pipeline(env)
    distances, areas = [], []
    try:
        for seed in range(2):
            state, info = env.reset(seed=seed)
            nodes = env.world.nodes()
            seen = builder.measure(*cam.render(nodes, env.world.faces))
            outline = _true_outline(nodes, env.world.faces)
            distances += [float(np.min(np.linalg.norm(outline - p[:2], axis=1))) for p in seen.endpoints]
            areas.append(abs(seen.f_t - info["f_t"]))
            assert seen.state.shape == (28,) and len({tuple(p) for p in np.round(seen.endpoints, 4)}) == 8
            assert np.linalg.norm(seen.centre[:2] - state[24:26]) < 0.01  # the contour centre
    finally:
        env.close()
    assert np.median(distances) < 0.005, np.round(distances, 4)
    assert max(areas) < 0.03, areas


def test_tracking_keeps_corner_identities_through_a_diagonal_fold():
    """p1 is carried onto p3: the tracker gives it the placement point, the others follow by LK;
    every perceived corner stays nearest to its own mesh corner."""
    env = ClothEnv("diagonal-fold")
    cam, builder = _pipeline(env)
    try:
        for seed in range(2):
            state, _ = env.reset(seed=seed)
            rgb, depth = cam.render(env.world.nodes(), env.world.faces)
            seen = builder.measure(rgb, depth)
            assert completion(seen.outline, "diagonal-fold") < SUCCESS  # a square is not the triangle
            tracker = EndpointTracker()
            tracker.start(rgb, seen.pixels)
            for t in range(2):
                action = oracle_action(env, t)
                state, *_ = env.step(action)
                rgb, depth = cam.render(env.world.nodes(), env.world.faces)
                tracker.update(rgb)
                tracker.placed(action["p_g"], builder.camera.project(np.asarray(action["p_p"])[None])[0])
                seen = builder.measure(rgb, depth, pixels=tracker.pixels)
                tracker.start(rgb, seen.pixels)
                err = np.linalg.norm(seen.endpoints - env.endpoints(state), axis=1)
                assert err.max() < 0.01, (seed, t, np.round(err, 4))
                # no swaps: corners that are apart (p2, p4 across the crease) stay apart
                assert np.linalg.norm(seen.endpoints[1] - seen.endpoints[3]) > 0.2
            assert completion(seen.outline, "diagonal-fold") > SUCCESS  # the folded triangle
    finally:
        env.close()


def test_points_left_on_bare_table_when_the_cloth_is_dragged_take_their_corners_again():
    """A policy that drags the whole cloth: LK loses the far corners and they keep their last positions,
    which are now bare table. Each such point takes the nearest outline corner no other point holds,
    so the corners lie within 5 mm of the mesh's again and no two share one."""
    env = ClothEnv("diagonal-fold")
    cam, builder = _pipeline(env)
    try:
        env.reset(seed=3)
        nodes = env.world.nodes()
        rgb, depth = cam.render(nodes, env.world.faces)
        before = builder.measure(rgb, depth)
        shift = np.array([-0.06, -0.05, 0.0])  # dragged 8 cm, drawn without physics: a rigid move
        rgb, depth = cam.render(nodes + shift, env.world.faces)
        moved = env.endpoints(env.measure()[0]) + shift
        seen = builder.measure(rgb, depth, pixels=before.pixels)  # every point where it was
        contour = seen.detection.contour.reshape(-1, 1, 2).astype(np.int32)
        off = [i for i, p in enumerate(before.pixels) if cv2.pointPolygonTest(contour, tuple(map(float, p)), True) < -20]
        assert len(off) >= 2, off  # the trailing corners were left on bare table
        err = np.linalg.norm(seen.endpoints - moved, axis=1)
        assert err[off].max() < 0.005, np.round(err, 4)
        assert len({tuple(np.round(p, 1)) for p in seen.pixels}) == 4
    finally:
        env.close()


def test_camera_state_env_runs_the_pipeline_and_reports_the_gap():
    env = ClothEnv("diagonal-fold", state_source="camera")
    try:
        state, info = env.reset(seed=0)
        assert np.abs(state - info["state_mesh"]).max() < 0.005
        done = False
        t = 0
        while not done:
            state, r, done, truncated, info = env.step(oracle_action(env, t))
            t += 1
            done = done or truncated
        assert not info.get("error") and r > 90 and np.abs(state - info["state_mesh"]).max() < 0.01
    finally:
        env.close()


def test_mmdvs_is_exact_while_enumerable_and_bounded_beyond():
    rng = np.random.default_rng(0)
    for _ in range(5):
        pts = rng.uniform(0, 100, (11, 2))
        got = mmdvs(pts, 4)
        brute = max(combinations(range(11), 4),
                    key=lambda c: min(np.linalg.norm(pts[a] - pts[b]) for a, b in combinations(c, 2)))
        md = lambda idx: min(np.linalg.norm(pts[a] - pts[b]) for a, b in combinations(idx, 2))  # noqa: B023, E731
        assert md(got) == pytest.approx(md(brute))
    # the worst case: a dense outline, far past what enumeration could do (C(2000, 8) ≈ 5e21 subsets)
    circle = np.stack([np.cos(np.linspace(0, 2 * np.pi, 2000, endpoint=False)),
                       np.sin(np.linspace(0, 2 * np.pi, 2000, endpoint=False))], axis=1)
    assert math.comb(2000, 8) > MMDVS_EXHAUSTIVE
    idx = mmdvs(circle, 8)
    chosen = circle[idx]
    gaps = [np.linalg.norm(a - b) for a, b in combinations(chosen, 2)]
    assert len(set(idx.tolist())) == 8 and min(gaps) > 0.5 * 2 * np.sin(np.pi / 8)  # ≥ half the optimum
    # greedy farthest-point with swaps keeps at least half the optimum where both can be computed
    pts = rng.uniform(0, 1, (30, 2))
    from common.perception import endpoints

    exact = mmdvs(pts, 4)
    approx = endpoints._greedy_swap(pts, 4)
    md = lambda idx: min(np.linalg.norm(pts[a] - pts[b]) for a, b in combinations(idx, 2))  # noqa: E731
    assert md(approx) >= 0.5 * md(exact)


def test_a_frame_without_cloth_is_refused_by_name():
    table = np.full((480, 640, 3), 176, np.uint8)
    with pytest.raises(NoCloth, match="no edges"):
        detect(table, 4)
    with pytest.raises(ValueError, match="RGB"):
        detect(np.zeros((480, 640), np.uint8), 4)


def test_shape_completion_scores_targets_and_refuses_bad_outlines():
    rot = np.array([[np.cos(0.7), -np.sin(0.7)], [np.sin(0.7), np.cos(0.7)]])
    for task in ("diagonal-fold", "axis-fold", "flatten"):
        target = target_shape(task)
        dense = np.concatenate([np.linspace(a, b, 50) for a, b in zip(target, np.roll(target, -1, axis=0))])
        assert completion(dense @ rot.T + 0.3, task) > 0.99  # moved and turned: the same shape
    # a fold's start (the flat square) is not its target
    assert completion(target_shape("flatten"), "diagonal-fold") < SUCCESS
    assert completion(target_shape("flatten"), "axis-fold") < SUCCESS
    with pytest.raises(ValueError, match="3 points"):
        completion(np.zeros((2, 2)), "flatten")
    with pytest.raises(ValueError, match="unknown task"):
        target_shape("juggle")


def test_tracking_through_a_fold_seen_with_the_arm_over_the_cloth():
    """Frames along the gateway's motion on the simulated UR5e, the arm and gripper drawn over the cloth
    (hiding part of it): none is tracked while the robot moves; after the place every corner keeps its
    identity, nearest its own mesh corner, within 2 cm."""
    from common.perception.endpoints import NoCloth
    from common.robot.motion import MotionConfig, grasp_place
    from common.robot.sim import SimDriver
    from services.perception.loop import Perceiver

    env = ClothEnv("diagonal-fold")
    try:
        state, _ = env.reset(seed=0)
        driver = SimDriver(env.world, env)
        cam = driver.camera
        model = CameraModel(cam.K, cam.T_base_cam, cam.width, cam.height)
        perceiver = Perceiver("diagonal-fold")
        seen, hidden = [], 0

        class Filming:
            def __getattr__(self, name):
                return getattr(driver, name)

            def moveL(self, *args, **kwargs):
                done = driver.moveL(*args, **kwargs)
                nonlocal hidden
                rgb, depth = driver.frames()
                try:
                    seen.append(perceiver.frame(rgb, depth, model, time.time_ns()))
                except NoCloth:
                    hidden += 1
                return done

        rgb, depth = driver.frames()
        first, _, reasons = perceiver.frame(rgb, depth, model, time.time_ns())
        assert reasons == []
        assert np.linalg.norm(first.endpoints - env.endpoints(state), axis=1).max() < 0.005
        action = oracle_action(env, 0)
        g_t = env.endpoints(state)[0] + action["delta"]
        perceiver.begin_move()  # the service does this when the command arrives
        result = grasp_place(Filming(), g_t, action["p_p"], MotionConfig(retreat=(-0.15, 0.0, 0.4)))
        assert result.ok, result
        driver.settle(0.25)
        perceiver.placed(0, np.asarray(action["p_p"]), 1, time.time_ns())
        time.sleep(0.001)
        rgb, depth = driver.frames()
        last, _, reasons = perceiver.frame(rgb, depth, model, time.time_ns())
        assert reasons == [], reasons  # the fold's frame after the move passes every gate
        truth, _ = env.measure()
        ends = env.endpoints(truth)
        err = np.linalg.norm(last.endpoints - ends, axis=1)
        assert err.max() < 0.02, np.round(err, 4)
        for i in range(4):  # each perceived corner is nearest its own mesh corner: no swap
            others = [j for j in range(4) if j != i and np.linalg.norm(ends[j] - ends[i]) > 0.05]
            assert all(np.linalg.norm(last.endpoints[i] - ends[i]) < np.linalg.norm(last.endpoints[i] - ends[j])
                       for j in others)
        # frames during the move were taken (some with the cloth hidden) and none was tracked
        assert perceiver.last_placed == 1 and hidden + len(seen) > 3 and all(x is None for x in seen)
    finally:
        env.close()


def test_the_simulated_camera_never_puts_a_face_nearer_than_its_corners():
    """A layer seen edge-on is a sliver in the image; the pixels the rasteriser adds along its edges
    once took their depth from the barycentric weights far outside it, and a crumpled cloth's octagon
    point was then perceived up to 17 cm above the cloth's highest node. Depth now stays between a
    face's corners, so nothing rendered stands higher than the mesh."""
    from common.sim.engine import SimConfig

    cam = SimCamera.overhead(SimConfig())
    c = np.array([*SimConfig().centre, 0.0])
    rng = np.random.default_rng(0)
    for _ in range(20):  # nearly vertical slivers: a fold standing up, seen from above
        a = c + [*rng.uniform(-0.1, 0.1, 2), 0.0]
        b = a + [*rng.uniform(-0.03, 0.03, 2), 0.0]
        top = (a + b) / 2 + [*rng.uniform(-1e-3, 1e-3, 2), rng.uniform(0.01, 0.05)]
        nodes = np.array([a, b, top]) + [0, 0, 0.002]
        _, depth = cam.render(nodes, np.array([[0, 1, 2]]))
        cloth = depth[(depth > 0) & (depth < 899)]  # the table lies at 900 mm
        if cloth.size:
            nearest_mm = 1000 * (0.9 - nodes[:, 2].max())
            assert cloth.min() >= np.floor(nearest_mm) - 1, (cloth.min(), nearest_mm)


def test_the_gates_refuse_a_block_over_a_corner_and_a_jump_and_a_grained_table_does_not_mislead():
    """Frames of the simulated camera, then what a real cell adds: a grey block over one corner (6 cm
    high) is refused by name; a table whose dark seams once made the largest contour is measured as
    the plain frame is (the cloth is segmented first); a corner that moved with no action is refused.
    The plain frames pass."""
    from common.perception import gates

    env = ClothEnv("diagonal-fold")
    cam, builder = _pipeline(env)
    try:
        for seed in range(3):
            env.reset(seed=seed)
            rgb, depth = cam.render(env.world.nodes(), env.world.faces)
            seen = builder.measure(rgb, depth)
            assert gates.check(seen, "diagonal-fold") == []
            assert gates.check(seen, "diagonal-fold", previous=seen.endpoints) == []
            # a block over p2: grey, 6 cm nearer the camera than the table, covering the corner
            u, v = np.round(seen.pixels[1]).astype(int)
            blocked_rgb, blocked_depth = rgb.copy(), depth.copy()
            blocked_rgb[v - 25:v + 25, u - 25:u + 25] = 90
            blocked_depth[v - 25:v + 25, u - 25:u + 25] = 900 - 60
            reasons = gates.check(builder.measure(blocked_rgb, blocked_depth), "diagonal-fold")
            assert reasons and reasons[0].startswith("occluded: something 0.06 m above the table"), reasons
            # dark planks' seams across the whole table
            grain = rgb.copy()
            grain[:, ::40] = 40
            grain[::60, :] = 40
            on_grain = builder.measure(grain, depth)
            assert gates.check(on_grain, "diagonal-fold") == []
            assert np.abs(on_grain.endpoints - seen.endpoints).max() < 0.003
            # a corner 5 cm away from where the last trusted frame had it, with no action between
            moved = seen.endpoints.copy()
            moved[2, 0] += 0.05
            reasons = gates.check(seen, "diagonal-fold", previous=moved)
            assert reasons == [reasons[0]] and reasons[0].startswith("jump: p3 moved 0.050 m"), reasons
    finally:
        env.close()
