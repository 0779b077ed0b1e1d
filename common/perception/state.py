"""From a colour + depth frame to the task's state vector s_t, exactly as `common/sim` lays it out.

- Folds: p1..p4 are the cloth's corners going round the square from its (−x, −y) corner, counter-
  clockwise seen from above (the simulator's mesh-corner order on a flat cloth at its start pose).
- Flattening: eight contour points (MMDVS, k = 8) ordered by direction from the contour centre,
  starting at +x and going counter-clockwise (the simulator's 0°, 45°, … octagon order), then the
  contour centre, then f_t.
- f_t: the area of the cloth's outline, projected vertically on the table, over l_s².

The cloth is segmented first (`common.perception.segment`: the table plane from depth, the table's
colours, heights above the plane) and the paper's edge chain runs on its mask. Every point is in the
robot base frame: pixels are lifted onto the fitted table plane at the robust height of the cloth's top
layer around them, through the camera's pose (`CameraModel`).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from common.perception.camera import CameraModel
from common.perception.endpoints import Detection, detect, refine_corners
from common.perception.segment import Segmentation, SegmentConfig, Segmenter, lift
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
    reasons: list[str] = field(default_factory=list)
    """Why segmentation or lifting cannot be trusted (an occluder on the outline, a depth hole under an
    endpoint, the table moved); `common.perception.gates.check` adds the plausibility gates' reasons."""
    quality: float = 1.0
    """The smallest share, over the endpoints, of the cloth's pixels around one that have a depth
    return (1: every endpoint lifted from a full window; below `SegmentConfig.min_depth_share` refused)."""
    segmentation: Segmentation | None = None


MAX_CORNER_SKEW_DEG = 25.0
"""A fold's four corners seen afresh, on the table: each interior angle within 90° ± this."""


def corner_angles(xy: np.ndarray) -> np.ndarray:
    """Interior angles (degrees) of the polygon ``xy`` (k, 2) at each vertex, in order."""
    prev, nxt = np.roll(xy, 1, axis=0) - xy, np.roll(xy, -1, axis=0) - xy
    cos = (prev * nxt).sum(axis=1) / np.maximum(np.linalg.norm(prev, axis=1) * np.linalg.norm(nxt, axis=1), 1e-12)
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


def order_by_direction(points_xy: np.ndarray, centre_xy: np.ndarray, start_deg: float) -> np.ndarray:
    """Indices of ``points_xy`` by direction from ``centre_xy``, counter-clockwise from ``start_deg``."""
    d = points_xy - centre_xy
    angle = (np.degrees(np.arctan2(d[:, 1], d[:, 0])) - start_deg) % 360.0
    return np.argsort(angle, kind="stable")


class StateBuilder:
    """Lifts image points to the base frame and assembles s_t for one task and one camera."""

    def __init__(self, task: TaskSpec, camera: CameraModel, side: float = CLOTH_SIDE_M,
                 snap_px: float = 20.0, segment_config: SegmentConfig | None = None,
                 height_max: float | None = None) -> None:
        from common.perception.gates import GateLimits

        self.task, self.camera, self.side, self.snap_px = task, camera, side, snap_px
        self.segment_config = segment_config or SegmentConfig()
        kind = "flatten" if task.name == "flatten" else "fold"
        self.height_max = GateLimits().height_max[kind] if height_max is None else height_max
        """Above this (m) a return is not cloth but an occluder (an arm, a hand, a block)."""
        self.segmenter = Segmenter(camera, self.height_max, self.segment_config)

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

    def detect(self, mask: np.ndarray) -> Detection:
        """The paper's edge chain (`common.perception.endpoints.detect`) on the cloth's mask, in the
        mask's bounding box (a margin around it) and returned in the frame's pixels."""
        x, y, w, h = cv2.boundingRect(mask)
        x0, y0 = max(0, x - 8), max(0, y - 8)
        crop = mask[y0:y + h + 8, x0:x + w + 8]
        d = detect(np.repeat(crop[..., None] * np.uint8(255), 3, axis=2), self.task.endpoints)
        shift = np.array([x0, y0])
        d.contour, d.polygon, d.endpoints = d.contour + shift, d.polygon + shift, d.endpoints + shift
        return d

    def lift(self, seg: Segmentation, uv: np.ndarray, height_at: np.ndarray | None = None
             ) -> tuple[np.ndarray, np.ndarray]:
        """(base-frame points, depth support) of pixels ``uv`` on the segmented cloth."""
        return lift(seg, self.camera, np.asarray(uv, np.float64), self.segment_config.window, height_at)

    def outline(self, seg: Segmentation, contour: np.ndarray) -> tuple[np.ndarray, float, np.ndarray]:
        """(outline xy on the table, f_t, centre (x, y, z)) of a contour."""
        pts, _ = lift(seg, self.camera, contour.astype(np.float64), 5)  # (a smaller window: many points)
        xy = pts[:, :2]
        area = abs(cv2.contourArea(xy.astype(np.float32)))
        hull = cv2.convexHull(xy.astype(np.float32))
        m = cv2.moments(hull)
        cxy = xy.mean(axis=0) if m["m00"] <= 1e-12 else np.array([m["m10"] / m["m00"], m["m01"] / m["m00"]])
        return xy, area / (self.side * self.side), np.array([cxy[0], cxy[1], float(np.median(pts[:, 2]))])

    def measure(self, rgb: np.ndarray, depth: np.ndarray, pixels: np.ndarray | None = None) -> Perceived:
        """s_t of a frame. ``pixels`` (k, 2): endpoints already known in order (from tracking); without
        them they are detected and numbered by the rule of the module docstring. Raises `NoCloth`
        when there is no table or cloth to measure; a state that can be measured but not trusted
        comes back with its ``reasons``."""
        fresh = pixels is None
        seg = self.segmenter(rgb, depth)
        detection = self.detect(seg.mask)
        xy, f_t, centre = self.outline(seg, detection.contour)
        vertices = detection.endpoints
        if self.task.name != "flatten":  # a fold's corners meet straight sides: sub-pixel corners
            detection.endpoints = refine_corners(detection.contour, detection.polygon, vertices)
        if pixels is None:  # fresh
            pts, support = self.lift(seg, detection.endpoints, height_at=vertices)
            start = FIRST_DIRECTION_DEG["flatten" if self.task.name == "flatten" else "fold"]
            order = order_by_direction(pts[:, :2], centre[:2], start)
            pixels, ends, support = detection.endpoints[order], pts[order], support[order]
        else:
            pixels = self.snap(pixels, detection.contour) if self.snap_px > 0 else np.asarray(pixels, np.float64)
            ends, support = self.lift(seg, pixels)
        reasons = list(seg.reasons)
        k = self.task.endpoints
        if fresh and self.task.name != "flatten" and detection.corners != k:
            reasons.append(f"corners: the outline has {detection.corners} corners, a fold's state numbers {k}: "
                           "a cloth seen afresh is numbered only when its outline is a quadrilateral (a folded "
                           "one's corners are tracked through the fold)")
        elif fresh and self.task.name != "flatten":  # numbered by going round: it must be the cloth's rectangle
            for i, angle in enumerate(corner_angles(ends[:, :2])):
                if abs(angle - 90.0) > MAX_CORNER_SKEW_DEG:
                    reasons.append(f"corners: the outline's angle at p{i + 1} is {angle:.0f}°, a flat or folded "
                                   f"cloth's corners are 90 ± {MAX_CORNER_SKEW_DEG:g}°: not the cloth's outline")
        need = self.segment_config.min_depth_share
        for j in np.flatnonzero(support < need):
            reasons.append(f"depth: p{j + 1} has a return at {100 * support[j]:.0f} % of the cloth's pixels around "
                           f"it (at least {100 * need:.0f} %): a hole in the depth image under it")
        parts = [ends.ravel()] + ([centre] if self.task.name == "flatten" else []) + [[f_t]]
        state = np.concatenate(parts).astype(np.float32)
        return Perceived(state, ends, pixels, float(f_t), centre, xy, detection, reasons=reasons,
                         quality=float(support.min()), segmentation=seg)
