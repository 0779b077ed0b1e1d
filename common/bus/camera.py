"""A camera's frames on the bus: ``camera/<cam>/{color,depth,info}`` (DROP, the newest wins).

The sim gateway publishes its simulated camera this way, and the perception service publishes a camera
it reads itself (a RealSense, a video device), so that whatever needs images on other processes (the
demo page, the live page, Foxglove, a second perception service) finds them in one place either way.
Colour and depth of one frame carry the same ``seq``.
"""

from __future__ import annotations

import time

import numpy as np
import zenoh

from common.bus import keys
from common.bus.frames import encode_color, encode_depth
from common.bus.messages import CameraFrame, CameraInfo
from common.bus.pubsub import LatestSender


class CameraPublisher:
    """Publishes at most ``hz`` frames per second (`due`) of camera ``cam``: PNG colour, 16-bit PNG depth,
    and the intrinsics and pose beside them."""

    def __init__(self, session: zenoh.Session, run: str, cam: str, hz: float) -> None:
        self.cam, self.period = cam, 1.0 / max(hz, 1e-3)
        self.color = LatestSender(session, keys.camera(run, cam, "color"))
        self.depth = LatestSender(session, keys.camera(run, cam, "depth"))
        self.info = LatestSender(session, keys.camera(run, cam, "info"))
        self.last = 0.0
        self.published = 0

    def due(self) -> bool:
        return time.monotonic() - self.last >= self.period

    def publish(self, rgb: np.ndarray, depth: np.ndarray, K: np.ndarray, T_base_cam: np.ndarray,
                D: np.ndarray | None = None, depth_scale: float = 0.001) -> None:
        """One frame: ``rgb`` (H, W, 3) uint8, ``depth`` (H, W) uint16 in units of ``depth_scale`` metres,
        K, T_base_cam (and D)."""
        h, w = depth.shape
        self.info.put(CameraInfo(cam=self.cam, width=w, height=h, K=np.asarray(K, np.float64),
                                 D=np.zeros(5) if D is None else np.asarray(D, np.float64).ravel(),
                                 T_base_cam=np.asarray(T_base_cam, np.float64)))
        # one seq for both streams of a frame
        self.color.seq = self.depth.seq = self.published
        self.color.put(CameraFrame(cam=self.cam, stream="color", format="png", width=w, height=h,
                                   data=encode_color(rgb)))
        self.depth.put(CameraFrame(cam=self.cam, stream="depth", format="png", width=w, height=h,
                                   data=encode_depth(depth), depth_scale=depth_scale))
        self.published += 1
        self.last = time.monotonic()

    def close(self) -> None:
        for pub in (self.color, self.depth, self.info):
            pub.close()
