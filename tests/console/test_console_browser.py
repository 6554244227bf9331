"""The console end to end in a real browser: headless Debian Chromium driven by Playwright
against a real ``retnav-console`` process. Runs in the default suite (CI): the set-up
installs Chromium when it is missing (``apt-get install chromium``, about 20 s)."""

from __future__ import annotations

import math
import os
import shutil
import subprocess
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from consolehelpers import ConsoleProcess

# The console steps its world in real time: measured alone, not beside another worker.
pytestmark = pytest.mark.serial

CHROMIUM = "/usr/bin/chromium"


@pytest.fixture(scope="module")
def chromium() -> str:
    """Debian's Chromium, installed by apt when missing (Playwright's own download cannot
    work here)."""
    if not os.path.exists(CHROMIUM):
        apt = shutil.which("apt-get")
        if apt is None:
            pytest.fail(f"{CHROMIUM} is missing and there is no apt-get to install it")
        env = dict(os.environ, DEBIAN_FRONTEND="noninteractive")
        r = subprocess.run([apt, "install", "-y", "-q", "chromium"], capture_output=True,
                           text=True, env=env, timeout=900)
        if r.returncode != 0:
            subprocess.run([apt, "update", "-q"], capture_output=True, env=env, timeout=900)
            r = subprocess.run([apt, "install", "-y", "-q", "chromium"], capture_output=True,
                               text=True, env=env, timeout=900)
        if not os.path.exists(CHROMIUM):
            pytest.fail(f"could not install chromium (apt-get install chromium):\n{r.stderr}")
    return CHROMIUM


@pytest.fixture(scope="module")
def browser(chromium: str) -> Iterator[object]:
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=chromium, headless=True,
                              args=["--no-sandbox", "--disable-gpu"])
        yield b
        b.close()


def _state(page) -> dict:
    return page.evaluate("window.consoleStats.state")


def _wait_phase(page, phases: tuple[str, ...], timeout_ms: int) -> dict:
    page.wait_for_function(
        f"window.consoleStats.phase && {list(phases)!r}.includes(window.consoleStats.phase)",
        timeout=timeout_ms)
    return _state(page)


def _click_image(page, u: float, v: float) -> None:
    box = page.locator("#view").bounding_box()
    page.mouse.click(box["x"] + u * box["width"] / 640.0, box["y"] + v * box["height"] / 480.0)


def test_click_a_goal_watch_it_land_then_stop_a_second_one(browser, tmp_path: Path) -> None:
    proc = ConsoleProcess(tmp_path / "console")
    try:
        page = browser.new_page(viewport={"width": 1200, "height": 800})
        page.goto(proc.url)
        # 1. frames arrive, and two of them differ (the camera's noise, the tip's motion)
        page.wait_for_function("window.consoleStats.frames >= 3", timeout=30_000)
        a = page.evaluate("document.getElementById('view').toDataURL()")
        page.wait_for_timeout(400)
        b = page.evaluate("document.getElementById('view').toDataURL()")
        assert a != b
        assert _state(page)["phase"] == "idle"

        # a click off the retina is refused on the page, and nothing starts
        _click_image(page, 3, 3)
        page.wait_for_function("document.getElementById('message').textContent.length > 0",
                               timeout=10_000)
        assert "off the retina" in page.inner_text("#message")
        assert _state(page)["phase"] == "idle"

        # 2. a click on the image sets the goal; the oracle-driven navigation stops at it
        _click_image(page, 335, 250)
        _wait_phase(page, ("sampling", "fit", "navigating"), 10_000)
        st = _wait_phase(page, ("reached", "safe_stop", "timeout", "failed"), 90_000)
        assert st["phase"] == "reached", st["reason"]
        np.testing.assert_allclose(st["goal_px"], [335, 250], atol=1.0)

        # 3. the final error, as the page shows it, against the world's truth
        page.wait_for_function("window.consoleStats.state.last_trial", timeout=10_000)
        st = _state(page)
        last = st["last_trial"]
        tip, goal = np.array(st["truth"]["tip_p"]), np.array(st["truth"]["last_goal_p"])
        assert last["xy_error_mm"] <= 0.05
        assert abs(float(np.hypot(*(tip - goal)[:2])) - last["xy_error_mm"]) < 0.01
        assert f"{last['xy_error_mm']:.4f} mm" in page.inner_text("#last-trial")

        # 4. a second navigation, stopped from the page: honoured within one control period
        page.wait_for_function("window.consoleStats.state.truth.speed_mm_s < 0.02",
                               timeout=10_000)  # a click is taken with the tip at rest
        _click_image(page, 300, 225)
        _wait_phase(page, ("navigating",), 30_000)
        page.wait_for_function("window.consoleStats.state.truth.speed_mm_s > 0.4",
                               timeout=30_000)
        page.wait_for_timeout(300)  # 5. (below) a screenshot during the navigation
        page.screenshot(path=str(tmp_path / "console.png"))
        page.click("#stop")
        st = _wait_phase(page, ("stopped",), 10_000)
        T = st["period_s"]
        stop = st["stop"]
        assert 0.0 <= stop["applied_t"] - stop["requested_t"] <= T + 1e-9
        # wall time: a few periods on a quiet machine, 206 ms once with the suite sharing its 2
        # cores with a collection; the bound catches a stop left queued to the plan's end (s).
        # The exact check, in the world's time, is the line above.
        assert stop["latency_ms"] <= 1000.0
        a_max = 10.0  # robot.a_max_mm_s2: braking from <= 3 mm/s takes ceil(3 / (a T)) periods
        t_rest = stop["applied_t"] + (math.ceil(3.0 / (a_max * T)) + 2) * T
        page.wait_for_function(f"window.consoleStats.state.t > {t_rest}", timeout=10_000)
        assert _state(page)["truth"]["speed_mm_s"] < 0.02

        # 5. the screenshot of the console during that navigation
        shot = os.environ.get("RETNAV_CONSOLE_SCREENSHOT")
        if shot:  # the README's picture: RETNAV_CONSOLE_SCREENSHOT=docs/images/console.png
            shutil.copy(tmp_path / "console.png", shot)
        assert (tmp_path / "console.png").stat().st_size > 10_000
        page.close()
        assert proc.interrupt() == 0
        (csv_path,) = (tmp_path / "console").glob("*/trials.csv")  # the session's folder
        rows = csv_path.read_text().splitlines()
        assert len(rows) == 3 and "reached" in rows[1] and "stopped" in rows[2]
    finally:
        proc.kill()
