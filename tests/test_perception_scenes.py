"""Perception on frames the project's renderer does not make (tests/scenes.py): every frame is either
measured within 5 mm of the truth or refused with a reason that names the gate, never silently wrong."""

from __future__ import annotations

import math
from typing import Any

import cv2
import numpy as np
import pytest
import scenes as S

from common.perception import gates
from common.perception.camera import CameraModel
from common.perception.endpoints import NoCloth
from common.perception.state import StateBuilder
from common.tasks import CLOTH_SIDE_M, TASKS

CENTRE = np.array([0.45, 0.0])
RED, BLUE, GREY = S.solid((190, 35, 40)), S.solid((40, 70, 170)), S.solid((110, 110, 110))
GATES = ("area", "extent", "height", "jump", "occluded", "depth", "table", "corners")


def _camera(seed: int) -> S.Camera:
    r = np.random.default_rng(seed)
    return S.Camera.looking_at([*CENTRE, 0.0], r.uniform(0.75, 0.95), r.uniform(55, 75), r.uniform(-30, 30))


def _over(camera: S.Camera, point: np.ndarray, height: float) -> np.ndarray:
    """The (x, y) at ``height`` on the line from ``point`` to the camera: what stands there hides it."""
    eye = camera.T_base_cam[:3, 3]
    t = (height - point[2]) / (eye[2] - point[2])
    return (point + t * (eye - point))[:2]


def _case(name: str, seed: int) -> tuple[S.Scene, str, dict]:
    """(scene, task, render options) of one named case."""
    cam = _camera(seed)
    a = float(np.random.default_rng(100 + seed).uniform(-0.4, 0.4))
    wood = S.wood(seed=seed)
    corner = np.array([*S._square(CENTRE, a)[1], 0.002])
    stripes = S.stripes(CENTRE, np.array([math.cos(a), math.sin(a)]), 0.02, (235, 232, 220), (40, 70, 170))
    task, opts = "diagonal-fold", dict[str, Any]()
    if name == "plain table":
        sc = S.Scene(cam).cloth_square(CENTRE, a, RED)
    elif name == "wood grain and seams":
        sc = S.Scene(cam, table=wood).cloth_square(CENTRE, a, BLUE)
    elif name == "checkered table":
        sc = S.Scene(cam, table=S.checker()).cloth_square(CENTRE, a, RED)
    elif name == "striped cloth on wood":
        sc = S.Scene(cam, table=wood).cloth_square(CENTRE, a, stripes)
    elif name == "striped cloth, one stripe the table's colour":
        sc = S.Scene(cam).cloth_square(CENTRE, a, stripes)
    elif name == "axis fold on wood":
        sc, task = S.Scene(cam, table=wood).axis_fold(CENTRE, a, RED), "axis-fold"
    elif name == "diagonal fold seen afresh":
        sc = S.Scene(cam, table=wood).diagonal_fold(CENTRE, a, RED)
    elif name == "crumpled on wood":
        sc, task = S.Scene(cam, table=wood).crumpled(CENTRE, RED, seed), "flatten"
    elif name == "a shadow across the cloth":
        sc = S.Scene(cam, table=wood).cloth_square(CENTRE, a, BLUE).shadow(CENTRE + [0.1, 0.05], [0.12, 0.06], 0.5)
    elif name == "under-exposed":
        sc, opts = S.Scene(cam, table=wood).cloth_square(CENTRE, a, BLUE), {"exposure": 0.35}
    elif name == "over-exposed":
        sc, opts = S.Scene(cam, table=wood).cloth_square(CENTRE, a, RED), {"exposure": 1.9}
    elif name == "depth dropout and flying pixels":
        sc = S.Scene(cam, table=wood).cloth_square(CENTRE, a, RED).box(CENTRE + [0.3, 0.2], (0.06, 0.06, 0.1), GREY)
        opts = {"dropout": 0.05, "flying": 1.0}
    elif name == "an arm in view, clear of the cloth":
        sc = S.Scene(cam, table=wood).cloth_square(CENTRE, a, RED).box(CENTRE + [0.3, 0.0], (0.07, 0.5, 0.07),
                                                                        S.solid((90, 150, 200)), bottom=0.25)
    elif name == "an arm over a corner":
        sc = S.Scene(cam, table=wood).cloth_square(CENTRE, a, RED)
        sc.box(_over(cam, corner, 0.28), (0.07, 0.4, 0.07), S.solid((90, 150, 200)), bottom=0.25)
    elif name == "a hand over a corner":
        sc = S.Scene(cam, table=wood).cloth_square(CENTRE, a, RED)
        sc.box(_over(cam, corner, 0.08), (0.09, 0.17, 0.03), S.solid((222, 172, 140)), bottom=0.05)
    elif name == "a block on a corner":
        sc = S.Scene(cam, table=wood).cloth_square(CENTRE, a, RED).box(corner[:2], (0.06, 0.06, 0.06), GREY)
    elif name == "a depth hole under a corner":
        sc = S.Scene(cam, table=wood).cloth_square(CENTRE, a, RED)
        opts = {"holes": [(tuple(cam.project(corner[None])[0][0]), 14)]}
    elif name == "the table 3 cm higher than calibrated":
        sc = S.Scene(cam, table=wood, table_z=0.03).cloth_square(CENTRE, a, RED, z=0.032)
    else:
        raise KeyError(name)
    return sc, task, opts


MEASURED = ["plain table", "wood grain and seams", "checkered table", "striped cloth on wood", "axis fold on wood",
            "crumpled on wood", "a shadow across the cloth", "under-exposed", "over-exposed",
            "depth dropout and flying pixels", "an arm in view, clear of the cloth"]
REFUSED = {"a block on a corner": "occluded", "an arm over a corner": "occluded", "a hand over a corner": "occluded",
           "a depth hole under a corner": "depth", "the table 3 cm higher than calibrated": "table",
           "diagonal fold seen afresh": "corners"}
EITHER = ["striped cloth, one stripe the table's colour"]


def _errors(sc: S.Scene, task: str, seen) -> np.ndarray:
    """Per perceived endpoint, its distance (m) to the truth: the nearest true corner (3-D) for the
    folds, the true outline (on the table) for flattening's octagon points."""
    if task == "flatten":
        outline = sc.outline.astype(np.float32).reshape(-1, 1, 2)
        return np.array([abs(cv2.pointPolygonTest(outline, (float(p[0]), float(p[1])), True)) for p in seen.endpoints])
    return np.array([np.linalg.norm(sc.corners - p, axis=1).min() for p in seen.endpoints])


def _outcome(name: str, seed: int):
    sc, task, opts = _case(name, seed)
    rgb, depth = sc.render(seed=seed, **opts)
    cam = CameraModel(sc.camera.K, sc.camera.T_base_cam, sc.camera.width, sc.camera.height)
    try:
        seen = StateBuilder(TASKS[task], cam).measure(rgb, depth)
    except NoCloth as e:
        return sc, task, None, [f"no cloth: {e}"]
    return sc, task, seen, gates.check(seen, task)


@pytest.mark.parametrize("seed", [0, 1])
def test_every_frame_is_measured_within_5_mm_or_refused_by_name(seed):
    worst, refused = {}, {}
    for name in MEASURED + list(REFUSED) + EITHER:
        sc, task, seen, reasons = _outcome(name, seed)
        assert all(r.split(":")[0] in GATES + ("no cloth",) for r in reasons), (name, reasons)
        if reasons:
            refused[name] = reasons
            continue
        err = _errors(sc, task, seen)
        worst[name] = float(err.max())
        assert err.max() < 0.005, (name, np.round(1000 * err, 1))  # accepted: within 5 mm, never worse
        truth = abs(cv2.contourArea(sc.outline.astype(np.float32))) / CLOTH_SIDE_M ** 2
        assert seen.f_t == pytest.approx(truth, abs=0.04), name
        if task != "flatten":  # and every true corner has a perceived one
            assert all(np.linalg.norm(seen.endpoints - c, axis=1).min() < 0.005 for c in sc.corners), name
    assert not set(MEASURED) & set(refused), {k: refused[k] for k in set(MEASURED) & set(refused)}
    for name, gate in REFUSED.items():
        assert name in refused and any(r.startswith(gate) for r in refused[name]), (name, refused.get(name))


def test_the_service_says_on_the_bus_why_it_refuses_a_frame(router_endpoint, session, monkeypatch):
    """`hgcr perception` on the bus camera, fed the generator's frames: a bare table goes out as a
    state with the reason "no cloth: …" and quality 0 (not silence: the robot holds and says it), a
    block on a corner as "occluded: …", and the plain cloth with no reasons and its quality."""
    import threading

    from conftest import until

    from common.bus import keys
    from common.bus.camera import CameraPublisher
    from common.bus.messages import PerceptionState, decode
    from services.perception.loop import run
    from services.perception.settings import PerceptionSettings

    monkeypatch.setenv("ZENOH_CONNECT", router_endpoint)
    got: list[PerceptionState] = []
    sub = session.declare_subscriber(keys.perception_state("scenes", "top"),
                                     lambda s: got.append(decode(s.payload.to_bytes(), PerceptionState)))
    stop = threading.Event()
    service = threading.Thread(target=run, args=(PerceptionSettings(run="scenes", task="diagonal-fold"), stop))
    service.start()
    camera = CameraPublisher(session, "scenes", "top", 100.0)
    try:
        bare = S.Scene(_camera(0), table=S.wood(seed=0))
        blocked, _, _ = _case("a block on a corner", 0)
        plain, _, _ = _case("wood grain and seams", 0)
        for scene, expect in ((bare, "no cloth: "), (blocked, "occluded: "), (plain, None)):
            rgb, depth = scene.render(seed=0)
            first = camera.published  # the service may still answer the scene before: its frames are older
            until(lambda: camera.publish(rgb, depth, scene.camera.K, scene.camera.T_base_cam)  # noqa: B023
                  or any(m.frame_seq >= first for m in got), 20, f"a state for {expect}")  # noqa: B023
            msg = next(m for m in got if m.frame_seq >= first)
            if expect is None:
                assert msg.reasons == [] and msg.quality > 0.9, msg.reasons
            else:
                assert msg.reasons and msg.reasons[0].startswith(expect) and msg.quality == 0.0, msg.reasons
    finally:
        stop.set()
        service.join(timeout=10)
        sub.undeclare()
    assert not service.is_alive()
