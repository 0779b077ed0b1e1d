"""The robot gateway as a process on a real router, with the simulated UR5e behind the driver interface."""

from __future__ import annotations

import queue
import subprocess
import time
from typing import Any

import msgpack
import numpy as np
import pytest
from conftest import PYTHON, REPO, until

from common.bus import keys
from common.bus.liveliness import PresenceWatcher, declare_presence
from common.bus.messages import RobotCommand, RobotMove, RobotResult, RobotState, RobotStop, decode, encode

RUN, ROBOT = "gw", "ur5e"
CORNER = np.array([-0.6265, -0.1146, 0.0032], np.float32)  # p1 of the diagonal fold's start, seed 0
PLACE = np.array([-0.368, 0.105, 0.0], np.float32)


HOLDER = "test"


def command(cid: int, g_t=CORNER, p_p=PLACE, **over) -> RobotCommand:
    fields: dict[str, Any] = dict(robot=ROBOT, command_id=cid, task="diagonal-fold", p_g=0, delta=np.zeros(3, np.float32),
                  g_t=np.asarray(g_t, np.float32), p_p=np.asarray(p_p, np.float32), policy_version=-1,
                  holder=HOLDER)
    msg = RobotCommand(**(fields | over))
    msg.t = time.time_ns()
    return msg


SLOW = dict(g_t=[-0.4, -0.1, 0.004], p_p=[-0.6, 0.1, 0.0], speed=0.02)
"""A grasp-and-place that takes about 20 s: long enough to be stopped in the middle."""


@pytest.fixture
def gateway(session, child_env):
    from common.robot.lease import LeaseClient

    proc = subprocess.Popen([PYTHON, "-m", "services.robot_gateway", "--run", RUN, "--robot", ROBOT, "--worker", "gw-0",
                             "--json"],
                            cwd=REPO, env=child_env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    watcher = PresenceWatcher(session, RUN)
    try:
        assert watcher.wait_for(lambda alive: "gateway/gw-0" in alive, 90), "the gateway did not come up"
    finally:
        watcher.close()
    results: queue.Queue[RobotResult] = queue.Queue()
    states: list[RobotState] = []
    subs = [session.declare_subscriber(keys.robot(RUN, ROBOT, "result"),
                                       lambda s: results.put(decode(s.payload.to_bytes(), RobotResult))),
            session.declare_subscriber(keys.robot(RUN, ROBOT, "state"),
                                       lambda s: states.append(decode(s.payload.to_bytes(), RobotState)))]
    commander = {"token": declare_presence(session, RUN, "robot", HOLDER)}  # the robot actor, as far as it knows
    lease = LeaseClient(session, RUN, ROBOT, HOLDER)
    lease.acquire()
    until(lambda: states, 10, "the gateway's first state")
    yield proc, results, states, commander | {"lease": lease}
    lease.close()
    for sub in subs:
        sub.undeclare()
    commander.clear()
    proc.terminate()
    proc.communicate(timeout=60)


def _result(results, cid, timeout=60.0) -> RobotResult:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            r = results.get(timeout=1.0)
        except queue.Empty:
            continue
        if r.command_id == cid:
            return r
    raise AssertionError(f"no result for command {cid}")


def _still(states, seconds: float = 1.5) -> np.ndarray:
    """The tool's position, after checking that it stays put for ``seconds`` (state at 10 Hz)."""
    start = len(states)
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline or len(states) < start + 5:
        time.sleep(0.1)
    recent = np.array([s.tcp[:3] for s in states[start:]])
    assert np.abs(recent - recent[0]).max() < 1e-4 and not states[-1].moving, recent
    return recent[-1]


def test_gateway_refuses_bad_commands_by_name_without_moving(session, gateway):
    proc, results, states, _ = gateway
    before = states[-1].tcp.copy()
    put = lambda payload: session.put(keys.robot(RUN, ROBOT, "command"), payload)  # noqa: E731
    wire = msgpack.unpackb(encode(command(1)))
    wire["g_t"] = {"dtype": "<f4", "shape": [3], "data": np.array([np.nan, 0, 0], np.float32).tobytes()}
    put(msgpack.packb(wire))
    assert "NaN" in _result(results, 1).error
    put(encode(command(2, p_p=[0.3, 0.0, 0.0])))
    assert "outside the workspace box" in _result(results, 2).error
    put(encode(command(3, speed=3.0)))
    assert "`speed`" in _result(results, 3).error
    put(encode(command(3, speed=1e-4)))
    assert "`speed` = 0.0001" in _result(results, 3).error  # a crawl
    stale = command(4)
    stale.t = time.time_ns() - int(10e9)
    put(encode(stale))
    assert "stale" in _result(results, 4).error
    future = command(4)
    future.t = time.time_ns() + int(3600e9)
    put(encode(future))
    assert "from the future" in _result(results, 4).error
    put(encode(command(4, task="axis-fold", p_g=0)))
    assert "for task 'axis-fold'" in _result(results, 4).error
    put(encode(command(4, delta=np.array([1e6, 0, 0], np.float32))))
    assert "`delta`" in _result(results, 4).error
    # a plain move with the tool pointing up at table height
    session.put(keys.robot(RUN, ROBOT, "move"), encode(RobotMove(robot=ROBOT, command_id=4, holder=HOLDER,
                                                                 pose=np.array([-0.4, 0.0, 0.01, 0.0, 0.0, 0.0]))))
    assert "away from straight down" in _result(results, 4).error
    # absurd ids: the largest one the decoder takes is answered, and, refused, locks nothing out
    put(encode(command(2**64 - 1, p_p=[0.3, 0.0, 0.0])))
    assert "outside the workspace box" in _result(results, 2**64 - 1).error
    bad = msgpack.unpackb(encode(command(5)))
    bad["command_id"] = 1e30
    put(msgpack.packb(bad))
    assert "not a valid command" in _result(results, 0).error  # answered, under id 0
    # a second commander without the lease
    put(encode(command(6, holder="intruder")))
    assert "held by 'test', not 'intruder'" in _result(results, 6).error
    put(b"\xc1 not msgpack")
    assert np.allclose(_still(states), before[:3])  # nothing moved
    # and after all that the next good command (id 4, never used up by a refusal) runs
    put(encode(command(4)))
    assert _result(results, 4).ok
    assert proc.poll() is None


def test_gateway_folds_on_command_and_the_stop_key_halts_a_move(session, gateway):
    proc, results, states, _ = gateway
    session.put(keys.robot(RUN, ROBOT, "command"), encode(command(10)))
    r = _result(results, 10)
    assert r.ok and r.error == "" and r.duration_s > 0.5, r
    until(lambda: any(s.moving for s in states) and not states[-1].moving
          and np.linalg.norm(states[-1].tcp[:3] - [-0.15, 0.0, 0.40]) < 0.01, 10,
          "the arm at rest out of the camera's view")
    session.put(keys.robot(RUN, ROBOT, "command"), encode(command(11, **SLOW)))
    until(lambda: states[-1].moving, 10, "the slow move under way")
    session.put(keys.robot(RUN, ROBOT, "stop"), encode(RobotStop(robot=ROBOT, reason="test")))
    t0 = time.monotonic()
    r = _result(results, 11, timeout=20)
    assert not r.ok and r.error.startswith("stopped") and time.monotonic() - t0 < 5, r


def test_a_stop_cancels_what_was_sent_behind_it_latches_and_only_the_holder_resumes(session, gateway):
    proc, results, states, commander = gateway
    put = lambda msg: session.put(keys.robot(RUN, ROBOT, "command"), encode(msg))  # noqa: E731
    put(command(30, **SLOW))
    until(lambda: states and states[-1].moving, 10, "the slow move under way")
    put(command(31))  # sent while the first runs: refused, not queued
    assert _result(results, 31, timeout=10).error.startswith("busy: command 30")
    session.put(keys.robot(RUN, ROBOT, "stop"), encode(RobotStop(robot=ROBOT, reason="operator")))
    assert _result(results, 30, timeout=10).error.startswith("stopped")
    held = _still(states, 3.0)  # nothing moves after the stop: no queued command starts
    put(command(32))
    assert "a stop is latched (stop: operator" in _result(results, 32).error
    from common.robot.lease import LeaseClient, LeaseError

    other = LeaseClient(session, RUN, ROBOT, "intruder")
    with pytest.raises(LeaseError, match="no liveliness token|held by 'test'"):
        other.acquire(timeout=2)
    with pytest.raises(LeaseError, match="held by 'test'"):
        other.resume()
    assert np.allclose(_still(states), held)
    assert commander["lease"].resume()["was"] == "stop: operator"
    put(command(33))
    assert _result(results, 33).ok  # the gripper was opened at the resume: the next grasp runs


def test_gateway_stops_and_latches_when_its_commander_disappears(session, gateway):
    proc, results, states, commander = gateway
    session.put(keys.robot(RUN, ROBOT, "command"), encode(command(20, **SLOW)))
    until(lambda: states and states[-1].moving, 10, "the slow move under way")
    commander["token"].undeclare()  # the robot actor went away mid-move
    r = _result(results, 20, timeout=20)
    assert not r.ok and r.error.startswith("stopped"), r
    held = _still(states, 2.0)
    session.put(keys.robot(RUN, ROBOT, "command"), encode(command(21)))
    assert "lease" in _result(results, 21).error  # its lease went with it
    commander["token"] = declare_presence(session, RUN, "robot", HOLDER)
    assert commander["lease"].acquire()["latched"]  # back, and the stop still holds the robot
    session.put(keys.robot(RUN, ROBOT, "command"), encode(command(22)))
    assert "latched" in _result(results, 22).error
    assert np.allclose(_still(states), held)
    commander["lease"].resume()
    session.put(keys.robot(RUN, ROBOT, "command"), encode(command(23)))
    assert _result(results, 23).ok


@pytest.mark.slow
def test_the_real_path_with_the_sim_driver_runs_by_one_command(tmp_path):
    """`hgcr real dry-run` on a secured cell (TLS, a user per service, the access control of `hgcr secure
    init`): gateway (sim driver) → camera frames → perception → robot actor acting with a checkpoint
    under the gateway's lease; every robot transition reaches the learner and the log, every process
    exits 0. (On the open router the same command gives the same rewards: docs/real-robot.md.)"""
    import json

    import torch

    from common.algo.hgcr import HGCRDDPG, HGCRConfig
    from common.bus.router import free_tcp_endpoint
    from common.bus.security import make_cell
    from common.tasks import task_spec

    spec = task_spec("diagonal-fold")
    agent = HGCRDDPG(1, spec.state_dim, spec.endpoints, spec.action_scale(), HGCRConfig(depth=2))
    agent.selector.add(np.zeros(13), 0)
    agent.fit_grasp()
    torch.save({"agent": agent.state_dict(), "task": "diagonal-fold"}, tmp_path / "policy.pt")
    cell = make_cell(tmp_path / "cell", port=int(free_tcp_endpoint().rsplit(":", 1)[1]))
    out = subprocess.run([PYTHON, "-m", "services.cli", "real", "dry-run", "--checkpoint", str(tmp_path / "policy.pt"),
                          "--episodes", "2", "--out", str(tmp_path / "run"), "--cell", str(cell.folder), "--json"],
                         cwd=REPO, capture_output=True, text=True, timeout=400)
    assert out.returncode == 0, out.stderr[-3000:]
    r = json.loads(out.stdout.strip().splitlines()[-1])
    assert set(r["exit_codes"].values()) == {0}, r["exit_codes"]
    assert len(r["robot_path_rewards"]) == len(r["plain_env_rewards"]) == 2
    assert r["robot_transitions_sent"] == r["received"] == r["recorded"] >= 2 and r["missing"] == 0
    # the camera frames are in the log too, and the mcap source of the perception service reads them back
    from services.perception.sources import McapSource, SourceError

    source = McapSource(r["logs"][0], "dryrun", "top")
    frame = source.read()
    assert frame.rgb.shape == (480, 640, 3) and frame.depth.dtype == np.uint16 and source.model is not None
    count = 1
    try:
        while True:
            source.read()
            count += 1
    except SourceError as e:
        assert "no more camera frames" in str(e) and count > 2


@pytest.mark.slow
def test_calibrate_through_the_gateway_finds_the_simulated_cameras_pose(session, child_env, tmp_path):
    """`hgcr calibrate` against the sim driver with a chessboard on its flange: the board is seen from
    12 poses and cv2.calibrateHandEye recovers the overhead camera's known pose."""
    import json

    gw = subprocess.Popen([PYTHON, "-m", "services.robot_gateway", "--run", "cal", "--worker", "gw-cal",
                           "--board"], cwd=REPO, env=child_env, stdout=subprocess.DEVNULL,
                          stderr=subprocess.DEVNULL)
    try:
        watcher = PresenceWatcher(session, "cal")
        assert watcher.wait_for(lambda alive: "gateway/gw-cal" in alive, 90)
        watcher.close()
        out = subprocess.run([PYTHON, "-m", "services.cli", "calibrate", "--run", "cal", "--out",
                              str(tmp_path / "top.json"), "--json"], cwd=REPO, env=child_env, capture_output=True,
                             text=True, timeout=300)
        assert out.returncode == 0, out.stderr[-3000:]
        r = json.loads(out.stdout.strip().splitlines()[-1])
        assert r["used"] >= 8 and r["residual_mm"] < 3 and r["error_vs_camera_info_mm"] < 8, r
        assert r["error_vs_camera_info_deg"] < 1.0
        from common.perception.handeye import read_camera_pose

        assert read_camera_pose(tmp_path / "top.json").shape == (4, 4)
    finally:
        gw.terminate()
        gw.wait(60)


def test_the_robot_actor_grasps_at_the_perceived_height_whatever_delta_z(session):
    """The simulator ignores g_t's height (it grasps the node nearest horizontally), so the robot env
    sends g_t at the chosen endpoint's perceived z, with δ_x, δ_y applied. This test answers as the
    gateway and the perception service would, on the bus."""
    from common.bus.messages import PerceptionState
    from common.robot.bus_env import RobotEnv

    state = np.array([-0.62, -0.12, 0.004, -0.38, -0.12, 0.003, -0.38, 0.12, 0.004, -0.62, 0.12, 0.005, 1.0],
                     np.float32)

    def perceived(placed: int) -> bytes:
        return encode(PerceptionState(cam="top", task="diagonal-fold", frame_seq=max(placed, 0), state=state,
                                      endpoints=state[:12].reshape(4, 3), f_t=1.0, placed=placed))

    commands: queue.Queue = queue.Queue()
    state_key = keys.perception_state(RUN, "top")

    refuse = {"why": ""}

    def on_command(sample):
        cmd = decode(sample.payload.to_bytes(), RobotCommand)
        commands.put(cmd)
        if refuse["why"]:
            session.put(keys.robot(RUN, ROBOT, "result"), encode(RobotResult(
                robot=ROBOT, command_id=cmd.command_id, ok=False, duration_s=0.0, error=refuse["why"], refused=True)))
            return
        session.put(keys.robot(RUN, ROBOT, "result"), encode(RobotResult(robot=ROBOT, command_id=cmd.command_id,
                                                                          ok=True, duration_s=0.1)))
        session.put(state_key, perceived(cmd.command_id))

    leases: list[dict] = []

    def on_lease(query):
        leases.append(dict(query.parameters))
        query.reply(keys.robot(RUN, ROBOT, "lease"), b'{"holder": "robot-actor", "ttl_s": 10, "latched": false}')

    subs = [session.declare_subscriber(keys.robot(RUN, ROBOT, "command"), on_command),
            session.declare_queryable(keys.robot(RUN, ROBOT, "lease"), on_lease),
            session.declare_queryable(keys.perception_detect(RUN, "top"),
                                      lambda q: q.reply(keys.perception_detect(RUN, "top"), perceived(-1)))]
    env = RobotEnv(session, RUN, "diagonal-fold", "simple", ROBOT, "top", reset="operator", reset_wait=0.0,
                   result_timeout=10, state_timeout=10)
    try:
        env.reset(seed=0)
        for dz in (0.05, -0.05):
            env.step({"p_g": 0, "delta": np.array([0.01, -0.02, dz]), "p_p": np.array([-0.38, 0.12, 0.0])})
            cmd = commands.get(timeout=10)
            assert cmd.g_t == pytest.approx([-0.61, -0.14, 0.004], abs=1e-6), cmd.g_t
            assert cmd.holder == "robot-actor"  # under the lease it took at the reset
        assert leases[0] == {"holder": "robot-actor", "ttl": "10"}
        # a refused action moved nothing: no transition, the gateway's reason instead
        from common.robot.bus_env import RobotRefused

        refuse["why"] = "stopped: a stop is latched (stop: operator, 3 s ago)"
        with pytest.raises(RobotRefused, match="a stop is latched"):
            env.step({"p_g": 0, "delta": np.zeros(3), "p_p": np.array([-0.38, 0.12, 0.0])})
    finally:
        env.close()
        for sub in subs:
            sub.undeclare()


def test_a_camera_the_perception_service_reads_itself_is_put_on_the_bus(session, child_env, tmp_path):
    """A cell whose perception service reads its camera directly (RealSense, a video device; here a video
    file of the simulated overhead camera's frames) puts the frames on camera/<cam>/… too, with the
    intrinsics and pose from its calibration files, so the demo and live pages of that cell have an
    image: what a bus camera reader gets back is the video's frame, K and T_base_cam."""
    import json
    import signal

    import cv2

    from common.sim.camera import SimCamera
    from common.sim.env import ClothEnv
    from services.perception.sources import BusSource

    env = ClothEnv("diagonal-fold")
    env.reset(seed=0)
    cam = SimCamera.overhead(env.world.config)
    rgb, _ = cam.render(env.world.nodes(), env.world.faces)
    env.close()
    video = tmp_path / "top.avi"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 10, (cam.width, cam.height))
    for _ in range(5):
        writer.write(cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    writer.release()
    (tmp_path / "intrinsics.json").write_text(json.dumps({"K": cam.K.tolist(), "D": [0.0] * 5,
                                                         "width": cam.width, "height": cam.height}))
    (tmp_path / "pose.json").write_text(json.dumps({"T_base_cam": cam.T_base_cam.tolist()}))
    reader = BusSource(session, "vidcell", "top")
    proc = subprocess.Popen([PYTHON, "-m", "services.cli", "perception", "--run", "vidcell", "--source", "video",
                             "--device", str(video), "--intrinsics", str(tmp_path / "intrinsics.json"),
                             "--camera-pose", str(tmp_path / "pose.json"), "--table-depth", "0.9",
                             "--camera", "top", "--publish-hz", "5", "--json"],
                            cwd=REPO, env=child_env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        frame = reader.read(timeout=60)
        while reader.model is None:
            frame = reader.read(timeout=10)
    finally:
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=60)
        reader.close()
    assert proc.returncode == 0, err[-2000:]
    assert frame.rgb.shape == rgb.shape and np.abs(frame.rgb.astype(int) - rgb).mean() < 3  # (MJPG is lossy)
    assert np.allclose(reader.model.K, cam.K) and np.allclose(reader.model.T_base_cam, cam.T_base_cam)
    assert frame.depth.dtype == np.uint16 and (frame.depth == 900).all()  # the video source's table depth, mm
    result = json.loads(out.strip().splitlines()[-1])
    assert result["frames_published"] >= 1 and result["frames"] >= result["frames_published"]
