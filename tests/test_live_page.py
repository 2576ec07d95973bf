"""The live map page in a real headless Chromium (Debian's chromium + chromium-driver, driven by
selenium): it loads, draws the map's nodes, and a session appears and moves as frames are posted.
A screenshot is kept in test-artifacts/."""

import json
import shutil
import time
from pathlib import Path

import httpx
import pytest

from sbev.datasets import open_drive
from sbev.io import png_bytes
from tests.servers import API_KEYS

ARTIFACTS = Path(__file__).resolve().parents[1] / "test-artifacts"


@pytest.fixture
def browser():
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    chromium = shutil.which("chromium") or shutil.which("chromium-browser")
    driver_path = shutil.which("chromedriver")
    if not chromium or not driver_path:
        pytest.fail("chromium and chromedriver are needed: apt-get install -y chromium chromium-driver")
    opts = webdriver.ChromeOptions()
    opts.binary_location = chromium
    for flag in (
        "--headless=new",
        "--no-sandbox",
        "--disable-gpu",
        "--disable-dev-shm-usage",
        "--no-first-run",
        "--disable-background-networking",
        "--disable-component-update",
        "--disable-sync",
        "--disable-quic",
        "--window-size=1400,900",
    ):
        opts.add_argument(flag)
    driver = webdriver.Chrome(service=Service(executable_path=driver_path), options=opts)
    yield driver
    driver.quit()


def wait_for(fn, timeout_s=30.0, what="condition"):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = fn()
        if value:
            return value
        time.sleep(0.2)
    raise AssertionError(f"timed out waiting for {what}")


def test_page_draws_nodes_and_a_moving_session(server, browser, tiny_drive, tiny_sbevs):
    from selenium.webdriver.common.by import By

    key = API_KEYS[0]
    browser.get(f"{server.http_url}/?key={key}")
    canvas = browser.find_element(By.ID, "map")
    nodes = httpx.get(f"{server.http_url}/v1/map", headers={"X-API-Key": key}).json()["nodes"]
    wait_for(lambda: canvas.get_attribute("data-nodes") == str(len(nodes)), what="nodes drawn")
    assert "live" in wait_for(lambda: browser.find_element(By.ID, "status").text == "live" and "live")

    drive = open_drive(tiny_drive)
    speed, yaw, _ = drive.sensor_rows()
    with httpx.Client(base_url=server.http_url, headers={"X-API-Key": key}, timeout=30) as c:
        sid = c.post("/v1/sessions", json={"vehicle_id": "browser-car"}).json()["session_id"]

        def post(i):
            meta = {"timestamp_s": float(drive.timestamps_s[i]), "speed_mps": speed[i], "yaw_rate_radps": yaw[i]}
            r = c.post(
                f"/v1/sessions/{sid}/frames",
                data={"meta": json.dumps(meta)},
                files={"sbev": ("s.png", png_bytes(tiny_sbevs[i]), "image/png")},
            )
            assert r.status_code == 200, r.text

        for i in range(5):
            post(i)
        item = wait_for(lambda: browser.find_elements(By.CSS_SELECTOR, "#sessions li[data-x]"), what="session listed")
        assert "browser-car" in item[0].text and sid not in browser.page_source  # shown by tag, never by id
        x0 = float(item[0].get_attribute("data-x"))
        for i in range(5, 40):
            post(i)
        moved = wait_for(
            lambda: (
                abs(float(browser.find_element(By.CSS_SELECTOR, "#sessions li").get_attribute("data-x")) - x0) > 5
                and browser.find_element(By.CSS_SELECTOR, "#sessions li").get_attribute("data-frames") == "40"
            ),
            what="session moved",
        )
        assert moved
    images = wait_for(
        lambda: browser.execute_script(
            "return ['sbev','avg'].every(id => { const i = document.getElementById(id); "
            "return i.complete && i.naturalWidth > 0; })"
        ),
        what="S-BEV and node-average images",
    )
    assert images
    ARTIFACTS.mkdir(exist_ok=True)
    assert browser.save_screenshot(str(ARTIFACTS / "live_page.png"))
    assert (ARTIFACTS / "live_page.png").stat().st_size > 20000
