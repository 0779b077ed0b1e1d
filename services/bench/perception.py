"""`hgcr bench perception`: the camera pipeline's cost per 640×480 frame of the simulated camera.

Frames come from oracle episodes (flat, folded part-way, folded) at several start poses. ``detect_ms``
is a whole detection from pixels to s_t (the table plane and the cloth's mask, then edges, contour,
Douglas–Peucker, MMDVS, sub-pixel corners, lifting onto the plane, f_t); ``track_ms`` is one pyramidal Lucas–Kanade update of the endpoints between consecutive frames;
``fps`` is the rate of the per-frame loop a camera stream runs after the first detection (track, then
s_t from the tracked points). One thread, the process pinned to whatever core it runs on.
"""

from __future__ import annotations

import statistics
import time
from typing import Any

import cv2
import numpy as np

from common.perception.camera import CameraModel
from common.perception.state import StateBuilder
from common.perception.tracking import EndpointTracker
from common.sim.camera import SimCamera
from common.sim.env import ClothEnv
from common.sim.oracle import oracle_action


def frames(task: str, episodes: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """(rgb, depth) of every state of ``episodes`` oracle episodes."""
    env = ClothEnv(task)
    cam = SimCamera.overhead(env.world.config)
    out = []
    try:
        for seed in range(episodes):
            env.reset(seed=seed)
            out.append(cam.render(env.world.nodes(), env.world.faces))
            done, t = False, 0
            while not done:
                _, _, done, truncated, _ = env.step(oracle_action(env, t))
                out.append(cam.render(env.world.nodes(), env.world.faces))
                done, t = done or truncated, t + 1
    finally:
        env.close()
    return out


def bench(task: str = "diagonal-fold", episodes: int = 4, repeats: int = 20) -> dict[str, Any]:
    cv2.setNumThreads(1)
    shots = frames(task, episodes)
    env = ClothEnv(task)
    cam = SimCamera.overhead(env.world.config)
    spec = env.spec_task
    env.close()
    builder = StateBuilder(spec, CameraModel(cam.K, cam.T_base_cam, cam.width, cam.height))
    detect_s, track_s, loop_s = [], [], []
    for _ in range(repeats):
        for rgb, depth in shots:
            t0 = time.perf_counter()
            builder.measure(rgb, depth)
            detect_s.append(time.perf_counter() - t0)
    tracker = EndpointTracker()
    for _ in range(repeats):
        rgb0, depth0 = shots[0]
        tracker.start(rgb0, builder.measure(rgb0, depth0).pixels)
        for rgb, depth in shots[1:]:
            t0 = time.perf_counter()
            tracker.update(rgb)
            t1 = time.perf_counter()
            builder.measure(rgb, depth, pixels=tracker.pixels)
            t2 = time.perf_counter()
            track_s.append(t1 - t0)
            loop_s.append(t2 - t0)
    ms = lambda xs: round(1000 * statistics.median(xs), 3)  # noqa: E731
    return {"task": task, "frames": len(shots), "width": cam.width, "height": cam.height,
            "detect_ms": ms(detect_s), "detect_ms_p90": round(1000 * float(np.percentile(detect_s, 90)), 3),
            "track_ms": ms(track_s), "track_ms_p90": round(1000 * float(np.percentile(track_s, 90)), 3),
            "fps": round(1.0 / statistics.median(loop_s), 1),
            "targets": "detect_ms ≤ 30, track_ms ≤ 5, fps ≥ 30 (one core)"}
