"""A UR5e arm for PyBullet, built from Universal Robots' published DH parameters.

pybullet_data ships no UR5e, so the URDF is generated: joint i's origin is the fixed part of DH row
i-1, T = Tz(d) Tx(a) Rx(alpha), and every joint turns about its own z. Links are primitive cylinders
along the DH segments. The arm is driven kinematically (IK, then joint states set), which is how a
position-controlled UR behaves at the speeds used here.
"""

from __future__ import annotations

import math
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

# (a, d, alpha) per joint, metres and radians: Universal Robots' UR5e DH table.
DH = (
    (0.0, 0.1625, math.pi / 2),
    (-0.425, 0.0, 0.0),
    (-0.3922, 0.0, 0.0),
    (0.0, 0.1333, math.pi / 2),
    (0.0, 0.0997, -math.pi / 2),
    (0.0, 0.0996, 0.0),
)
MASSES = (3.761, 8.058, 2.846, 1.37, 1.3, 0.365)
JOINT_NAMES = tuple(f"joint{i + 1}" for i in range(6))
HOME_Q = (0.0, -math.pi / 2, math.pi / 2, -math.pi / 2, -math.pi / 2, 0.0)
"""Default initial pose: elbow up, tool pointing down."""
TCP_OFFSET = 0.20
"""Tool centre point beyond the flange along its z (RG2 gripper fingertips), metres."""
RADIUS = 0.045


def _cylinder(length: float, along: str, radius: float = RADIUS) -> str:
    if length <= 1e-9:
        return ""
    if along == "x":
        origin = f'<origin xyz="{length / 2:.5f} 0 0" rpy="0 {math.pi / 2:.6f} 0"/>'
    else:
        origin = f'<origin xyz="0 0 {length / 2:.5f}" rpy="0 0 0"/>'
    geom = f'<geometry><cylinder radius="{radius}" length="{abs(length):.5f}"/></geometry>'
    return (f"<visual>{origin}{geom}<material name=\"grey\"/></visual>"
            f"<collision>{origin}{geom}</collision>")


def _link(name: str, mass: float, body: str) -> str:
    inertia = max(mass * 0.01, 1e-4)
    return (f'<link name="{name}"><inertial><mass value="{mass}"/>'
            f'<inertia ixx="{inertia}" iyy="{inertia}" izz="{inertia}" ixy="0" ixz="0" iyz="0"/>'
            f"</inertial>{body}</link>")


def urdf_text() -> str:
    """The UR5e URDF: base_link, six revolute joints, flange and a tcp frame."""
    parts = ['<?xml version="1.0"?><robot name="ur5e">',
             '<material name="grey"><color rgba="0.7 0.7 0.72 1"/></material>',
             _link("base_link", 4.0, _cylinder(0.06, "z", 0.075))]
    prev = "base_link"
    fixed = (0.0, 0.0, 0.0)
    for i, ((a, d, alpha), mass) in enumerate(zip(DH, MASSES)):
        pa, pd, palpha = fixed
        link = f"link{i + 1}"
        body = _cylinder(d, "z") + _cylinder(a, "x") if (a or d) else ""
        parts.append(_link(link, mass, body))
        parts.append(
            f'<joint name="{JOINT_NAMES[i]}" type="revolute"><parent link="{prev}"/><child link="{link}"/>'
            f'<origin xyz="{pa} 0 {pd}" rpy="{palpha} 0 0"/><axis xyz="0 0 1"/>'
            f'<limit lower="{-2 * math.pi}" upper="{2 * math.pi}" effort="150" velocity="3.14"/></joint>'
        )
        prev, fixed = link, (a, d, alpha)
    a, d, alpha = fixed
    parts.append(_link("flange", 0.05, ""))
    parts.append(f'<joint name="flange_joint" type="fixed"><parent link="{prev}"/><child link="flange"/>'
                 f'<origin xyz="{a} 0 {d}" rpy="{alpha} 0 0"/></joint>')
    parts.append(_link("tcp", 0.01, _cylinder(TCP_OFFSET, "z", 0.02)))
    parts.append('<joint name="tcp_joint" type="fixed"><parent link="flange"/><child link="tcp"/>'
                 f'<origin xyz="0 0 {TCP_OFFSET}" rpy="0 0 0"/></joint>')
    parts.append("</robot>")
    return "".join(parts)


def write_urdf(directory: str | Path | None = None) -> Path:
    """Write the URDF to ``directory`` (default: a temporary folder) and return its path."""
    folder = Path(directory) if directory else Path(tempfile.mkdtemp(prefix="hgcr-ur5e-"))
    path = folder / "ur5e.urdf"
    path.write_text(urdf_text())
    return path


def dh_forward(q: np.ndarray | tuple[float, ...]) -> np.ndarray:
    """Flange pose (4x4) in the base frame from the DH table: the reference the URDF must match."""
    T = np.eye(4)
    for (a, d, alpha), theta in zip(DH, q):
        ct, st, ca, sa = math.cos(theta), math.sin(theta), math.cos(alpha), math.sin(alpha)
        T = T @ np.array([[ct, -st * ca, st * sa, a * ct],
                          [st, ct * ca, -ct * sa, a * st],
                          [0, sa, ca, d],
                          [0, 0, 0, 1]])
    return T


@dataclass
class Arm:
    """A loaded UR5e: body id, joint indices and the tcp link."""

    body: int
    joints: tuple[int, ...]
    tcp_link: int
    flange_link: int
