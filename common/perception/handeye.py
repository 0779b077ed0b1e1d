"""Eye-to-hand calibration: where the fixed camera is in the robot base frame (paper, Section II.A).

A calibration target (a chessboard) rides on the tool flange; for each robot pose i the robot reports
T_base_tcp_i and the camera sees the target at T_cam_target_i. With the camera fixed and the target
fixed on the tool,

    T_base_cam · T_cam_target_i = T_base_tcp_i · T_tcp_target      for every i,

an AX = XB problem. `cv2.calibrateHandEye` solves the eye-in-hand form; eye-to-hand is the same call
with the robot poses inverted (base→tool instead of tool→base), and its answer is then T_base_cam.

The residual says how well one (T_base_cam, T_tcp_target) explains every pose: each pose gives its own
estimate of T_tcp_target, and their spread (translation RMS in metres, rotation RMS in degrees) is
what a bad pose, a moved target or a wrong intrinsic shows up as.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

METHODS = {"park": cv2.CALIB_HAND_EYE_PARK, "tsai": cv2.CALIB_HAND_EYE_TSAI, "horaud": cv2.CALIB_HAND_EYE_HORAUD,
           "andreff": cv2.CALIB_HAND_EYE_ANDREFF, "daniilidis": cv2.CALIB_HAND_EYE_DANIILIDIS}


def transform(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = np.asarray(R).reshape(3, 3), np.asarray(t).ravel()
    return T


def invert(T: np.ndarray) -> np.ndarray:
    R, t = T[:3, :3], T[:3, 3]
    return transform(R.T, -R.T @ t)


@dataclass
class HandEyeResult:
    T_base_cam: np.ndarray
    T_tcp_target: np.ndarray
    residual_m: float
    """RMS over poses of the translation of each pose's T_tcp_target estimate from their mean."""
    residual_deg: float
    """RMS over poses of the rotation angle between each estimate and the mean one."""
    poses: int
    method: str


def _rotation_angle_deg(R: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1.0, 1.0))))


def solve_eye_to_hand(T_base_tcp: list[np.ndarray], T_cam_target: list[np.ndarray],
                      method: str = "park") -> HandEyeResult:
    """T_base_cam from paired robot and target poses (at least 3, with rotations about ≥ 2 axes)."""
    if len(T_base_tcp) != len(T_cam_target):
        raise ValueError(f"{len(T_base_tcp)} robot poses but {len(T_cam_target)} target poses")
    if len(T_base_tcp) < 3:
        raise ValueError(f"hand-eye calibration needs at least 3 poses, got {len(T_base_tcp)}")
    if method not in METHODS:
        raise ValueError(f"unknown method {method!r}; expected one of {sorted(METHODS)}")
    tcp_base = [invert(np.asarray(T, np.float64)) for T in T_base_tcp]  # eye-to-hand: base→tool
    R_cam, t_cam = cv2.calibrateHandEye(
        [T[:3, :3] for T in tcp_base], [T[:3, 3] for T in tcp_base],
        [np.asarray(T, np.float64)[:3, :3] for T in T_cam_target],
        [np.asarray(T, np.float64)[:3, 3] for T in T_cam_target], method=METHODS[method])
    T_base_cam = transform(R_cam, t_cam)
    if not np.isfinite(T_base_cam).all():
        raise ValueError("the hand-eye solution is not finite: are the poses varied enough (rotations "
                         "about at least two axes)?")
    estimates = [invert(np.asarray(Tb)) @ T_base_cam @ np.asarray(Tc) for Tb, Tc in zip(T_base_tcp, T_cam_target)]
    t_mean = np.mean([E[:3, 3] for E in estimates], axis=0)
    u, _, vt = np.linalg.svd(np.sum([E[:3, :3] for E in estimates], axis=0))
    R_mean = u @ np.diag([1, 1, np.linalg.det(u @ vt)]) @ vt
    res_t = float(np.sqrt(np.mean([np.sum((E[:3, 3] - t_mean) ** 2) for E in estimates])))
    res_r = float(np.sqrt(np.mean([_rotation_angle_deg(R_mean.T @ E[:3, :3]) ** 2 for E in estimates])))
    return HandEyeResult(T_base_cam, transform(R_mean, t_mean), res_t, res_r, len(estimates), method)


def chessboard_pose(rgb_or_gray: np.ndarray, K: np.ndarray, D: np.ndarray, inner: tuple[int, int],
                    square_m: float) -> np.ndarray | None:
    """T_cam_target of a chessboard with ``inner`` = (columns, rows) inner corners and squares of
    ``square_m`` metres (target frame: origin at the first inner corner, x along columns, z out of the
    board); None when the board is not found in the frame."""
    gray = cv2.cvtColor(rgb_or_gray, cv2.COLOR_RGB2GRAY) if rgb_or_gray.ndim == 3 else rgb_or_gray
    found, corners = cv2.findChessboardCorners(gray, inner,  # type: ignore[call-overload]  # cv2's stub: MatLike
                                               cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE)
    if not found:
        return None
    corners = cv2.cornerSubPix(gray, corners, (5, 5), (-1, -1),
                               (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_MAX_ITER, 50, 1e-4))
    obj = chessboard_points(inner, square_m)
    ok, rvec, tvec = cv2.solvePnP(obj, corners, K, D, flags=cv2.SOLVEPNP_ITERATIVE)
    if not ok:
        return None
    return transform(cv2.Rodrigues(rvec)[0], tvec)


def chessboard_points(inner: tuple[int, int], square_m: float) -> np.ndarray:
    """The inner corners in the target frame, (cols·rows, 3), in OpenCV's detection order."""
    cols, rows = inner
    grid = np.mgrid[0:cols, 0:rows].T.reshape(-1, 2) * square_m
    return np.column_stack([grid, np.zeros(len(grid))]).astype(np.float64)


def write_camera_pose(path: str | Path, result: HandEyeResult, camera: str) -> None:
    """The file the perception service reads: T_base_cam with how it was obtained."""
    Path(path).write_text(json.dumps({
        "camera": camera, "T_base_cam": result.T_base_cam.tolist(), "T_tcp_target": result.T_tcp_target.tolist(),
        "residual_m": result.residual_m, "residual_deg": result.residual_deg, "poses": result.poses,
        "method": result.method}, indent=1))


def read_camera_pose(path: str | Path) -> np.ndarray:
    """T_base_cam from a file of `write_camera_pose`; ValueError naming what is wrong."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"camera pose file {path} does not exist: run `hgcr calibrate` first")
    try:
        T = np.asarray(json.loads(path.read_text())["T_base_cam"], np.float64)
    except (json.JSONDecodeError, KeyError, TypeError, ValueError) as e:
        raise ValueError(f"camera pose file {path} holds no T_base_cam: {e}") from None
    if T.shape != (4, 4) or not np.isfinite(T).all() or not np.allclose(T[3], [0, 0, 0, 1]):
        raise ValueError(f"camera pose file {path}: T_base_cam must be a finite 4×4 rigid transform")
    if not np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-6):
        raise ValueError(f"camera pose file {path}: the rotation part of T_base_cam is not orthonormal")
    return T
