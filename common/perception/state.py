"""From a colour + depth frame to the task's state vector s_t, exactly as `common/sim` lays it out.

- Folds: p1..p4 are the cloth's corners going round the square from its (−x, −y) corner, counter-
  clockwise seen from above (the simulator's mesh-corner order on a flat cloth at its start pose).
- Flattening: eight contour points (MMDVS, k = 8) ordered by direction from the contour centre,
  starting at +x and going counter-clockwise (the simulator's 0°, 45°, … octagon order), then the
  contour centre, then f_t.
- f_t: the area of the cloth's outline, projected vertically on the table, over l_s².

Every point is in the robot base frame: pixels are lifted with the depth of the nearest surface
around them and the camera's pose (`CameraModel`).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from common.perception.camera import CameraModel
from common.perception.endpoints import Detection, NoCloth, detect
from common.tasks import CLOTH_SIDE_M, TaskSpec

FIRST_DIRECTION_DEG = {"fold": 180.0, "flatten": -22.5}
"""Where counting starts (counter-clockwise from the centre): p1 is the first corner past 180°, i.e.
the (−x, −y) corner of a cloth turned by less than ±45°; the first octagon point is the one nearest
to +x."""


@dataclass
class Perceived:
    state: np.ndarray
    """s_t, float32, the simulator's layout."""
    endpoints: np.ndarray
    """p_1..p_k (k, 3), base frame."""
    pixels: np.ndarray
    """p_1..p_k (k, 2) in the image."""
    f_t: float
    centre: np.ndarray
    """Contour centre (x, y) and the cloth's median height z."""
    outline: np.ndarray
    """The cloth's outline projected on the table, (N, 2) base-frame x, y."""
    detection: Detection | None = None


def order_by_direction(points_xy: np.ndarray, centre_xy: np.ndarray, start_deg: float) -> np.ndarray:
    """Indices of ``points_xy`` by direction from ``centre_xy``, counter-clockwise from ``start_deg``."""
    d = points_xy - centre_xy
    angle = (np.degrees(np.arctan2(d[:, 1], d[:, 0])) - start_deg) % 360.0
    return np.argsort(angle, kind="stable")


class StateBuilder:
    """Lifts image points to the base frame and assembles s_t for one task and one camera."""

    def __init__(self, task: TaskSpec, camera: CameraModel, side: float = CLOTH_SIDE_M,
                 snap_px: float = 20.0) -> None:
        self.task, self.camera, self.side, self.snap_px = task, camera, side, snap_px

    def snap(self, pixels: np.ndarray, contour: np.ndarray) -> np.ndarray:
        """Tracked points moved onto the nearest corner of the cloth's outline (a vertex of a fine
        Douglas–Peucker polygon) within ``snap_px``: LK keeps identities, the outline gives accuracy
        where the cloth's shape changed under a point. Points farther from every corner stay, unless
        they lie off the cloth (more than ``snap_px`` outside its outline): a point LK lost when the
        whole cloth was dragged kept its last position on bare table, where no corner can be, and
        takes the nearest outline corner no other point holds (the paper's keep-the-last-position
        rule is for points hidden under the gripper, and the frames tracked are taken with the arm
        out of the way)."""
        c = contour.reshape(-1, 1, 2).astype(np.int32)
        corners = cv2.approxPolyDP(c, 0.01 * cv2.arcLength(c, True), True)[:, 0, :].astype(np.float64)
        out = np.asarray(pixels, np.float64).copy()
        held: set[int] = set()
        off: list[int] = []
        for i, p in enumerate(out):
            d = np.linalg.norm(corners - p, axis=1)
            j = int(np.argmin(d))
            if d[j] <= self.snap_px:
                out[i] = corners[j]
                held.add(j)
            elif cv2.pointPolygonTest(c, (float(p[0]), float(p[1])), True) < -self.snap_px:
                off.append(i)
        for i in off:
            free = [j for j in range(len(corners)) if j not in held]
            if not free:
                break
            j = min(free, key=lambda j: float(np.linalg.norm(corners[j] - out[i])))
            out[i] = corners[j]
            held.add(j)
        return out

    def lift(self, near: np.ndarray, uv: np.ndarray) -> np.ndarray:
        """Base-frame points of pixels ``uv`` with the nearest-surface depth map ``near``."""
        h, w = near.shape
        ij = np.clip(np.round(uv).astype(int), 0, [w - 1, h - 1])
        z = near[ij[:, 1], ij[:, 0]].astype(np.float64)
        if np.isnan(z).any():
            raise NoCloth(f"no depth at {int(np.isnan(z).sum())} of {len(z)} cloth pixels")
        return self.camera.deproject(uv, z)

    def outline(self, near: np.ndarray, contour: np.ndarray) -> tuple[np.ndarray, float, np.ndarray]:
        """(outline xy on the table, f_t, centre (x, y, z)) of a contour."""
        pts = self.lift(near, contour.astype(np.float64))
        xy = pts[:, :2]
        area = abs(cv2.contourArea(xy.astype(np.float32)))
        hull = cv2.convexHull(xy.astype(np.float32))
        m = cv2.moments(hull)
        cxy = xy.mean(axis=0) if m["m00"] <= 1e-12 else np.array([m["m10"] / m["m00"], m["m01"] / m["m00"]])
        return xy, area / (self.side * self.side), np.array([cxy[0], cxy[1], float(np.median(pts[:, 2]))])

    def measure(self, rgb: np.ndarray, depth: np.ndarray, pixels: np.ndarray | None = None) -> Perceived:
        """s_t of a frame. ``pixels`` (k, 2): endpoints already known in order (from tracking); without
        them they are detected and numbered by the rule of the module docstring."""
        detection = detect(rgb, self.task.endpoints)
        near = self.camera.surface_depth(depth)
        xy, f_t, centre = self.outline(near, detection.contour)
        if pixels is None:
            pts = self.lift(near, detection.endpoints)
            start = FIRST_DIRECTION_DEG["flatten" if self.task.name == "flatten" else "fold"]
            order = order_by_direction(pts[:, :2], centre[:2], start)
            pixels, ends = detection.endpoints[order], pts[order]
        else:
            pixels = self.snap(pixels, detection.contour) if self.snap_px > 0 else np.asarray(pixels, np.float64)
            ends = self.lift(near, pixels)
        parts = [ends.ravel()] + ([centre] if self.task.name == "flatten" else []) + [[f_t]]
        state = np.concatenate(parts).astype(np.float32)
        return Perceived(state, ends, pixels, float(f_t), centre, xy, detection)
