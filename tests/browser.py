"""Open a page in a real headless Chromium (Debian's `chromium`, driven by playwright) offline.

CI installs the browser (.ci/run); elsewhere a test that needs it is skipped when it is absent.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"


def open_offline(page_path: Path, screenshot: Path, evaluate: dict[str, str] | None = None) -> dict:
    """Load `page_path` with the network off; console errors, requests, images, screenshots.

    Returns `errors` (console errors and uncaught exceptions), `requests` (every URL the page
    asked for), `images` ([complete, naturalWidth] of each <img>), `canvas` (the #view
    canvas as an RGB array, from a screenshot of it: what the browser really drew), and under
    each key of `evaluate` what its JavaScript expression gave in the loaded page (the DOM as
    the browser built it).
    """
    if not Path(CHROMIUM).exists():
        if os.environ.get("CI"):
            pytest.fail(f"{CHROMIUM} not found: .ci/run installs Debian's chromium package")
        pytest.skip("headless Chromium (Debian package chromium) is not installed")
    from playwright.sync_api import sync_playwright

    errors: list[str] = []
    requests: list[str] = []
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=["--no-sandbox"])
        try:
            context = browser.new_context(offline=True, viewport={"width": 1200, "height": 900})
            page = context.new_page()
            page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
            page.on("pageerror", lambda e: errors.append(str(e)))
            page.on("request", lambda r: requests.append(r.url))
            page.goto(Path(page_path).resolve().as_uri())
            page.wait_for_load_state("load")
            images = page.evaluate(
                "Array.from(document.images).map(i => [i.complete, i.naturalWidth])"
            )
            found = {key: page.evaluate(js) for key, js in (evaluate or {}).items()}
            page.screenshot(path=str(screenshot), full_page=True)
            canvas_png = page.locator("#view").screenshot()
        finally:
            browser.close()
    canvas = cv2.imdecode(np.frombuffer(canvas_png, np.uint8), cv2.IMREAD_COLOR)[..., ::-1]
    return {"errors": errors, "requests": requests, "images": images, "canvas": canvas, **found}


def colour_fraction(image: np.ndarray, rgb: tuple[int, int, int], tolerance: int = 60) -> float:
    """Fraction of the pixels within `tolerance` (max abs difference) of a colour."""
    return float((np.abs(image.astype(int) - rgb).max(-1) <= tolerance).mean())
