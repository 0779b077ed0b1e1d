"""The demo page in a real browser: clicking a diagonal fold records it; bad clicks change nothing."""

from __future__ import annotations

import time

import numpy as np
import pytest
from browser import NO_CHROMIUM, browser_page, chromium_path, screenshot

from common.mcaplog.dataset import read_transitions
from common.net import free_port
from common.web import WebServer

MARGIN = 40  # demo.js's grey border around the image


@pytest.fixture
def demo_server(tmp_path):
    from services.demo_ui.app import create_app
    from services.demo_ui.session import DemoSession

    session = DemoSession("diagonal-fold", "simple", tmp_path / "human.mcap", seed=0)
    server = WebServer(create_app(session), "127.0.0.1", free_port()).start()
    yield server, session
    server.close()
    session.close()


def _click(page, uv):
    box = page.locator("#scene").bounding_box()
    scale = box["width"] / 720
    page.mouse.click(box["x"] + (MARGIN + uv[0]) * scale, box["y"] + (MARGIN + uv[1]) * scale)


def _grasp(page, uv) -> None:
    """The first click, and the page's answer that an action can start from it."""
    _click(page, uv)
    page.wait_for_function("document.getElementById('message').textContent.startsWith('grasping p')", timeout=20_000)


def _error(page) -> str:
    page.wait_for_selector("#error:not([hidden])", timeout=20_000)
    text = page.locator("#error").inner_text()
    page.evaluate("clearError()")
    return text


@pytest.mark.skipif(chromium_path() is None, reason=NO_CHROMIUM)
def test_demo_page_records_a_clicked_diagonal_fold_and_refuses_bad_input(demo_server, tmp_path):
    server, session = demo_server
    dataset = tmp_path / "human.mcap"
    with browser_page() as page:
        page.goto(server.url)
        page.wait_for_selector("#scene[data-ready]", timeout=20_000)
        view = page.evaluate("fetch('/api/view').then(r => r.json())")
        p1, p3 = view["endpoints"][0], view["endpoints"][2]
        assert view["image"].startswith("data:image/png;base64,") and view["step"] == 0
        # the shared style sheet is served with the page (no CDN, nothing fetched from outside)
        assert page.evaluate("getComputedStyle(document.querySelector('header')).backgroundColor") == "rgb(43, 58, 74)"

        assert page.locator("#goal").inner_text().startswith("Goal: fold the cloth along its diagonal: p1 onto p3")

        # bad input: each is shown on the page and nothing is recorded or moved; a bad grasp is refused
        # at its own click, before a placement is asked for
        _click(page, (-20, -20))
        assert "outside the camera image" in _error(page)
        _click(page, (p1[0] - 80, p1[1] - 40))  # on the table, 10 cm from every endpoint
        page.wait_for_selector("#error:not([hidden])", timeout=20_000)
        screenshot(page, tmp_path, "ui-demo-refused.png")  # (docs/ui.md: a refused click)
        assert "from the nearest endpoint" in _error(page)
        _grasp(page, p1), _click(page, (8, 8))  # the image's corner is off the table workspace
        assert "outside the table workspace" in _error(page)
        assert "moving" not in page.locator("#message").inner_text()  # no "the arm is moving…" left behind
        _grasp(page, p1), _click(page, (p1[0] + 2, p1[1]))  # the same point twice would use up a step
        assert "clicked on the grasp point" in _error(page)
        page.evaluate("ws.send('{not json')")
        assert "malformed message" in _error(page)
        page.evaluate("ws.send(JSON.stringify({op: 'act', grasp: 'p1'}))")
        assert "needs `grasp` and `place`" in _error(page)
        assert page.locator("#step").inner_text() == "0" and not dataset.exists()

        # a person's diagonal fold: p1 onto p3, then keep the episode
        _grasp(page, p1), _click(page, p3)
        page.wait_for_function("document.getElementById('final').textContent !== '–'", timeout=60_000)
        final = float(page.locator("#final").inner_text())
        assert final >= 80.0, final
        screenshot(page, tmp_path, "ui-demo.png")
        page.click("#keep")
        page.wait_for_function("document.getElementById('s-episodes').textContent === '1'", timeout=20_000)
        assert page.locator("#step").inner_text() == "0"  # the next episode started
        assert not page.js_errors, page.js_errors

    episodes = {}
    for key, tr in read_transitions(dataset):
        assert "/transitions/demo/" in key and tr.policy_version == -1
        episodes.setdefault(tr.episode, []).append(tr)
    assert len(episodes) == 1
    (steps,) = episodes.values()
    assert steps[-1].done and steps[-1].reward >= 80.0 and abs(steps[-1].reward - final) < 0.05


def test_demo_ui_with_gateway_acts_on_the_robot_cell(child_env, tmp_path):
    """`hgcr demo-ui --gateway`: the clicks go to the robot through the gateway (sim driver), the page's
    image is the cell's camera on the bus, the state comes from the perception service, and the kept
    episode lands in the dataset like a simulated one. (The page is the one the browser test drives.)"""
    import json
    import signal
    import subprocess

    import httpx
    from conftest import PYTHON, REPO
    from websockets.sync.client import connect

    env = dict(child_env, HGCR_RUN="cell", HGCR_TASK="diagonal-fold")
    port, out = free_port(), tmp_path / "cell-human.mcap"
    commands = (["gateway", "--robot", "ur5e", "--driver", "sim", "--camera", "top"],
                ["perception", "--source", "bus", "--camera", "top", "--robot", "ur5e"],
                ["demo-ui", "--port", str(port), "--run", "cell", "--gateway", "ur5e", "--out", str(out), "--json"])
    procs = [subprocess.Popen([PYTHON, "-m", "services.cli", *c], cwd=REPO, env=env, text=True,
                              stdout=open(tmp_path / f"{c[0]}.out", "w"), stderr=subprocess.STDOUT) for c in commands]
    try:
        view = None
        for _ in range(240):
            try:
                view = httpx.get(f"http://127.0.0.1:{port}/api/view", timeout=2).json()
                break
            except httpx.HTTPError:
                assert all(p.poll() is None for p in procs), (tmp_path / "demo-ui.out").read_text()[-2000:]
                time.sleep(0.5)
        assert view is not None and view["where"].startswith("robot ur5e")
        assert view["image"].startswith("data:image/png;base64,") and view["e_t"] > 0.5
        with connect(f"ws://127.0.0.1:{port}/ws", max_size=None) as ws:
            ws.recv(timeout=10)
            ws.send(json.dumps({"op": "act", "grasp": view["endpoints"][0], "place": view["endpoints"][2]}))
            done = json.loads(ws.recv(timeout=120))
            assert done["op"] == "view" and done["done"] and done["final_reward"] >= 80, done.get("message")
            ws.send(json.dumps({"op": "keep"}))
            assert json.loads(ws.recv(timeout=30))["stats"]["episodes"] == 1
    finally:
        for p in reversed(procs):
            p.send_signal(signal.SIGTERM)
        codes = [p.wait(60) for p in procs]
    assert codes == [0, 0, 0], [(tmp_path / f"{c[0]}.out").read_text()[-1500:] for c in commands]
    (steps,) = [[tr for _, tr in read_transitions(out)]]
    assert len(steps) == 1 and steps[0].done and steps[0].reward >= 80


def test_the_flattening_page_draws_eight_points_the_centre_and_a_flat_square(tmp_path):
    """What the page draws for flattening (no browser needed: the overlay is data): the octagon's 8 points
    and the contour centre as single pixels, the goal a square of side l_s around the centre."""
    from services.demo_ui.session import DemoSession

    session = DemoSession("flatten", "simple", tmp_path / "f.mcap", seed=3)
    try:
        v = session.view()
    finally:
        session.close()
    assert len(v["endpoints"]) == 8 and all(len(p) == 2 for p in v["endpoints"])
    assert len(v["centre"]) == 2 and all(isinstance(x, float) for x in v["centre"])
    goal = np.array(v["goal"])
    side_px = np.linalg.norm(goal[1] - goal[0])
    assert goal.shape == (4, 2) and abs(np.linalg.norm(goal[2] - goal[1]) - side_px) < 1.0
    assert abs(goal.mean(axis=0) - v["centre"]).max() < 2.0 and v["t_max"] == 10 and v["f_t"] < 0.9


def test_the_demo_page_shows_perceptions_reason_instead_of_an_action(tmp_path):
    """A cell whose perception refuses the start state (as `RobotEnv.reset` raises `StateRefused` with
    perception's reasons): the page's view carries the reason and no endpoints, a click is refused
    naming it, and "discard" asks again; once perception trusts the state, the episode goes on."""
    from common.robot.bus_env import StateRefused
    from services.demo_ui.scenes import SimScene
    from services.demo_ui.session import ClickError, DemoSession

    scene = SimScene("diagonal-fold", "simple")
    real_reset, refusals = scene.env.reset, ["occluded: something 0.21 m above the table covers the cloth's outline"]

    def reset(**kwargs):  # the first start is refused, as perception refuses a hand over a corner
        out = real_reset(**kwargs)
        if refusals:
            raise StateRefused(f"perception does not trust the start state: {refusals.pop()}")
        return out

    scene.env.reset = reset
    session = DemoSession("diagonal-fold", "simple", tmp_path / "human.mcap", seed=0, scene=scene)
    try:
        view = session.view()
        assert view["refused"] and "occluded: something 0.21 m" in view["refused"], view["refused"]
        assert view["endpoints"] == [] and view["goal"] == [] and view["e_t"] is None
        with pytest.raises(ClickError, match="occluded"):
            session.act([100, 100], [200, 200])
        session.discard()  # asks again: perception now trusts the state
        view = session.view()
        assert view["refused"] is None and len(view["endpoints"]) == 4 and view["e_t"] > 0.5
    finally:
        session.close()


def test_the_live_page_says_whether_the_actors_improve_on_the_demonstrations():
    """The live page's verdict (services/dashboard/view.py): the newest held-out evaluation against the
    end of pre-training's, beyond twice their standard error or not; and the learner's backlog as advice."""
    from services.dashboard.view import behind_verdict, learning_verdict

    pre = {"label": "pretrained", "version": 161, "mean": 85.3, "sem": 4.8, "success_rate": 0.8}
    assert learning_verdict([]).startswith("waiting")
    assert "newer weights are evaluated" in learning_verdict([pre])
    better = {"label": "latest", "version": 900, "mean": 97.0, "sem": 1.0, "success_rate": 0.98}
    assert learning_verdict([pre, better]).startswith("learning: weights v900: 97.0 ± 1.0 (success 98 %), +11.7")
    same = dict(better, mean=84.2, sem=4.3)
    assert learning_verdict([pre, same]).startswith("no change beyond noise yet")
    worse = dict(better, mean=64.6, sem=7.1)
    assert learning_verdict([pre, better, worse]).startswith("worse than its demonstrations")  # the newest counts
    assert behind_verdict(0) == "keeping up" and "fewer actors" in behind_verdict(2960) and behind_verdict(None) == "–"
    assert "behind by 2,960 updates (≈ 41 s of updates at 72/s)" in behind_verdict(2960, 72.0)
    from services.dashboard.view import process_state  # how a process ended, from its token and last metrics

    assert process_state(True, {}) == "running" and process_state(False, {"transitions": 5.0}) == "lost"
    assert process_state(False, {"finished": 1.0, "exit_code": 0.0}) == "finished (exit 0)"
    assert process_state(False, {"finished": 1.0, "exit_code": 1.0}) == "failed (exit 1)"
