"""Endpoint tracking between frames: pyramidal Lucas–Kanade with the paper's occlusion rule.

A point LK loses (no solution, a forward–backward error over `fb_max_px`, or a jump beyond
`max_jump_px`) keeps its last position: the paper's rule for points hidden by the end effector. The
grasped point is the exception: after the place it takes the placement point (`placed`), since it is
where the robot left it. Identities never change: index i is p_{i+1} for the whole episode.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np


@dataclass
class TrackResult:
    pixels: np.ndarray
    """(k, 2) positions, in the order the tracker was started with."""
    lost: np.ndarray
    """(k,) bool: the points that kept their last position this frame."""


@dataclass
class EndpointTracker:
    win: int = 31
    """LK window side (pixels)."""
    levels: int = 4
    """Pyramid levels above the full image."""
    fb_max_px: float = 2.0
    max_jump_px: float = 120.0
    _gray: np.ndarray | None = field(default=None, repr=False)
    _pixels: np.ndarray | None = field(default=None, repr=False)

    @staticmethod
    def gray(rgb: np.ndarray) -> np.ndarray:
        return cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY) if rgb.ndim == 3 else rgb

    def start(self, rgb: np.ndarray, pixels: np.ndarray) -> None:
        """Begin from detected endpoints (k, 2) in ``rgb``."""
        self._gray = self.gray(rgb)
        self._pixels = np.asarray(pixels, np.float32).reshape(-1, 2).copy()

    @property
    def pixels(self) -> np.ndarray:
        if self._pixels is None:
            raise RuntimeError("call start() with detected endpoints first")
        return self._pixels.astype(np.float64)

    def update(self, rgb: np.ndarray) -> TrackResult:
        """Follow every point into the next frame ``rgb``."""
        if self._gray is None or self._pixels is None:
            raise RuntimeError("call start() with detected endpoints first")
        gray = self.gray(rgb)
        prev = self._pixels.reshape(-1, 1, 2)
        crit = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01)
        args: dict[str, Any] = dict(winSize=(self.win, self.win), maxLevel=self.levels, criteria=crit)
        nxt, ok, _ = cv2.calcOpticalFlowPyrLK(self._gray, gray, prev, None, **args)
        back, ok_back, _ = cv2.calcOpticalFlowPyrLK(gray, self._gray, nxt, None, **args)
        fb = np.linalg.norm(back[:, 0] - prev[:, 0], axis=1)
        jump = np.linalg.norm(nxt[:, 0] - prev[:, 0], axis=1)
        h, w = gray.shape
        inside = (nxt[:, 0, 0] >= 0) & (nxt[:, 0, 0] < w) & (nxt[:, 0, 1] >= 0) & (nxt[:, 0, 1] < h)
        good = ok[:, 0].astype(bool) & ok_back[:, 0].astype(bool) & (fb <= self.fb_max_px) & (
            jump <= self.max_jump_px) & inside
        out = self._pixels.copy()
        out[good] = nxt[good, 0]
        self._gray, self._pixels = gray, out
        return TrackResult(out.astype(np.float64), ~good)

    def placed(self, index: int, pixel: np.ndarray) -> None:
        """The grasped point ``index`` was released at ``pixel`` (the placement point in the image)."""
        if self._pixels is None:
            raise RuntimeError("call start() with detected endpoints first")
        self._pixels[index] = np.asarray(pixel, np.float32).reshape(2)
