"""The pages in headless Chromium (Debian's chromium + chromium-driver; no browser download) over real HTTP.

Skipped where Chromium is absent (`.ci/run` installs it). Screenshots go to the test's tmp dir, and to
/work/notes/ when that folder exists (the team's notes beside the checkout). Here the daemon is the
recording stand-in; tests/test_server_daemon.py drives the page against the real capture daemon.
"""

from __future__ import annotations

import shutil
import sqlite3
from collections.abc import Iterator
from pathlib import Path

import pytest

from bench.support.logbook_fill import RecordingDaemon
from tests.server_support import SECRETS, Env, LiveServer, make_app

pytest_plugins = ("tests.server_fixtures",)

CHROMIUM, CHROMEDRIVER = Path("/usr/bin/chromium"), Path("/usr/bin/chromedriver")
NOTES = Path("/work/notes")
pytestmark = pytest.mark.skipif(
    not (CHROMIUM.exists() and CHROMEDRIVER.exists()), reason="chromium and chromium-driver not installed"
)


@pytest.fixture
def browser() -> Iterator[object]:
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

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
        "--window-size=720,1100",
    ):
        options.add_argument(flag)
    driver = webdriver.Chrome(service=Service(str(CHROMEDRIVER)), options=options)
    driver.set_page_load_timeout(30)
    try:
        yield driver
    finally:
        driver.quit()


def save(driver: object, tmp_path: Path, name: str) -> Path:
    path = tmp_path / name
    assert driver.save_screenshot(str(path))  # type: ignore[attr-defined]
    if NOTES.is_dir():
        shutil.copyfile(path, NOTES / name)
    return path


def enter_token(driver, wait, secret: str) -> None:  # type: ignore[no-untyped-def]
    from selenium.webdriver.common.by import By
    from selenium.webdriver.support import expected_conditions as ec

    field = wait.until(ec.visibility_of_element_located((By.ID, "token-input")))
    field.send_keys(secret)
    driver.find_element(By.ID, "token-save").click()
    wait.until(ec.invisibility_of_element_located((By.ID, "token-panel")))


def test_driver_page_start_count_stop(
    browser,
    env: Env,
    daemon: RecordingDaemon,
    tmp_path: Path,  # type: ignore[no-untyped-def]
) -> None:
    from selenium.webdriver.common.by import By
    from selenium.webdriver.support.ui import WebDriverWait

    driver = browser
    wait = WebDriverWait(driver, 20, poll_frequency=0.1)
    daemon.interval_s = 0.25
    with LiveServer(make_app(env)) as live:
        driver.get(f"{live.url}/driver")
        enter_token(driver, wait, SECRETS["driver"])
        assert driver.execute_script("return localStorage.getItem('vinemap.token')") == SECRETS["driver"]
        button = driver.find_element(By.ID, "startstop")
        wait.until(lambda d: button.is_enabled() and button.text == "Start")
        lamp = lambda name: driver.find_element(By.ID, f"light-{name}").get_attribute("class")  # noqa: E731
        assert "green" in lamp("gnss") and "green" in lamp("camera") and "grey" in lamp("daemon")

        row = driver.find_element(By.ID, "row")
        row.clear()
        row.send_keys("12")
        driver.find_element(By.ID, "row-up").click()  # 13
        button.click()
        wait.until(lambda d: button.text == "Stop")
        assert daemon.requests[-1]["cmd"] == "start" or any(r["cmd"] == "start" for r in daemon.requests)
        assert next(r for r in daemon.requests if r["cmd"] == "start") == {
            "cmd": "start",
            "row": "13",
            "role": "target",
        }
        counts = []

        def counted_up(d) -> bool:  # type: ignore[no-untyped-def]
            counts.append(int(d.find_element(By.ID, "captures").text))
            return counts[-1] >= 3

        wait.until(counted_up)
        assert counts[0] < counts[-1]  # the page showed the count growing, not only a final value
        assert "green" in lamp("daemon") and not row.is_enabled()
        save(driver, tmp_path, "driver_page_standin_recording.png")

        button.click()
        wait.until(lambda d: button.text == "Start" and button.is_enabled())
        assert daemon.state == "idle"
        shown = int(driver.find_element(By.ID, "captures").text)
        assert shown == 0 and row.is_enabled()
        shot = save(driver, tmp_path, "driver_page_standin.png")
        assert shot.stat().st_size > 10_000

    conn = sqlite3.connect(env.logbook_path)
    state, captures = conn.execute(
        "SELECT a.state, COUNT(c.id) FROM acquisitions a LEFT JOIN captures c ON c.acquisition_id = a.id "
        "WHERE a.row = '13' GROUP BY a.id"
    ).fetchone()
    conn.close()
    assert state == "closed" and captures == daemon.captures >= 3


def test_office_page_rows_jobs_map_history(browser, env: Env, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    from selenium.webdriver.common.action_chains import ActionChains
    from selenium.webdriver.common.by import By
    from selenium.webdriver.support.ui import Select, WebDriverWait

    driver = browser
    wait = WebDriverWait(driver, 20, poll_frequency=0.1)
    driver.set_window_size(1280, 1000)
    with LiveServer(make_app(env)) as live:
        driver.get(f"{live.url}/office")
        enter_token(driver, wait, SECRETS["office"])
        wait.until(lambda d: len(d.find_elements(By.CSS_SELECTOR, "#row-list li")) == 2)
        wait.until(lambda d: len(d.find_elements(By.CSS_SELECTOR, "#acq-body tr")) == 2)
        rows = [r.text for r in driver.find_elements(By.CSS_SELECTOR, "#acq-body tr")]
        assert "running · register · 69%" in rows[0] and "★" in rows[1] and "done · publish · 100%" in rows[1]
        wait.until(lambda d: "12 stocks" in d.find_element(By.ID, "map-info").text)

        canvas = driver.find_element(By.ID, "map")
        width, height = canvas.size["width"], canvas.size["height"]
        # the row runs left to right from a 24 px margin: the first stock sits at the left end, mid-height
        ActionChains(driver).move_to_element_with_offset(canvas, 24 - width // 2 + 1, 0).click().perform()
        wait.until(lambda d: len(d.find_elements(By.CSS_SELECTOR, "#history-body tr")) == 2)
        assert "#0" in driver.find_element(By.ID, "stock-title").text
        history = [r.text for r in driver.find_elements(By.CSS_SELECTOR, "#history-body tr")]
        assert "reference" in history[0] and "0.620" in history[0] and "target" in history[1]
        Select(driver.find_element(By.ID, "colour-by")).select_by_value("ndvi")
        assert "NDVI" in driver.find_element(By.ID, "legend").text
        assert height > 100
        save(driver, tmp_path, "office_page.png")
