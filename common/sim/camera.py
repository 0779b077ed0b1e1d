"""A simulated eye-to-hand RGB-D camera with pinhole intrinsics.

PyBullet's renderers draw no soft bodies (TinyRenderer and EGL both give zero cloth pixels), so the
camera rasterises the scene itself: the table plane analytically per pixel (neutral grey, depth from
the ray–plane intersection), then the cloth mesh's triangles with a z-buffer, flat-shaded red as in
the paper, then (optionally) the arm's links and the gripper as thick segments over it. Frames follow OpenCV: x right, y down, z forward; ``T_base_cam`` maps camera coordinates
to the robot base frame. Depth is 16-bit in millimetres (0 = no return).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

CLOTH_RGB = np.array([200.0, 28.0, 32.0])
TABLE_RGB = np.array([178.0, 176.0, 170.0])
ARM_RGB = np.array([90.0, 150.0, 200.0])
GRIPPER_RGB = np.array([40.0, 40.0, 44.0])
LIGHT = np.array([0.25, -0.35, 1.0]) / np.linalg.norm([0.25, -0.35, 1.0])
DEPTH_SCALE = 0.001
"""Metres per depth unit."""


@dataclass
class SimCamera:
    K: np.ndarray
    """3x3 intrinsics."""
    T_base_cam: np.ndarray
    """4x4 camera pose in the robot base frame."""
    width: int = 640
    height: int = 480

    @classmethod
    def overhead(cls, config, height_m: float = 0.9, width: int = 640, height: int = 480,
                 fov_deg: float = 50.0) -> SimCamera:
        """A camera straight above the cloth's start position, image x along base +x."""
        f = (width / 2) / np.tan(np.radians(fov_deg) / 2)
        K = np.array([[f, 0, width / 2 - 0.5], [0, f, height / 2 - 0.5], [0, 0, 1.0]])
        T = np.eye(4)
        T[:3, :3] = np.column_stack([(1.0, 0, 0), (0, -1.0, 0), (0, 0, -1.0)])
        T[:3, 3] = (config.centre[0], config.centre[1], height_m)
        return cls(K=K, T_base_cam=T, width=width, height=height)

    def to_camera(self, points: np.ndarray) -> np.ndarray:
        R, t = self.T_base_cam[:3, :3], self.T_base_cam[:3, 3]
        return (points - t) @ R

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pixel coordinates (N, 2) and depths (N,) of base-frame points."""
        pc = self.to_camera(points)
        z = pc[:, 2]
        uv = (pc[:, :2] / z[:, None]) * (self.K[0, 0], self.K[1, 1]) + (self.K[0, 2], self.K[1, 2])
        return uv, z

    def pixel_rays(self) -> np.ndarray:
        """Unit-depth ray directions (H, W, 3) in the base frame."""
        u, v = np.meshgrid(np.arange(self.width), np.arange(self.height))
        d = np.stack([(u - self.K[0, 2]) / self.K[0, 0], (v - self.K[1, 2]) / self.K[1, 1],
                      np.ones_like(u, dtype=float)], axis=-1)
        return d @ self.T_base_cam[:3, :3].T

    def _table(self) -> tuple[np.ndarray, np.ndarray]:
        if not hasattr(self, "_table_cache"):
            rays = self.pixel_rays()
            origin = self.T_base_cam[:3, 3]
            with np.errstate(divide="ignore", invalid="ignore"):
                s = -origin[2] / rays[..., 2]  # camera depth along the optical axis to z = 0
            depth = np.where(s > 0, s, 0.0)
            hit = origin + rays * depth[..., None]
            shade = 0.97 + 0.03 * np.cos(hit[..., 0] * 60) * np.cos(hit[..., 1] * 60)
            rgb = np.clip(TABLE_RGB * shade[..., None], 0, 255)
            self._table_cache = (rgb, depth)
        rgb, depth = self._table_cache
        return rgb.copy(), depth.copy()

    def render(self, nodes: np.ndarray, faces: np.ndarray, arm: np.ndarray | None = None,
               quads: list[tuple[np.ndarray, np.ndarray]] | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(RGB uint8 (H, W, 3), depth uint16 (H, W) in mm) of the table with the cloth on it, and the
        arm over it when ``arm`` (points from the fingertips to the base, `ClothWorld.arm_points`) is
        given: the gripper and links hide what lies under them, as in a real cell."""
        rgb, zbuf = self._table()
        zbuf[zbuf == 0] = np.inf
        uv, z = self.project(nodes)
        tri = nodes[faces]
        normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
        intensity = 0.35 + 0.65 * np.abs(normals @ LIGHT)
        for f, face in enumerate(faces):
            if (z[face] <= 0).any():
                continue
            pts = uv[face]
            x0, y0 = np.floor(pts.min(axis=0)).astype(int)
            x1, y1 = np.ceil(pts.max(axis=0)).astype(int)
            x0, y0 = max(x0, 0), max(y0, 0)
            x1, y1 = min(x1, self.width - 1), min(y1, self.height - 1)
            if x1 < x0 or y1 < y0:
                continue
            mask = np.zeros((y1 - y0 + 1, x1 - x0 + 1), np.uint8)
            cv2.fillConvexPoly(mask, np.round((pts - (x0, y0)) * 16).astype(np.int32), 1,
                               lineType=cv2.LINE_8, shift=4)
            ys, xs = np.nonzero(mask)
            if ys.size == 0:
                continue
            depth = _interpolate_depth(pts, z[face], xs + x0, ys + y0)
            patch = zbuf[y0:y1 + 1, x0:x1 + 1]
            closer = depth < patch[ys, xs]
            ys, xs, depth = ys[closer], xs[closer], depth[closer]
            patch[ys, xs] = depth
            rgb[y0 + ys, x0 + xs] = CLOTH_RGB * intensity[f]
        if arm is not None:
            self._draw_arm(rgb, zbuf, np.asarray(arm, float))
        for corners, colour in quads or ():  # e.g. a calibration board on the flange, drawn in order
            self._draw_quad(rgb, zbuf, np.asarray(corners, float), np.asarray(colour, float))
        zbuf[~np.isfinite(zbuf)] = 0
        depth_mm = np.clip(np.round(zbuf / DEPTH_SCALE), 0, 65535).astype(np.uint16)
        return rgb.astype(np.uint8), depth_mm

    def _draw_quad(self, rgb: np.ndarray, zbuf: np.ndarray, corners: np.ndarray, colour: np.ndarray) -> None:
        """A flat quadrilateral (4, 3) in the base frame, over whatever it is not behind (ties drawn)."""
        uv, z = self.project(corners)
        if (z <= 0.05).any():
            return
        mask = np.zeros(zbuf.shape, np.uint8)
        cv2.fillConvexPoly(mask, np.round(uv * 16).astype(np.int32), 1, cv2.LINE_8, shift=4)
        ys, xs = np.nonzero(mask)
        if ys.size == 0:
            return
        depth = _interpolate_depth(uv[:3], z[:3], xs, ys, bounds=(z.min(), z.max()))  # the plane of all four
        closer = depth <= zbuf[ys, xs] + 1e-4
        zbuf[ys[closer], xs[closer]] = depth[closer]
        rgb[ys[closer], xs[closer]] = colour

    def _draw_arm(self, rgb: np.ndarray, zbuf: np.ndarray, points: np.ndarray) -> None:
        """Links as thick segments (the RG2 4 cm wide, the UR5e's links 7 cm), nearer than what is behind them."""
        uv, z = self.project(points)
        f = self.K[0, 0]
        for i in range(len(points) - 1):
            if z[i] <= 0.05 or z[i + 1] <= 0.05:
                continue
            radius_m = 0.02 if i == 0 else 0.035
            width = max(int(round(2 * f * radius_m / max(min(z[i], z[i + 1]), 0.05))), 1)
            mask = np.zeros(zbuf.shape, np.uint8)
            cv2.line(mask, tuple(np.round(uv[i]).astype(int)), tuple(np.round(uv[i + 1]).astype(int)), 1, width)
            ys, xs = np.nonzero(mask)
            if ys.size == 0:
                continue
            depth = float(min(z[i], z[i + 1]))  # the link's near end: above everything on the table
            closer = depth < zbuf[ys, xs]
            zbuf[ys[closer], xs[closer]] = depth
            rgb[ys[closer], xs[closer]] = ARM_RGB if i else GRIPPER_RGB


def _interpolate_depth(tri_uv: np.ndarray, tri_z: np.ndarray, xs: np.ndarray, ys: np.ndarray,
                       bounds: tuple[float, float] | None = None) -> np.ndarray:
    """Perspective-correct depth at pixels inside a projected triangle (barycentric on 1/z), kept within
    ``bounds`` (default: the triangle's own corners' depths; a planar quad passes its four's)."""
    (ax, ay), (bx, by), (cx, cy) = tri_uv
    det = (by - cy) * (ax - cx) + (cx - bx) * (ay - cy)
    if abs(det) < 1e-12:
        return np.full(xs.shape, tri_z.mean())
    l1 = ((by - cy) * (xs - cx) + (cx - bx) * (ys - cy)) / det
    l2 = ((cy - ay) * (xs - cx) + (ax - cx) * (ys - cy)) / det
    l3 = 1 - l1 - l2
    inv = l1 / tri_z[0] + l2 / tri_z[1] + l3 / tri_z[2]
    # pixels the rasteriser adds along a face's edges lie just outside it, where the barycentric
    # weights of a sliver (a layer seen edge-on) extrapolate far: a face's depth lies between its corners'
    lo, hi = bounds if bounds is not None else (tri_z.min(), tri_z.max())
    return np.clip(1.0 / np.maximum(inv, 1e-9), lo, hi)
