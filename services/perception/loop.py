"""The perception service: camera frames → s_t on ``perception/<cam>/state``, one per usable frame.

Folds keep their corners' identities from frame to frame (LK tracking, `common.perception`). While the
watched robot executes a command, frames are not tracked (the moving layer would drag the points under
it along, measured: p3 3.6 cm off after a diagonal fold); the first frame after its result
(``robot/<robot>/result``) is tracked from the last one before, and the grasped point takes that
command's placement point. ``perception/<cam>/detect`` (a queryable) starts over: the next frame is
detected and numbered afresh (the start of an episode) and the query is answered with its state.
Every state passes the plausibility gates (`common.perception.gates`) or goes out with the reasons it
failed them, which nothing acts on; a refused frame is not tracked from.
Flattening is detected afresh in every frame. A frame without a cloth in view (the arm over it) is
counted and skipped; a camera that goes away is reported and reopened, never a crash.
"""

from __future__ import annotations

import logging
import threading
import time
from typing import Any

import numpy as np
import zenoh

from common.bus import keys
from common.bus.camera import CameraPublisher
from common.bus.config import close_session, open_session
from common.bus.lifecycle import ConfigAnnouncement, MetricsPublisher
from common.bus.liveliness import declare_presence
from common.bus.messages import MessageError, PerceptionState, RobotCommand, RobotResult, decode
from common.bus.pubsub import LatestSender
from common.perception import gates
from common.perception.camera import CameraModel
from common.perception.endpoints import NoCloth
from common.perception.handeye import read_camera_pose
from common.perception.state import StateBuilder
from common.perception.tracking import EndpointTracker
from common.tasks import task_spec
from services.perception.settings import PerceptionSettings
from services.perception.sources import (
    BusSource,
    McapSource,
    RealSenseSource,
    SourceError,
    VideoSource,
    load_intrinsics,
)

log = logging.getLogger(__name__)


def open_source(s: PerceptionSettings, session: zenoh.Session):
    if s.source == "bus":
        return BusSource(session, s.run, s.camera)
    if s.source == "mcap":
        return McapSource(s.device, s.run, s.camera)
    if s.camera_pose is None:
        raise ValueError(f"the {s.source} source needs --camera-pose (the file `hgcr calibrate` writes)")
    T = read_camera_pose(s.camera_pose)
    if s.source == "realsense":
        return RealSenseSource(s.device, T)
    if s.intrinsics is None:
        raise ValueError("the video source needs --intrinsics (a JSON file with K, D, width, height)")
    K, D, w, h = load_intrinsics(s.intrinsics)
    return VideoSource(s.device or "0", CameraModel(K, T, w, h, D), s.table_depth)


class Perceiver:
    """Frame by frame: detect or track, apply the placement rule, build s_t."""

    def __init__(self, task: str) -> None:
        self.spec = task_spec(task)
        self.builder: StateBuilder | None = None
        self.tracker = EndpointTracker()
        self.started = False
        self.renumber = threading.Event()
        self.placements: list[tuple[int, np.ndarray, int, int]] = []
        """(p_g, p_p, command id, result time): applied to the first frame taken after the result."""
        self.last_placed = -1
        self.moving = False
        """Between a robot command and its result: frames are not tracked (the moving layer would drag
        the points under it along); the next frame after the result is tracked from the last one before."""
        self._lock = threading.Lock()
        self.trusted: np.ndarray | None = None
        """The endpoints of the last frame that passed every gate."""

    def begin_move(self) -> None:
        with self._lock:
            self.moving = True

    def placed(self, p_g: int, p_p: np.ndarray, command_id: int, result_ns: int) -> None:
        with self._lock:
            self.placements.append((p_g, np.asarray(p_p, float), command_id, result_ns))

    def _due(self, frame_ns: int) -> list[tuple[int, np.ndarray, int, int]]:
        with self._lock:
            due = [p for p in self.placements if p[3] < frame_ns]
            self.placements = [p for p in self.placements if p[3] >= frame_ns]
            if due:
                self.moving = False
        return due

    def frame(self, rgb: np.ndarray, depth: np.ndarray, model: CameraModel, frame_ns: int):
        """(state, fresh, reasons) of a frame, or None for a frame taken while the robot moves. A state
        with reasons failed a plausibility gate (`common.perception.gates`): it is reported, and
        nothing is tracked from it."""
        if self.builder is None or self.builder.camera is not model:
            self.builder = StateBuilder(self.spec, model)
        due = self._due(frame_ns)
        fresh = not self.started or self.renumber.is_set() or self.spec.name == "flatten"
        if self.moving and not fresh:
            return None
        if fresh:
            seen = self.builder.measure(rgb, depth)
        else:
            self.tracker.update(rgb)
            for p_g, p_p, _, _ in due:
                if p_g >= 0:  # a failed action moved nothing to p_p
                    self.tracker.placed(p_g, model.project(p_p[None])[0])
            seen = self.builder.measure(rgb, depth, pixels=self.tracker.pixels)
        # the jump gate compares with the last trusted frame only while no action ran since
        still = not fresh and not due and self.trusted is not None
        reasons = gates.check(seen, self.spec.name, previous=self.trusted if still else None)
        if due:  # (applied to the tracker above: a later trusted frame includes them)
            self.last_placed = max(self.last_placed, max(p[2] for p in due))
        if reasons:
            return seen, fresh, reasons
        if fresh:
            self.renumber.clear()
        self.tracker.start(rgb, seen.pixels)
        self.trusted = seen.endpoints.copy()
        self.started = True
        return seen, fresh, []


def run(s: PerceptionSettings, stop: threading.Event) -> dict[str, Any]:
    session = open_session()
    perceiver = Perceiver(s.task)
    counts = {"frames": 0, "states": 0, "no_cloth": 0, "during_moves": 0, "source_errors": 0, "placements": 0,
              "refused": 0}
    out = LatestSender(session, keys.perception_state(s.run, s.camera))
    commands: dict[int, RobotCommand] = {}
    fresh_state: dict[str, Any] = {}
    fresh_ready = threading.Condition()

    def on_command(sample: zenoh.Sample) -> None:
        try:
            cmd = decode(sample.payload.to_bytes(), RobotCommand)
        except MessageError:
            return
        commands[cmd.command_id] = cmd
        perceiver.begin_move()
        for old in [c for c in commands if c < cmd.command_id - 50]:
            del commands[old]

    def on_result(sample: zenoh.Sample) -> None:
        try:
            res = decode(sample.payload.to_bytes(), RobotResult)
        except MessageError:
            return
        cmd = commands.get(res.command_id)
        if cmd is not None:  # a failed action still ends: the next state is the cloth as it lies
            perceiver.placed(cmd.p_g if res.ok else -1, cmd.p_p, res.command_id, res.t)
            counts["placements"] += 1

    def on_detect(query: zenoh.Query) -> None:
        """Detect afresh at the next frame and answer with its state (inside the callback: a query is
        answered before its callback returns)."""
        with fresh_ready:
            before = fresh_state.get("n", 0)
            perceiver.renumber.set()
            if not fresh_ready.wait_for(lambda: fresh_state.get("n", 0) > before, timeout=10.0):
                query.reply_err(b"no frame with the cloth in view within 10 s")
                return
            payload = fresh_state["payload"]
        query.reply(keys.perception_detect(s.run, s.camera), payload)

    subs: list[zenoh.Subscriber | zenoh.Queryable] = [
            session.declare_subscriber(keys.robot(s.run, s.robot, "command"), on_command),
            session.declare_subscriber(keys.robot(s.run, s.robot, "result"), on_result),
            session.declare_queryable(keys.perception_detect(s.run, s.camera), on_detect)]
    metrics = MetricsPublisher(session, s.run, "perception", s.worker)
    config = ConfigAnnouncement(session, s.run, "perception", s.worker, s.model_dump(mode="json"))
    token = declare_presence(session, s.run, "perception", s.worker)
    # a camera read here is put on the bus too (a bus camera is already there)
    frames_out = CameraPublisher(session, s.run, s.camera, s.publish_hz) if s.source != "bus" and s.publish_hz else None
    counts["frames_published"] = 0
    source = None
    try:
        while not stop.is_set():
            if source is None:
                try:
                    source = open_source(s, session)
                except SourceError as e:
                    counts["source_errors"] += 1
                    log.warning("camera %s: %s; retrying in %.0f s", s.camera, e, s.retry_s)
                    stop.wait(s.retry_s)
                    continue
            try:
                frame = source.read(timeout=1.0)
            except SourceError as e:
                if s.source != "bus":  # a bus camera that is quiet is waited for; a device is reopened
                    counts["source_errors"] += 1
                    log.warning("camera %s: %s; reopening", s.camera, e)
                    source.close()
                    source = None
                    stop.wait(s.retry_s)
                continue
            model = source.model
            if model is None:
                continue  # the bus source's intrinsics have not come yet
            counts["frames"] += 1
            if frames_out is not None and frames_out.due():
                frames_out.publish(frame.rgb, frame.depth, model.K, model.T_base_cam, model.D, model.depth_scale)
                counts["frames_published"] += 1
            try:
                got = perceiver.frame(frame.rgb, frame.depth, model, frame.t_ns or time.time_ns())
            except NoCloth as e:  # said on the bus, as a refused state: the robot holds and says why
                counts["no_cloth"] += 1
                log.warning("frame %d: no cloth: %s", frame.seq, e)
                spec = task_spec(s.task)
                out.put(PerceptionState(cam=s.camera, task=s.task, frame_seq=frame.seq,
                                        state=np.zeros(spec.state_dim, np.float32),
                                        endpoints=np.zeros((spec.endpoints, 3), np.float32), f_t=0.0,
                                        placed=perceiver.last_placed, reasons=[f"no cloth: {e}"], quality=0.0))
                metrics.maybe(counts)
                continue
            if got is None:
                counts["during_moves"] += 1
                continue
            seen, fresh, reasons = got
            msg = PerceptionState(cam=s.camera, task=s.task, frame_seq=frame.seq, state=seen.state,
                                  endpoints=seen.endpoints.astype(np.float32), f_t=float(seen.f_t),
                                  placed=perceiver.last_placed, reasons=reasons,
                                  quality=0.0 if reasons else float(np.clip(seen.quality, 0.0, 1.0)))
            payload = out.put(msg)
            counts["states"] += 1
            if reasons:
                counts["refused"] += 1
                log.warning("frame %d refused: %s", frame.seq, "; ".join(reasons))
            if fresh:
                with fresh_ready:
                    fresh_state.update(n=fresh_state.get("n", 0) + 1, payload=payload)
                    fresh_ready.notify_all()
            metrics.maybe(counts)
        return counts
    finally:
        if source is not None:
            source.close()
        if frames_out is not None:
            frames_out.close()
        for sub in subs:
            sub.undeclare()
        out.close()
        metrics.close()
        config.close()
        del token
        close_session(session)
