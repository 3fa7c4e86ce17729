"""The Sequoia contract: one suite, run against the virtual camera always and a real one on demand.

Real hardware: ``VINEMAP_REAL_SEQUOIA=1`` (optionally ``VINEMAP_REAL_SEQUOIA_URL=usb://19cf:5039/SERIAL``).
It takes real pictures onto the camera's storage and sets its clock to UTC now.
"""

from __future__ import annotations

import hashlib
import os
import re
from collections.abc import Iterator
from datetime import UTC, datetime, timedelta
from pathlib import Path

import pytest

from device import ptp
from device.errors import Unsupported
from device.sequoia import ALL_SENSORS, Capture, Sequoia

NAME = re.compile(r"^IMG_(\d{6}_\d{6})_(\d{4})_(RGB|GRE|RED|REG|NIR)\.(JPG|TIF)$")
REAL = os.environ.get("VINEMAP_REAL_SEQUOIA") == "1"


@pytest.fixture(
    scope="module",
    params=["virtual", pytest.param("real", marks=pytest.mark.hardware)],
)
def camera(request: pytest.FixtureRequest) -> Iterator[Sequoia]:
    if request.param == "real":
        if not REAL:
            pytest.skip("real Sequoia tests need VINEMAP_REAL_SEQUOIA=1")
        url = os.environ.get("VINEMAP_REAL_SEQUOIA_URL", "usb://19cf:5039")
    else:
        url = "sim://sequoia?latency=0&mbps=0"
    cam = Sequoia.open(url, timeout_s=10.0)
    cam.set_sensors(ALL_SENSORS)
    yield cam
    cam.close()


@pytest.fixture(scope="module")
def shot(camera: Sequoia) -> Capture:
    return camera.capture(timeout=30.0)


def test_identity(camera: Sequoia) -> None:
    info = camera.device_info()
    assert info.model == "Sequoia" and "Parrot" in info.manufacturer
    assert info.vendor_extension_id == 0x1B and info.vendor_extension_desc.startswith("parrot.com")
    for op in (
        ptp.OperationCode.InitiateCapture,
        ptp.OperationCode.GetPartialObject,
        ptp.OperationCode.GetSunshineValues,
    ):
        assert info.supports(op)


def test_storages(camera: Sequoia) -> None:
    stores = camera.storages()
    assert stores
    for s in stores:
        assert s.storage_id & 0xFFFF and s.max_capacity > 0 and s.free_space_bytes <= s.max_capacity


def test_sensor_mask_property(camera: Sequoia) -> None:
    desc = camera.property_desc(ptp.PropertyCode.PhotoSensorEnableMask)
    assert desc.writable and desc.datatype == ptp.DataType.UINT32
    assert camera.get_property(ptp.PropertyCode.PhotoSensorEnableMask) == ALL_SENSORS
    with pytest.raises(ValueError):
        camera.set_sensors(0)
    camera.keep_sensors_on(True)
    assert camera.get_property(ptp.PropertyCode.PhotoSensorsKeepOn) == 1


def test_capture_gives_the_five_files_of_one_shot(camera: Sequoia, shot: Capture) -> None:
    assert shot.transaction_id > 0 and shot.completed_mono >= shot.started_mono
    assert len(shot.handles) == 5 == len(set(shot.handles)) and len(shot.objects) == 5
    names = [NAME.match(o.filename) for o in shot.objects]
    assert all(names), [o.filename for o in shot.objects]
    assert {m.group(3) for m in names if m} == {"RGB", "GRE", "RED", "REG", "NIR"}
    assert len({(m.group(1), m.group(2)) for m in names if m}) == 1  # one time stamp and number
    for o, m in zip(shot.objects, names, strict=True):
        assert m is not None and (m.group(4) == "JPG") == (m.group(3) == "RGB")
        assert o.compressed_size > 0 and not o.is_folder
    assert set(shot.handles) <= set(camera.object_handles())


def test_download_is_whole_and_hashed(camera: Sequoia, shot: Capture, tmp_path: Path) -> None:
    for handle, info in zip(shot.handles, shot.objects, strict=True):
        got = camera.download(handle, tmp_path / info.filename)
        data = got.path.read_bytes()
        assert got.size == len(data) == info.compressed_size
        assert got.sha256 == hashlib.sha256(data).hexdigest()
        magic = b"\xff\xd8" if info.filename.endswith(".JPG") else (b"II*\x00", b"MM\x00*")
        assert data.startswith(magic)
    assert not list(tmp_path.glob("*.part"))


def test_download_resumes_from_a_partial_file(camera: Sequoia, shot: Capture, tmp_path: Path) -> None:
    handle, info = shot.handles[0], shot.objects[0]
    whole = camera.download(handle, tmp_path / "whole" / info.filename)
    data = whole.path.read_bytes()
    dest = tmp_path / info.filename
    half = len(data) // 2
    (tmp_path / (info.filename + ".part")).write_bytes(data[:half])
    got = camera.download(handle, dest)
    assert got.resumed_from == half and got.sha256 == whole.sha256 and dest.read_bytes() == data


def test_sensor_readings(camera: Sequoia) -> None:
    sun = camera.sunshine()
    assert len(sun) == 8 and all(isinstance(v, int) and v >= 0 for v in sun)
    temps = camera.temperatures()
    assert temps and any(t is not None and -40 < t < 110 for t in temps)
    yaw, pitch, roll = camera.angles()
    assert -360 <= yaw <= 360 and -180 <= pitch <= 180 and -180 <= roll <= 180
    lat, lon, _alt = camera.gps()
    assert -90 <= lat <= 90 and -180 <= lon <= 180
    assert isinstance(camera.status(), int)


def test_clock_names_the_files(camera: Sequoia) -> None:
    now = datetime.now(UTC).replace(microsecond=0)
    camera.set_datetime(now)
    read = camera.camera_datetime()
    assert read is not None and abs(read - now) < timedelta(seconds=5)
    shot = camera.capture(timeout=30.0)
    m = NAME.match(shot.objects[0].filename)
    assert m is not None
    stamp = datetime.strptime(m.group(1), "%y%m%d_%H%M%S").replace(tzinfo=UTC)
    assert abs(stamp - now) < timedelta(seconds=30)


def test_geotag_only_where_supported(camera: Sequoia) -> None:
    class Fix:
        time = datetime.now(UTC)
        lat, lon, alt, sats = 46.7785, 6.6412, 437.2, 14
        speed_mps, course_deg = 1.5, 90.0
        sigma_lat_m = sigma_lon_m = 0.02
        sigma_alt_m = 0.03

    if camera.device_info().supports(ptp.OperationCode.SetGeotag):
        camera.set_geotag(Fix())
    else:
        with pytest.raises(Unsupported, match="0x9400"):
            camera.set_geotag(Fix())
