"""A stock's crops and an acquisition's report through the API: auth as every route, an empty list for a
stock without views, files only from the work directory, the report standing alone (plots inlined)."""

from __future__ import annotations

import json
import sqlite3
from pathlib import Path

import cv2
import numpy as np
from fastapi.testclient import TestClient

from logbook import Logbook, stock_views
from tests.server_support import Env, auth
from tests.test_server_api import assert_error

pytest_plugins = ("tests.server_fixtures",)


def _observed(env: Env, stock_id: int) -> tuple[int, int, str]:
    conn = sqlite3.connect(env.logbook_path)
    try:
        acq, index = conn.execute(
            "SELECT acquisition_id, target_index FROM stock_observations WHERE stock_id=? AND target_index IS NOT NULL "
            "ORDER BY acquisition_id LIMIT 1", (stock_id,)).fetchone()  # fmt: skip
        uuid = conn.execute("SELECT uuid FROM acquisitions WHERE id=?", (acq,)).fetchone()[0]
    finally:
        conn.close()
    return acq, index, uuid


def _add_view(env: Env, stock_id: int, rgb_path: str) -> int:
    acq, index, _ = _observed(env, stock_id)
    view = {"target_index": index, "rank": 1, "image_name": "IMG_0001_RGB.JPG", "score": 0.9, "points": 120,
            "box": json.dumps([10, 20, 74, 148]), "width": 64, "height": 128,
            "outline": json.dumps([[5, 5], [60, 8], [40, 120]]), "rgb_path": rgb_path, "ndvi_path": None}  # fmt: skip
    with Logbook(env.logbook_path) as book:
        book.submit(lambda c: stock_views.replace(c, acq, [view])).result()
        return int(book.submit(lambda c: c.execute("SELECT max(id) FROM stock_views").fetchone()[0]).result())


def test_crops_need_a_reading_token_and_a_stock_without_views_is_an_empty_list(client: TestClient, env: Env) -> None:
    stock = env.filled.stock_ids[0]
    url = f"/api/v1/stocks/{stock}/images"
    assert_error(client.get(url), 401)
    assert_error(client.get(url, headers={"Authorization": "Bearer vm_wrong"}), 401)
    assert_error(client.get(url, headers=auth("driver")), 403)
    r = client.get(url, headers=auth("office"))
    assert r.status_code == 200, r.text
    assert r.json() == {"stock_id": stock, "items": []}
    assert_error(client.get(f"/api/v1/stocks/{max(env.filled.stock_ids) + 100}/images", headers=auth("office")), 404)
    assert_error(client.get(f"{url}/1/rgb", headers=auth("office")), 404)
    assert_error(client.get(f"{url}/1/rgb", headers=auth("driver")), 403)
    assert_error(client.get(f"{url}/1/rgb"), 401)


def test_a_recorded_crop_is_listed_and_served_from_the_work_directory(client: TestClient, env: Env) -> None:
    stock = env.filled.stock_ids[1]
    _, _, uuid = _observed(env, stock)
    crop = env.root / "work" / uuid / "publish" / "crops" / "t1_r1.jpg"
    crop.parent.mkdir(parents=True)
    ok, jpg = cv2.imencode(".jpg", np.full((128, 64, 3), 90, np.uint8))
    crop.write_bytes(jpg.tobytes())
    view_id = _add_view(env, stock, f"{uuid}/publish/crops/t1_r1.jpg")
    body = client.get(f"/api/v1/stocks/{stock}/images", headers=auth("admin")).json()
    (item,) = body["items"]
    assert item["id"] == view_id and item["box"] == [10, 20, 74, 148] and len(item["outline"]) == 3
    assert item["observed_at"] and item["ndvi_url"] is None
    r = client.get(item["rgb_url"], headers=auth("office"))
    assert r.status_code == 200 and r.headers["content-type"] == "image/jpeg" and r.content == jpg.tobytes()
    assert_error(client.get(item["rgb_url"].replace("/rgb", "/ndvi"), headers=auth("office")), 404)
    # the view belongs to its stock only
    other = env.filled.stock_ids[2]
    assert_error(client.get(f"/api/v1/stocks/{other}/images/{view_id}/rgb", headers=auth("office")), 404)
    assert client.get(f"/api/v1/stocks/{other}/images", headers=auth("office")).json()["items"] == []


def test_a_crop_path_leading_out_of_the_work_directory_is_refused(client: TestClient, env: Env) -> None:
    secret = env.root / "secret.jpg"
    secret.write_bytes(b"not yours")
    stock = env.filled.stock_ids[1]
    view_id = _add_view(env, stock, "../secret.jpg")
    assert_error(client.get(f"/api/v1/stocks/{stock}/images/{view_id}/rgb", headers=auth("office")), 404)


def test_the_report_is_served_with_its_plots_inlined(client: TestClient, env: Env, tmp_path: Path) -> None:
    acq = env.filled.reference_id
    url = f"/api/v1/acquisitions/{acq}/report"
    assert_error(client.get(url), 401)
    assert_error(client.get(url, headers=auth("driver")), 403)
    assert_error(client.get(url, headers=auth("office")), 404, "no_report")  # not processed (no file) yet
    _, _, uuid = _observed(env, env.filled.stock_ids[0])
    folder = env.root / "work" / uuid / "publish"
    folder.mkdir(parents=True, exist_ok=True)
    ok, png = cv2.imencode(".png", np.zeros((4, 4), np.uint8))
    (folder / "track.png").write_bytes(png.tobytes())
    (folder / "report.html").write_text('<h1>Acquisition</h1><img src="track.png"><img src="absent.png">'
                                        '<img src="../../secret.png">')  # fmt: skip
    r = client.get(url, headers=auth("office"))
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/html")
    assert 'src="data:image/png;base64,' in r.text and 'src="track.png"' not in r.text
    assert 'src="absent.png"' in r.text and 'src="../../secret.png"' in r.text  # no path is ever looked up
    assert_error(client.get("/api/v1/acquisitions/999999/report", headers=auth("office")), 404)
