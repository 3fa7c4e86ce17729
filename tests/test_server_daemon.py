"""The server in front of the real capture daemon (virtual Sequoia, virtual receiver on a pty).

The rig of tests/hil_mocks/capture_rig.py drives a short row faster than real time; the server reads the
logbook the daemon writes and talks to its control socket, as on the appliance.
"""

from __future__ import annotations

import hashlib
import shutil
from collections.abc import Iterator
from pathlib import Path

import pytest
from fastapi.testclient import TestClient

from bench.support.capture_rig import Rig, Row, rig, wait_until
from server.app import create_app
from tests.server_support import SECRETS, LiveServer, auth, settings

CHROMIUM, CHROMEDRIVER = Path("/usr/bin/chromium"), Path("/usr/bin/chromedriver")
NOTES = Path("/work/notes")


@pytest.fixture
def capture_rig() -> Iterator[Rig]:
    with rig(Row(length_m=15)) as r:
        yield r


def app_for(r: Rig):  # type: ignore[no-untyped-def]
    return create_app(
        settings(),
        logbook_path=r.tmp / "logbook.sqlite",
        data_dir=r.daemon.settings.data_dir,
        control_socket=r.daemon.settings.socket,
    )


def test_a_row_through_the_api(capture_rig: Rig) -> None:
    r = capture_rig
    driver, office = auth("driver"), auth("office")
    with TestClient(app_for(r)) as client:
        idle = client.get("/api/v1/status", headers=driver).json()
        assert idle["daemon"]["reachable"] and idle["daemon"]["state"] == "idle"
        assert (
            idle["camera"]["light"] == "green"
            and idle["gnss"]["quality"] == 4
            and idle["gnss"]["light"] == "green"
        )

        started = client.post(
            "/api/v1/acquisitions/start", headers=driver, json={"row": "3", "role": "reference"}
        )
        assert started.status_code == 200, started.text
        acq_id = started.json()["acquisition_id"]
        assert acq_id is not None and started.json()["state"] == "recording"
        r.feed.go()  # the tractor moves off
        seen = []

        def counted(n: int) -> bool:
            s = client.get("/api/v1/status", headers=driver).json()
            seen.append(s["captures"])
            return s["captures"] >= n

        wait_until(lambda: counted(5), 30, "five captures")
        assert seen[0] < seen[-1]
        status = client.get("/api/v1/status", headers=driver).json()
        assert status["daemon"]["state"] == "recording" and status["acquisition"]["row"] == "3"
        assert status["daemon"]["acquisition_id"] == acq_id and status["daemon"]["row"] == "3"
        r.drive()
        stopped = client.post("/api/v1/acquisitions/stop", headers=driver)
        assert stopped.status_code == 200 and stopped.json()["state"] in ("finishing", "idle")
        wait_until(
            lambda: client.get("/api/v1/status", headers=driver).json()["daemon"]["state"] == "idle",
            60,
            "closing",
        )

        acq = client.get(f"/api/v1/acquisitions/{acq_id}", headers=office).json()
        assert acq["state"] == "closed" and acq["role"] == "reference" and acq["captures"] >= 25
        assert acq["images"] == acq["images_downloaded"] == 5 * acq["captures"]
        assert acq["job"]["state"] == "queued"
        track = client.get(f"/api/v1/track/{acq_id}", headers=office).json()
        assert track["properties"]["source"] == "fixes" and track["properties"]["points"] > acq["captures"]
        caps = client.get(f"/api/v1/captures?acquisition_id={acq_id}&limit=1000", headers=office).json()
        assert caps["total"] == acq["captures"] and all(c["fix_quality"] == 4 for c in caps["items"])
        image = client.get(f"/api/v1/images?acquisition_id={acq_id}&band=RGB&limit=1", headers=office).json()[
            "items"
        ][0]
        body = client.get(image["file_url"], headers=office).content
        assert hashlib.sha256(body).hexdigest() == image["sha256"] and len(body) == image["size"]
        part = client.get(image["file_url"], headers={**office, "Range": "bytes=4-7"})
        assert part.status_code == 206 and part.content == body[4:8]


@pytest.mark.skipif(not (CHROMIUM.exists() and CHROMEDRIVER.exists()), reason="chromium not installed")
def test_driver_page_with_the_real_daemon(capture_rig: Rig, tmp_path: Path) -> None:
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service
    from selenium.webdriver.common.by import By
    from selenium.webdriver.support import expected_conditions as ec
    from selenium.webdriver.support.ui import WebDriverWait

    r = capture_rig
    options = webdriver.ChromeOptions()
    options.binary_location = str(CHROMIUM)
    for flag in (
        "--headless",
        "--no-sandbox",
        "--disable-gpu",
        "--disable-background-networking",
        "--disable-component-update",
        "--disable-sync",
        "--no-first-run",
        "--window-size=720,1000",
    ):
        options.add_argument(flag)  # fmt: skip
    browser = webdriver.Chrome(service=Service(str(CHROMEDRIVER)), options=options)
    wait = WebDriverWait(browser, 30, poll_frequency=0.1)
    try:
        with LiveServer(app_for(r)) as live:
            browser.get(f"{live.url}/driver")
            wait.until(ec.visibility_of_element_located((By.ID, "token-input"))).send_keys(SECRETS["driver"])
            browser.find_element(By.ID, "token-save").click()
            button = browser.find_element(By.ID, "startstop")
            wait.until(lambda d: button.is_enabled() and button.text == "Start")
            row = browser.find_element(By.ID, "row")
            row.clear()
            row.send_keys("4")
            button.click()
            wait.until(lambda d: button.text == "Stop")
            r.feed.go()
            counts: list[int] = []

            def counted_up(d) -> bool:  # type: ignore[no-untyped-def]
                counts.append(int(d.find_element(By.ID, "captures").text))
                return counts[-1] >= 10

            wait.until(counted_up)
            assert counts[0] < counts[-1]
            assert "green" in str(browser.find_element(By.ID, "light-camera").get_attribute("class"))
            assert "green" in str(browser.find_element(By.ID, "light-gnss").get_attribute("class"))
            browser.save_screenshot(str(tmp_path / "driver_page_recording.png"))
            r.drive()
            button.click()
            wait.until(lambda d: button.text == "Start" and button.is_enabled())  # finishing, then idle
            browser.save_screenshot(str(tmp_path / "driver_page.png"))
    finally:
        browser.quit()
    if NOTES.is_dir():
        for name in ("driver_page_recording.png", "driver_page.png"):
            shutil.copyfile(tmp_path / name, NOTES / name)
    db = r.db()
    acq = db.execute("SELECT * FROM acquisitions WHERE row = '4'").fetchone()
    n = db.execute("SELECT COUNT(*) FROM captures WHERE acquisition_id = ?", [acq["id"]]).fetchone()[0]
    db.close()
    assert acq["state"] == "closed" and n >= 25
