"""The Sequoia's factory camera models: readers on the real capture's tags, round trips, straight lines."""

from __future__ import annotations

from fractions import Fraction
from pathlib import Path

import numpy as np
import pytest

from processing.sequoia_camera import CameraTagsMissing, Fisheye, Perspective, read_capture, read_sensor

CAPTURE = "sequoia_capture/IMG_180413_080658_0000"
BAND_PX_PER_MM = float(Fraction(2147483647, 8053064))  # the band TIFFs' EXIF FocalPlaneXResolution


def test_rgb_perspective_read_from_its_xmp_and_exif(fixtures: Path) -> None:
    rgb = read_sensor(fixtures / f"{CAPTURE}_RGB.JPG")
    assert rgb.name == "RGB" and rgb.kind == "perspective" and rgb.size == (4608, 3456)
    lens = rgb.lens
    assert isinstance(lens, Perspective)
    assert lens.fx == pytest.approx(4.829311 * 746.2686792733459, rel=1e-9)
    assert (lens.cx, lens.cy) == pytest.approx((3.051434 * 746.2686792733459, 2.274263 * 746.2686792733459))
    assert lens.k == (0.179485362, -0.495503284, 0.424831322) and lens.p == (-0.000949212, 0.000767722)
    assert rgb.line_readout_s == pytest.approx(0.0475)
    assert rgb.pixel_pitch_mm == pytest.approx(1 / 746.2686792733459)
    assert rgb.rig_index is None and rgb.rig_relatives is None
    np.testing.assert_array_equal(rgb.stored_rotation, np.eye(3))


def test_band_fisheyes_read_from_their_xmp_and_exif(fixtures: Path) -> None:
    sensors = read_capture(sorted(fixtures.glob(f"{CAPTURE}_*.TIF")))
    assert sorted(sensors) == ["GRE", "NIR", "RED", "REG"]
    assert {n: s.rig_index for n, s in sensors.items()} == {"GRE": 0, "RED": 1, "REG": 2, "NIR": 3}
    nir = sensors["NIR"]
    assert isinstance(nir.lens, Fisheye) and nir.size == (1280, 960)
    assert nir.lens.poly == (0.0, 1.0, 0.013732464, -0.152095545)
    assert nir.lens.affine == (1659.160013929, 0.0, 0.0, 1659.160013929)
    assert (nir.lens.cx, nir.lens.cy) == pytest.approx((2.437008 * BAND_PX_PER_MM, 1.878439 * BAND_PX_PER_MM))
    assert nir.pixel_pitch_mm == pytest.approx(0.00375, rel=1e-6)  # 3.75 um
    assert nir.rig_relatives == pytest.approx((-0.428217331042056, -0.317172020120632, -0.0285496913762841))
    assert sensors["GRE"].rig_relatives is None  # the rig's reference band carries no relatives
    assert nir.line_readout_s == pytest.approx(0.023076)
    np.testing.assert_array_equal(nir.stored_rotation, np.diag([-1.0, -1.0, 1.0]))  # stored half a turn


def _pixel_grid(size: tuple[int, int], n: int = 25) -> np.ndarray:
    gx, gy = np.meshgrid(np.linspace(0, size[0] - 1, n), np.linspace(0, size[1] - 1, n))
    return np.column_stack([gx.ravel(), gy.ravel()])


def test_band_pixel_ray_pixel_round_trip(fixtures: Path) -> None:
    for path in sorted(fixtures.glob(f"{CAPTURE}_*")):
        sensor = read_sensor(path)
        uv = _pixel_grid(sensor.size)
        rays = sensor.unproject(uv)
        assert np.allclose(np.linalg.norm(rays, axis=1), 1.0) and np.all(rays[:, 2] > 0)
        back = sensor.project(rays)
        assert np.max(np.linalg.norm(back - uv, axis=1)) < 0.01, path.name


def test_fisheye_angles_follow_parrots_formula() -> None:
    lens = Fisheye((0.0, 1.0, 0.0137, -0.152), (1659.0, 0.0, 0.0, 1659.0), 640.0, 480.0)
    ray = np.array([[np.tan(0.4), 0.0, 1.0]])  # 0.4 rad off axis, along +x
    theta = (2 / np.pi) * 0.4
    rho = theta + 0.0137 * theta**2 - 0.152 * theta**3
    assert lens.project(ray)[0] == pytest.approx([640.0 + 1659.0 * rho, 480.0])


def _undistorted(sensor, image: np.ndarray, K: np.ndarray) -> np.ndarray:
    """The lens' image resampled into the pinhole camera K (same size): pinhole ray -> lens pixel."""
    import cv2

    h, w = image.shape
    uv = np.column_stack([c.ravel() for c in np.meshgrid(np.arange(w, dtype=float), np.arange(h, dtype=float))])
    rays = np.column_stack([uv, np.ones(len(uv))]) @ np.linalg.inv(K).T
    m = sensor.project(rays).astype(np.float32).reshape(h, w, 2)
    return cv2.remap(image, m[..., 0], m[..., 1], cv2.INTER_LINEAR)


def _render(sensor, size: tuple[int, int], K: np.ndarray, square: float, pattern: tuple[int, int]) -> np.ndarray:
    """A checkerboard (``pattern`` inner corners, on white) drawn on the pinhole image plane K, as the lens
    images it: each lens pixel unprojected and looked up on the board."""
    w, h = size
    uv = np.column_stack([c.ravel() for c in np.meshgrid(np.arange(w, dtype=float), np.arange(h, dtype=float))])
    total = np.zeros(len(uv))
    offsets = (np.arange(3) - 1) / 3  # 3x3 samples per pixel: anti-aliased edges
    for dx in offsets:
        for dy in offsets:
            rays = sensor.unproject(uv + [dx, dy])
            q = (rays / rays[:, 2:3]) @ K.T
            i = np.floor((q[:, 0] - K[0, 2]) / square + (pattern[0] + 1) / 2)
            j = np.floor((q[:, 1] - K[1, 2]) / square + (pattern[1] + 1) / 2)
            inside = (i >= 0) & (i <= pattern[0]) & (j >= 0) & (j <= pattern[1])
            total += np.where(inside & ((i + j) % 2 == 0), 30, 220)
    return (total / 9).reshape(h, w).astype(np.uint8)


def _line_bend(image: np.ndarray, pattern: tuple[int, int]) -> float:
    """The largest distance (px) of a checkerboard corner from the straight line through its row."""
    import cv2

    found, corners = cv2.findChessboardCorners(image, pattern)
    assert found
    corners = cv2.cornerSubPix(image, corners, (5, 5), (-1, -1), (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 50, 1e-3))
    rows = corners.reshape(pattern[1], pattern[0], 2)
    worst = 0.0
    for row in rows:
        centred = row - row.mean(axis=0)
        normal = np.linalg.svd(centred)[2][1]
        worst = max(worst, float(np.max(np.abs(centred @ normal))))
    return worst


@pytest.mark.parametrize("sensor_name", ["RGB", "NIR"])
def test_straight_edges_stay_straight_after_undistortion(fixtures: Path, sensor_name: str) -> None:
    suffix = "JPG" if sensor_name == "RGB" else "TIF"
    sensor = read_sensor(fixtures / f"{CAPTURE}_{sensor_name}.{suffix}")
    sensor = sensor.scaled((640, 480))
    f = sensor.lens.K()[0, 0]
    K = np.array([[f, 0, 320.0], [0, f, 240.0], [0, 0, 1]])
    image = _render(sensor, (640, 480), K, 50.0, (11, 8))
    bent = _line_bend(image, (11, 8))
    straight = _line_bend(_undistorted(sensor, image, K), (11, 8))
    assert bent > 0.8  # the lens bends the board's lines (RGB ~1 px, NIR ~7 px): the check can fail
    assert straight < 0.35 and straight < bent / 3, (bent, straight)  # what is left: resampling noise


def test_a_file_without_the_tags_is_refused_naming_them(fixtures: Path, tmp_path: Path) -> None:
    from PIL import Image

    plain = tmp_path / "IMG_000000_000000_0000_RGB.JPG"
    Image.new("RGB", (64, 48)).save(plain)
    with pytest.raises(CameraTagsMissing) as err:
        read_sensor(plain)
    for tag in ("Camera:ModelType", "Camera:PrincipalPoint", "EXIF FocalPlaneXResolution"):
        assert tag in str(err.value)
    # one tag renamed in a real band file (same length: the TIFF's offsets stay valid)
    data = (fixtures / f"{CAPTURE}_NIR.TIF").read_bytes().replace(b"FisheyePolynomial", b"FisheyePolynomiaX")
    edited = tmp_path / "IMG_180413_080658_0000_NIR.TIF"
    edited.write_bytes(data)
    with pytest.raises(CameraTagsMissing) as err:
        read_sensor(edited)
    assert err.value.missing == ["Camera:FisheyePolynomial"]


def test_sfm_default_camera_is_the_rgbs_factory_model(fixtures: Path, tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    from types import SimpleNamespace

    from PIL import Image

    from processing.calibration import Calibration, write_calibration
    from processing.sequoia_camera import factory_calibration
    from processing.stages.sfm import resolve_camera

    rgb = fixtures / f"{CAPTURE}_RGB.JPG"
    cal = factory_calibration(rgb, (2304, 1728))
    assert cal is not None and cal.model == "FULL_OPENCV" and (cal.width, cal.height) == (2304, 1728)
    fx, fy, cx, cy, k1, k2, p1, p2, k3 = cal.params[:9]
    assert fx == pytest.approx(4.829311 * 746.2686792733459 / 2) and cx == pytest.approx(3.051434 * 746.2686792733459 / 2 + 0.25)
    assert (k1, k2, k3, p1, p2) == (0.179485362, -0.495503284, 0.424831322, -0.000949212, 0.000767722)
    assert cal.meta["refine"] is False
    # through the SfM stage: the factory camera without a file, a calibration file as the override
    ctx = SimpleNamespace(camera_path=None, settings=SimpleNamespace(camera=None), acq_dir=tmp_path)
    assert resolve_camera(ctx, (4608, 3456), rgb).model == "FULL_OPENCV"  # type: ignore[arg-type,union-attr]
    write_calibration(tmp_path / "camera.json", Calibration("PINHOLE", 4608, 3456, (3500.0, 3500.0, 2304.0, 1728.0)))
    assert resolve_camera(ctx, (4608, 3456), rgb).model == "PINHOLE"  # type: ignore[arg-type,union-attr]
    # a file from another camera: no factory model, a warning naming the missing tags
    plain = tmp_path / "other.jpg"
    Image.new("RGB", (64, 48)).save(plain)
    with caplog.at_level("WARNING"):
        assert factory_calibration(plain, (64, 48)) is None
    assert "Camera:PerspectiveFocalLength" in caplog.text and "vinemap calibrate" in caplog.text
