"""State features measured from cloth points: projected area ratio f_t, octagon endpoints, contour.

Pure numpy/OpenCV, shared by the ground-truth state (mesh nodes) and the camera-based one.
"""

from __future__ import annotations

import cv2
import numpy as np

from common.tasks.workspace import OCTAGON_DIRECTIONS

AREA_RESOLUTION = 1000.0
"""Pixels per metre of the area raster (1 mm)."""


def projected_area(nodes: np.ndarray, faces: np.ndarray, resolution: float = AREA_RESOLUTION) -> float:
    """Area (m²) of the union of the mesh's triangles projected on the table plane.

    Each triangle is filled on its own: one `fillPoly` over many triangles uses even-odd filling, and
    overlapping layers of a fold would cancel out.
    """
    xy = nodes[:, :2]
    lo = xy.min(axis=0) - 0.005
    size = np.ceil((xy.max(axis=0) + 0.005 - lo) * resolution).astype(int) + 1
    if size.max() > 20_000:
        raise ValueError(f"cloth spans {size.max() / resolution:.1f} m: the simulation has blown up")
    image = np.zeros((size[1], size[0]), np.uint8)
    pix = np.round((xy - lo) * resolution).astype(np.int32)
    for tri in pix[faces]:
        cv2.fillConvexPoly(image, tri, 1)
    return float(np.count_nonzero(image)) / resolution**2


def area_ratio(nodes: np.ndarray, faces: np.ndarray, side: float) -> float:
    """f_t: projected area over the flat area l_s²."""
    return projected_area(nodes, faces) / (side * side)




def octagon(points_xy: np.ndarray) -> np.ndarray:
    """Indices of the 8 contour points that best span the shape: the extreme point in each of the
    eight compass directions (0°, 45°, …, 315°), in that order.

    Douglas-Peucker with a fixed vertex count is unstable on a crumpled outline (its vertices jump
    between frames); extremes along fixed directions always give 8 points in a stable order.
    """
    return np.argmax(points_xy @ OCTAGON_DIRECTIONS.T, axis=0)


def fit_rigid(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """``src`` moved by the rotation + translation that best matches ``dst`` (Kabsch in 2-D)."""
    cs, cd = src.mean(axis=0), dst.mean(axis=0)
    u, _, vt = np.linalg.svd((src - cs).T @ (dst - cd))
    r = (u @ vt).T
    if np.linalg.det(r) < 0:
        vt[-1] *= -1
        r = (u @ vt).T
    return (src - cs) @ r.T + cd

