"""Every robot command is checked before anything moves: the gateway refuses, with the reason, a
command that is not finite, leaves the workspace box, asks for more speed or acceleration than the
caps, is older than the timeout, or repeats an id already seen."""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from common.tasks import workspace_box


def _default_box() -> tuple[tuple[float, ...], tuple[float, ...]]:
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
    """A command sent longer ago than this is stale and refused."""
    move_z_max: float = 0.5
    """Highest tool position of a plain move (a calibration pose): the box's footprint up to this height."""


class CommandChecker:
    """Validates commands in arrival order and remembers the ids it has seen."""

    def __init__(self, limits: SafetyLimits) -> None:
        self.limits = limits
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

    def _check(self, command_id: int, points: dict[str, object], high: tuple[float, ...], sent_ns: int,
               speed: float | None, acceleration: float | None, now_ns: int | None) -> str:
        lim = self.limits
        now_ns = time.time_ns() if now_ns is None else now_ns
        if command_id <= self.last_id:
            return f"command id {command_id} was already seen (last {self.last_id}): commands are never repeated"
        self.last_id = command_id
        why = self._points(points, high)
        if why:
            return why
        for name, v, cap in (("speed", speed, lim.max_speed), ("acceleration", acceleration, lim.max_acceleration)):
            if v is not None and (not math.isfinite(v) or v <= 0 or v > cap):
                return f"`{name}` = {v} is not in (0, {cap}]"
        age = (now_ns - sent_ns) / 1e9
        if age > lim.timeout_s:
            return f"the command is stale: sent {age:.1f} s ago, more than the {lim.timeout_s} s timeout"
        return ""

    def check(self, command_id: int, g_t, p_p, sent_ns: int, speed: float | None = None,
              acceleration: float | None = None, now_ns: int | None = None) -> str:
        """'' if a grasp-and-place may run, else why not (naming the field). A refused command's id
        counts as seen too: a retry must come with a new id."""
        return self._check(command_id, {"g_t": g_t, "p_p": p_p}, self.limits.box_high, sent_ns, speed,
                           acceleration, now_ns)

    def check_move(self, command_id: int, pose, sent_ns: int, speed: float | None = None,
                   acceleration: float | None = None, now_ns: int | None = None) -> str:
        """'' if the tool may go to ``pose`` (x, y, z, rx, ry, rz): the box's footprint up to
        `move_z_max`, finite rotation; ids, caps and staleness as for commands."""
        a = np.asarray(pose, np.float64)
        if a.shape != (6,) or not np.isfinite(a).all():
            self.last_id = max(self.last_id, command_id)
            return f"`pose` must be 6 finite numbers, got {np.asarray(pose).tolist()}"
        lim = self.limits
        high = (lim.box_high[0], lim.box_high[1], lim.move_z_max)
        return self._check(command_id, {"pose": a[:3]}, high, sent_ns, speed, acceleration, now_ns)
