"""geo.txt, gcp_list.txt, CRSs, NMEA positions per capture, calibration files and `vinemap calibrate`."""

from __future__ import annotations

import datetime as dt
import json
import math
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from processing import geo
from processing.calibration import (
    Board,
    Calibration,
    CalibrationError,
    calibrate,
    read_calibration,
    write_calibration,
)
from processing.geo import GeoEntry, GeoError, GeoFile


# -- CRS ----------------------------------------------------------------------------------------------------
def test_parse_crs_forms() -> None:
    assert geo.crs_name(geo.parse_crs("WGS84 UTM 32N")) == "EPSG:32632"
    assert geo.crs_name(geo.parse_crs("wgs84 utm 16s")) == "EPSG:32716"
    assert geo.crs_name(geo.parse_crs("EPSG:4326")) == "EPSG:4326"
    assert geo.parse_crs("+proj=utm +zone=10 +ellps=WGS84 +datum=WGS84 +units=m +no_defs").is_projected
    with pytest.raises(GeoError, match="unknown coordinate reference system"):
        geo.parse_crs("not a crs at all")
    with pytest.raises(GeoError, match="zone out of range"):
        geo.parse_crs("WGS84 UTM 61N")


def test_utm_zone_choice_and_exceptions() -> None:
    assert geo.utm_zone(6.67, 46.84) == (32, True)  # Yverdon
    assert geo.utm_zone(-85.6, 44.7) == (16, True)
    assert geo.utm_zone(105.0, -5.2) == (48, False)
    assert geo.utm_zone(5.5, 60.0) == (32, True)  # south-west Norway widens 32V
    assert geo.utm_zone(15.0, 78.0) == (33, True)  # Svalbard
    with pytest.raises(GeoError):
        geo.utm_zone(200.0, 0.0)


def test_working_crs_and_local_frame() -> None:
    ll = np.array([[6.672, 46.838, 480.0], [6.673, 46.839, 481.0]])
    crs = geo.working_crs(geo.WGS84, ll)
    assert geo.crs_name(crs) == "EPSG:32632"
    utm = geo.transform(ll, geo.WGS84, crs)
    assert 300_000 < utm[0, 0] < 400_000 and 5_100_000 < utm[0, 1] < 5_300_000
    frame = geo.LocalFrame.around(crs, utm)
    assert all(float(v).is_integer() for v in frame.origin)
    local = frame.to_local(utm)
    assert np.abs(local).max() < 100
    np.testing.assert_allclose(frame.to_world(local), utm)
    assert geo.LocalFrame.from_json(json.loads(json.dumps(frame.to_json()))) == frame
    # a metric projected CRS is kept as it is
    assert geo.working_crs(crs, utm) == crs


# -- geo.txt ------------------------------------------------------------------------------------------------
def test_geo_roundtrip_and_optional_columns(tmp_path: Path) -> None:
    crs = geo.parse_crs("EPSG:32632")
    g = GeoFile(crs, [GeoEntry("a.jpg", 322400.12345, 5189800.5, 480.25, h_acc=0.02, v_acc=0.03),
                      GeoEntry("b.jpg", 322400.6, 5189800.7, 480.3, h_acc=0.02, v_acc=0.03)])
    p = geo.write_geo(tmp_path / "geo.txt", g)
    lines = p.read_text().splitlines()
    assert lines[0] == "EPSG:32632" and lines[1].split()[:4] == ["a.jpg", "322400.1235", "5189800.5000", "480.2500"]
    back = geo.read_geo(p)
    assert [e.name for e in back.entries] == ["a.jpg", "b.jpg"]
    assert back.entries[0].h_acc == pytest.approx(0.02) and back.entries[1].v_acc == pytest.approx(0.03)
    # ODM's minimal form: lon lat, no z, comments and blank lines
    (tmp_path / "min.txt").write_text("EPSG:4326\n# comment\n\nDJI_0028.JPG -91.9942096111111 46.84252125\n")
    m = geo.read_geo(tmp_path / "min.txt")
    assert math.isnan(m.entries[0].z) and m.entries[0].h_acc is None


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("", "empty"),
        ("EPSG:4326\n", "no image positions"),
        ("EPSG:4326\na.jpg 1.0\n", "expected 'image_name x y"),
        ("EPSG:4326\na.jpg 1.0 north\n", "column 3 is not a number"),
        ("EPSG:4326\na.jpg 1 2 3\na.jpg 1 2 3\n", "listed twice"),
        ("EPSG:4326\na.jpg 1 2 3 0 0 0 -1 1\n", "accuracies must be positive"),
        ("EPSG:4326\na.jpg 1 2 nan\n", "not finite"),
    ],
)
def test_bad_geo_files_are_clear_errors(tmp_path: Path, text: str, match: str) -> None:
    p = tmp_path / "geo.txt"
    p.write_text(text)
    with pytest.raises(GeoError, match=match):
        geo.read_geo(p)


# -- gcp_list.txt -------------------------------------------------------------------------------------------
def test_odm_gcp_fixtures(fixtures: Path) -> None:
    folder = fixtures / "odm_gcp"
    utm = geo.read_gcp(folder / "gcp_utm_north_valid.txt")
    assert geo.crs_name(utm.crs) == "EPSG:32616" and len(utm.observations) == 3
    assert len(utm.points()) == 1  # three observations of one ground point (same coordinates, no name)
    extras = geo.read_gcp(folder / "gcp_extras.txt")
    assert extras.observations[0].name == "gcp1"
    feet = geo.read_gcp(folder / "gcp_michigan_feet_valid.txt")
    ll = geo.read_gcp(folder / "gcp_latlon_valid.txt")
    assert ll.crs.is_geographic
    # the feet file and the UTM file describe the same place: same metres once transformed
    f = feet.observations[0]
    xyz = geo.transform(np.array([[f.x, f.y, f.z]]), feet.crs, utm.crs)[0]
    u = utm.observations[0]
    assert abs(xyz[2] - u.z) < 0.01  # 563.1987598425 ft = 171.663 m
    south = geo.read_gcp(folder / "gcp_latlon_south.txt")
    o = south.observations[0]
    assert geo.utm_zone(o.x, o.y) == (48, False)


def test_bad_gcp_line(tmp_path: Path) -> None:
    p = tmp_path / "gcp_list.txt"
    p.write_text("EPSG:32632\n1 2 3 4 image.jpg\n")
    with pytest.raises(GeoError, match=r"gcp_list.txt:2"):
        geo.read_gcp(p)


# -- NMEA -> geo.txt of an acquisition ----------------------------------------------------------------------
def _acquisition(tmp_path: Path) -> Path:
    from sim.nmea import epoch_sentences

    acq = tmp_path / "acq"
    acq.mkdir()
    t0 = dt.datetime(2026, 5, 20, 8, 40, 0, tzinfo=dt.UTC)
    lines = ["$GNGGA,garbage*00\r\n", "\x00\x01binary\r\n"]
    for k in range(60):  # 6 s at 10 Hz, 1 m/s north, a 1.5 s dropout from 3.0 s
        t = t0 + dt.timedelta(seconds=k / 10)
        if 30 <= k < 45:
            lines += epoch_sentences(t, None, None, None, quality=0)
            continue
        lat = 46.838 + (k / 10) / 111_200.0
        lines += epoch_sentences(t, lat, 6.672, 480.0, quality=4, sigma_lat_m=0.012, sigma_lon_m=0.016, sigma_alt_m=0.025,
                                 speed_mps=1.0)
    (acq / "gnss.nmea").write_text("".join(lines))
    caps = [{"seq": i, "time": (t0 + dt.timedelta(seconds=s)).isoformat().replace("+00:00", "Z"), "rgb": f"IMG_{i:04d}_RGB.JPG"}
            for i, s in enumerate([0.5, 1.25, 3.5, 5.0, 7.0])]
    (acq / "captures.json").write_text(json.dumps(caps))
    return acq


def test_nmea_positions_per_capture(tmp_path: Path) -> None:
    acq = _acquisition(tmp_path)
    log = geo.read_nmea(acq / "gnss.nmea")
    assert log.counts["bad"] == 2 and log.counts["GGA"] == 60
    assert len(log.fixes) == 45 and log.fixes[0].sigma_lon_m == pytest.approx(0.016)
    g = geo.geo_from_acquisition(acq)
    # inside the dropout (3.5 s) and after the log (7.0 s) there is no position rather than an invented one
    assert [e.name for e in g.entries] == ["IMG_0000_RGB.JPG", "IMG_0001_RGB.JPG", "IMG_0003_RGB.JPG"]
    assert geo.crs_name(g.crs) == "EPSG:32632"
    a, b = g.entries[0], g.entries[1]
    assert math.hypot(b.x - a.x, b.y - a.y) == pytest.approx(0.75, abs=0.002)  # 0.75 s at 1 m/s
    assert a.h_acc == pytest.approx(math.hypot(0.012, 0.016) / math.sqrt(2), rel=1e-3) and a.v_acc == pytest.approx(0.025)


def test_acquisition_without_gnss_is_an_error(tmp_path: Path) -> None:
    acq = _acquisition(tmp_path)
    (acq / "gnss.nmea").write_text("$GNGGA,084000.00,,,,,0,00,,,,,,,*66\r\n")
    with pytest.raises(GeoError, match="no position fix"):
        geo.geo_from_acquisition(acq)
    (acq / "captures.json").write_text("{}")
    with pytest.raises(GeoError, match="non-empty list"):
        geo.geo_from_acquisition(acq)


# -- calibration --------------------------------------------------------------------------------------------
def test_calibration_file_roundtrip_and_errors(tmp_path: Path) -> None:
    cal = Calibration("OPENCV", 1280, 960, (1000.0, 1001.0, 640.5, 480.5, -0.03, 0.01, 0.0, 0.0), {"rms_px": 0.2})
    p = write_calibration(tmp_path / "cam.json", cal)
    back = read_calibration(p)
    assert back == cal and back.meta["rms_px"] == 0.2
    K, dist = back.opencv()
    assert K[0, 2] == pytest.approx(640.0) and dist[0] == pytest.approx(-0.03)
    half = back.scaled(640, 480)
    assert half.params[0] == pytest.approx(500.0) and half.params[2] == pytest.approx(320.25)
    for bad, match in [({"model": "FISHEYE9", "width": 1, "height": 1, "params": [1]}, "unknown camera model"),
                       ({"model": "PINHOLE", "width": 10, "height": 10, "params": [1, 2]}, "takes 4 params"),
                       ({"model": "PINHOLE", "width": 10}, "needs model, width, height, params"),
                       ({"model": "PINHOLE", "width": 10, "height": 10, "params": [-1, 1, 5, 5]}, "invalid camera")]:
        (tmp_path / "bad.json").write_text(json.dumps(bad))
        with pytest.raises(CalibrationError, match=match):
            read_calibration(tmp_path / "bad.json")


def _board_views(tmp_path: Path, K: np.ndarray, dist: np.ndarray, n: int = 6, charuco: Board | None = None) -> list[Path]:
    """Board photos rendered with a known camera: the board warped by each pose's homography, then
    distorted (inverse map by fixed-point undistortion of the target pixels)."""
    import cv2

    cols, rows, sq = 9, 6, 0.03
    px = 40  # board texture pixels per square
    board = np.full(((rows + 3) * px, (cols + 3) * px), 255, np.uint8)
    for r in range(rows + 1):
        for c in range(cols + 1):
            if (r + c) % 2 == 0:
                board[(r + 1) * px:(r + 2) * px, (c + 1) * px:(c + 2) * px] = 0
    if charuco is not None:  # squares cols x rows, the board's outer corner at texture (px, px)
        img = charuco.charuco().generateImage((charuco.cols * px, charuco.rows * px), marginSize=0)
        board = np.full(((charuco.rows + 2) * px, (charuco.cols + 2) * px), 255, np.uint8)
        board[px:-px, px:-px] = img
        sq = charuco.square_m
    W, H = 960, 720
    paths = []
    rng = np.random.default_rng(0)
    for i in range(n):
        rvec = np.array([rng.uniform(-0.4, 0.4), rng.uniform(-0.4, 0.4), rng.uniform(-0.2, 0.2)])
        R, _ = cv2.Rodrigues(rvec)
        t = np.array([rng.uniform(-0.12, -0.08), rng.uniform(-0.08, -0.05), rng.uniform(0.5, 0.65)])
        # board texture pixel (u, v) -> board metres (origin at the first inner corner; ChArUco: the outer one)
        o = 1 if charuco is not None else 2
        S = np.array([[sq / px, 0, -o * sq], [0, sq / px, -o * sq], [0, 0, 1]])
        Hm = K @ np.column_stack([R[:, 0], R[:, 1], t]) @ S
        ys, xs = np.mgrid[0:H, 0:W].astype(np.float32)
        und = cv2.undistortPoints(np.stack([xs.ravel(), ys.ravel()], -1).reshape(-1, 1, 2), K, dist, P=K).reshape(H, W, 2)
        inv = np.linalg.inv(Hm)
        q = np.concatenate([und, np.ones((H, W, 1), np.float32)], -1) @ inv.T
        mx, my = (q[..., 0] / q[..., 2]).astype(np.float32), (q[..., 1] / q[..., 2]).astype(np.float32)
        img = cv2.remap(board, mx, my, cv2.INTER_LINEAR, borderValue=200)
        paths.append(tmp_path / f"board_{i}.png")
        cv2.imwrite(str(paths[-1]), img)
    cv2.imwrite(str(tmp_path / "blank.png"), np.full((H, W), 128, np.uint8))
    return paths + [tmp_path / "blank.png"]


def test_calibrate_recovers_a_known_camera(tmp_path: Path) -> None:
    K = np.array([[820.0, 0, 483.0], [0, 818.0, 356.0], [0, 0, 1]])
    dist = np.array([-0.12, 0.05, 0.0, 0.0])
    paths = _board_views(tmp_path, K, dist)
    res = calibrate(paths, Board("chessboard", 9, 6, 0.03), model="OPENCV")
    c = res.calibration
    assert res.rejected == ["blank.png"] and len(res.used) == 6 and res.rms_px < 0.5
    assert c.params[0] == pytest.approx(820.0, rel=0.01) and c.params[1] == pytest.approx(818.0, rel=0.01)
    assert c.params[2] == pytest.approx(483.5, abs=2.0)  # COLMAP convention: +0.5
    assert c.params[4] == pytest.approx(-0.12, abs=0.03)
    # the CLI writes the same file
    from vinemap.cli import main

    out = tmp_path / "cam.json"
    r = CliRunner().invoke(main, ["calibrate", *map(str, paths), "--cols", "9", "--rows", "6", "--square", "0.03", "--out", str(out)])
    assert r.exit_code == 0, r.output
    assert read_calibration(out).params[0] == pytest.approx(c.params[0], rel=1e-6)
    bad = CliRunner().invoke(main, ["calibrate", str(tmp_path / "blank.png"), "--cols", "9", "--rows", "6", "--square", "0.03", "--out", str(out)])
    assert bad.exit_code != 0 and "at least 3 are needed" in bad.output


def test_calibrate_from_charuco(tmp_path: Path) -> None:
    K = np.array([[820.0, 0, 483.0], [0, 818.0, 356.0], [0, 0, 1]])
    board = Board("charuco", 7, 5, 0.04, 0.03)
    paths = _board_views(tmp_path, K, np.zeros(4), charuco=board)
    res = calibrate(paths, board, model="PINHOLE")
    assert len(res.used) >= 5 and res.rms_px < 1.0
    assert res.calibration.model == "PINHOLE" and res.calibration.params[0] == pytest.approx(820.0, rel=0.02)
    with pytest.raises(CalibrationError, match="marker size"):
        calibrate(paths, Board("charuco", 7, 5, 0.04, 0.05))


def test_travelled_distance_from_speed(tmp_path: Path) -> None:
    acq = _acquisition(tmp_path)  # 1 m/s north for 6 s, no fix from 3.0 to 4.5 s
    log = geo.read_nmea(acq / "gnss.nmea")
    t0 = dt.datetime(2026, 5, 20, 8, 40, 0, tzinfo=dt.UTC)
    at = [t0 + dt.timedelta(seconds=s) for s in (0.5, 2.5, 5.5)]
    assert log.fixes[10].speed_mps == pytest.approx(1.0, abs=0.01)
    assert geo.travelled(log.fixes, at[0], at[1]) == pytest.approx(2.0, abs=0.01)
    assert geo.travelled(log.fixes, at[0], at[2]) == pytest.approx(5.0, abs=0.01)  # a 1.5 s dropout bridged
    assert geo.travelled(log.fixes, at[0], at[2], max_gap_s=0.5) is None  # across the dropout
    assert geo.travelled(log.fixes, at[2], at[0]) is None


def test_calibrated_camera_keeps_its_focal() -> None:
    cam = Calibration("PINHOLE", 640, 480, (500.0, 500.0, 320.0, 240.0)).to_colmap()
    assert cam.has_prior_focal_length  # else COLMAP estimates the focal again at every registration
