"""The robot side (common/robot): command checks, the grasp–lift–carry–place motion on the simulated
UR5e through the driver interface, the thin-cloth retry, and stopping a running move."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
from conftest import until

from common.robot.motion import MotionConfig, grasp_place
from common.robot.safety import CommandChecker, SafetyLimits
from common.robot.sim import SimDriver
from common.sim.env import ClothEnv
from common.sim.oracle import oracle_action


@pytest.fixture
def env():
    e = ClothEnv("diagonal-fold")
    yield e
    e.close()


def test_the_motion_through_the_driver_folds_as_the_simulator_does(env):
    ref = ClothEnv("diagonal-fold")
    spec = env.spec_task
    try:
        for seed in range(2):
            state, _ = env.reset(seed=seed)
            ref.reset(seed=seed)
            driver = SimDriver(env.world)
            for t in range(2):
                action, same = oracle_action(env, t), oracle_action(ref, t)
                g_t = env.endpoints(state)[action["p_g"]] + action["delta"]
                result = grasp_place(driver, g_t, action["p_p"])
                assert result.ok and result.grasp_attempts == 1, result
                driver.settle(0.25)
                state, _ = env.measure()
                env._state = state
                ref.step(same)
            got = spec.final_reward(spec.error(state), float(state[-1]))
            assert got > 90 and abs(got - ref.terminal_reward()) < 10, (seed, got, ref.terminal_reward())
    finally:
        ref.close()


def test_the_simulated_robot_drives_the_mujoco_cloth_with_its_own_arm():
    """An engine without an arm (MuJoCo's): the driver keeps the UR5e in a PyBullet client of its own,
    the fold through it lands where the engine's own primitive's does, poses and reachability read
    from that arm, and a reset puts it home with the gripper at its tool."""
    pytest.importorskip("mujoco")
    from common.sim.engine import SimConfig

    sim = SimConfig.for_task("diagonal-fold", "mujoco")
    env, ref = ClothEnv("diagonal-fold", sim=sim), ClothEnv("diagonal-fold", sim=sim)
    spec = env.spec_task
    try:
        state, _ = env.reset(seed=0)
        ref.reset(seed=0)
        driver = SimDriver(env.world, env)
        home = np.asarray(driver.getActualTCPPose()[:3])
        assert np.allclose(env.world.effector, home)  # the gripper waits at the arm's tool
        for t in range(2):
            action, same = oracle_action(env, t), oracle_action(ref, t)
            g_t = env.endpoints(state)[action["p_g"]] + action["delta"]
            result = grasp_place(driver, g_t, action["p_p"])
            assert result.ok and result.grasp_attempts == 1, result
            assert np.linalg.norm(np.asarray(driver.getActualTCPPose()[:3]) - env.world.effector) < 0.01
            driver.settle(0.25)
            state, _ = env.measure()
            ref.step(same)
        got = spec.final_reward(spec.error(state), float(state[-1]))
        assert abs(got - ref.terminal_reward()) < 5, (got, ref.terminal_reward())
        assert driver.isPoseWithinSafetyLimits([-0.4, 0.0, 0.05, 0, 0, 0])
        assert not driver.isPoseWithinSafetyLimits([2.0, 0.0, 0.05, 0, 0, 0])  # beyond the UR5e's reach
        rgb, depth = driver.frames()
        assert rgb.shape[:2] == depth.shape
        driver.reset(seed=1)
        assert np.allclose(driver.getActualTCPPose()[:3], home) and env.world.held == 0
    finally:
        driver.close()
        env.close()
        ref.close()


def test_a_grip_that_closes_on_nothing_is_retried_2_mm_lower(env):
    state, _ = env.reset(seed=0)
    driver = SimDriver(env.world)
    corner = env.endpoints(state)[0]
    high = corner + (0, 0, 0.0135)  # 13.5 mm above the cloth: out of the fingers' reach (10 mm)
    result = grasp_place(driver, high, corner + (0.05, 0.05, 0), MotionConfig(grasp_retries=3))
    assert result.ok and result.grasp_attempts == 4 and len(result.notes) == 3, result  # at 14, 12, 10, 8 mm
    nothing = grasp_place(driver, np.array([-0.3, -0.2, 0.006]), np.array([-0.4, 0.0, 0.0]))  # no cloth there
    assert not nothing.ok and "nothing grasped" in nothing.error and nothing.grasp_attempts == 4


def test_stop_halts_a_running_move(env):
    """The gateway's stop: the latch the motion looks at between moves, and stopL for the move running.
    The moves are slow (1 cm/s: the action takes 16.9 s of wall time, 3.4 s at 5 cm/s) so that the
    stop lands while one runs even when this thread is scheduled late (at 5 cm/s a fresh-clone run
    once saw the action end, ok, 3.3 s after it started, before the stop was sent)."""
    state, _ = env.reset(seed=0)
    driver = SimDriver(env.world)
    corner = env.endpoints(state)[0]
    place = np.array([-0.37, 0.1, 0.0])
    out, stop = {}, threading.Event()
    worker = threading.Thread(target=lambda: out.update(r=grasp_place(
        driver, corner, place, MotionConfig(speed=0.01), should_stop=stop.is_set)))
    worker.start()
    until(lambda: driver.moving, 10, "the arm to be moving")
    t0 = time.monotonic()
    stop.set()
    driver.stopL()
    worker.join(10)
    assert not worker.is_alive() and time.monotonic() - t0 < 1.0
    assert not out["r"].ok and out["r"].error.startswith("stopped")
    assert np.linalg.norm(np.asarray(driver.getActualTCPPose()[:2]) - place[:2]) > 0.05  # it did not get there


def test_a_stop_that_lands_between_two_moves_is_not_lost(env):
    """Stopped while the gripper closes (no move running for stopL to end): the carry must not start."""
    state, _ = env.reset(seed=0)
    stop = threading.Event()

    class StoppedDuringGrip(SimDriver):
        def grip(self) -> bool:
            stop.set()
            self.stopL()
            return super().grip()

    driver = StoppedDuringGrip(env.world)
    corner = env.endpoints(state)[0]
    result = grasp_place(driver, corner, np.array([-0.37, 0.1, 0.0]), should_stop=stop.is_set)
    assert not result.ok and result.error.startswith("stopped"), result
    assert np.linalg.norm(np.asarray(driver.getActualTCPPose()[:3]) - corner) < 0.01  # held at the grasp


def test_commands_are_refused_with_their_reason_before_anything_moves():
    lim = SafetyLimits()
    checker = CommandChecker(lim, task="diagonal-fold")
    now = time.time_ns()
    inside, place = np.array([-0.5, 0.0, 0.01]), np.array([-0.45, 0.05, 0.0])
    assert checker.check(1, inside, place, now, now_ns=now) == ""
    checker.accept(1)
    cases = [
        (dict(g_t=[np.nan, 0, 0]), "finite"),
        (dict(p_p=[0.2, 0.0, 0.0]), "outside the workspace box"),
        (dict(g_t=[-0.5, 0.0, -0.01]), "outside the workspace box"),
        (dict(speed=2.0), "`speed`"),
        (dict(speed=1e-4), "`speed` = 0.0001 is not in [0.01, 0.25]"),  # a crawl
        (dict(acceleration=50.0), "`acceleration`"),
        (dict(sent=now - int(5e9)), "stale"),
        (dict(sent=now + int(3600e9)), "from the future"),  # would pass the staleness check for an hour
        (dict(task="axis-fold"), "for task 'axis-fold'; this gateway runs 'diagonal-fold'"),
        (dict(delta=[1e6, 0.0, 0.0]), "`delta`"),
    ]
    for i, (over, words) in enumerate(cases, start=2):
        args = dict(g_t=inside, p_p=place, sent=now, speed=None, acceleration=None, task="diagonal-fold",
                    delta=np.zeros(3)) | over
        why = checker.check(i, args["g_t"], args["p_p"], args["sent"], args["speed"], args["acceleration"], now_ns=now,
                            task=args["task"], delta=args["delta"])
        assert words in why, (over, why)
    # a refused id is not used up: the next good command may take it (or any id above the last accepted)
    assert checker.check(3, inside, place, now, now_ns=now) == ""
    assert "already seen" in checker.check(1, inside, place, now, now_ns=now)
    # even an absurd id refused for another reason leaves the later ids free
    assert "outside" in checker.check(2**64 - 1, [0.2, 0, 0], place, now, now_ns=now)
    assert checker.check(4, inside, place, now, now_ns=now) == ""
    # a plain move: the tool down within the cone; pointing up (at table height) is refused
    down = [-0.4, 0.0, 0.3, np.pi, 0.0, 0.0]
    assert checker.check_move(5, down, now, now_ns=now) == ""
    assert "180° away from straight down" in checker.check_move(5, [-0.4, 0.0, 0.01, 0.0, 0.0, 0.0], now, now_ns=now)


def test_the_tool_tilt_agrees_with_opencvs_rotation():
    import cv2

    from common.robot.safety import tool_tilt_deg

    rng = np.random.default_rng(0)
    for _ in range(50):
        r = rng.normal(size=3) * rng.uniform(0, np.pi)
        z = cv2.Rodrigues(r)[0][:, 2]
        assert tool_tilt_deg(r) == pytest.approx(np.degrees(np.arccos(np.clip(-z[2], -1, 1))), abs=1e-6)


def test_the_retry_never_goes_below_the_table(env):
    env.reset(seed=0)
    result = grasp_place(SimDriver(env.world), np.array([-0.3, -0.2, 0.001]), np.array([-0.4, 0.0, 0.0]))
    assert not result.ok and result.grasp_attempts == 1 and "nothing grasped" in result.error


def test_the_sim_driver_answers_reachability_as_ur_rtde_does(env):
    """`isPoseWithinSafetyLimits`: the gateway asks it for every waypoint before anything moves (the
    real UR5e's controller answers it on the real arm)."""
    env.reset(seed=0)
    driver = SimDriver(env.world)
    q = driver.getActualQ()
    assert driver.isPoseWithinSafetyLimits([-0.4, 0.0, 0.1, np.pi, 0.0, 0.0])
    assert not driver.isPoseWithinSafetyLimits([-2.0, 0.0, 0.1, np.pi, 0.0, 0.0])  # 2 m away: beyond the arm
    assert np.allclose(driver.getActualQ(), q)  # asking moved nothing


def test_a_wrist_flip_between_waypoints_is_named_and_the_sim_ik_reaches_its_poses(env):
    from common.robot.safety import wrist_flip

    q0 = [0.0, -1.5, 1.5, -1.5, -1.57, 0.0]
    assert wrist_flip(["now", "above g_t"], [q0, [0.1, -1.4, 1.4, -1.6, -1.5, 0.2]]) == ""
    assert wrist_flip(["now", "above g_t"], [q0, [0.0, -1.5, 1.5, -1.5, 1.57, 0.0]]).startswith(
        "a wrist flip between now and above g_t: joint 5 turns 180°")
    assert wrist_flip(["a", "b"], [[0, 0, 0, 0, 0, 3.1], [0, 0, 0, 0, 0, -3.1]]) == ""  # (wrapped: 4.6°)
    env.reset(seed=0)
    driver = SimDriver(env.world)
    q = driver.getActualQ()
    target = [-0.45, 0.05, 0.1, np.pi, 0.0, 0.0]
    solution = driver.getInverseKinematics(target, q)
    assert np.allclose(driver.getActualQ(), q)  # asking moved nothing
    saved = env.world.joint_positions()
    for j, qj in zip(env.world.arm.joints, solution):
        env.world.pb.resetJointState(env.world.arm.body, j, qj)
    assert np.linalg.norm(env.world.tcp_position() - target[:3]) < 0.005
    for j, qj in zip(env.world.arm.joints, saved):
        env.world.pb.resetJointState(env.world.arm.body, j, qj)
