"""The operator page (issue 18) in a real browser: Debian's headless Chromium, driven
by Selenium, against a real server while a simulated robot runs an episode."""

import os
import shutil
import threading
import time
from pathlib import Path

import httpx
import pytest

from clients.remote import connect_policy
from clients.sim.env import make_env
from clients.sim.episodes import run_episode, sim_executor_config
from service.testing import RunningServer

# starts a server, a simulator and a browser: left out of `pytest -m "not slow"`
pytestmark = pytest.mark.slow

BUNDLE = Path(__file__).resolve().parents[1] / "service" / "default_bundle"
TOKEN = "operator-page-test-token"
ADMIN = "operator-page-admin-token"
CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
CHROMEDRIVER = shutil.which("chromedriver")


@pytest.fixture(scope="module")
def server():
    with RunningServer(BUNDLE, token=TOKEN, admin_token=ADMIN, ui_rate_hz=4.0) as srv:
        yield srv


def test_the_page_is_static_and_its_data_needs_the_token(server):
    page = httpx.get(server.url + "/ui")
    assert page.status_code == 200 and "operator view" in page.text
    assert "focuspoolLast" not in page.text  # no data in the shell itself
    assert httpx.get(server.url + "/ui/app.js").status_code == 200
    for name in ("config.py", "..%2Fconfig.py", "index.html"):  # a fixed list of files, nothing else
        assert httpx.get(server.url + "/ui/" + name).status_code == 404, name
    assert httpx.get(server.url + "/ui/events").status_code == 401
    bad = httpx.get(server.url + "/ui/events", headers={"Authorization": "Bearer nope"})
    assert bad.status_code == 401
    with httpx.stream("GET", server.url + "/ui/events", headers={"Authorization": f"Bearer {TOKEN}"},
                      timeout=10) as resp:
        assert resp.status_code == 200 and resp.headers["content-type"].startswith("text/event-stream")
        line = next(iter(resp.iter_lines()))
        assert line.startswith("data: {") and '"model"' in line


def test_the_page_is_off_when_disabled():
    with RunningServer(BUNDLE, ui=False) as srv:
        assert httpx.get(srv.url + "/ui").status_code == 404
        assert httpx.get(srv.url + "/ui/events").status_code == 404


def test_a_live_episode_shows_up_with_attention_and_latency_in_chromium(server, tmp_path):
    if not (CHROMIUM and CHROMEDRIVER):
        pytest.skip("needs Debian's chromium and chromium-driver (scripts/setup.sh installs them as root)")
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    done = threading.Event()
    result = {}

    def robot():
        policy = connect_policy(server.zenoh_endpoint, session_id="ui-robot", token=TOKEN, namespace="test")
        try:
            with make_env("lift", "Panda") as env:
                while not done.is_set():  # episodes until the page has been checked
                    result["episode"] = run_episode(policy, env, 600000, config=sim_executor_config(), max_steps=60)
        finally:
            policy.close()

    # a reload that fails (no bundle there): the page's counter must show it
    r = httpx.post(server.url + "/v1/admin/reload", json={"bundle": str(BUNDLE.parent / "no-such-bundle")},
                   headers={"Authorization": f"Bearer {ADMIN}"}, timeout=30)
    assert r.status_code == 422 and "no-such-bundle" in r.text, r.text
    thread = threading.Thread(target=robot, daemon=True)
    thread.start()
    options = webdriver.ChromeOptions()
    options.binary_location = CHROMIUM
    for arg in ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage",
                "--window-size=1400,1500"):
        options.add_argument(arg)
    driver = webdriver.Chrome(service=Service(CHROMEDRIVER), options=options)
    try:
        driver.get(f"{server.url}/ui#token={TOKEN}")
        deadline = time.time() + 90
        state = {}
        while time.time() < deadline:
            state = driver.execute_script("""
                const s = document.querySelector('[data-session="ui-robot"]');
                const cams = s ? [...s.querySelectorAll('.cams canvas')] : [];
                const enc = document.querySelector('#hist-encode canvas');
                return {session: !!s, cams: cams.length,
                        lit: cams.map(c => +(c.dataset.attentionCells || 0)),
                        encoded: enc ? +(enc.dataset.count || 0) : 0,
                        status: document.getElementById('status').textContent,
                        stats: document.getElementById('serverstats').textContent,
                        model: document.getElementById('modelbody').textContent};""")
            if state["session"] and state["cams"] == 2 and min(state["lit"] or [0]) > 0 and state["encoded"] >= 5:
                break
            time.sleep(0.5)
        assert state.get("status") == "live", state
        assert state["session"], state
        assert state["cams"] == 2 and min(state["lit"]) > 0, state  # an attention overlay on both cameras
        assert state["encoded"] >= 5, state  # the encode-stage histogram fills as the episode runs
        assert "lift-panda-focuspool-l2" in state["model"]
        assert "0 / 1reloads ok / failed" in state["stats"], state["stats"]
        # the overlay really coloured pixels: count red-dominant ones in a camera canvas
        red = driver.execute_script("""
            const c = document.querySelector('[data-session="ui-robot"] .cams canvas');
            const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;
            let n = 0; for (let i = 0; i < d.length; i += 4) if (d[i] > d[i + 1] + 60 && d[i] > d[i + 2] + 60) n++;
            return n;""")
        assert red > 50, red
        # the fleet card: this server, as the one replica of its namespace, with its traffic
        sid = server.settings.server_id
        deadline = time.time() + 20  # the card polls every 2 s: wait for a poll after the robot's requests
        while True:
            fleet = driver.execute_script("""
                const f = window.focuspoolFleet || {};
                return {replicas: (f.replicas || []).map(r => [r.server_id, r.requests_ok > 0]),
                        text: document.getElementById('fleet').textContent};""")
            if fleet["replicas"] == [[sid, True]] or time.time() > deadline:
                break
            time.sleep(0.5)
        assert fleet["replicas"] == [[sid, True]], fleet
        assert f"{sid} (this page)" in fleet["text"] and "1 replica(s)" in fleet["text"], fleet
        shot = Path(os.environ.get("FOCUSPOOL_UI_SCREENSHOT") or tmp_path / "operator_page.png")
        driver.save_screenshot(str(shot))
        assert shot.stat().st_size > 10_000
    finally:
        done.set()
        driver.quit()
        thread.join(60)
    assert "episode" in result  # the robot ran through the page check
