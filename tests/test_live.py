"""The live browser viewer (storm_jax.viz.live): its server starts and stops in-process, what the
handle sets reaches the controller, and a real headless Chromium draws the page.

One viewer (a small controller: 100 particles x 20 steps, the kinematic plant) serves every test of
this file on a free port; `start` returns once the server listens and the first control step ran,
and every wait counts control steps or screenshots, never seconds. The browser test is skipped
where no Chromium is installed (`.ci/run` installs it).
"""

from __future__ import annotations

import threading
import urllib.error
import urllib.request

import numpy as np
import pytest

pytest.importorskip("viser", reason="the live viewer needs viser: pip install -e '.[viewer]'")

import storm_jax as sj  # noqa: E402
from storm_jax.viz.browser import HeadlessBrowser, find_chromium, png_pixels  # noqa: E402
from storm_jax.viz.live import LiveConfig, LiveViewer, live_task  # noqa: E402

MAX_SCREENSHOTS = 60  # tries for the page's first drawing (software WebGL on a busy CPU is slow)


@pytest.fixture(scope="module")
def viewer():
    from storm_jax.sim import make_kinematic_plant

    robot = sj.load_robot("franka_panda")
    start = robot.configuration("start")
    controller = sj.make_mpc(robot, sj.MPCConfig(num_particles=100, horizon=20), live_task(robot, start))
    plant = make_kinematic_plant(robot.chain, controller.config.control_dt)
    live = LiveViewer(robot, controller, plant, start, obstacles=[((0.3, -0.35, 0.3), 0.06)],
                      config=LiveConfig(port=0, realtime=False))
    live.start()
    yield live
    live.stop()


def test_bad_settings_fail_before_anything_starts():
    with pytest.raises(ValueError, match="port"):
        LiveConfig(port=70000)
    with pytest.raises(ValueError, match="draw_hz"):
        LiveConfig(draw_hz=0.0)
    robot = sj.load_robot("franka_panda")
    quiet = sj.make_mpc(robot, sj.MPCConfig(num_particles=16, horizon=4, info="none"))
    with pytest.raises(ValueError, match="info='full'"):
        LiveViewer(robot, quiet, None, robot.configuration("start"))


def test_the_page_is_served(viewer):
    with urllib.request.urlopen(viewer.url) as reply:
        assert reply.status == 200
        assert b"<html" in reply.read().lower()
    assert viewer.latest().step >= 1


def test_a_goal_set_through_the_handle_reaches_the_controller(viewer):
    viewer.set_mode("reach")
    first = viewer.latest()
    goal = first.ee_position + np.array([0.0, -0.1, -0.08])
    viewer.set_goal(goal, [0.0, 1.0, 0.0, 0.0])
    sent = viewer.wait_for(lambda s: np.allclose(s.target_position, goal, atol=1e-6), max_steps=5)
    assert sent.position_error > 0.1  # the arm starts 12.8 cm away
    reached = viewer.wait_for(lambda s: s.position_error < 0.02, max_steps=600)
    assert np.linalg.norm(reached.ee_position - goal) < 0.02
    with pytest.raises(ValueError, match="3 finite"):
        viewer.set_goal([0.0, np.nan, 0.0])


def test_weights_temperature_and_modes_change_the_next_steps(viewer):
    viewer.set_weight("goal_pose", "position_weight", 150.0)
    viewer.set_temperature(2.0)
    with pytest.raises(KeyError, match="no weight"):
        viewer.set_weight("goal_pose", "nonexistent", 1.0)
    with pytest.raises(ValueError, match="temperature"):
        viewer.set_temperature(0.0)
    anchor = viewer.latest().target_position.copy()
    viewer.set_goal(anchor)
    viewer.set_mode("track")
    on_circle = viewer.wait_for(lambda s: s.mode == "track", max_steps=5)
    later = viewer.wait_for(lambda s: s.step >= on_circle.step + 10, max_steps=20)
    radius = viewer.config.track_radius
    centre = anchor - np.array([radius, 0.0, 0.0])  # the circle starts at the anchor
    for stats in (on_circle, later):
        assert abs(np.linalg.norm(stats.target_position - centre) - radius) < 1e-4
    assert np.linalg.norm(later.target_position - on_circle.target_position) > 1e-3  # the target moves
    viewer.set_mode("orientation cone")
    coned = viewer.wait_for(lambda s: s.mode == "orientation cone", max_steps=5)
    assert np.allclose(coned.target_position, anchor, atol=1e-6)  # back at the gizmo
    viewer.set_mode("reach")


def settled(browser) -> np.ndarray:
    return png_pixels(browser.settled_screenshot(MAX_SCREENSHOTS))


def _changed_pixels(a: np.ndarray, b: np.ndarray) -> int:
    return int((np.abs(a - b).max(axis=-1) > 30).sum())


@pytest.mark.slow  # a real browser end to end (~85 s on 2 cores): the slow tier (.ci/run's third step)
@pytest.mark.skipif(find_chromium() is None, reason="no Chromium on PATH (apt-get install chromium): "
                                                     "the real-browser test needs one")
def test_a_real_browser_draws_the_arm_and_follows_the_goal(viewer):
    viewer.pause()  # a still scene: what changes on the page is what the test changes
    viewer.wait_for(lambda s: s.paused, max_steps=5)
    with HeadlessBrowser(960, 640) as browser:
        browser.open(viewer.url)
        assert viewer.wait_for_client(), "the page never connected to the viewer"
        browser.drawn_screenshot(MAX_SCREENSHOTS)
        with_arm = settled(browser)
        viewer.show_robot(False)
        without_arm = settled(browser)
        viewer.show_robot(True)
        assert _changed_pixels(settled(browser), with_arm) < 50  # the arm back: the picture as before
        viewer.set_goal(viewer.latest().target_position + np.array([0.0, 0.25, 0.15]))
        moved = settled(browser)
    viewer.resume()
    arm_pixels, goal_pixels = _changed_pixels(without_arm, with_arm), _changed_pixels(moved, with_arm)
    assert arm_pixels > 2000, f"hiding the arm changed only {arm_pixels} pixels: is it drawn?"
    assert goal_pixels > 200, f"moving the goal changed only {goal_pixels} pixels"


def test_stop_ends_the_threads_and_closes_the_port(viewer):
    port = viewer.port
    viewer.stop()
    assert not [t for t in threading.enumerate() if t.name.startswith("storm_jax-")]
    with pytest.raises(urllib.error.URLError):
        urllib.request.urlopen(f"http://127.0.0.1:{port}/", timeout=5)
    viewer.stop()  # idempotent (the fixture stops it again)


@pytest.mark.slow  # the script end to end (compile, server, a headless browser): the slow tier
@pytest.mark.skipif(find_chromium() is None, reason="no Chromium on PATH (apt-get install chromium): "
                                                     "--measure connects one")
def test_the_script_measures_the_step_without_and_with_a_browser(tmp_path):
    import json
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parent.parent
    output = tmp_path / "live.json"
    result = subprocess.run([sys.executable, "experiments/live.py", "--port", "0", "--particles", "32", "--horizon",
                             "8", "--measure", "10", "--output", str(output)], cwd=root, capture_output=True,
                            text=True)
    assert result.returncode == 0, result.stderr[-2000:]
    rows = json.loads(output.read_text())["rows"]
    assert [row["browser"] for row in rows] == ["none", "headless Chromium (drawing)"]
    assert all(row["steps"] >= 10 and row["step_p50_ms"] > 0 for row in rows)
