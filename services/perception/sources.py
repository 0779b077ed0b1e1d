"""Camera sources behind one small interface: read the next frame, the latest one, the intrinsics.

- `BusSource`: ``camera/<cam>/{color,depth,info}`` on the bus (the sim driver's camera, or a camera
  served by another host), colour and depth paired by their ``seq``;
- `RealSenseSource`: a RealSense D435i through ``pyrealsense2``, depth aligned to colour, the colour
  stream's intrinsics;
- `VideoSource`: an OpenCV ``VideoCapture`` device or file (colour only; depth is the table's);
- `McapSource`: the camera channels of an MCAP log, in log order.

A source that cannot deliver raises `SourceError`; the service reports it and reopens the source.
"""

from __future__ import annotations

import json
import logging
import queue
import threading
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import zenoh

from common.bus import keys
from common.bus.frames import FrameError, decode_color, decode_depth
from common.bus.messages import CameraFrame, CameraInfo, MessageError, decode
from common.perception.camera import CameraModel

log = logging.getLogger(__name__)


class SourceError(RuntimeError):
    """The camera is gone or delivers nothing usable; the text says which."""


@dataclass
class Frame:
    seq: int
    rgb: np.ndarray
    depth: np.ndarray
    """uint16, in units of the camera model's depth_scale."""
    t_ns: int


class FramePairs:
    """Colour and depth messages of one frame (same ``seq``) joined into a `Frame`; a half whose other
    half never comes is forgotten after a few frames."""

    def __init__(self) -> None:
        self._parts: dict[int, dict[str, CameraFrame]] = {}

    def add(self, msg: CameraFrame) -> Frame | None:
        parts = self._parts.setdefault(msg.seq, {})
        parts[msg.stream] = msg
        if len(parts) < 2:
            for old in [seq for seq in self._parts if seq < msg.seq - 8]:
                del self._parts[old]
            return None
        del self._parts[msg.seq]
        c, d = parts["color"], parts["depth"]
        return Frame(msg.seq, decode_color(c.data, c.width, c.height), decode_depth(d.data, d.width, d.height),
                     max(c.t, d.t))


class BusSource:
    def __init__(self, session: zenoh.Session, run: str, cam: str) -> None:
        self.cam = cam
        self.model: CameraModel | None = None
        self.bad = 0
        self._pairs = FramePairs()
        self._frames: queue.Queue[Frame] = queue.Queue(maxsize=4)
        self._lock = threading.Lock()
        self._subs = [session.declare_subscriber(keys.camera(run, cam, "info"), self._on_info),
                      session.declare_subscriber(keys.camera(run, cam, "color"), self._on_frame),
                      session.declare_subscriber(keys.camera(run, cam, "depth"), self._on_frame)]

    def _on_info(self, sample: zenoh.Sample) -> None:
        try:
            info = decode(sample.payload.to_bytes(), CameraInfo)
        except MessageError as e:
            self.bad += 1
            log.warning("bad camera_info: %s", e)
            return
        self.model = CameraModel(info.K, info.T_base_cam, info.width, info.height, info.D)

    def _on_frame(self, sample: zenoh.Sample) -> None:
        try:
            msg = decode(sample.payload.to_bytes(), CameraFrame)
        except MessageError as e:
            self.bad += 1
            log.warning("bad camera frame: %s", e)
            return
        try:
            with self._lock:
                frame = self._pairs.add(msg)
        except FrameError as e:
            self.bad += 1
            log.warning("camera frame %d skipped: %s", msg.seq, e)
            return
        if frame is None:
            return
        try:
            self._frames.put_nowait(frame)
        except queue.Full:  # the newest wins: drop the oldest waiting frame
            try:
                self._frames.get_nowait()
            except queue.Empty:
                pass
            self._frames.put_nowait(frame)

    def read(self, timeout: float = 5.0) -> Frame:
        try:
            return self._frames.get(timeout=timeout)
        except queue.Empty:
            raise SourceError(f"no frame on {self.cam} for {timeout:.0f} s") from None

    def close(self) -> None:
        for sub in self._subs:
            sub.undeclare()


class VideoSource:
    """An OpenCV VideoCapture device or file; the depth of every pixel is the table's (``table_depth``)."""

    def __init__(self, device: str, model: CameraModel, table_depth: float) -> None:
        import cv2

        self.cv2 = cv2
        self.cap = cv2.VideoCapture(int(device) if device.isdigit() else device)
        if not self.cap.isOpened():
            raise SourceError(f"cannot open video source {device!r}")
        self.model, self.table_mm = model, int(round(table_depth / model.depth_scale))
        self.seq = 0

    def read(self, timeout: float = 5.0) -> Frame:
        ok, bgr = self.cap.read()
        if not ok:
            raise SourceError("the video source delivered no frame (unplugged, or the file ended)")
        self.seq += 1
        rgb = self.cv2.cvtColor(bgr, self.cv2.COLOR_BGR2RGB)
        return Frame(self.seq, rgb, np.full(rgb.shape[:2], self.table_mm, np.uint16), 0)

    def close(self) -> None:
        self.cap.release()


class RealSenseSource:
    """A RealSense D435i: colour and depth at 640×480, depth aligned to colour."""

    def __init__(self, serial: str, T_base_cam: np.ndarray, fps: int = 30) -> None:
        try:
            import pyrealsense2 as rs
        except ImportError:
            raise SourceError("the realsense source needs pyrealsense2 (pip install pyrealsense2)") from None
        self.rs = rs
        self.pipe = rs.pipeline()
        cfg = rs.config()
        if serial:
            cfg.enable_device(serial)
        cfg.enable_stream(rs.stream.color, 640, 480, rs.format.rgb8, fps)
        cfg.enable_stream(rs.stream.depth, 640, 480, rs.format.z16, fps)
        try:
            profile = self.pipe.start(cfg)
        except RuntimeError as e:
            raise SourceError(f"cannot start the RealSense {serial or '(first found)'}: {e}") from None
        self.align = rs.align(rs.stream.color)
        intr = profile.get_stream(rs.stream.color).as_video_stream_profile().get_intrinsics()
        K = np.array([[intr.fx, 0, intr.ppx], [0, intr.fy, intr.ppy], [0, 0, 1]])
        scale = profile.get_device().first_depth_sensor().get_depth_scale()
        self.model = CameraModel(K, T_base_cam, intr.width, intr.height, np.asarray(intr.coeffs), scale)
        self.seq = 0

    def read(self, timeout: float = 5.0) -> Frame:
        try:
            frames = self.align.process(self.pipe.wait_for_frames(int(timeout * 1000)))
        except RuntimeError as e:
            raise SourceError(f"the RealSense delivered no frame: {e}") from None
        color, depth = frames.get_color_frame(), frames.get_depth_frame()
        self.seq += 1
        return Frame(self.seq, np.asanyarray(color.get_data()).copy(), np.asanyarray(depth.get_data()).copy(), 0)

    def close(self) -> None:
        self.pipe.stop()


class McapSource:
    """Camera frames from a log (the bus source's channels, recorded), then SourceError at its end."""

    def __init__(self, path: str, run: str, cam: str) -> None:
        from common.mcaplog.reader import LogReader

        if not Path(path).is_file():
            raise SourceError(f"log {path} does not exist")
        self._it = iter(LogReader(path, f"hgcr/*/camera/{cam}/**"))
        self.model: CameraModel | None = None
        self._pairs = FramePairs()

    def read(self, timeout: float = 5.0) -> Frame:
        for m in self._it:
            try:
                msg = decode(m.payload)
            except MessageError:
                continue
            if isinstance(msg, CameraInfo):
                self.model = CameraModel(msg.K, msg.T_base_cam, msg.width, msg.height, msg.D)
                continue
            try:
                frame = self._pairs.add(msg)
            except FrameError as e:
                log.warning("logged frame %d skipped: %s", msg.seq, e)
                continue
            if frame is not None:
                return frame
        raise SourceError("the log has no more camera frames")

    def close(self) -> None:
        pass


def load_intrinsics(path: Path) -> tuple[np.ndarray, np.ndarray, int, int]:
    """(K, D, width, height) from a JSON file ``{"K": 3×3, "D": [...], "width": W, "height": H}``."""
    try:
        d = json.loads(Path(path).read_text())
        return np.asarray(d["K"], float).reshape(3, 3), np.asarray(d.get("D", [0] * 5), float), int(d["width"]), \
            int(d["height"])
    except (OSError, json.JSONDecodeError, KeyError, ValueError) as e:
        raise ValueError(f"intrinsics file {path}: {e}") from None
