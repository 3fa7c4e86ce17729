"""A stock's crops and an acquisition's report through the API: auth as every route (tests/
test_server_security.py lists them too), an empty list for a stock without views, files only from the work
directory, the report standing alone (plots inlined)."""

from __future__ import annotations

from pathlib import Path

from fastapi.testclient import TestClient

from tests.server_support import Env, add_crop_and_report, auth
from tests.test_server_api import assert_error

pytest_plugins = ("tests.server_fixtures",)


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
    view_id = add_crop_and_report(env, stock)
    body = client.get(f"/api/v1/stocks/{stock}/images", headers=auth("admin")).json()
    (item,) = body["items"]
    assert item["id"] == view_id and item["box"] == [10, 20, 74, 148] and len(item["outline"]) == 3
    assert item["observed_at"] and item["ndvi_url"] is None
    r = client.get(item["rgb_url"], headers=auth("office"))
    assert r.status_code == 200 and r.headers["content-type"] == "image/jpeg" and r.content[:2] == b"\xff\xd8"
    assert_error(client.get(item["rgb_url"].replace("/rgb", "/ndvi"), headers=auth("office")), 404)
    # the view belongs to its stock only
    other = env.filled.stock_ids[2]
    assert_error(client.get(f"/api/v1/stocks/{other}/images/{view_id}/rgb", headers=auth("office")), 404)
    assert client.get(f"/api/v1/stocks/{other}/images", headers=auth("office")).json()["items"] == []


def test_a_crop_path_leading_out_of_the_work_directory_is_refused(client: TestClient, env: Env) -> None:
    (env.root / "secret.jpg").write_bytes(b"not yours")
    stock = env.filled.stock_ids[1]
    view_id = add_crop_and_report(env, stock, rgb_path="../secret.jpg")
    assert_error(client.get(f"/api/v1/stocks/{stock}/images/{view_id}/rgb", headers=auth("office")), 404)


def test_the_report_is_served_with_its_plots_inlined(client: TestClient, env: Env, tmp_path: Path) -> None:
    acq = env.filled.reference_id
    url = f"/api/v1/acquisitions/{acq}/report"
    assert_error(client.get(url), 401)
    assert_error(client.get(url, headers=auth("driver")), 403)
    assert_error(client.get(url, headers=auth("office")), 404, "no_report")  # not processed (no file) yet
    add_crop_and_report(env, env.filled.stock_ids[0])
    r = client.get(url, headers=auth("office"))
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/html")
    assert 'src="data:image/png;base64,' in r.text and 'src="track.png"' not in r.text
    assert 'src="../../x.png"' in r.text  # only plain names beside the report are looked up, never a path
    assert_error(client.get("/api/v1/acquisitions/999999/report", headers=auth("office")), 404)
