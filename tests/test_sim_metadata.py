"""Sequoia-like files: EXIF GPS and XMP Camera tags that third-party readers (Pillow, tifffile) find."""

from __future__ import annotations

import base64
import datetime as dt
import io

import numpy as np
import pytest
import tifffile
from PIL import Image

from sim.metadata import (
    GpsFix,
    ImageMeta,
    MetadataError,
    encode_jpeg,
    encode_tiff,
    read_exif_gps,
    read_xmp,
    unpack_irradiance,
    yaw_pitch_roll,
)

WHEN = dt.datetime(2026, 5, 20, 8, 40, 12, 345000, tzinfo=dt.UTC)
FIX = GpsFix(46.8381234, 6.6712345, 480.123, WHEN, 0.02, 0.03, 0.8)
IRR = [(1_800_000_000, 12000, 4440, 3, 100, 62.5, 0.3, -0.2), (1_800_200_000, 12010, 4443, 3, 100, 62.4, 0.2, -0.1)]


def _band_meta() -> ImageMeta:
    return ImageMeta(time=WHEN, capture_uuid="0b0c1d2e-3f40-4a5b-8c6d-7e8f90a1b2c3", band="NIR", central_nm=790,
                     fwhm_nm=40, rig_index=4, gps=FIX, yaw_pitch_roll=(62.0, -15.0, 0.5), exposure_s=1 / 1250,
                     sensor_model=(6.9e6, 4096.0, 0.0), irradiance=IRR, irradiance_calibration=[(0, 100, 5000, 1850)])


def test_tiff_pixels_exif_gps_and_xmp_read_back() -> None:
    img = (np.arange(60 * 80, dtype=np.uint32).reshape(60, 80) * 13 % 65536).astype(np.uint16)
    data = encode_tiff(img, _band_meta())
    with tifffile.TiffFile(io.BytesIO(data)) as tf:
        page = tf.pages.first
        assert np.array_equal(page.asarray(), img)
        assert page.tags["Make"].value == "Parrot" and page.tags["Model"].value == "Sequoia"
        exif = page.tags["ExifTag"].value
        assert exif["ISOSpeedRatings"] == 100 and exif["DateTimeOriginal"] == "2026:05:20 08:40:12"
        assert abs(exif["ExposureTime"][0] / exif["ExposureTime"][1] - 1 / 1250) < 1e-9
        assert page.tags["GPSTag"].value["GPSMapDatum"] == "WGS-84"
    with Image.open(io.BytesIO(data)) as im:
        assert im.size == (80, 60) and im.mode.startswith("I;16")
    lat, lon, alt = read_exif_gps(data)
    assert abs(lat - FIX.lat) < 1e-8 and abs(lon - FIX.lon) < 1e-8 and abs(alt - FIX.alt) < 1e-3
    xmp = read_xmp(data)
    assert xmp["BandName"] == ["NIR"] and xmp["CentralWavelength"] == ["790"] and xmp["WavelengthFWHM"] == ["40"]
    assert xmp["CaptureUUID"] == "0b0c1d2e-3f40-4a5b-8c6d-7e8f90a1b2c3" and xmp["RigCameraIndex"] == "4"
    assert [float(v) for v in xmp["SensorModel"].split(",")] == [6.9e6, 4096.0, 0.0]
    assert unpack_irradiance(base64.b64decode(xmp["IrradianceList"])) == [
        (r[0], r[1], r[2], r[3], r[4], pytest.approx(r[5]), pytest.approx(r[6]), pytest.approx(r[7])) for r in IRR]
    assert float(xmp["Yaw"]) == 62.0 and float(xmp["Pitch"]) == -15.0


def test_jpeg_exif_gps_xmp_and_no_band_tags() -> None:
    rgb = np.zeros((48, 64, 3), np.uint8)
    rgb[..., 0] = 200
    meta = ImageMeta(time=WHEN, capture_uuid="u-1", gps=FIX)
    data = encode_jpeg(rgb, meta)
    assert data[:2] == b"\xff\xd8" and data[2:4] == b"\xff\xe1"
    with Image.open(io.BytesIO(data)) as im:
        assert im.size == (64, 48)
        assert abs(int(np.asarray(im)[..., 0].mean()) - 200) <= 2  # channel order kept
        assert im.getexif().get(271) == "Parrot"
        assert im.getexif().get_ifd(0x8769)[36867] == "2026:05:20 08:40:12"
    assert abs(read_exif_gps(data)[0] - FIX.lat) < 1e-8
    xmp = read_xmp(data)
    assert xmp["CaptureUUID"] == "u-1" and "BandName" not in xmp and "IrradianceList" not in xmp


def test_bad_input_is_a_clear_error() -> None:
    meta = ImageMeta(time=WHEN, capture_uuid="x")
    with pytest.raises(MetadataError, match="uint16"):
        encode_tiff(np.zeros((4, 4), np.float32), meta)
    with pytest.raises(MetadataError, match="uint8"):
        encode_jpeg(np.zeros((4, 4), np.uint8), meta)
    with pytest.raises(MetadataError, match="28-byte"):
        unpack_irradiance(b"\x00" * 27)
    with pytest.raises(MetadataError, match="no XMP"):
        read_xmp(b"\xff\xd8\xff\xd9")
    no_gps = encode_tiff(np.zeros((4, 4), np.uint16), meta)
    with pytest.raises(MetadataError, match="no GPS"):
        read_exif_gps(no_gps)


def test_yaw_pitch_roll_of_a_camera_looking_east_and_down() -> None:
    pitch = np.radians(15)
    z = np.array([np.cos(pitch), 0.0, -np.sin(pitch)])  # east, down
    x = np.cross(z, [0, 0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    yaw, p, roll = yaw_pitch_roll(np.stack([x, y, z]), grid_convergence_deg=-1.5)
    assert abs(yaw - 88.5) < 1e-9 and abs(p + 15) < 1e-9 and abs(roll) < 1e-9
