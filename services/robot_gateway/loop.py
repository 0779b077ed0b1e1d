"""The robot gateway: commands in, motion on the driver, results and state out, stop at any time.

Inputs: ``robot/<robot>/command`` (validated before anything moves: `common.robot.safety`; a payload
that does not decode is answered too, with the id it carries if any), ``robot/<robot>/stop`` (halts a
running move at once), and the liveliness of the commander (the robot actor, kind ``robot``): when the
last one leaves, a running move is stopped and the gateway holds until one is back.
Outputs: ``robot/<robot>/result`` (ok, or an error naming the reason), ``robot/<robot>/state`` at
``--state-hz``, ``metrics/gateway/<robot>``. Commands run one at a time on a worker thread, so stops
and state never wait for a move.
"""

from __future__ import annotations

import json
import logging
import queue
import threading
import time
from typing import Any

import msgpack
import numpy as np
import zenoh

from common.bus import keys
from common.bus.camera import CameraPublisher
from common.bus.config import close_session, open_session
from common.bus.lifecycle import ConfigAnnouncement, MetricsPublisher
from common.bus.liveliness import PresenceWatcher, declare_presence
from common.bus.messages import MessageError, RobotCommand, RobotMove, RobotResult, RobotState, RobotStop, decode
from common.bus.pubsub import LatestSender, ReliableSender
from common.robot.motion import MotionConfig, grasp_place
from common.robot.safety import CommandChecker
from services.robot_gateway.settings import GatewaySettings

log = logging.getLogger(__name__)


def make_driver(s: GatewaySettings):
    """The driver the settings name, with what it needs closed at the end."""
    if s.driver == "ur5e":
        from common.robot.ur5e import UR5eDriver

        if not s.ur_host or not s.rg2_host:
            raise ValueError("the ur5e driver needs --ur-host (the robot) and --rg2-host (the Compute Box)")
        driver = UR5eDriver(s.ur_host, gripper_host=s.rg2_host)
        return driver, driver.close
    from common.robot.sim import Board, SimDriver
    from common.sim.env import ClothEnv

    env = ClothEnv(s.task)
    env.reset(seed=s.seed)
    return SimDriver(env.world, env, board=Board() if s.board else None), env.close


def _pose_state(robot: str, driver, moving: bool) -> RobotState:
    pose = driver.getActualTCPPose()
    rotvec = np.asarray(pose[3:6], float)
    angle = float(np.linalg.norm(rotvec))
    axis = rotvec / angle if angle > 1e-12 else np.array([1.0, 0.0, 0.0])
    quat = np.concatenate([axis * np.sin(angle / 2), [np.cos(angle / 2)]])
    return RobotState(robot=robot, q=np.asarray(driver.getActualQ(), np.float64),
                      tcp=np.concatenate([pose[:3], quat]).astype(np.float64), gripper=float(driver.gripper_width()),
                      moving=moving)


class SimFrames(CameraPublisher):
    """The simulated camera's frames, rendered by the sim driver, on ``camera/<cam>/…``."""

    def __init__(self, session: zenoh.Session, s: GatewaySettings) -> None:
        super().__init__(session, s.run, s.camera, max(s.camera_hz, 0.1))

    def publish_from(self, driver) -> None:
        rgb, depth = driver.frames()
        self.publish(rgb, depth, driver.camera.K, driver.camera.T_base_cam)


def run(s: GatewaySettings, stop: threading.Event) -> dict[str, Any]:
    driver, close_driver = make_driver(s)
    checker = CommandChecker(s.limits())
    motion = MotionConfig(speed=s.speed, retreat=s.retreat)
    session = open_session()
    counts = {"commands": 0, "ok": 0, "refused": 0, "failed": 0, "stops": 0, "undecodable": 0}
    results = ReliableSender(session, keys.robot(s.run, s.robot, "result"))
    state_pub = LatestSender(session, keys.robot(s.run, s.robot, "state"))
    work: queue.Queue[tuple | None] = queue.Queue()
    camera = SimFrames(session, s) if hasattr(driver, "frames") else None
    moving = threading.Event()
    lock = threading.Lock()  # the driver is used by the worker, the state loop and the stop handler

    def answer(command_id: int, ok: bool, error: str = "", duration: float = 0.0) -> None:
        results.put(RobotResult(robot=s.robot, command_id=max(command_id, 0), ok=ok, duration_s=duration,
                                error=error[:4096]))
        if not ok:
            log.warning("command %d: %s", command_id, error)

    def admit(sample: zenoh.Sample, kind, what: str, check) -> None:
        """Decode, check (robot id, the safety checks, a live commander) and queue, or answer why not."""
        payload = sample.payload.to_bytes()
        counts["commands"] += 1
        try:
            msg = decode(payload, kind)
        except MessageError as e:
            counts["undecodable"] += 1
            counts["refused"] += 1
            try:
                raw = msgpack.unpackb(payload)
                cid = int(raw.get("command_id", 0)) if isinstance(raw, dict) else 0
            except Exception:  # not even msgpack: nothing to answer to but the log
                cid = 0
            answer(cid, False, f"not a valid {what}: {e}")
            return
        why = "" if msg.robot == s.robot else f"{what} for robot {msg.robot!r}, this gateway drives {s.robot!r}"
        why = why or check(msg)
        if not why and not watcher_ok():
            why = f"no commander ({s.commander}) is alive: holding"
        if why:
            counts["refused"] += 1
            answer(msg.command_id, False, why)
            return
        work.put((what, msg))

    def on_command(sample: zenoh.Sample) -> None:
        admit(sample, RobotCommand, "command",
              lambda c: checker.check(c.command_id, c.g_t, c.p_p, c.t, c.speed, c.acceleration))

    def on_move(sample: zenoh.Sample) -> None:
        admit(sample, RobotMove, "move",
              lambda m: checker.check_move(m.command_id, m.pose, m.t, m.speed, m.acceleration))

    def on_reset(query: zenoh.Query) -> None:
        """A new start state (``?seed=N``), or with ``?truth`` the cloth's ground-truth state and final
        reward now (a simulated cell's diagonostic); answered in the callback."""
        params = dict(query.parameters)
        if "truth" in params:
            with lock:
                state, f_t = driver.env.measure()
            spec = driver.env.spec_task
            e_t = spec.error(state)
            query.reply(keys.robot(s.run, s.robot, "reset"), json.dumps(
                {"state": state.tolist(), "e_t": e_t, "f_t": f_t, "final_reward": spec.final_reward(e_t, f_t)}).encode())
            return
        try:
            seed = int(params.get("seed", s.seed))
        except (TypeError, ValueError):
            query.reply_err(b"seed must be an integer")
            return
        if moving.is_set():
            query.reply_err(b"the robot is moving: reset between actions")
            return
        with lock:
            driver.reset(seed)
            camera.publish_from(driver)
        log.info("cloth reset to the start state of seed %d", seed)
        query.reply(keys.robot(s.run, s.robot, "reset"), f'{{"ok": true, "seed": {seed}}}'.encode())

    stops = {"last_ns": 0}

    def halt() -> None:
        """End the running action: the move running now (stopL) and every later move of it (the latch
        the motion looks at between moves)."""
        stops["last_ns"] = time.monotonic_ns()
        driver.stopL()

    def on_stop(sample: zenoh.Sample) -> None:
        try:
            msg = decode(sample.payload.to_bytes(), RobotStop)
            reason = msg.reason
        except MessageError as e:
            reason = f"(undecodable stop: {e})"  # a stop is honoured even when it does not decode
        counts["stops"] += 1
        log.warning("stop: %s", reason or "no reason given")
        halt()

    commanders: dict[str, bool] = {"seen": False}

    def watcher_ok() -> bool:
        alive = any(w.split("/", 1)[0] == s.commander for w in watcher.alive)
        commanders["seen"] = commanders["seen"] or alive
        return alive

    def on_presence(event) -> None:
        if event.change == "leave" and event.worker.split("/", 1)[0] == s.commander and not watcher_ok():
            if moving.is_set():
                log.warning("the commander %s left during a move: stopping and holding", event.worker)
                halt()

    watcher = PresenceWatcher(session, s.run, on_event=on_presence)

    last: dict[str, RobotState] = {}

    class Recording:
        """The driver as the motion sees it: after every move the worker notes the pose for the state loop."""

        def __getattr__(self, name: str):
            return getattr(driver, name)

        def moveL(self, *args, **kwargs) -> bool:
            done = driver.moveL(*args, **kwargs)
            last["state"] = _pose_state(s.robot, driver, True)
            if camera is not None:
                camera.publish_from(driver)
            return done

    def worker() -> None:
        while True:
            item = work.get()
            if item is None:
                return
            if item[0] == "move":
                msg = item[1]
                moving.set()
                start = time.monotonic()
                try:
                    with lock:
                        ok = driver.moveL([float(x) for x in msg.pose], msg.speed or s.speed, msg.acceleration or 0.5)
                        if camera is not None:
                            camera.publish_from(driver)
                    answer(msg.command_id, bool(ok), "" if ok else "stopped: the move was stopped",
                           time.monotonic() - start)
                except Exception as e:  # a driver failure must answer, not kill the gateway
                    log.exception("move %d failed", msg.command_id)
                    answer(msg.command_id, False, f"driver error: {e}")
                finally:
                    moving.clear()
                continue
            cmd = item[1]
            moving.set()
            started = time.monotonic_ns()
            try:
                with lock:
                    result = grasp_place(Recording(), cmd.g_t.astype(float), cmd.p_p.astype(float), motion, cmd.speed,
                                         should_stop=lambda: stops["last_ns"] >= started)
                    if result.ok and hasattr(driver, "settle"):
                        driver.settle(0.25)
                    if camera is not None:
                        camera.publish_from(driver)
            except Exception as e:  # a driver failure must answer, not kill the gateway
                log.exception("command %d failed", cmd.command_id)
                result = None
                answer(cmd.command_id, False, f"driver error: {e}")
                counts["failed"] += 1
            finally:
                moving.clear()
            if result is not None:
                counts["ok" if result.ok else "failed"] += 1
                answer(cmd.command_id, result.ok, result.error, result.duration_s)

    thread = threading.Thread(target=worker, name="gateway motion", daemon=True)
    thread.start()
    subs = [session.declare_subscriber(keys.robot(s.run, s.robot, "command"), on_command),
            session.declare_subscriber(keys.robot(s.run, s.robot, "stop"), on_stop),
            session.declare_subscriber(keys.robot(s.run, s.robot, "move"), on_move)]
    if hasattr(driver, "reset"):
        subs.append(session.declare_queryable(keys.robot(s.run, s.robot, "reset"), on_reset))
    metrics = MetricsPublisher(session, s.run, "gateway", s.worker)
    config = ConfigAnnouncement(session, s.run, "gateway", s.worker, s.model_dump(mode="json"))
    token = declare_presence(session, s.run, "gateway", s.worker)  # alive = listening
    period = 1.0 / max(s.state_hz, 0.1)
    try:
        while not stop.wait(period):
            if not moving.is_set() and lock.acquire(blocking=False):  # during a move the worker owns the driver
                try:
                    last["state"] = _pose_state(s.robot, driver, False)
                    if camera is not None and camera.due():
                        camera.publish_from(driver)
                finally:
                    lock.release()
            state = last.get("state")
            if state is not None:
                state.moving = moving.is_set()
                state_pub.put(state)
            metrics.maybe(counts)
        return counts
    finally:
        driver.stopL()
        work.put(None)
        thread.join(30)
        for sub in subs:
            sub.undeclare()
        results.close()
        state_pub.close()
        if camera is not None:
            camera.close()
        watcher.close()
        metrics.close()
        config.close()
        del token
        close_session(session)
        close_driver()
