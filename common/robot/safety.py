"""Every robot command is checked before anything moves: the gateway refuses, with the reason, a
command that is not finite, leaves the workspace box, points the tool away from the table, asks for a
speed or acceleration outside the limits, is older than the timeout or from the future, names another
task or a δ beyond the task's reach, or repeats an id already accepted. A refused command's id is not
used up: only an accepted one moves the last id on, so one absurd id cannot lock out the commands
after it (docs/real-robot.md, "The safety box")."""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from common.tasks import DELTA_MAX, workspace_box


def _default_box() -> tuple[tuple[float, float, float], tuple[float, float, float]]:
    lo, hi = workspace_box()
    return (float(lo[0]), float(lo[1]), 0.0), (float(hi[0]), float(hi[1]), float(hi[2]))


@dataclass
class SafetyLimits:
    box_low: tuple[float, float, float] = field(default_factory=lambda: _default_box()[0])
    box_high: tuple[float, float, float] = field(default_factory=lambda: _default_box()[1])
    """Grasp and place points must lie in this box (robot base frame, m); z = 0 is the table top."""
    max_speed: float = 0.25
    """Tool speed cap (m/s)."""
    max_acceleration: float = 1.0
    """Tool acceleration cap (m/s²)."""
    timeout_s: float = 2.0
    """A command sent longer ago than this is stale and refused (checked on arrival and again when it
    starts)."""
    move_z_max: float = 0.5
    """Highest tool position of a plain move (a calibration pose): the box's footprint up to this height."""
    min_speed: float = 0.01
    """Slowest tool speed a command may ask for (m/s): below it a move crawls for minutes."""
    min_acceleration: float = 0.05
    """Smallest tool acceleration a command may ask for (m/s²)."""
    clock_skew_s: float = 0.5
    """How far ahead of the gateway's clock a command's timestamp may be (s); further is refused, since a
    timestamp from the future would pass the staleness check for as long as it is ahead."""
    tool_cone_deg: float = 45.0
    """A plain move's tool axis must point down within this angle of the base frame's −z (calibration
    poses tilt up to 34°); grasp-and-place actions always point it straight down."""


def _ms(v: float) -> str:
    return f"{v:g}"


class CommandChecker:
    """Validates commands in arrival order; remembers the last id it accepted (`accept`)."""

    def __init__(self, limits: SafetyLimits, task: str | None = None) -> None:
        self.limits = limits
        self.task = task
        """The gateway's task: a command naming another is refused (None: any task)."""
        self.last_id = -1

    def _points(self, points: dict[str, object], high: tuple[float, ...]) -> str:
        lo, hi = np.asarray(self.limits.box_low), np.asarray(high)
        for name, v in points.items():
            a = np.asarray(v, np.float64)
            if a.shape != (3,) or not np.isfinite(a).all():
                return f"`{name}` must be 3 finite numbers, got {np.asarray(v).tolist()}"
            if (a < lo - 1e-9).any() or (a > hi + 1e-9).any():
                return (f"`{name}` = {np.round(a, 3).tolist()} is outside the workspace box "
                        f"{list(self.limits.box_low)}..{list(high)}")
        return ""

    def fresh(self, sent_ns: int, now_ns: int | None = None) -> str:
        """'' if a command sent at ``sent_ns`` may run now: neither stale nor from the future."""
        lim = self.limits
        now_ns = time.time_ns() if now_ns is None else now_ns
        age = (now_ns - sent_ns) / 1e9
        if age > lim.timeout_s:
            return f"the command is stale: sent {age:.1f} s ago, more than the {_ms(lim.timeout_s)} s timeout"
        if age < -lim.clock_skew_s:
            return (f"the command is from the future: sent {-age:.1f} s ahead of this gateway's clock, more than "
                    f"the {_ms(lim.clock_skew_s)} s skew allowed (synchronise the clocks, e.g. with NTP)")
        return ""

    def _check(self, command_id: int, points: dict[str, object], high: tuple[float, ...], sent_ns: int,
               speed: float | None, acceleration: float | None, now_ns: int | None) -> str:
        lim = self.limits
        if command_id <= self.last_id:
            return f"command id {command_id} was already seen (last {self.last_id}): commands are never repeated"
        why = self._points(points, high)
        if why:
            return why
        for name, v, low, cap in (("speed", speed, lim.min_speed, lim.max_speed),
                                  ("acceleration", acceleration, lim.min_acceleration, lim.max_acceleration)):
            if v is not None and (not math.isfinite(v) or v < low or v > cap):
                return f"`{name}` = {v} is not in [{_ms(low)}, {_ms(cap)}]"
        return self.fresh(sent_ns, now_ns)

    def check(self, command_id: int, g_t, p_p, sent_ns: int, speed: float | None = None,
              acceleration: float | None = None, now_ns: int | None = None, task: str | None = None,
              delta=None) -> str:
        """'' if a grasp-and-place may run, else why not (naming the field or the limit). ``task`` and
        ``delta``: the command's, checked against the gateway's task and the task's reach."""
        if self.task is not None and task is not None and task != self.task:
            return f"the command is for task {task!r}; this gateway runs {self.task!r}"
        if delta is not None:
            d = np.asarray(delta, np.float64)
            if d.shape != (3,) or not np.isfinite(d).all():
                return f"`delta` must be 3 finite numbers, got {d.tolist()}"
            if np.abs(d).max() > DELTA_MAX + 1e-6:
                return f"`delta` = {np.round(d, 3).tolist()} is beyond the ±{DELTA_MAX} m a grasp may be offset"
        return self._check(command_id, {"g_t": g_t, "p_p": p_p}, self.limits.box_high, sent_ns, speed,
                           acceleration, now_ns)

    def check_move(self, command_id: int, pose, sent_ns: int, speed: float | None = None,
                   acceleration: float | None = None, now_ns: int | None = None) -> str:
        """'' if the tool may go to ``pose`` (x, y, z, rx, ry, rz): the box's footprint up to
        `move_z_max`, the tool pointing down within `tool_cone_deg`; ids, limits and time as for commands."""
        a = np.asarray(pose, np.float64)
        if a.shape != (6,) or not np.isfinite(a).all():
            return f"`pose` must be 6 finite numbers, got {np.asarray(pose).tolist()}"
        lim = self.limits
        tilt = tool_tilt_deg(a[3:])
        if tilt > lim.tool_cone_deg:
            return (f"`pose` points the tool {tilt:.0f}° away from straight down, more than the "
                    f"{_ms(lim.tool_cone_deg)}° cone allowed")
        high = (lim.box_high[0], lim.box_high[1], lim.move_z_max)
        return self._check(command_id, {"pose": a[:3]}, high, sent_ns, speed, acceleration, now_ns)

    def accept(self, command_id: int) -> None:
        """The command passed every check and runs: later ones need a greater id."""
        self.last_id = max(self.last_id, int(command_id))


def tool_tilt_deg(rotvec) -> float:
    """Angle (degrees) between the tool's z axis, rotated by the axis-angle ``rotvec``, and the base
    frame's −z (0: pointing straight down, as `common.robot.driver.TOOL_DOWN`)."""
    r = np.asarray(rotvec, np.float64)
    angle = float(np.linalg.norm(r))
    if angle < 1e-12:
        z = np.array([0.0, 0.0, 1.0])
    else:
        k = r / angle
        e = np.array([0.0, 0.0, 1.0])  # Rodrigues' rotation of the tool's z axis
        z = e * math.cos(angle) + np.cross(k, e) * math.sin(angle) + k * (k @ e) * (1 - math.cos(angle))
    return math.degrees(math.acos(float(np.clip(-z[2], -1.0, 1.0))))


WRIST_FLIP_RAD = math.pi / 2
"""Largest change of a wrist joint (UR joints 4–6) between two consecutive waypoints' IK solutions: more
is a wrist flip, a fast swing of the tool the straight line between the two points does not show."""


def wrist_flip(names: list[str], qs: list) -> str:
    """'' if the joint solutions ``qs`` (one per waypoint, in order, the first the arm's own) move every
    wrist joint by at most `WRIST_FLIP_RAD` from one to the next, else which step flips."""
    q = np.asarray(qs, np.float64)
    for i in range(1, len(q)):
        step = np.abs(np.angle(np.exp(1j * (q[i, 3:6] - q[i - 1, 3:6]))))  # wrapped to [0, π]
        if step.max() > WRIST_FLIP_RAD:
            j = int(np.argmax(step))
            return (f"a wrist flip between {names[i - 1]} and {names[i]}: joint {4 + j} turns "
                    f"{math.degrees(step[j]):.0f}° (more than {math.degrees(WRIST_FLIP_RAD):.0f}°)")
    return ""
