"""Bands in 3D: a band's rig pose fitted to 3D points and their band pixels, and projection through it."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from processing.band_rig import BandPose, estimate_pose, factory_pose, project, read_rig, write_rig
from processing.sequoia_camera import Fisheye, SensorModel
from sim.optics import HALF_TURN, band_lens, band_to_rgb


def _nir() -> SensorModel:
    lens = band_lens("NIR", 640, 480)
    return SensorModel("NIR", (640, 480), Fisheye(lens.poly, lens.affine, lens.cx, lens.cy), 0.0075, HALF_TURN)


def test_rig_pose_recovered_from_points_and_band_pixels(tmp_path: Path) -> None:
    sensor = _nir()
    truth = BandPose(*band_to_rgb("NIR"))
    rng = np.random.default_rng(3)
    pts = np.column_stack([rng.uniform(-0.6, 0.6, 400), rng.uniform(-0.45, 0.45, 400), rng.uniform(0.6, 1.6, 400)])
    uv, ok = project(sensor, truth, pts)
    assert ok.sum() > 300
    pts, uv = pts[ok], uv[ok] + rng.normal(0, 0.3, (ok.sum(), 2))
    uv[:20] += 40.0  # a few wrong matches
    start = factory_pose(sensor)
    start_err = np.median(np.linalg.norm(project(sensor, start, pts)[0] - uv, axis=1))
    est = estimate_pose(sensor, pts, uv)
    angle = np.degrees(np.arccos(np.clip((np.trace(est.R @ truth.R.T) - 1) / 2, -1, 1)))
    assert start_err > 5 and est.residual_px is not None and est.residual_px < 0.5
    assert angle < 0.05 and np.linalg.norm(est.t - truth.t) < 0.003
    back = read_rig(write_rig(tmp_path / "bands_rig.json", {"NIR": est}))["NIR"]
    assert np.allclose(back.R, est.R) and back.residual_px == pytest.approx(est.residual_px, abs=1e-3)
    with pytest.raises(ValueError, match="at least 6"):
        estimate_pose(sensor, pts[:3], uv[:3])


def test_points_behind_or_outside_the_band_are_not_seen() -> None:
    sensor = _nir()
    uv, ok = project(sensor, factory_pose(sensor), np.array([[0.0, 0.0, 1.0], [0.0, 0.0, -1.0], [5.0, 0.0, 1.0]]))
    assert ok.tolist() == [True, False, False]
    assert uv[0] == pytest.approx([sensor.lens.cx, sensor.lens.cy])


def test_reflectance_reads_a_band_in_3d_through_its_lens_and_pose(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    import datetime as dt

    from processing.stages.dense import View
    from processing.stages.reflectance import _band_pixels
    from sim.metadata import ImageMeta, encode_tiff
    from sim.optics import xmp_fisheye

    meta = ImageMeta(time=dt.datetime(2026, 6, 1, tzinfo=dt.UTC), capture_uuid="0" * 32, band="NIR",
                     pixel_mm=0.0075, optics=xmp_fisheye("NIR", 640, 480))
    band_file = tmp_path / "IMG_260601_000000_0000_NIR.TIF"
    band_file.write_bytes(encode_tiff(np.zeros((480, 640), np.uint16), meta))
    K = np.array([[500.0, 0, 319.5], [0, 500.0, 239.5], [0, 0, 1]])
    R = np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]])  # a camera looking along +y of the local frame
    view = View("IMG_RGB.JPG", K, R, np.array([0.0, 0.0, 0.5]), (640, 480), np.zeros(4))
    pts = np.array([[0.1, 1.0, 0.0], [-0.2, 1.5, 0.3], [0.0, 0.8, -0.1]])
    uv, _ = view.project(pts)
    pose = BandPose(*band_to_rgb("NIR"))
    q = _band_pixels(view, band_file, pose, uv, pts, None, (480, 640))
    expected, ok = project(_nir(), pose, pts @ R.T + view.t)
    assert ok.all() and np.array_equal(q, np.rint(expected).astype(int))
    # the scene turned half a turn: far from where plain scaling reads it
    scaled = _band_pixels(view, band_file, None, uv, pts, None, (480, 640))
    assert np.min(np.linalg.norm(q - scaled, axis=1)) > 50
    # a band file without its lens tags: a warning, and the scaling
    plain = tmp_path / "other" / "IMG_260601_000000_0000_NIR.TIF"
    plain.parent.mkdir()
    plain.write_bytes(encode_tiff(np.zeros((480, 640), np.uint16), ImageMeta(time=meta.time, capture_uuid="0" * 32, band="NIR", optics={"ModelType": "fisheye"})))
    with caplog.at_level("WARNING"):
        fallback = _band_pixels(view, plain, pose, uv, pts, None, (480, 640))
    assert np.array_equal(fallback, scaled) and "Camera:FisheyePolynomial" in caplog.text


def test_matched_rgb_features_take_the_sfm_points_under_them() -> None:
    from processing.band_rig import LIFT_PX, lift, sfm_sensor

    K = np.array([[500.0, 0, 319.5], [0, 500.0, 239.5], [0, 0, 1]])
    rgb = sfm_sensor(K, np.array([-0.03, 0.01, 0.0002, -0.0001]), (640, 480))
    rng = np.random.default_rng(1)
    pts = np.column_stack([rng.uniform(-0.5, 0.5, 50), rng.uniform(-0.4, 0.4, 50), rng.uniform(1.0, 3.0, 50)])
    px = rgb.project(pts)
    near, far = px[:25] + 0.5 * LIFT_PX, px[25:] + 3 * LIFT_PX
    idx, xyz = lift(rgb, np.vstack([near, far]), pts)
    assert idx.tolist() == list(range(25)) and np.allclose(xyz, pts[:25])


def test_a_row_capture_names_the_band_tags_it_lacks(tmp_path: Path) -> None:
    import datetime as dt

    import cv2

    from processing.stages.dense import View
    from processing.stages.reflectance import _row_capture
    from sim.metadata import ImageMeta, encode_tiff
    from sim.optics import xmp_fisheye

    when = dt.datetime(2026, 6, 1, tzinfo=dt.UTC)
    (tmp_path / "NIR.TIF").write_bytes(encode_tiff(np.zeros((480, 640), np.uint16), ImageMeta(
        time=when, capture_uuid="0" * 32, band="NIR", pixel_mm=0.0075, optics=xmp_fisheye("NIR", 640, 480))))
    (tmp_path / "RED.TIF").write_bytes(encode_tiff(np.zeros((480, 640), np.uint16), ImageMeta(
        time=when, capture_uuid="0" * 32, band="RED", optics={"ModelType": "fisheye"})))
    cv2.imwrite(str(tmp_path / "RGB.JPG"), np.zeros((480, 640, 3), np.uint8))
    K = np.array([[500.0, 0, 319.5], [0, 500.0, 239.5], [0, 0, 1]])
    view = View("RGB.JPG", K, np.eye(3), np.zeros(3), (640, 480), np.zeros(4), sparse=np.array([[319.5, 239.5, 2.0]]))
    missing: dict[str, str] = {}
    cap = _row_capture(tmp_path, view, {"bands": {"NIR": "NIR.TIF", "RED": "RED.TIF"}}, missing)
    assert cap is not None and set(cap.bands) == {"NIR"} and np.allclose(cap.points, [[0.0, 0.0, 2.0]])
    assert set(missing) == {"RED"} and "Camera:FisheyePolynomial" in missing["RED"] and "Camera:FisheyeAffineMatrix" in missing["RED"]
