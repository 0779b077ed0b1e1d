"""Eye-to-hand calibration (common/perception/handeye.py) on poses and images with a known answer."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from common.perception.handeye import (
    chessboard_points,
    chessboard_pose,
    invert,
    read_camera_pose,
    solve_eye_to_hand,
    transform,
    write_camera_pose,
)

INNER, SQUARE = (7, 5), 0.025
K = np.array([[615.0, 0, 319.5], [0, 615.0, 239.5], [0, 0, 1]])
D = np.zeros(5)


def _rot(rng, deg):
    axis = rng.normal(size=3)
    return cv2.Rodrigues(axis / np.linalg.norm(axis) * np.radians(rng.uniform(-deg, deg)))[0]


def _cell():
    """A camera 0.9 m above the table looking down, a target 5 cm in front of the flange."""
    T_base_cam = transform(cv2.Rodrigues(np.array([np.pi, 0, 0]))[0] @ cv2.Rodrigues(np.array([0, 0, 0.1]))[0],
                           [-0.5, 0.02, 0.9])
    T_tcp_target = transform(cv2.Rodrigues(np.array([0, 0, 0.3]))[0], [0.01, -0.02, 0.05])
    return T_base_cam, T_tcp_target


def _robot_poses(rng, n):
    """Tool poses over the table, the target facing the camera, tilted by up to 25°."""
    down = cv2.Rodrigues(np.array([np.pi, 0, 0]))[0]
    return [transform(down @ _rot(rng, 25), [-0.5 + rng.uniform(-0.12, 0.12), rng.uniform(-0.12, 0.12),
                                             rng.uniform(0.25, 0.4)]) for _ in range(n)]


def test_eye_to_hand_recovers_a_known_camera_pose_from_noisy_poses():
    rng = np.random.default_rng(0)
    T_base_cam, T_tcp_target = _cell()
    tcp = _robot_poses(rng, 15)
    seen = []
    for T in tcp:  # what the camera would see, with 0.5 mm / 0.1° of detection noise
        T_cam_target = invert(T_base_cam) @ T @ T_tcp_target
        seen.append(transform(_rot(rng, 0.1) @ T_cam_target[:3, :3], T_cam_target[:3, 3] + rng.normal(0, 0.0005, 3)))
    result = solve_eye_to_hand(tcp, seen)
    assert np.linalg.norm(result.T_base_cam[:3, 3] - T_base_cam[:3, 3]) < 0.002
    assert np.degrees(np.arccos((np.trace(result.T_base_cam[:3, :3].T @ T_base_cam[:3, :3]) - 1) / 2)) < 0.3
    assert result.residual_m < 0.002 and result.residual_deg < 0.5 and result.poses == 15
    # a pose whose target reading is 3 cm off shows in the residual
    seen[4] = transform(seen[4][:3, :3], seen[4][:3, 3] + [0.03, 0, 0])
    assert solve_eye_to_hand(tcp, seen).residual_m > 3 * result.residual_m


def test_eye_to_hand_refuses_too_few_or_unpaired_poses():
    T = np.eye(4)
    with pytest.raises(ValueError, match="at least 3"):
        solve_eye_to_hand([T, T], [T, T])
    with pytest.raises(ValueError, match="3 robot poses but 2"):
        solve_eye_to_hand([T, T, T], [T, T])
    with pytest.raises(ValueError, match="unknown method"):
        solve_eye_to_hand([T] * 3, [T] * 3, method="magic")


def _render_board(T_cam_target, size=(480, 640)):
    """A white frame with the chessboard drawn at T_cam_target (squares of the board, a white margin)."""
    img = np.full(size, 255, np.uint8)
    cols, rows = INNER
    rvec = cv2.Rodrigues(T_cam_target[:3, :3])[0]
    for i in range(-1, cols):
        for j in range(-1, rows):
            if (i + j) % 2:
                continue
            sq = np.array([[i, j, 0], [i + 1, j, 0], [i + 1, j + 1, 0], [i, j + 1, 0]], np.float64) * SQUARE
            uv, _ = cv2.projectPoints(sq, rvec, T_cam_target[:3, 3], K, D)
            cv2.fillConvexPoly(img, np.round(uv[:, 0] * 16).astype(np.int32), 0, cv2.LINE_AA, shift=4)
    return img


def test_chessboard_images_to_a_camera_pose_end_to_end(tmp_path):
    rng = np.random.default_rng(1)
    T_base_cam, T_tcp_target = _cell()
    tcp, seen = [], []
    for T in _robot_poses(rng, 12):
        truth = invert(T_base_cam) @ T @ T_tcp_target
        pose = chessboard_pose(_render_board(truth), K, D, INNER, SQUARE)
        assert pose is not None
        assert np.linalg.norm(pose[:3, 3] - truth[:3, 3]) < 0.002
        tcp.append(T)
        seen.append(pose)
    result = solve_eye_to_hand(tcp, seen)
    assert np.linalg.norm(result.T_base_cam[:3, 3] - T_base_cam[:3, 3]) < 0.003
    write_camera_pose(tmp_path / "top.json", result, "top")
    assert np.allclose(read_camera_pose(tmp_path / "top.json"), result.T_base_cam)
    assert chessboard_pose(np.full((480, 640), 255, np.uint8), K, D, INNER, SQUARE) is None
    assert chessboard_points(INNER, SQUARE).shape == (35, 3)


def test_a_bad_camera_pose_file_is_refused_by_name(tmp_path):
    with pytest.raises(ValueError, match="does not exist"):
        read_camera_pose(tmp_path / "none.json")
    (tmp_path / "bad.json").write_text('{"T_base_cam": [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0]]}')
    with pytest.raises(ValueError, match="4×4"):
        read_camera_pose(tmp_path / "bad.json")
    (tmp_path / "skew.json").write_text('{"T_base_cam": [[2, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]}')
    with pytest.raises(ValueError, match="orthonormal"):
        read_camera_pose(tmp_path / "skew.json")
    (tmp_path / "junk.json").write_text("not json")
    with pytest.raises(ValueError, match="no T_base_cam"):
        read_camera_pose(tmp_path / "junk.json")
