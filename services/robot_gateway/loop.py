"""The robot gateway: commands in, motion on the driver, results and state out, stop at any time.

Inputs: ``robot/<robot>/command`` and ``move`` (validated before anything moves: `common.robot.safety`;
a payload that does not decode is answered too, with the id it carries if any), ``robot/<robot>/stop``
(ends the running move at once, drops what is admitted and latches), the queryables ``lease`` (one
commander at a time: `common.robot.lease`) and ``resume`` (the lease holder clears the latch), and the
liveliness of the lease holder (kind ``robot``): when it leaves, or its lease expires, during a move,
the move is stopped and the stop latched. At most one command is admitted at a time: a second while
one runs is refused, not queued, and the lease, the latch and the command's age are checked again
when it starts. Outputs: ``robot/<robot>/result`` (ok, or an error naming the reason),
``robot/<robot>/state`` at ``--state-hz``, ``metrics/gateway/<robot>``. Commands run on a worker
thread, so stops and state never wait for a move. The rules are docs/real-robot.md's.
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
from common.robot.driver import TOOL_DOWN
from common.robot.lease import LeaseBook
from common.robot.motion import MotionConfig, grasp_place
from common.robot.safety import CommandChecker, wrist_flip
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
    from common.sim.engine import SimConfig
    from common.sim.env import ClothEnv

    env = ClothEnv(s.task, sim=SimConfig.for_task(s.task, s.engine))
    env.reset(seed=s.seed)
    sim = SimDriver(env.world, env, board=Board() if s.board else None)

    def close() -> None:
        sim.close()
        env.close()

    return sim, close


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


UINT64_MAX = 2**64 - 1


def _parameters(query: zenoh.Query) -> dict[str, str]:
    """A query's ``?a=1;b`` parameters (a bare name maps to "")."""
    return dict(query.parameters)  # type: ignore[call-overload]  # iterable of pairs; zenoh's stub has no __iter__


def _raw_id(payload: bytes) -> int:
    """The command id an undecodable payload carries, if it is one a result can carry; else 0."""
    try:
        raw = msgpack.unpackb(payload)
        cid = raw.get("command_id", 0) if isinstance(raw, dict) else 0
        return cid if isinstance(cid, int) and not isinstance(cid, bool) and 0 <= cid <= UINT64_MAX else 0
    except Exception:  # not even msgpack: nothing to answer to but the log
        return 0


def run(s: GatewaySettings, stop: threading.Event) -> dict[str, Any]:
    driver, close_driver = make_driver(s)
    checker = CommandChecker(s.limits(), task=s.task)
    motion = MotionConfig(speed=s.speed, retreat=s.retreat)
    session = open_session()
    counts = {"commands": 0, "ok": 0, "refused": 0, "failed": 0, "stops": 0, "undecodable": 0, "cancelled": 0,
              "resumes": 0, "leases": 0}
    results = ReliableSender(session, keys.robot(s.run, s.robot, "result"))
    state_pub = LatestSender(session, keys.robot(s.run, s.robot, "state"))
    work: queue.Queue[tuple | None] = queue.Queue()
    camera = SimFrames(session, s) if hasattr(driver, "frames") else None
    moving = threading.Event()
    lock = threading.Lock()  # the driver is used by the worker, the state loop and the stop handler
    book = LeaseBook()
    gate = threading.Lock()  # the lease, the latch and the one command slot change together
    slot: dict[str, Any] = {"id": None}  # the one command admitted and not yet answered
    latch: dict[str, Any] = {}  # set by a stop: {"reason", "since"}; cleared by the holder's resume

    def answer(command_id: int, ok: bool, error: str = "", duration: float = 0.0, refused: bool = False) -> None:
        results.put(RobotResult(robot=s.robot, command_id=min(max(int(command_id), 0), UINT64_MAX), ok=ok,
                                duration_s=duration, error=error[:4096], refused=refused))
        if not ok:
            log.warning("command %d: %s", command_id, error)

    def latched() -> str:
        if not latch:
            return ""
        return (f"stopped: a stop is latched ({latch['reason']}, {time.monotonic() - latch['since']:.0f} s ago); "
                f"the lease holder resumes with robot/{s.robot}/resume")

    def holder_alive(holder: str) -> bool:
        return f"{s.commander}/{holder}" in watcher.alive

    def may_run(holder: str) -> str:
        """'' if a command of ``holder`` may start now: no latch, and its lease is live (caller holds gate)."""
        return latched() or book.check(holder, time.monotonic()) or (
            "" if holder_alive(holder) else f"the lease holder {holder!r} has no liveliness token any more")

    def admit(sample: zenoh.Sample, kind, what: str, check) -> None:
        """Decode, check (robot id, latch, lease, the one slot, the safety checks) and hand to the worker,
        or answer why not. Only an admitted command uses up its id."""
        payload = sample.payload.to_bytes()
        counts["commands"] += 1
        try:
            msg = decode(payload, kind)
        except MessageError as e:
            counts["undecodable"] += 1
            counts["refused"] += 1
            answer(_raw_id(payload), False, f"not a valid {what}: {e}", refused=True)
            return
        with gate:
            why = "" if msg.robot == s.robot else f"{what} for robot {msg.robot!r}, this gateway drives {s.robot!r}"
            why = why or may_run(msg.holder)
            if not why and slot["id"] is not None:
                why = (f"busy: command {slot['id']} has not finished; one command at a time (send the next "
                       "after its result)")
            why = why or check(msg)
            if not why:
                checker.accept(msg.command_id)
                slot["id"] = msg.command_id
        if why:
            counts["refused"] += 1
            answer(msg.command_id, False, why, refused=True)
            return
        work.put((what, msg))

    def reachable(poses: dict[str, list[float]]) -> str:
        """'' if the driver's inverse kinematics reaches every named pose (none to ask: '')."""
        ask = getattr(driver, "isPoseWithinSafetyLimits", None)
        if ask is None:
            return ""
        ik = getattr(driver, "getInverseKinematics", None)
        with lock:
            for name, pose in poses.items():
                if not ask(pose):
                    return (f"{name} {np.round(pose[:3], 3).tolist()} is not reachable within the robot's "
                            "safety limits (its inverse kinematics)")
            if ik is None:
                return ""
            qs = [list(driver.getActualQ())]
            for pose in poses.values():  # each waypoint's solution from the one before: no wrist flip
                qs.append(ik(pose, qs[-1]))
        return wrist_flip(["the tool now", *poses], qs)

    def waypoints(c: RobotCommand) -> dict[str, list[float]]:
        up = np.array([0.0, 0.0, motion.approach_height])
        place = np.array([c.p_p[0], c.p_p[1], max(float(c.p_p[2]), motion.min_place_z)])
        points = {"above g_t": c.g_t + up, "g_t": c.g_t, "p_p": place, "above p_p": place + up}
        return {k: [*map(float, v), *TOOL_DOWN] for k, v in points.items()}

    def on_command(sample: zenoh.Sample) -> None:
        admit(sample, RobotCommand, "command",
              lambda c: checker.check(c.command_id, c.g_t, c.p_p, c.t, c.speed, c.acceleration, task=c.task,
                                      delta=c.delta) or reachable(waypoints(c)))

    def on_move(sample: zenoh.Sample) -> None:
        admit(sample, RobotMove, "move",
              lambda m: checker.check_move(m.command_id, m.pose, m.t, m.speed, m.acceleration)
              or reachable({"pose": [float(x) for x in m.pose]}))

    def on_reset(query: zenoh.Query) -> None:
        """A new start state (``?seed=N``), or with ``?truth`` the cloth's ground-truth state and final
        reward now (a simulated cell's diagonostic); answered in the callback."""
        params = _parameters(query)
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
            if camera is not None:
                camera.publish_from(driver)
        log.info("cloth reset to the start state of seed %d", seed)
        query.reply(keys.robot(s.run, s.robot, "reset"), f'{{"ok": true, "seed": {seed}}}'.encode())

    def on_lease(query: zenoh.Query) -> None:
        """``?holder=H;ttl=S`` takes or renews the robot for H; ``?holder=H;release`` gives it back."""
        params = _parameters(query)
        holder = params.get("holder", "")
        with gate:
            if not holder:  # who holds it (an operator's question, `hgcr robot resume`)
                now = time.monotonic()
                query.reply(keys.robot(s.run, s.robot, "lease"), json.dumps(
                    {"holder": book.current(now), "expires_in_s": max(book.expires - now, 0.0) if book.current(now)
                     else 0.0, "latched": latch.get("reason")}).encode())
                return
            if "release" in params:
                if book.release(holder):
                    log.info("lease released by %s", holder)
                query.reply(keys.robot(s.run, s.robot, "lease"), json.dumps({"holder": book.holder}).encode())
                return
            try:
                ttl = float(params.get("ttl", "10"))
            except ValueError:
                ttl = float("nan")
            before, grants = book.current(time.monotonic()), book.grants
            why = book.acquire(holder, ttl, time.monotonic(), holder_alive(holder))
            if not why and book.grants != grants:  # a new lease: its commands count their ids afresh
                checker.last_id = -1
                counts["leases"] += 1
                log.info("lease granted to %s (before: %s)", holder, before or "nobody")
        if why:
            query.reply_err(why.encode())
            return
        query.reply(keys.robot(s.run, s.robot, "lease"),
                    json.dumps({"holder": holder, "ttl_s": ttl, "latched": bool(latch)}).encode())

    def on_resume(query: zenoh.Query) -> None:
        """The lease holder clears the stop latch; the gripper opens where it is (a cloth held at the
        stop is let go there), so the next action starts with an open gripper."""
        holder = _parameters(query).get("holder", "")
        with gate:
            why = book.check(holder, time.monotonic())
            if not why and moving.is_set():
                why = "the robot is still stopping: resume once it has come to rest"
            was = dict(latch)
            if not why:
                latch.clear()
        if why:
            query.reply_err(f"resume refused: {why}".encode())
            return
        with lock:
            driver.release()
        counts["resumes"] += 1
        log.warning("resumed by %s (the stop was: %s)", holder, was.get("reason", "none"))
        query.reply(keys.robot(s.run, s.robot, "resume"), json.dumps({"ok": True, "was": was.get("reason")}).encode())

    stops = {"last_ns": 0}

    def halt(reason: str) -> None:
        """End the running action (the move running now, stopL, and every later move of it: the latch
        the motion looks at between moves), drop what is admitted and not started, and latch."""
        with gate:
            if not latch:
                latch.update(reason=reason, since=time.monotonic())
            stops["last_ns"] = time.monotonic_ns()
        driver.stopL()
        while True:  # a command admitted but not yet started never starts
            try:
                item = work.get_nowait()
            except queue.Empty:
                break
            if item is None:
                work.put(None)
                break
            counts["cancelled"] += 1
            with gate:
                slot["id"] = None
            answer(item[1].command_id, False, f"cancelled: {reason}", refused=True)

    def on_stop(sample: zenoh.Sample) -> None:
        try:
            msg = decode(sample.payload.to_bytes(), RobotStop)
            reason = msg.reason
        except MessageError as e:
            reason = f"(undecodable stop: {e})"  # a stop is honoured even when it does not decode
        counts["stops"] += 1
        log.warning("stop: %s", reason or "no reason given")
        halt(f"stop: {reason or 'no reason given'}")

    def lease_lost(why: str) -> None:
        """The holder's lease ended without a release (expired, or its token left): stop and latch if
        it was moving the robot."""
        with gate:
            book.release(book.holder or "")
        log.warning("%s", why)
        if moving.is_set() or slot["id"] is not None:
            halt(why)

    def on_presence(event) -> None:
        if event.change == "leave" and event.worker == f"{s.commander}/{book.holder}":
            lease_lost(f"the lease holder {book.holder!r} left")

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
            what, msg = item
            with gate:  # checked again as it starts: a stop, a lease lost, or the time it waited
                why = may_run(msg.holder) or checker.fresh(msg.t)
            if why:
                counts["refused"] += 1
                ok, error, duration = False, why, 0.0
            else:
                ok, error, duration = execute(what, msg)
            with gate:  # free the slot before the answer: the commander's next command may follow at once
                slot["id"] = None
            answer(msg.command_id, ok, error, duration, refused=bool(why))

    def execute(what: str, msg) -> tuple[bool, str, float]:
        """Run one admitted command on the driver: (ok, error, seconds); never raises."""
        moving.set()
        start, started_ns = time.monotonic(), time.monotonic_ns()
        try:
            with lock:
                if what == "move":
                    done = bool(driver.moveL([float(x) for x in msg.pose], msg.speed or s.speed,
                                             msg.acceleration or 0.5))
                    result = (done, "" if done else "stopped: the move was stopped", time.monotonic() - start)
                else:
                    r = grasp_place(Recording(), msg.g_t.astype(float), msg.p_p.astype(float), motion, msg.speed,
                                    should_stop=lambda: stops["last_ns"] >= started_ns)
                    if r.ok and hasattr(driver, "settle"):
                        driver.settle(0.25)
                    result = (r.ok, r.error, r.duration_s)
                if camera is not None:
                    camera.publish_from(driver)
            counts["ok" if result[0] else "failed"] += 1
            return result
        except Exception as e:  # a driver failure must answer, not kill the gateway
            log.exception("%s %d failed", what, msg.command_id)
            counts["failed"] += 1
            return False, f"driver error: {e}", time.monotonic() - start
        finally:
            moving.clear()

    thread = threading.Thread(target=worker, name="gateway motion", daemon=True)
    thread.start()
    subs: list[zenoh.Subscriber | zenoh.Queryable] = [
            session.declare_subscriber(keys.robot(s.run, s.robot, "command"), on_command),
            session.declare_subscriber(keys.robot(s.run, s.robot, "stop"), on_stop),
            session.declare_subscriber(keys.robot(s.run, s.robot, "move"), on_move)]
    subs += [session.declare_queryable(keys.robot(s.run, s.robot, "lease"), on_lease),
             session.declare_queryable(keys.robot(s.run, s.robot, "resume"), on_resume)]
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
            if book.holder is not None and book.current(time.monotonic()) is None:
                lease_lost(f"the lease of {book.holder!r} expired without a renewal")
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
