"""A calibrated camera: pinhole intrinsics K, distortion D and its pose T_base_cam in the robot base frame.

Pixels follow OpenCV (x right, y down); camera coordinates x right, y down, z forward; ``T_base_cam``
maps camera coordinates to the robot base frame (metres). Depth images hold the distance along the
optical axis in units of ``depth_scale`` metres, 0 where there is no return.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np


@dataclass
class CameraModel:
    K: np.ndarray
    T_base_cam: np.ndarray
    width: int
    height: int
    D: np.ndarray = field(default_factory=lambda: np.zeros(5))
    depth_scale: float = 0.001

    def __post_init__(self) -> None:
        self.K = np.asarray(self.K, np.float64).reshape(3, 3)
        self.T_base_cam = np.asarray(self.T_base_cam, np.float64).reshape(4, 4)
        self.D = np.asarray(self.D, np.float64).ravel()
        if not np.isfinite(self.K).all() or not np.isfinite(self.T_base_cam).all():
            raise ValueError("camera intrinsics and pose must be finite")

    def normalised(self, uv: np.ndarray) -> np.ndarray:
        """Undistorted normalised image coordinates (N, 2) of pixels (N, 2)."""
        uv = np.asarray(uv, np.float64).reshape(-1, 1, 2)
        if not self.D.any():
            return ((uv[:, 0] - self.K[:2, 2]) / np.diag(self.K)[:2])
        return cv2.undistortPoints(uv, self.K, self.D)[:, 0]

    def deproject(self, uv: np.ndarray, depth_m: np.ndarray) -> np.ndarray:
        """Base-frame points (N, 3) of pixels (N, 2) at optical-axis depths (N,)."""
        xy = self.normalised(uv)
        pc = np.column_stack([xy * np.asarray(depth_m, np.float64)[:, None], depth_m])
        return pc @ self.T_base_cam[:3, :3].T + self.T_base_cam[:3, 3]

    def plane_point(self, uv: np.ndarray, z: float = 0.0) -> np.ndarray:
        """Base-frame points (N, 3) where the rays of pixels (N, 2) meet the horizontal plane at
        height ``z`` (the table top at 0); NaN for a ray that never reaches it (above the horizon)."""
        xy = self.normalised(uv)
        rays = np.column_stack([xy, np.ones(len(xy))]) @ self.T_base_cam[:3, :3].T
        origin = self.T_base_cam[:3, 3]
        with np.errstate(divide="ignore", invalid="ignore"):
            s = (z - origin[2]) / rays[:, 2]
        s = np.where(s > 0, s, np.nan)
        return origin + rays * s[:, None]

    def project(self, points: np.ndarray) -> np.ndarray:
        """Pixels (N, 2) of base-frame points (N, 3)."""
        R, t = self.T_base_cam[:3, :3], self.T_base_cam[:3, 3]
        pc = (np.asarray(points, np.float64).reshape(-1, 3) - t) @ R
        rvec = np.zeros(3)
        uv, _ = cv2.projectPoints(pc.reshape(-1, 1, 3), rvec, np.zeros(3), self.K, self.D)
        return uv[:, 0]

    def surface_depth(self, depth: np.ndarray, window: int = 5) -> np.ndarray:
        """Per pixel, the nearest return (m) in a ``window``² neighbourhood: on a cloth's outline that is
        the cloth (the table lies behind it), on stacked layers the top one; NaN where there is none.
        One min filter per frame, indexed by as many pixels as needed."""
        d = depth.astype(np.float32)
        d[d <= 0] = np.inf
        near = cv2.erode(d, np.ones((window, window), np.uint8))
        near[~np.isfinite(near)] = np.nan
        return near * np.float32(self.depth_scale)
