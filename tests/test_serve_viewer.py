"""The live viewer in a real headless Chromium, and the simulated tracker that feeds it."""

from __future__ import annotations

import json
import shutil
import tempfile
import time
import urllib.request

import numpy as np
import pytest
from serve_fixtures import monkeypatch_module, planner, running_server, serve_pipe  # noqa: F401 (fixtures)

from omg_core.serve.client import PlanClient
from omg_core.serve.live import LiveTracker, LiveTrackerConfig
from omg_core.serve.protocol import MotionPlanChunk
from omg_core.serve.viewer import Viewer, frame_difference

CHROMIUM_FLAGS = (
    "--headless --no-sandbox --disable-gpu --disable-quic --no-first-run --disable-background-networking "
    "--disable-component-update --disable-sync --window-size=1100,800"
).split()


def _browser_or_skip():
    webdriver = pytest.importorskip("selenium.webdriver", reason="selenium is not installed (pip install selenium)")
    from selenium.webdriver.chrome.service import Service

    binary = shutil.which("chromium") or shutil.which("chromium-browser") or shutil.which("google-chrome")
    driver = shutil.which("chromedriver")
    if binary is None or driver is None:
        pytest.skip("no Chromium / chromedriver (Debian: apt-get install chromium chromium-driver; .ci/run does)")
    options = webdriver.ChromeOptions()
    for flag in CHROMIUM_FLAGS:
        options.add_argument(flag)
    profile = tempfile.mkdtemp(prefix="omg-chromium-")
    options.add_argument(f"--user-data-dir={profile}")
    options.binary_location = binary
    browser = webdriver.Chrome(service=Service(driver), options=options)
    browser.set_page_load_timeout(30)
    browser.set_script_timeout(30)
    return browser, profile


def _render_or_skip():
    from omg_core.sim.render import RenderError, available_backend

    try:
        available_backend()
    except RenderError as exc:
        pytest.skip(str(exc))


def test_live_tracker_splices_plans_at_the_current_frame(planner, serve_pipe):
    with running_server(planner) as server, PlanClient(server.endpoint, timeout_s=20) as client:
        tracker = LiveTracker(client, serve_pipe.robot, LiveTrackerConfig(root_assist=0.3))
        tracker.set_prompt("walk forward")
        deadline = time.monotonic() + 30
        while tracker.plans < 2 and time.monotonic() < deadline:
            tracker.step()
        assert tracker.plans >= 2 and tracker.status()["plan_prompt"] == "walk forward"
        assert tracker.frame > 0 and np.isfinite(tracker.qpos).all()
        assert tracker.history().shape == (10, 36)
        # a plan requested 10 frames ago starts 10 tracker frames (0.2 s) in
        qpos = np.repeat(tracker.qpos[None].astype(np.float32), 60, axis=0)
        qpos[:, 7] = np.arange(60) / 30.0  # a ramp to read the time off
        plan = MotionPlanChunk(qpos, fps=30.0, request_id="x", plan_id=99, request_tracker_frame=tracker.frame - 10)
        tracker.splice(plan)
        assert tracker.buffer_remaining == 99 - 10 + 0  # 2 s at 50 Hz is 99 frames; 10 already executed
        start = tracker._buffer[tracker.frame - tracker._offset]
        assert start[7] == pytest.approx(10 / 50.0, abs=1e-6)


def test_viewer_in_a_real_headless_browser(planner, serve_pipe, tmp_path):
    _render_or_skip()
    browser, profile = _browser_or_skip()
    from selenium.webdriver.common.by import By
    from selenium.webdriver.support.ui import WebDriverWait

    try:
        with running_server(planner, mode="async") as server, PlanClient(server.endpoint, timeout_s=20) as client:
            tracker = LiveTracker(client, serve_pipe.robot, LiveTrackerConfig(root_assist=0.3))
            viewer = Viewer(tracker, modalities=serve_pipe.modalities, port=0, mode="async").start()
            try:
                status = json.loads(urllib.request.urlopen(viewer.url + "status", timeout=10).read())
                assert status["modalities"] == ["text", "audio", "human_ref"]
                browser.get(viewer.url)
                assert "OMG live planner" in browser.title
                buttons = [b.text for b in browser.find_elements(By.CSS_SELECTOR, "button[data-modality]")]
                assert buttons == ["text", "audio", "human_ref"]
                wait = WebDriverWait(browser, 40)
                wait.until(lambda b: b.execute_script("return document.getElementById('view').naturalWidth") > 0)
                wait.until(lambda b: b.find_element(By.ID, "plan-id").text not in ("", "-"))
                view = browser.find_element(By.ID, "view")
                first = view.screenshot_as_png
                changed = False
                for _ in range(40):  # the MJPEG stream keeps drawing the robot as it moves
                    time.sleep(0.25)
                    if frame_difference(first, view.screenshot_as_png) > 0.5:
                        changed = True
                        break
                assert changed, "the live frame did not change"
                before = int(browser.find_element(By.ID, "plan-id").text)
                box = browser.find_element(By.ID, "prompt")
                box.clear()
                box.send_keys("wave both hands")
                browser.find_element(By.ID, "send").click()
                wait.until(lambda b: b.find_element(By.ID, "plan-prompt").text == "wave both hands")
                assert int(browser.find_element(By.ID, "plan-id").text) > before
                assert browser.find_element(By.ID, "latency").text.endswith("ms")
                assert tracker.latest_plan.prompt == "wave both hands"
                browser.save_screenshot(str(tmp_path / "viewer.png"))
                assert (tmp_path / "viewer.png").stat().st_size > 10_000
                bad = urllib.request.Request(
                    viewer.url + "condition", data=b'{"modality": "pico", "path": "x"}', method="POST",
                    headers={"Content-Type": "application/json"},
                )
                with pytest.raises(urllib.error.HTTPError) as caught:
                    urllib.request.urlopen(bad, timeout=10)
                assert caught.value.code == 400
            finally:
                viewer.stop()
    finally:
        browser.quit()
        shutil.rmtree(profile, ignore_errors=True)
