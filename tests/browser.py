"""Headless Chromium for the browser tests: Debian's `chromium` driven by Playwright, never a download.

``chromium_path()`` is the system browser or None; tests that need it skip, saying why, without one.
Screenshots go to the test's folder, and also to ``HGCR_SCREENSHOTS`` (docs/img) when that is set.
"""

from __future__ import annotations

import os
import shutil
from contextlib import contextmanager
from pathlib import Path


def chromium_path() -> str | None:
    return os.environ.get("HGCR_CHROMIUM") or shutil.which("chromium") or shutil.which("chromium-browser")


NO_CHROMIUM = "no Chromium here (apt-get install chromium, or HGCR_CHROMIUM=/path/to/chromium)"


@contextmanager
def browser_page(width: int = 1280, height: int = 860):
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=chromium_path(), headless=True,
                                    args=["--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage"])
        try:
            page = browser.new_page(viewport={"width": width, "height": height})
            errors: list[str] = []
            page.on("pageerror", lambda e: errors.append(str(e)))
            page.js_errors = errors  # type: ignore[attr-defined]  # what the tests read the page's errors from
            yield page
        finally:
            browser.close()


def screenshot(page, tmp_path: Path, name: str) -> Path:
    path = tmp_path / name
    page.screenshot(path=str(path), full_page=True)
    if os.environ.get("HGCR_SCREENSHOTS"):
        dst = Path(os.environ["HGCR_SCREENSHOTS"])
        dst.mkdir(parents=True, exist_ok=True)
        shutil.copy(path, dst / name)
    return path
