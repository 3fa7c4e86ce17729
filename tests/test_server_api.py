"""The REST API with TestClient against a real logbook file, real image files and a real control socket."""

from __future__ import annotations

import csv
import hashlib
import io
import json
import sqlite3
import time

import cv2
import numpy as np
import pytest
from fastapi.testclient import TestClient

from bench.support.logbook_fill import RecordingDaemon, add_acquisition
from logbook import Logbook
from logbook.acquisitions import AcquisitionState
from logbook.times import utc_iso
from server import files as server_files
from tests.server_support import Env, auth, make_app

pytest_plugins = ("tests.server_fixtures",)

ADMIN, OFFICE, DRIVER = auth("admin"), auth("office"), auth("driver")


def wait_for(predicate, timeout: float = 10.0, every: float = 0.05):  # type: ignore[no-untyped-def]
    """Poll a condition (here: what another thread writes) until it holds or the timeout passes."""
    deadline = time.monotonic() + timeout
    while True:
        value = predicate()
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError("condition not met in time")
        time.sleep(every)


def assert_error(r, status: int, code: str | None = None) -> dict:  # type: ignore[no-untyped-def]
    assert r.status_code == status, r.text
    assert r.headers["content-type"].startswith("application/json")
    body = r.json()
    assert set(body) == {"error"} and set(body["error"]) == {"status", "code", "message", "details"}
    assert body["error"]["status"] == status and body["error"]["message"]
    if code is not None:
        assert body["error"]["code"] == code
    return body["error"]


# -- health and status ------------------------------------------------------------------------------------
def test_health_answers_without_token(client: TestClient) -> None:
    r = client.get("/api/v1/health")
    assert r.status_code == 200 and r.json()["status"] == "ok"


def test_status_with_daemon_down_says_so(client: TestClient, env: Env) -> None:
    s = client.get("/api/v1/status", headers=DRIVER).json()
    assert s["daemon"] == {**s["daemon"], "reachable": False, "state": "unreachable"}
    assert "not running" in s["daemon"]["message"]
    assert s["camera"]["light"] == "grey" and s["camera"]["connected"] is None
    # the newest fix in the logbook (target pass, quality 1, weeks old) is stale
    assert s["gnss"]["quality"] == 1 and s["gnss"]["light"] == "red" and "stale" in s["gnss"]["quality_name"]
    assert s["disk"]["free_bytes"] > 0 and s["disk"]["light"] in ("green", "amber", "red")
    assert s["camera"]["temperatures"][:2] == [41.5, 43.0]
    assert s["captures"] == 0 and s["acquisition"] is None


def test_start_counts_captures_then_stop(client: TestClient, daemon: RecordingDaemon) -> None:
    r = client.post("/api/v1/acquisitions/start", headers=DRIVER, json={"row": "7", "role": "reference"})
    assert r.status_code == 200, r.text
    started = r.json()
    assert started["state"] == "recording" and started["acquisition_id"] is not None
    assert started["row"] == "7" and started["captures"] == 0
    assert daemon.requests[-1] == {"cmd": "start", "row": "7", "role": "reference"}

    status = wait_for(
        lambda: (s := client.get("/api/v1/status", headers=DRIVER).json())["captures"] >= 3 and s
    )
    assert status["daemon"]["state"] == "recording" and status["daemon"]["row"] == "7"
    assert status["acquisition"]["id"] == started["acquisition_id"] and status["acquisition"]["row"] == "7"
    assert status["gnss"]["light"] == "green" and status["camera"]["light"] == "green"

    again = client.post("/api/v1/acquisitions/start", headers=DRIVER, json={"row": "8"})
    assert_error(again, 409, "daemon_refused")

    stopped = client.post("/api/v1/acquisitions/stop", headers=DRIVER)
    assert stopped.status_code == 200 and stopped.json()["state"] == "idle"
    acq = client.get(f"/api/v1/acquisitions/{started['acquisition_id']}", headers=OFFICE).json()
    assert acq["state"] == "closed" and acq["role"] == "reference"
    assert acq["captures"] == daemon.captures >= 3
    after = client.get("/api/v1/status", headers=DRIVER).json()
    assert after["daemon"]["state"] == "idle" and after["captures"] == 0
    last = after["last_acquisition"]  # what the driver's page shows once the row is done
    assert (
        last["id"] == started["acquisition_id"]
        and last["captures"] == daemon.captures
        and last["state"] == "closed"
    )


def test_start_without_body_and_bad_body(client: TestClient, daemon: RecordingDaemon) -> None:
    assert client.post("/api/v1/acquisitions/start", headers=DRIVER).status_code == 200
    assert daemon.requests[-1] == {"cmd": "start", "row": None, "role": None}
    client.post("/api/v1/acquisitions/stop", headers=DRIVER)
    err = assert_error(client.post("/api/v1/acquisitions/start", headers=DRIVER, json={"role": "boss"}), 422)
    assert err["details"][0]["loc"][:2] == ["body", "role"]
    assert_error(client.post("/api/v1/acquisitions/start", headers=DRIVER, json={"row": "1\n2"}), 422)
    assert_error(client.post("/api/v1/acquisitions/start", headers=DRIVER, json={"rows": "1"}), 422)


def test_start_with_no_daemon_is_503(client: TestClient) -> None:
    assert_error(
        client.post("/api/v1/acquisitions/start", headers=DRIVER, json={"row": "1"}),
        503,
        "daemon_unreachable",
    )
    assert_error(client.post("/api/v1/acquisitions/stop", headers=DRIVER), 503)


# -- acquisitions -----------------------------------------------------------------------------------------
def test_acquisitions_list_filters_and_pages(client: TestClient, env: Env) -> None:
    f = env.filled
    page = client.get("/api/v1/acquisitions", headers=OFFICE).json()
    assert page["total"] == 3 and [a["id"] for a in page["items"]] == [
        f.target_id,
        f.reference_id,
        f.other_id,
    ]
    target = page["items"][0]
    assert target["captures"] == 4 and target["images"] == 20 and target["images_downloaded"] == 19
    assert target["job"]["state"] == "running" and target["job"]["stage"] == "register"
    assert 0 < target["job"]["progress"] < 1 and not target["is_reference"]
    assert page["items"][1]["is_reference"] and page["items"][1]["job"]["state"] == "done"

    get = lambda q: client.get(f"/api/v1/acquisitions?{q}", headers=OFFICE).json()  # noqa: E731
    assert [a["id"] for a in get("row=1")["items"]] == [f.target_id, f.reference_id]
    assert [a["id"] for a in get("role=reference")["items"]] == [f.reference_id]
    assert get("state=recording")["total"] == 0
    assert [a["id"] for a in get("since=2026-05-04")["items"]] == [f.target_id, f.reference_id]
    assert [a["id"] for a in get("until=2026-05-04T09:30:00Z")["items"]] == [f.other_id]
    assert [a["id"] for a in get("since=2026-05-04T11:30:00%2B02:00&until=2026-06-01")["items"]] == [
        f.reference_id
    ]
    assert [a["id"] for a in get("since=2026-05-04T09:30:00.001")["items"]] == [f.target_id]
    paged = get("limit=1&offset=1")
    assert (
        paged["total"] == 3 and paged["limit"] == 1 and [a["id"] for a in paged["items"]] == [f.reference_id]
    )
    assert_error(client.get("/api/v1/acquisitions?limit=0", headers=OFFICE), 422)
    assert_error(client.get("/api/v1/acquisitions?since=yesterday", headers=OFFICE), 422)


def test_acquisition_one_and_unknown(client: TestClient, env: Env) -> None:
    a = client.get(f"/api/v1/acquisitions/{env.filled.reference_id}", headers=OFFICE).json()
    assert a["role"] == "reference" and a["gnss_grade"] == "rtk" and a["row"] == "1"
    assert_error(client.get("/api/v1/acquisitions/999", headers=OFFICE), 404, "not_found")
    assert_error(client.get("/api/v1/acquisitions/abc", headers=OFFICE), 404)


def test_promote_target_to_reference(client: TestClient, env: Env) -> None:
    f = env.filled
    r = client.post(f"/api/v1/acquisitions/{f.target_id}/promote", headers=ADMIN)
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["previous_reference_id"] == f.reference_id
    assert body["acquisition"]["role"] == "reference" and body["acquisition"]["is_reference"]
    row = client.get("/api/v1/rows/1", headers=OFFICE).json()
    assert row["properties"]["reference_acquisition_id"] == f.target_id
    old = client.get(f"/api/v1/acquisitions/{f.reference_id}", headers=OFFICE).json()
    assert not old["is_reference"]
    conn = sqlite3.connect(env.logbook_path)
    assert conn.execute("SELECT kind, acquisition_id FROM events WHERE source='server'").fetchall() == [
        ("promote", f.target_id)
    ]
    conn.close()
    assert_error(client.post("/api/v1/acquisitions/999/promote", headers=ADMIN), 404)


def test_promote_refuses_open_or_rowless(env: Env) -> None:
    with Logbook(env.logbook_path) as lb:
        recording, _ = lb.submit(
            lambda c: add_acquisition(
                c, row="5", role="target", state=AcquisitionState.RECORDING, started=_now(), grade="gps", seconds=0
            )
        ).result()
        rowless, _ = lb.submit(
            lambda c: add_acquisition(
                c, row=None, role="target", state=AcquisitionState.CLOSED, started=_now(), grade="gps", seconds=3
            )
        ).result()
    with TestClient(make_app(env)) as client:
        assert (
            "recording"
            in assert_error(client.post(f"/api/v1/acquisitions/{recording}/promote", headers=ADMIN), 409)[
                "message"
            ]
        )
        assert (
            "no row"
            in assert_error(client.post(f"/api/v1/acquisitions/{rowless}/promote", headers=ADMIN), 409)[
                "message"
            ]
        )
        assert (
            client.get("/api/v1/rows/5", headers=OFFICE).json()["properties"]["reference_acquisition_id"]
            is None
        )


def _now():  # type: ignore[no-untyped-def]
    import datetime as dt

    return dt.datetime.now(dt.UTC)


# -- captures and images ----------------------------------------------------------------------------------
def test_captures_and_their_images(client: TestClient, env: Env) -> None:
    f = env.filled
    page = client.get(f"/api/v1/captures?acquisition_id={f.reference_id}", headers=OFFICE).json()
    assert page["total"] == 4 and [c["seq"] for c in page["items"]] == [0, 1, 2, 3]
    first = page["items"][0]
    assert first["sunshine"] == [1200, 1300, 1400, 1500, 40000] and first["temperatures"] == [
        41.5,
        43.0,
        None,
    ]
    assert first["angles"] == [30.0, 0.5, -1.0] and first["fix_quality"] == 4
    assert client.get("/api/v1/captures?limit=3&offset=6", headers=OFFICE).json()["total"] == 8
    detail = client.get(f"/api/v1/captures/{first['id']}", headers=OFFICE).json()
    assert sorted(i["band"] for i in detail["images"]) == ["GRE", "NIR", "RED", "REG", "RGB"]
    assert all(i["downloaded"] and i["file_url"].endswith("/file") for i in detail["images"])
    assert_error(client.get("/api/v1/captures/999", headers=OFFICE), 404)

    rgb = client.get(f"/api/v1/images?acquisition_id={f.target_id}&band=RGB", headers=OFFICE).json()
    assert rgb["total"] == 4 and {i["band"] for i in rgb["items"]} == {"RGB"}
    pending = client.get(f"/api/v1/images/{f.pending_image_id}", headers=OFFICE).json()
    assert pending["downloaded"] is False and pending["sha256"] is None
    assert_error(client.get("/api/v1/images?band=XYZ", headers=OFFICE), 422)


def test_file_download_whole_and_ranges(client: TestClient, env: Env) -> None:
    image_id, path = next(iter(env.filled.files.items()))
    data = path.read_bytes()
    whole = client.get(f"/api/v1/images/{image_id}/file", headers=OFFICE)
    assert whole.status_code == 200 and whole.content == data
    assert whole.headers["accept-ranges"] == "bytes" and whole.headers["content-type"] == "image/jpeg"
    assert path.name in whole.headers["content-disposition"]
    head = client.head(f"/api/v1/images/{image_id}/file", headers=OFFICE)
    assert (
        head.status_code == 200 and head.content == b"" and int(head.headers["content-length"]) == len(data)
    )
    assert head.headers["etag"] == whole.headers["etag"]
    meta = client.get(f"/api/v1/images/{image_id}", headers=OFFICE).json()
    assert hashlib.sha256(whole.content).hexdigest() == meta["sha256"] and meta["size"] == len(data)

    def ranged(spec: str):  # type: ignore[no-untyped-def]
        return client.get(
            f"/api/v1/images/{image_id}/file", headers={**OFFICE, "Range": spec.encode("latin-1")}
        )

    r = ranged("bytes=0-9")
    assert (
        r.status_code == 206
        and r.content == data[:10]
        and r.headers["content-range"] == f"bytes 0-9/{len(data)}"
    )
    r = ranged("bytes=-5")
    assert r.status_code == 206 and r.content == data[-5:]
    r = ranged("bytes=100-")
    assert r.status_code == 206 and r.content == data[100:]
    r = ranged(f"bytes=10-{len(data) + 500}")  # an end past the file is clipped
    assert r.status_code == 206 and r.content == data[10:]
    r = ranged("bytes=0-1, 20-29")
    assert r.status_code == 206 and r.headers["content-type"].startswith("multipart/byteranges")
    assert data[:2] in r.content and data[20:30] in r.content
    for ignored in (
        "bytes=5-1",
        "lines=0-3",
        "bytes=abc",
        "bytes=²-3",
    ):  # ignored as RFC 9110 allows: whole file
        r = ranged(ignored)
        assert r.status_code == 200 and r.content == data, ignored
    err = assert_error(ranged(f"bytes={len(data)}-"), 416, "range_not_satisfiable")
    assert "bytes" in err["message"]
    assert ranged(f"bytes={len(data)}-").headers["content-range"] == f"bytes */{len(data)}"
    assert_error(
        client.get(f"/api/v1/images/{env.filled.pending_image_id}/file", headers=OFFICE),
        409,
        "not_downloaded",
    )


def test_thumbnails_made_once_and_cached(
    client: TestClient, env: Env, monkeypatch: pytest.MonkeyPatch
) -> None:
    f = env.filled
    rgb = next(i for i, p in f.files.items() if p.name.endswith("_RGB.JPG"))
    band = next(i for i, p in f.files.items() if p.name.endswith("_NIR.TIF"))
    r = client.get(f"/api/v1/images/{rgb}/thumbnail?size=32", headers=OFFICE)
    assert r.status_code == 200 and r.headers["content-type"] == "image/jpeg"
    img = cv2.imdecode(np.frombuffer(r.content, np.uint8), cv2.IMREAD_COLOR)
    assert img is not None
    assert max(img.shape[:2]) == 32  # 64x48 source scaled to 32 on its long side
    tif = client.get(f"/api/v1/images/{band}/thumbnail", headers=OFFICE)
    timg = cv2.imdecode(np.frombuffer(tif.content, np.uint8), cv2.IMREAD_UNCHANGED)
    assert timg is not None
    assert (
        timg.shape[:2] == (24, 32) and timg.dtype == np.uint8 and timg.max() > timg.min()
    )  # 16-bit stretched
    cached = sorted(p.name for p in (env.data_dir / ".thumbnails").iterdir())
    assert len(cached) == 2 and all(p.endswith(".jpg") for p in cached)

    def must_not_render(data: bytes, size: int) -> bytes:
        raise AssertionError("rendered again instead of served from the cache")

    monkeypatch.setattr(server_files, "render_thumbnail", must_not_render)
    again = client.get(f"/api/v1/images/{rgb}/thumbnail?size=32", headers=OFFICE)
    assert again.status_code == 200 and again.content == r.content
    assert_error(client.get(f"/api/v1/images/{rgb}/thumbnail?size=5000", headers=OFFICE), 422)


def test_thumbnail_of_a_broken_file_is_409(client: TestClient, env: Env) -> None:
    image_id, path = next(iter(env.filled.files.items()))
    path.write_bytes(b"not a jpeg at all")
    assert_error(client.get(f"/api/v1/images/{image_id}/thumbnail", headers=OFFICE), 409, "not_an_image")


# -- track, rows, stocks ----------------------------------------------------------------------------------
def test_track_from_fixes_or_captures(client: TestClient, env: Env) -> None:
    f = env.filled
    t = client.get(f"/api/v1/track/{f.reference_id}", headers=OFFICE).json()
    assert t["type"] == "Feature" and t["geometry"]["type"] == "LineString"
    p = t["properties"]
    assert (
        p["source"] == "fixes"
        and p["points"] == 21 == p["returned"]
        and p["quality_min"] == p["quality_max"] == 4
    )
    lon, lat, alt = t["geometry"]["coordinates"][0]
    assert 9.5 < lon < 9.6 and 46.7 < lat < 46.8 and alt == 432.0
    thin = client.get(f"/api/v1/track/{f.reference_id}?max_points=5", headers=OFFICE).json()
    assert (
        thin["properties"]["returned"] == 5
        and thin["geometry"]["coordinates"][-1] == t["geometry"]["coordinates"][-1]
    )
    caps = client.get(f"/api/v1/track/{f.target_id}?source=captures", headers=OFFICE).json()
    assert caps["properties"]["source"] == "captures" and len(caps["geometry"]["coordinates"]) == 4
    empty = client.get(f"/api/v1/track/{f.other_id}", headers=OFFICE).json()
    assert empty["geometry"] is None and empty["properties"]["points"] == 0
    assert_error(client.get("/api/v1/track/999", headers=OFFICE), 404)


def test_rows_as_geojson(client: TestClient, env: Env) -> None:
    rows = client.get("/api/v1/rows", headers=OFFICE).json()
    assert rows["type"] == "FeatureCollection" and [r["id"] for r in rows["features"]] == ["1", "2"]
    one, two = rows["features"]
    assert one["properties"]["stocks"] == 12 and one["properties"]["acquisitions"] == 2
    assert one["properties"]["reference_acquisition_id"] == env.filled.reference_id
    assert one["geometry"]["type"] == "LineString" and len(one["geometry"]["coordinates"]) == 2
    assert two["geometry"] is None and two["properties"]["stocks"] == 0
    assert_error(client.get("/api/v1/rows/99", headers=OFFICE), 404)
    assert_error(client.get("/api/v1/rows/99/stocks", headers=OFFICE), 404)


def test_row_stocks_latest_or_per_acquisition(client: TestClient, env: Env) -> None:
    f = env.filled
    latest = client.get("/api/v1/rows/1/stocks", headers=OFFICE).json()
    assert latest["total"] == 12 and len(latest["features"]) == 12
    assert [s["properties"]["ordinal"] for s in latest["features"]] == list(range(12))
    first = latest["features"][0]
    assert first["geometry"]["type"] == "Point" and first["id"] == first["properties"]["stock_id"]
    assert first["properties"]["acquisition_id"] == f.target_id and first["properties"]["ndvi"] == 0.55
    missing = next(s for s in latest["features"] if s["id"] == f.missing_stock_id)
    assert (
        missing["properties"]["status"] == "missing"
        and missing["properties"]["observation_status"] == "missing"
    )

    ref = client.get(f"/api/v1/rows/1/stocks?acquisition_id={f.reference_id}", headers=OFFICE).json()
    assert {s["properties"]["acquisition_id"] for s in ref["features"]} == {f.reference_id}
    assert ref["features"][0]["properties"]["ndvi"] == 0.62 and len(ref["features"]) == 12

    tgt = client.get(f"/api/v1/rows/1/stocks?acquisition_id={f.target_id}", headers=OFFICE).json()
    assert len(tgt["features"]) == 13 and tgt["total"] == 12
    new = tgt["features"][-1]
    assert new["id"] is None and new["properties"]["status"] == "unmatched"
    assert new["properties"]["observation_status"] == "new"
    last = tgt["features"][11]["geometry"]["coordinates"]
    # the new stock lies ~1.5 m beyond the last one, located from its projected position via the row's CRS
    dlon, dlat = new["geometry"]["coordinates"][0] - last[0], new["geometry"]["coordinates"][1] - last[1]
    metres = ((dlon * 111_320 * np.cos(np.radians(last[1]))) ** 2 + (dlat * 111_320) ** 2) ** 0.5
    assert 1.2 < metres < 1.8


def test_stocks_paged_one_and_history(client: TestClient, env: Env) -> None:
    f = env.filled
    page = client.get("/api/v1/stocks?limit=5&offset=10", headers=OFFICE).json()
    assert page["total"] == 12 and [s["properties"]["ordinal"] for s in page["features"]] == [10, 11]
    assert client.get("/api/v1/stocks?status=missing", headers=OFFICE).json()["total"] == 1
    one = client.get(f"/api/v1/stocks/{f.stock_ids[3]}", headers=OFFICE).json()
    assert one["properties"]["ordinal"] == 3
    h = client.get(f"/api/v1/stocks/{f.stock_ids[3]}/history", headers=OFFICE).json()
    assert [o["acquisition_id"] for o in h["observations"]] == [f.reference_id, f.target_id]
    obs = h["observations"][1]
    assert obs["status"] == "matched" and obs["acquisition_role"] == "target" and obs["ndvi"] == 0.58
    assert obs["transform"][0] == [1.0, 0.0, 0.0, 0.02] and len(obs["transform"]) == 4
    assert obs["reflectance"]["NIR"] == 0.4
    assert [o["diameter_m"] for o in h["observations"]] == [0.076, 0.079]  # the trunk over the dates
    gone = client.get(f"/api/v1/stocks/{f.missing_stock_id}/history", headers=OFFICE).json()
    assert [o["status"] for o in gone["observations"]] == ["matched", "missing"]
    assert_error(client.get("/api/v1/stocks/999/history", headers=OFFICE), 404)


def test_malformed_json_columns_do_not_break_the_api(env: Env) -> None:
    with Logbook(env.logbook_path) as lb:
        lb.execute(
            "UPDATE captures SET sunshine = 'garbage', temperatures = '[1, \"x\"]' WHERE id = 1"
        ).result()
        lb.execute(
            "UPDATE stock_observations SET transform = '[1,2]', reflectance = '[]' WHERE id = 1"
        ).result()
    with TestClient(make_app(env)) as client:
        cap = client.get("/api/v1/captures/1", headers=OFFICE).json()
        assert cap["sunshine"] is None and cap["temperatures"] is None
        obs = client.get(f"/api/v1/stocks/{env.filled.stock_ids[0]}/history", headers=OFFICE).json()[
            "observations"
        ]
        assert obs[0]["transform"] is None and obs[0]["reflectance"] is None


# -- jobs and exports -------------------------------------------------------------------------------------
def test_jobs_with_stages(client: TestClient, env: Env) -> None:
    f = env.filled
    page = client.get("/api/v1/jobs", headers=OFFICE).json()
    assert page["total"] == 2 and [j["acquisition_id"] for j in page["items"]] == [
        f.target_id,
        f.reference_id,
    ]
    running = page["items"][0]
    assert running["state"] == "running" and [s["stage"] for s in running["stages"]][-1] == "register"
    assert running["stages"][-1]["state"] == "running" and running["stages"][0]["seconds"] == 10.0
    done = client.get(f"/api/v1/jobs/{f.job_ids[0]}", headers=OFFICE).json()
    assert done["state"] == "done" and len(done["stages"]) == 8 and done["progress"] == 1.0
    assert client.get("/api/v1/jobs?state=running", headers=OFFICE).json()["total"] == 1
    assert client.get(f"/api/v1/jobs?acquisition_id={f.reference_id}", headers=OFFICE).json()["total"] == 1
    assert_error(client.get("/api/v1/jobs/999", headers=OFFICE), 404)


def test_exports_geojson_and_csv(client: TestClient, env: Env) -> None:
    f = env.filled
    g = client.get("/api/v1/exports/stocks.geojson?row=1", headers=OFFICE)
    assert g.headers["content-type"].startswith("application/geo+json")
    assert 'filename="stocks-row-1.geojson"' in g.headers["content-disposition"]
    assert g.json() == client.get("/api/v1/rows/1/stocks", headers=OFFICE).json()

    c = client.get(f"/api/v1/exports/stocks.csv?row=1&acquisition_id={f.target_id}", headers=OFFICE)
    assert c.headers["content-type"].startswith("text/csv")
    rows = list(csv.DictReader(io.StringIO(c.text)))
    assert len(rows) == 13 and rows[0]["stock_id"] == str(f.stock_ids[0]) and rows[-1]["stock_id"] == ""
    assert float(rows[0]["lat"]) == pytest.approx(46.772, abs=0.01) and rows[0]["ndvi"] == "0.55"
    assert rows[0]["diameter_m"] == "0.073" and rows[-1]["diameter_m"] == "0.024"  # the target's trunk fits
    assert g.json()["features"][0]["properties"]["diameter_m"] == 0.073  # the latest observation's: the target's

    caps = client.get(f"/api/v1/exports/captures.csv?acquisition_id={f.reference_id}", headers=OFFICE)
    cap_rows = list(csv.DictReader(io.StringIO(caps.text)))
    assert [r["seq"] for r in cap_rows] == ["0", "1", "2", "3"] and json.loads(cap_rows[0]["sunshine"])[
        4
    ] == 40000
    assert_error(client.get("/api/v1/exports/captures.csv", headers=OFFICE), 422)
    assert_error(client.get("/api/v1/exports/stocks.csv?acquisition_id=999", headers=OFFICE), 404)


def test_csv_cells_never_start_a_formula(env: Env) -> None:
    with Logbook(env.logbook_path) as lb:
        lb.execute(
            "UPDATE stocks SET row = '=HYPERLINK(\"http://x\")' WHERE id = ?", [env.filled.stock_ids[0]]
        ).result()
    with TestClient(make_app(env)) as client:
        text = client.get("/api/v1/exports/stocks.csv", headers=OFFICE).text
        cells = [r["row"] for r in csv.DictReader(io.StringIO(text))]
        assert '\'=HYPERLINK("http://x")' in cells and not any(c.startswith("=") for c in cells)


# -- metrics, errors, pages -------------------------------------------------------------------------------
def test_metrics_in_prometheus_text(client: TestClient, env: Env) -> None:
    client.get("/api/v1/images/1", headers=OFFICE)
    client.get("/api/v1/images/2", headers=OFFICE)
    client.get("/api/v1/nowhere", headers=OFFICE)
    r = client.get("/metrics", headers=OFFICE)
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/plain; version=0.0.4")
    samples = {}
    for line in r.text.splitlines():
        if line.startswith("#"):
            assert line.split()[1] in ("HELP", "TYPE")
            continue
        name, value = line.rsplit(" ", 1)
        samples[name] = float(value)
    assert (
        samples['vinemap_http_requests_total{method="GET",route="/api/v1/images/{image_id}",status="200"}']
        == 2
    )
    assert samples['vinemap_http_requests_total{method="GET",route="unmatched",status="404"}'] == 1
    assert samples["vinemap_captures"] == 8 and samples["vinemap_images_downloaded"] == 39
    assert (
        samples['vinemap_acquisitions{state="closed"}'] == 3 and samples['vinemap_jobs{state="running"}'] == 1
    )
    assert samples['vinemap_stocks{status="missing"}'] == 1 and samples["vinemap_capture_daemon_up"] == 0
    assert samples["vinemap_disk_free_bytes"] > 0


def test_every_error_has_the_one_shape(env: Env) -> None:
    with TestClient(make_app(env), raise_server_exceptions=False) as client:
        assert_error(client.get("/api/v1/nowhere", headers=OFFICE), 404)
        r = client.delete("/api/v1/status", headers=ADMIN)
        assert_error(r, 405, "method_not_allowed")
        assert "GET" in r.headers["allow"]
        assert_error(client.get("/api/v1/stocks?limit=-1", headers=OFFICE), 422, "validation_error")
        assert_error(client.get("/api/v1/status"), 401, "unauthorized")
        assert_error(client.get("/api/v1/stocks", headers=DRIVER), 403, "forbidden")
        assert_error(client.post("/api/v1/acquisitions/start", headers=DRIVER, content=b"x" * 2_000_000), 413)
        # a real fault inside a handler: the table is gone
        conn = sqlite3.connect(env.logbook_path)
        conn.execute("DROP TABLE stock_observations")
        conn.commit()
        conn.close()
        err = assert_error(client.get("/api/v1/stocks", headers=OFFICE), 500, "internal_error")
        assert "stock_observations" not in err["message"]  # details stay in the server log


def test_pages_are_served_with_no_external_assets(client: TestClient) -> None:
    from server.routers.pages import ASSETS

    assert {"driver.html", "office.html", "common.js", "driver.js", "office.js", "style.css"} <= set(ASSETS)
    for url in ("/driver", "/office", *(f"/static/{n}" for n in ASSETS)):
        r = client.get(url)
        assert r.status_code == 200, url
        assert "default-src 'self'" in r.headers["content-security-policy"]
        text = r.text.lower().replace('xmlns="http://www.w3.org/2000/svg"', "")  # a namespace, not a load
        assert "http://" not in text and "https://" not in text and "//cdn" not in text, url
    assert client.get("/", follow_redirects=False).headers["location"] == "/driver"
    assert_error(client.get("/static/nothing.js"), 404)


def test_recording_acquisition_shows_on_status_when_daemon_is_down(env: Env) -> None:
    with Logbook(env.logbook_path) as lb:
        acq, _ = lb.submit(
            lambda c: add_acquisition(
                c, row="4", role="target", state=AcquisitionState.RECORDING, started=_now(), grade="rtk", seconds=0
            )
        ).result()
        lb.insert(
            "captures", {"acquisition_id": acq, "seq": 0, "trigger_wall": utc_iso(_now()), "trigger_mono": 1.0}
        ).result()
    with TestClient(make_app(env)) as client:
        s = client.get("/api/v1/status", headers=DRIVER).json()
        assert s["daemon"]["reachable"] is False and s["acquisition"]["id"] == acq and s["captures"] == 1
