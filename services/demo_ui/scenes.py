"""Where a person's clicks act: the simulated cloth (`SimScene`) or a robot cell on the bus (`RobotScene`).

A scene gives the env the episode runs in (``reset(seed)``, ``step(action)``, ``endpoints``, ``t_max``),
the camera model that maps pixels to the robot base frame, and the newest colour and depth image.
"""

from __future__ import annotations

import logging
import threading
import time

import numpy as np

from common.perception.camera import CameraModel

log = logging.getLogger(__name__)


class SimScene:
    """The cloth env and the simulated overhead camera the env's camera path uses."""

    def __init__(self, task: str, mode: str) -> None:
        from common.sim.camera import SimCamera
        from common.sim.env import ClothEnv

        self.env = ClothEnv(task, mode)
        self.camera = SimCamera.overhead(self.env.world.config)
        self.model = CameraModel(self.camera.K, self.camera.T_base_cam, self.camera.width, self.camera.height)
        self.where = "the cloth simulator"

    def frame(self) -> tuple[np.ndarray, np.ndarray | None]:
        return self.camera.render(self.env.world.nodes(), self.env.world.faces)

    def close(self) -> None:
        self.env.close()


class RobotScene:
    """A robot through its gateway (`RobotEnv`: commands out, perception states in) and the cell's camera
    frames on ``camera/<cam>/{color,depth,info}`` (the simulated UR5e's gateway publishes them). The
    demo page is then the commander the gateway waits for (liveliness kind ``robot``)."""

    def __init__(self, session, run: str, task: str, mode: str, robot: str, cam: str = "top",
                 reset: str = "sim", reset_wait: float = 30.0, info_timeout: float = 20.0) -> None:
        from common.bus import keys
        from common.bus.liveliness import declare_presence
        from common.robot.bus_env import RobotEnv

        self._lock = threading.Lock()
        self._latest: dict[str, bytes] = {}
        self._subs = [session.declare_subscriber(keys.camera(run, cam, stream), self._keep(stream))
                      for stream in ("color", "depth", "info")]
        self.model = self._await_info(info_timeout, keys.camera(run, cam, "info"))
        self.token = declare_presence(session, run, "robot", f"demo-ui-{robot}")
        self.env = RobotEnv(session, run, task, mode, robot, cam, reset=reset, reset_wait=reset_wait,
                            holder=f"demo-ui-{robot}")
        self.where = f"robot {robot} (camera {cam}, run {run})"

    def _keep(self, stream: str):
        def handler(sample) -> None:
            with self._lock:
                self._latest[stream] = sample.payload.to_bytes()
        return handler

    def _await_info(self, timeout: float, key: str) -> CameraModel:
        from common.bus.messages import CameraInfo, MessageError, decode

        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            with self._lock:
                payload = self._latest.get("info")
            if payload is not None:
                try:
                    info = decode(payload, CameraInfo)
                    return CameraModel(info.K, info.T_base_cam, info.width, info.height, D=info.D)
                except MessageError as e:
                    log.warning("bad camera info on %s: %s", key, e)
            time.sleep(0.1)
        raise ConnectionError(f"no camera info on {key} within {timeout:.0f} s: the page needs the cell's camera "
                              f"frames on the bus (the sim gateway publishes them)")

    def frame(self) -> tuple[np.ndarray, np.ndarray | None]:
        from common.bus.frames import FrameError, decode_color, decode_depth
        from common.bus.messages import CameraFrame, MessageError, decode

        with self._lock:
            color, depth = self._latest.get("color"), self._latest.get("depth")
        rgb = np.full((self.model.height, self.model.width, 3), 90, np.uint8)
        d = None
        try:
            if color is not None:
                frame = decode(color, CameraFrame)
                rgb = decode_color(frame.data, frame.width, frame.height)
            if depth is not None:
                frame = decode(depth, CameraFrame)
                d = decode_depth(frame.data, frame.width, frame.height)
        except (MessageError, FrameError) as e:
            log.warning("bad camera frame: %s", e)
        return rgb, d

    def close(self) -> None:
        self.env.close()
        self.token.undeclare()
        for sub in self._subs:
            sub.undeclare()
