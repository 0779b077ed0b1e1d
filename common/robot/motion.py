"""The paper's grasp–lift–carry–place action on any `RobotDriver`: one code path for sim and real.

above g_t → down to g_t → grip (the thin-cloth rule: a grip that closes on nothing is retried 2 mm
lower, up to `grasp_retries` times) → lift → carry on an arc over the crease → down to p_p → release →
up. The carry is a half-ellipse of waypoints (the simulator's fold path, which keeps the cloth between
the grasped point and the crease slack), sent as one blended moveL path.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from common.robot.driver import TOOL_DOWN, ProtectiveStop, RobotDriver


@dataclass
class MotionConfig:
    speed: float = 0.2
    acceleration: float = 0.5
    approach_height: float = 0.05
    """Height above the grasp and place points where the tool comes from and goes to (m)."""
    arc_height: float = 0.3
    """Peak of the carry arc as a fraction of half the horizontal grasp-to-place distance."""
    min_lift: float = 0.02
    min_place_z: float = 0.022
    """Lowest release height above the table. The fold is sensitive to it (simulated diagonal folds,
    seeds 0–2: 0.012 m → 77.7/75.8/75.9, 0.016 → 70.2/85.1/69.8, 0.022 → 97.6/98.4/98.8, 0.03 →
    98.7/91.3/97.6; the simulator's own primitive, which releases just above the top layer at about
    0.021 m, 98.3/98.2/98.0)."""
    arc_points: int = 24
    blend: float = 0.02
    """Blend radius between the arc's waypoints (m): one smooth carry, not twelve stops."""
    retreat: tuple[float, float, float] | None = None
    """Where the tool goes after each action (out of the camera's view, so that the next frame shows the
    cloth whole); None: it stays above the placement point."""
    grasp_retries: int = 3
    retry_step: float = 0.002
    """The paper's thin-cloth rule: lower the grasp by this much when a grip closed on nothing."""


@dataclass
class MotionResult:
    ok: bool
    error: str = ""
    grasp_attempts: int = 0
    duration_s: float = 0.0
    notes: list[str] = field(default_factory=list)


class Stopped(RuntimeError):
    """A moveL was stopped (the stop key, or the commander went away)."""


def carry_arc(start: np.ndarray, end: np.ndarray, cfg: MotionConfig,
              speed: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Waypoints (arc_points, 3) of the half-ellipse from ``start`` to ``end`` and the speed (m/s) of
    the segment that ends at each. The angle θ along the ellipse follows a smoothstep in time and the
    waypoints are equally spaced in time, so the tool lifts steeply, swings fastest over the crease and
    slows down onto the placement point: the simulator's fold motion, whose speed profile the fold's
    quality depends on (an arc walked at an even pace ends 25–30 reward points lower)."""
    d = float(np.linalg.norm((end - start)[:2]))
    height = max(cfg.arc_height * d / 2, cfg.min_lift)
    tau = np.linspace(0, 1, cfg.arc_points + 1)
    theta = np.pi * tau * tau * (3 - 2 * tau)
    path = start + (end - start) * ((1 - np.cos(theta)) / 2)[:, None]
    path[:, 2] += height * np.sin(theta)
    duration = math.pi / 2 * (d / 2 + height) / (speed or cfg.speed)  # the ellipse's length / speed
    seg = np.linalg.norm(np.diff(path, axis=0), axis=1)
    return path[1:], np.maximum(seg / (duration / cfg.arc_points), 1e-3)


def _checked(driver: RobotDriver, moved: Callable[[], bool], should_stop: Callable[[], bool]) -> None:
    """One moveL between two looks at the stop latch: a stop that lands between two moves (during the
    grip, say) would otherwise be lost, since a driver's stopL only ends the move running then."""
    if should_stop():
        raise Stopped("a stop was requested")
    if not moved() or should_stop():
        raise Stopped("the move was stopped")
    if driver.isProtectiveStopped():
        raise ProtectiveStop("the robot is in a protective stop: clear the cause, then unlock it on the "
                             "teach pendant before sending commands again")


def _never() -> bool:
    return False


def grasp_place(driver: RobotDriver, g_t: np.ndarray, p_p: np.ndarray, cfg: MotionConfig | None = None,
                speed: float | None = None, should_stop: Callable[[], bool] = _never) -> MotionResult:
    """Run the action; never raises for a stop, a protective stop or a missed grasp (the result says).
    ``should_stop``: the caller's stop latch, looked at before and after every move, so that a stop
    requested at any point of the action ends it (the arm holds where it is, the gripper as it is)."""
    cfg = cfg or MotionConfig()

    def _move(point: np.ndarray) -> None:
        _checked(driver, lambda: driver.moveL([*map(float, point), *TOOL_DOWN], speed or cfg.speed,
                                              cfg.acceleration), should_stop)

    g_t, p_p = np.asarray(g_t, float), np.asarray(p_p, float)
    start = time.monotonic()
    up = np.array([0.0, 0.0, cfg.approach_height])
    out = MotionResult(ok=False)
    place = np.array([p_p[0], p_p[1], max(p_p[2], cfg.min_place_z)])
    try:
        _move(g_t + up)
        grasp = g_t.copy()
        _move(grasp)
        for attempt in range(cfg.grasp_retries + 1):
            out.grasp_attempts = attempt + 1
            if driver.grip():
                break
            driver.release()
            if attempt == cfg.grasp_retries or grasp[2] - cfg.retry_step < 0.0:
                _move(g_t + up)
                out.error = f"nothing grasped at {np.round(g_t, 3).tolist()} after {out.grasp_attempts} tries"
                return out
            grasp = grasp - (0, 0, cfg.retry_step)  # thin cloth: 2 mm lower
            out.notes.append(f"grip closed on nothing; retrying at z = {grasp[2]:.3f}")
            _move(grasp)
        points, speeds = carry_arc(grasp, place, cfg, speed)
        path = [[*map(float, q), *TOOL_DOWN, float(v), cfg.acceleration, cfg.blend] for q, v in zip(points, speeds)]
        _checked(driver, lambda: driver.moveL(path), should_stop)
        driver.release()
        _move(place + up)
        if cfg.retreat is not None:
            _move(np.asarray(cfg.retreat, float))
        out.ok = True
    except Stopped as e:
        out.error = f"stopped: {e}"
    except ProtectiveStop as e:
        out.error = f"protective stop: {e}"
    finally:
        out.duration_s = time.monotonic() - start
    return out
