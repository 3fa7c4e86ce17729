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
from typing import Any

import pytest

from bench.support.logbook_fill import RecordingDaemon
from server.app import create_app
from tests.processed_block import Block
from tests.server_support import SECRETS, Env, LiveServer, make_app, settings
from tests.test_stock_crops import projected, truth_stock, views_of

pytest_plugins = ("tests.server_fixtures", "tests.processed_block")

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



def _texts(driver: Any, css: str) -> list[str] | None:
    """The texts of the elements ``css`` selects, or None (wait again) when the page redrew them meanwhile
    (the jobs table is redrawn as its jobs progress)."""
    from selenium.common.exceptions import StaleElementReferenceException
    from selenium.webdriver.common.by import By

    try:
        return [e.text for e in driver.find_elements(By.CSS_SELECTOR, css)]
    except StaleElementReferenceException:
        return None


def test_office_page_rows_jobs_map_history(browser, env: Env, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    from selenium.webdriver.common.by import By
    from selenium.webdriver.support.ui import Select, WebDriverWait

    driver = browser
    wait = WebDriverWait(driver, 20, poll_frequency=0.1)
    driver.set_window_size(1280, 1000)
    conn = sqlite3.connect(env.logbook_path)
    first = conn.execute("SELECT id FROM stocks WHERE ordinal = 0").fetchone()[0]
    conn.close()
    with LiveServer(make_app(env)) as live:
        driver.get(f"{live.url}/office")
        enter_token(driver, wait, SECRETS["office"])
        wait.until(lambda d: len(d.find_elements(By.CSS_SELECTOR, "#row-list li")) == 2)
        wait.until(lambda d: len(d.find_elements(By.CSS_SELECTOR, "#acq-body tr")) == 2)
        rows = wait.until(lambda d: _texts(d, "#acq-body tr"))
        assert "running · register · 69%" in rows[0] and "★" in rows[1] and "done · publish · 100%" in rows[1]
        assert "report" in rows[1] and "report" not in rows[0]  # only a processed acquisition has one
        wait.until(lambda d: "12 stocks" in d.find_element(By.ID, "map-info").text)

        driver.find_element(By.CSS_SELECTOR, f'#block-map circle[data-stock-id="{first}"]').click()
        wait.until(lambda d: len(d.find_elements(By.CSS_SELECTOR, "#history-body tr")) == 2)
        assert "#0" in driver.find_element(By.ID, "stock-title").text
        history = wait.until(lambda d: _texts(d, "#history-body tr"))
        assert "reference" in history[0] and "0.620" in history[0] and "target" in history[1]
        assert "7.0 cm" in history[0] and "7.3 cm" in history[1]  # the trunk diameter on each date
        assert driver.find_element(By.ID, "diameter-figure").is_displayed()
        assert "No crops of this stock." in driver.find_element(By.ID, "crops").text
        Select(driver.find_element(By.ID, "colour-by")).select_by_value("ndvi")
        assert "NDVI" in driver.find_element(By.ID, "legend").text
        Select(driver.find_element(By.ID, "colour-by")).select_by_value("diameter")
        assert "diameter 7.3 cm" in driver.find_element(By.ID, "legend").text  # the latest: the target's
        assert driver.find_element(By.ID, "block-map").size["height"] >= 200
        save(driver, tmp_path, "office_page.png")


def test_office_stock_card_crops_and_block_map(browser, block: Block, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    """On a processed block: the block map draws every stock of every row where the CRS puts it (north up);
    a stock seen on two dates shows both dates' crops, each holding that stock's reprojected points."""
    from selenium.webdriver.common.by import By
    from selenium.webdriver.support.ui import WebDriverWait

    driver = browser
    wait = WebDriverWait(driver, 30, poll_frequency=0.1)
    driver.set_window_size(1280, 1500)
    conn = sqlite3.connect(block.logbook_path)
    stocks = {r[0]: (r[1], r[2], r[3]) for r in conn.execute("SELECT id, row, x, y FROM stocks")}
    conn.close()
    views = views_of(block)
    dated: dict[int, set[int]] = {}
    for v in views:
        dated.setdefault(v["stock_id"], set()).add(v["acquisition_id"])
    stock = min(s for s, acqs in dated.items() if len(acqs) >= 2)
    app = create_app(settings(), logbook_path=block.logbook_path, data_dir=block.data_dir,
                     control_socket=block.root / "run" / "capture.sock", work_dir=block.work_dir)  # fmt: skip
    with LiveServer(app) as live:
        driver.get(f"{live.url}/office")
        enter_token(driver, wait, SECRETS["office"])
        wait.until(lambda d: len(d.find_elements(By.CSS_SELECTOR, "#block-map circle.stock")) == len(stocks))
        drawn = {
            int(c.get_attribute("data-stock-id")): (c.get_attribute("data-row"), float(c.get_attribute("cx")),
                                                     float(c.get_attribute("cy")))
            for c in driver.find_elements(By.CSS_SELECTOR, "#block-map circle.stock")
        }  # fmt: skip
        assert set(drawn) == set(stocks) and len({r for r, _, _ in stocks.values()}) == 2  # every stock, both rows
        ref = next(iter(stocks))
        for sid, (row, x, y) in stocks.items():  # metres of the CRS, east right, north up
            assert drawn[sid][0] == row
            assert drawn[sid][1] - drawn[ref][1] == pytest.approx(x - stocks[ref][1], abs=1e-3)
            assert drawn[sid][2] - drawn[ref][2] == pytest.approx(-(y - stocks[ref][2]), abs=1e-3)
        bar = driver.find_element(By.ID, "scale-bar")
        rect = bar.find_element(By.TAG_NAME, "rect")
        assert float(rect.get_attribute("width")) == float(bar.get_attribute("data-metres"))
        assert bar.text == f"{float(bar.get_attribute('data-metres')):g} m"
        assert "metres in EPSG:32632" in driver.find_element(By.ID, "map-info").text
        save(driver, tmp_path, "office_block_map.png")

        driver.find_element(By.CSS_SELECTOR, f'#block-map circle[data-stock-id="{stock}"]').click()
        wait.until(lambda d: len(d.find_elements(By.CSS_SELECTOR, "#crops .crop-date")) == len(dated[stock]))
        loaded = "return [...document.querySelectorAll('#crops img')].every(i => i.complete && i.naturalWidth > 0)"
        wait.until(lambda d: d.execute_script(loaded))
        columns = driver.find_elements(By.CSS_SELECTOR, "#crops .crop-date")
        assert {int(c.get_attribute("data-acquisition")) for c in columns} == dated[stock]
        dates = [c.find_element(By.TAG_NAME, "b").text for c in columns]
        assert len(set(dates)) == 2, dates  # two dates side by side
        mine = {v["id"]: v for v in views if v["stock_id"] == stock}
        shown = driver.find_elements(By.CSS_SELECTOR, "#crops .crop.rgb")
        assert {int(c.get_attribute("data-view")) for c in shown} == set(mine)
        truths = set()
        for tile in shown:
            v = mine[int(tile.get_attribute("data-view"))]
            img = tile.find_element(By.TAG_NAME, "img")
            assert (int(img.get_attribute("naturalWidth")), int(img.get_attribute("naturalHeight"))) == (
                v["width"], v["height"])  # fmt: skip
            assert len(tile.find_elements(By.CSS_SELECTOR, "svg.outline polygon")) == 1
            uv = projected(block, v)  # this stock's points through the georef camera (pycolmap, distorted)
            x0, y0, x1, y1 = (float(b) for b in v["box"].strip("[]").split(","))
            held = (uv[:, 0] >= x0) & (uv[:, 0] <= x1) & (uv[:, 1] >= y0) & (uv[:, 1] <= y1)
            assert len(uv) >= 10 and held.mean() >= 0.95, (v["id"], held.mean())
            truths.add(truth_stock(block, v)[0])
        assert len(truths) == 1  # the renderer drew one and the same stock in every crop, on both dates
        assert len(driver.find_elements(By.CSS_SELECTOR, "#crops .crop.ndvi img")) == len(mine)
        assert "since" in driver.find_element(By.ID, "stock-status").text
        card = driver.find_element(By.ID, "stock-card")
        driver.execute_script("arguments[0].scrollIntoView()", card)
        save(driver, tmp_path, "office_stock_card.png")
        assert card.screenshot(str(tmp_path / "office_stock_card_only.png"))

        reports = driver.find_elements(By.CSS_SELECTOR, "#acq-body button.report")
        assert reports
        main = driver.current_window_handle
        reports[0].click()
        wait.until(lambda d: len(d.window_handles) == 2)
        driver.switch_to.window(next(h for h in driver.window_handles if h != main))
        wait.until(lambda d: "Acquisition" in d.find_element(By.TAG_NAME, "h1").text)
        assert driver.execute_script("return [...document.images].every(i => i.complete && i.naturalWidth > 0)")
        save(driver, tmp_path, "office_report.png")
