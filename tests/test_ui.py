"""The demo page in a real browser: clicking a diagonal fold records it; bad clicks change nothing."""

from __future__ import annotations

import pytest

from browser import NO_CHROMIUM, browser_page, chromium_path, screenshot
from common.mcaplog.dataset import read_transitions
from common.web import WebServer, free_port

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

        # bad input: each is shown on the page and nothing is recorded or moved
        _click(page, (-20, -20)), _click(page, p3)
        assert "outside the 640 × 480 image" in _error(page)
        _click(page, (p1[0] - 80, p1[1] - 40)), _click(page, p3)  # on the table, 10 cm from every endpoint
        assert "from the nearest endpoint" in _error(page)
        _click(page, p1), _click(page, (8, 8))  # the image's corner is off the table workspace
        assert "outside the table workspace" in _error(page)
        page.evaluate("ws.send('{not json')")
        assert "malformed message" in _error(page)
        page.evaluate("ws.send(JSON.stringify({op: 'act', grasp: 'p1'}))")
        assert "needs `grasp` and `place`" in _error(page)
        assert page.locator("#step").inner_text() == "0" and not dataset.exists()

        # a person's diagonal fold: p1 onto p3, then keep the episode
        _click(page, p1), _click(page, p3)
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
