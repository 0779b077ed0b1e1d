"""`hgcr calibrate`: eye-to-hand calibration through the gateway and the camera on the bus.

The robot (its gateway) takes the tool through ``poses`` poses around ``centre``, tilted by up to
``tilt`` radians about random axes; after each move the first camera frame taken after the result is
searched for the chessboard on the flange, and the robot's reported tool pose is paired with the
board's pose in the camera. `cv2.calibrateHandEye` (eye-to-hand) gives T_base_cam, written to ``out``
for the perception service; the residual says how consistent the poses were. When the camera's own
info carries a pose (a simulated camera), the result is compared with it.
"""

from __future__ import annotations

import queue
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from common.bus import keys
from common.bus.config import close_session, open_session
from common.bus.liveliness import declare_presence
from common.bus.messages import MessageError, RobotMove, RobotResult, RobotState, decode
from common.bus.pubsub import LatestSender
from common.perception.handeye import chessboard_pose, solve_eye_to_hand, transform, write_camera_pose
from common.robot.lease import LeaseClient
from services.perception.sources import BusSource, SourceError


def _pose_matrix(tcp: np.ndarray) -> np.ndarray:
    """RobotState.tcp (x, y, z, qx, qy, qz, qw) → 4×4."""
    x, y, z, w = tcp[3:7]
    R = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                  [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                  [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
    return transform(R, tcp[:3])


def calibration_poses(centre: tuple[float, float, float], n: int, tilt: float, seed: int = 0) -> list[np.ndarray]:
    """Tool poses (x, y, z, rx, ry, rz) around ``centre``: the tool down, tilted about random axes."""
    rng = np.random.default_rng(seed)
    down = cv2.Rodrigues(np.array([np.pi, 0.0, 0.0]))[0]
    out = []
    for _ in range(n):
        axis = rng.normal(size=3)
        R = down @ cv2.Rodrigues(axis / np.linalg.norm(axis) * rng.uniform(0.3, 1.0) * tilt)[0]
        pos = np.asarray(centre) + rng.uniform(-0.04, 0.04, 3)
        out.append(np.concatenate([pos, cv2.Rodrigues(R)[0].ravel()]))
    return out


def calibrate(run: str, robot: str, camera: str, out: Path, poses: int = 12, centre=(-0.35, 0.0, 0.35),
              tilt: float = 0.6, inner: tuple[int, int] = (7, 5), square: float = 0.025,
              speed: float = 0.2, timeout: float = 30.0) -> dict[str, Any]:
    session = open_session()
    token = declare_presence(session, run, "robot", "calibrate")  # the gateway moves only for a commander
    results: queue.Queue[RobotResult] = queue.Queue()
    states: list[RobotState] = []

    def collect(kind, sink):
        def handler(sample):
            try:
                sink(decode(sample.payload.to_bytes(), kind))
            except MessageError:
                pass
        return handler

    subs = [session.declare_subscriber(keys.robot(run, robot, "result"), collect(RobotResult, results.put)),
            session.declare_subscriber(keys.robot(run, robot, "state"), collect(RobotState, states.append))]
    frames = BusSource(session, run, camera)
    mover = LatestSender(session, keys.robot(run, robot, "move"))
    lease = LeaseClient(session, run, robot, "calibrate")
    pairs_tcp, pairs_cam, skipped = [], [], []
    try:
        lease.acquire(timeout)  # the gateway moves only for the holder of its lease
        cid = time.time_ns() // 1_000_000
        for i, pose in enumerate(calibration_poses(centre, poses, tilt)):
            cid += 1
            mover.put(RobotMove(robot=robot, command_id=cid, pose=pose.astype(np.float64), speed=speed,
                                holder=lease.holder))
            deadline = time.monotonic() + timeout
            result = None
            while time.monotonic() < deadline:
                try:
                    r = results.get(timeout=0.5)
                except queue.Empty:
                    continue
                if r.command_id == cid:
                    result = r
                    break
            if result is None or not result.ok:
                raise RuntimeError(f"pose {i}: the gateway did not move there: "
                                   f"{f'no answer within {timeout:.0f} s' if result is None else result.error}")
            frame = None
            while time.monotonic() < deadline:
                try:
                    f = frames.read(timeout=1.0)
                except SourceError:
                    continue
                if f.t_ns > result.t:
                    frame = f
                    break
            state = next((s for s in reversed(states) if s.t > result.t and not s.moving), None)
            if frame is None or state is None or frames.model is None:
                raise RuntimeError(f"pose {i}: no camera frame or robot state after the move")
            T_cam_target = chessboard_pose(frame.rgb, frames.model.K, frames.model.D, inner, square)
            if T_cam_target is None:
                skipped.append(i)
                continue
            pairs_tcp.append(_pose_matrix(np.asarray(state.tcp)))
            pairs_cam.append(T_cam_target)
        solution = solve_eye_to_hand(pairs_tcp, pairs_cam)
        out.parent.mkdir(parents=True, exist_ok=True)
        write_camera_pose(out, solution, camera)
        known = frames.model.T_base_cam if frames.model is not None else None
        report = {"poses": poses, "used": solution.poses, "skipped_no_board": skipped,
                  "residual_mm": round(solution.residual_m * 1000, 3), "residual_deg": round(solution.residual_deg, 3),
                  "T_base_cam": np.round(solution.T_base_cam, 5).tolist(), "out": str(out)}
        if known is not None and not np.allclose(known, np.eye(4)):
            report["error_vs_camera_info_mm"] = round(float(np.linalg.norm(solution.T_base_cam[:3, 3] - known[:3, 3])) * 1000, 3)
            cos = (np.trace(solution.T_base_cam[:3, :3].T @ known[:3, :3]) - 1) / 2
            report["error_vs_camera_info_deg"] = round(float(np.degrees(np.arccos(np.clip(cos, -1, 1)))), 4)
        return report
    finally:
        lease.close()
        for sub in subs:
            sub.undeclare()
        frames.close()
        mover.close()
        del token
        close_session(session)
