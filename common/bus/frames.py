"""Camera frames as they travel on the bus: colour as PNG (or JPEG), depth as 16-bit PNG.

OpenCV is the codec, imported on the first frame: the bus itself (every service imports it) never
loads it, only a process that encodes or decodes a frame does."""

from __future__ import annotations

from typing import Any

import numpy as np


def _cv2() -> Any:
    import cv2

    return cv2


class FrameError(ValueError):
    """A frame that cannot be decoded (the text says why)."""


def encode_color(rgb: np.ndarray, fmt: str = "png", quality: int = 90) -> bytes:
    cv2 = _cv2()
    bgr = cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)
    ok, buf = cv2.imencode(".png" if fmt == "png" else ".jpg", bgr,
                           [] if fmt == "png" else [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise FrameError("colour frame could not be encoded")
    return buf.tobytes()


def encode_depth(depth: np.ndarray) -> bytes:
    cv2 = _cv2()
    if depth.dtype != np.uint16:
        raise FrameError(f"depth must be uint16, got {depth.dtype}")
    ok, buf = cv2.imencode(".png", depth)
    if not ok:
        raise FrameError("depth frame could not be encoded")
    return buf.tobytes()


def decode_color(data: bytes, width: int, height: int) -> np.ndarray:
    cv2 = _cv2()
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    if img is None:
        raise FrameError("colour frame is not a readable PNG/JPEG")
    if img.shape[:2] != (height, width):
        raise FrameError(f"colour frame is {img.shape[1]}×{img.shape[0]}, its message says {width}×{height}")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def decode_depth(data: bytes, width: int, height: int) -> np.ndarray:
    cv2 = _cv2()
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if img is None or img.dtype != np.uint16 or img.ndim != 2:
        raise FrameError("depth frame is not a 16-bit single-channel PNG")
    if img.shape != (height, width):
        raise FrameError(f"depth frame is {img.shape[1]}×{img.shape[0]}, its message says {width}×{height}")
    return img
