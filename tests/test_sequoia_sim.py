"""What the virtual Sequoia promises beyond the contract: the real DeviceInfo, naming, folders, events,
vendor payloads, properties, timings, image sources and URLs."""

from __future__ import annotations

import io
import re
import sys
import time
from datetime import UTC, datetime
from pathlib import Path

import pytest

from device import ptp
from device.errors import OperationFailed, Unsupported
from device.sequoia import Sequoia, geotag_from_fix
from sim import sequoia as simseq
from sim.sequoia import VirtualSequoia
from tests.hil_mocks import sequoia as hil

OP = ptp.OperationCode


def _fixture_lists(text: str) -> dict[str, list[int]]:
    """The code lists of libgphoto2's DeviceInfo dump, by section."""
    sections: dict[str, list[int]] = {"ops": [], "events": [], "props": []}
    current = None
    for line in text.splitlines():
        if line.startswith("Supported operations"):
            current = "ops"
        elif line.startswith("Events Supported"):
            current = "events"
        elif line.startswith("Device Properties Supported"):
            current = "props"
        elif current and (m := re.match(r"\s+0x([0-9a-fA-F]{4})", line)):
            sections[current].append(int(m.group(1), 16))
    return sections


def test_device_info_matches_the_real_camera(fixtures: Path) -> None:
    text = (fixtures / "libgphoto2" / "parrot-sequoia.txt").read_text()
    lists = _fixture_lists(text)
    info = simseq.device_info()
    assert list(info.operations_supported) == lists["ops"]
    assert list(info.events_supported) == lists["events"]
    assert list(info.device_properties_supported) == lists["props"]
    assert f"Vendor extension ID: 0x{info.vendor_extension_id:08x}" in text
    assert f"Vendor extension version: {info.vendor_extension_version}" in text
    assert f"Vendor extension description: {info.vendor_extension_desc}" in text
    assert f"PTP Standard Version: {info.standard_version}" in text
    assert f"Functional Mode: 0x{info.functional_mode:04x}" in text
    assert f"Manufacturer: {info.manufacturer}" in text
    assert f"Model: {info.model}" in text and f"device version: {info.device_version}" in text
    serial = re.search(r"serial number: '(.*)'", text)
    assert serial is not None and len(serial.group(1)) == len(info.serial_number)


def test_shipped_device_info_data() -> None:
    info = simseq.device_info()
    assert not info.supports(OP.SetGeotag) and simseq.device_info(geotag=True).supports(OP.SetGeotag)
    assert {0x100E, 0x101B, *range(0x9201, 0x920B)} <= set(info.operations_supported)
    assert {0x4002, 0x400A, 0x400D} <= set(info.events_supported)
    assert set(info.device_properties_supported) == set(simseq.PROPERTY_DESCRIPTIONS)
    assert ptp.DeviceInfo.decode(info.encode()) == info


def test_every_property_has_a_description() -> None:
    with hil.virtual_camera() as (_vs, cam):
        for code in simseq.PROPERTIES:
            desc = cam.property_desc(code)
            assert desc.code == code and simseq.PROPERTY_DESCRIPTIONS[code]
            assert desc.allows(desc.current)
            cam.get_property(code)
        assert cam.property_desc(0xD201).range == (1, 31, 1)


def test_property_writes_are_checked() -> None:
    with hil.virtual_camera() as (_vs, cam):
        with pytest.raises(OperationFailed) as info:
            cam.set_property(ptp.PropertyCode.OverlapRate, 100)
        assert info.value.code == ptp.ResponseCode.InvalidDevicePropValue
        with pytest.raises(ValueError, match="read-only"):
            cam.set_property(ptp.PropertyCode.FNumber, 280)
        resp = cam.transport.transaction(
            OP.SetDevicePropValue, (ptp.PropertyCode.FNumber,), data=ptp.pack_value(4, 280), check=False
        )
        assert resp.code == ptp.ResponseCode.AccessDenied
        with pytest.raises(Unsupported):
            cam.property_desc(0xD2FF)
        cam.set_property(ptp.PropertyCode.OverlapRate, 70)
        assert cam.get_property(ptp.PropertyCode.OverlapRate) == 70
        cam.transport.transaction(OP.ResetDevicePropValue, (ptp.PropertyCode.OverlapRate,))
        assert cam.get_property(ptp.PropertyCode.OverlapRate) == 80


def test_names_folders_and_events() -> None:
    start = datetime(2026, 5, 4, 10, 11, 12, tzinfo=UTC)
    with hil.virtual_camera(start_time=start, folder_size=2, image_source=hil.sized_source(900, 500)) as (
        vs,
        cam,
    ):
        shots = [cam.capture(timeout=2) for _ in range(3)]
        names = [[o.filename for o in s.objects] for s in shots]
        assert names[0][0].startswith("IMG_260504_1011") and names[0][0].endswith("_0000_RGB.JPG")
        assert [n[0][-12:] for n in names] == ["0000_RGB.JPG", "0001_RGB.JPG", "0000_RGB.JPG"]
        assert [n.rsplit("_", 1)[1] for n in names[0]] == [
            "RGB.JPG",
            "GRE.TIF",
            "RED.TIF",
            "REG.TIF",
            "NIR.TIF",
        ]
        paths = [p for p, _ in vs.files()]
        assert paths[0].startswith("DCIM/0000SET/000/") and paths[-1].startswith("DCIM/0000SET/001/")
        sd = simseq.SD_STORAGE
        assert all(o.storage_id == sd for s in shots for o in s.objects)
        folders = [h for h in cam.object_handles(sd, ptp.ObjectFormat.Association)]
        assert [cam.object_info(h).filename for h in folders] == ["DCIM", "0000SET", "000", "001"]
        # the raw events of one capture: folder ObjectAdded (new sub-folder), five files, then complete
        vs.folder_size = 1
        resp = cam.transport.transaction(OP.InitiateCapture, (0, 0))
        events = [cam.next_event(1.0) for _ in range(7)]
        assert all(e is not None and e.transaction_id == resp.transaction_id for e in events)
        codes = [e.code for e in events if e]
        assert codes == [ptp.EventCode.ObjectAdded] * 6 + [ptp.EventCode.CaptureComplete]
        assert cam.object_info(events[0].params[0]).is_folder  # type: ignore[union-attr]


def test_replug_opens_a_new_set_and_keeps_the_files() -> None:
    with hil.virtual_camera() as (vs, cam):
        first = cam.capture(timeout=2)
        vs.unplug()
        vs.replug()
        cam.reconnect(timeout_s=2)
        second = cam.capture(timeout=2)
        assert cam.object_info(first.handles[0]).filename == first.objects[0].filename
        assert [p.split("/")[1] for p, _ in vs.files()][::5] == ["0000SET", "0001SET"]
        assert second.objects[0].filename.split("_")[3] == "0000"


def test_sensor_mask_selects_the_files() -> None:
    with hil.virtual_camera() as (_vs, cam):
        cam.set_sensors(0b10001)  # RGB and NIR
        shot = cam.capture(timeout=2)
        assert [o.filename[-7:] for o in shot.objects] == ["RGB.JPG", "NIR.TIF"]


def test_vendor_payloads_are_signed_and_documented() -> None:
    with hil.virtual_camera() as (vs, cam):
        vs.set_position(-33.8688, -151.2093, -12.5)
        vs.attitude = (-170.25, -4.5, 2.125)
        vs.temperatures_mc = [45_000, -274_000]
        assert cam.gps() == pytest.approx((-33.8688, -151.2093, -12.5), abs=1e-6)
        assert cam.angles() == pytest.approx((-170.25, -4.5, 2.125))
        assert cam.temperatures() == [45.0, None]
        assert len(cam.sunshine()) == 8
        assert cam.accelerometer()[2] == pytest.approx(9.80665)
        assert cam.gyroscope() == pytest.approx((120e-6, -340e-6, 55e-6))
        assert cam.magnetometer() == pytest.approx((21.0, -1.5, 42.0))
        assert len(cam.imu()) == 12
        assert cam.status() & ptp.ParrotStatus.CameraRunning
        raw = cam.transport.transaction(OP.GetAngleValues, (0,)).data or b""
        assert ptp.unpack_array(raw, "i")[0] == -170_250_000
        assert (
            cam.transport.transaction(OP.GetAngleValues, (7,), check=False).code
            == ptp.ResponseCode.InvalidParameter
        )


def test_sunshine_source_plugs_in() -> None:
    seen: list[datetime] = []

    def sunshine(when: datetime) -> list[int]:
        seen.append(when)
        return [1, 2, 3, 4, 5, 6, 7, 8]

    with hil.virtual_camera(sunshine_source=sunshine) as (_vs, cam):
        assert cam.sunshine() == [1, 2, 3, 4, 5, 6, 7, 8] and seen and seen[0].tzinfo is not None


def test_default_images_are_real_jpeg_and_16_bit_tiff(tmp_path: Path) -> None:
    import cv2
    import numpy as np
    import tifffile

    with hil.virtual_camera() as (_vs, cam):
        shot = cam.capture(timeout=5)
        files = {
            o.filename[-7:-4]: cam.download(h, tmp_path / o.filename).path
            for h, o in zip(shot.handles, shot.objects, strict=True)
        }
    rgb = cv2.imdecode(np.frombuffer(files["RGB"].read_bytes(), np.uint8), cv2.IMREAD_COLOR)
    assert rgb is not None and rgb.shape[2] == 3
    for band in ("GRE", "RED", "REG", "NIR"):
        img = tifffile.imread(io.BytesIO(files[band].read_bytes()))
        assert img.dtype == np.uint16 and img.ndim == 2


def test_image_source_gets_index_and_camera_time() -> None:
    calls: list[tuple[int, datetime]] = []
    base = hil.sized_source(700, 300)

    def source(seq: int, when: datetime) -> dict[str, bytes]:
        calls.append((seq, when))
        return base(seq, when)

    start = datetime(2026, 6, 1, 8, 0, 0, tzinfo=UTC)
    with hil.virtual_camera(image_source=source, start_time=start) as (vs, cam):
        shots = [cam.capture(timeout=2) for _ in range(3)]
        assert [c[0] for c in calls] == [0, 1, 2]
        assert all(abs((w - start).total_seconds()) < 60 for _, w in calls)
        blob = cam.transport.transaction(OP.GetObject, (shots[2].handles[1],)).data
        assert blob == base(2, start)["GRE"] == vs.file_bytes(shots[2].objects[1].filename)


def test_capture_latency_and_busy_while_exposing() -> None:
    with hil.virtual_camera(capture_latency_s=0.2) as (vs, cam):
        first = cam.transport.transaction(OP.InitiateCapture, (0, 0))
        second = cam.transport.transaction(OP.InitiateCapture, (0, 0), check=False)
        assert first.ok and second.code == ptp.ResponseCode.DeviceBusy
        assert cam.status() & ptp.ParrotStatus.SnapshotRequested
        shot = cam.capture(timeout=5)  # retried while busy, then the events of its own transaction
        assert len(shot.handles) == 5 and shot.completed_mono - shot.started_mono >= 0.2


def test_usb_throughput_is_emulated() -> None:
    with hil.virtual_camera(usb_mb_per_s=10.0, image_source=hil.sized_source(500_000, 1000)) as (_vs, cam):
        shot = cam.capture(timeout=2)
        t0 = time.monotonic()
        cam.transport.transaction(OP.GetObject, (shot.handles[0],))
        assert time.monotonic() - t0 >= 0.045  # 500 kB at 10 MB/s: 50 ms of wire time at least


def test_geotag_on_newer_firmware() -> None:
    class Fix:
        time = datetime(2026, 5, 4, 10, 11, 12, 500000, tzinfo=UTC)
        lat, lon, alt, sats = 46.7785123, -6.6412, 437.25, 17
        speed_mps, course_deg = 2.0, 90.0
        sigma_lat_m, sigma_lon_m, sigma_alt_m = 0.03, 0.04, 0.06

    with hil.virtual_camera(geotag=True) as (vs, cam):
        cam.set_geotag(Fix())
    (g,) = vs.geotags
    assert g == geotag_from_fix(Fix())
    assert (g.latitude_e7, g.longitude_e7, g.altitude_mm, g.satellites) == (
        467_785_123,
        -66_412_000,
        437_250,
        17,
    )
    assert g.timestamp == int(Fix.time.timestamp() * 1e6) and g.accuracy_xy_mm == 50 and g.accuracy_z_mm == 60
    assert (g.north_speed_mm_s, g.east_speed_mm_s) == (0, 2000)
    Fix.lat = None  # type: ignore[assignment]
    with pytest.raises(ValueError):
        geotag_from_fix(Fix())


def test_delete_and_format_free_space() -> None:
    with hil.virtual_camera(image_source=hil.sized_source(1000, 1000)) as (vs, cam):
        shot = cam.capture(timeout=2)
        sd = next(s for s in cam.storages() if s.storage_id == simseq.SD_STORAGE)
        assert sd.max_capacity - sd.free_space_bytes == 5000
        cam.transport.transaction(OP.DeleteObject, (shot.handles[0], 0))
        assert shot.handles[0] not in cam.object_handles()
        cam.transport.transaction(OP.FormatStore, (simseq.SD_STORAGE,))
        sd = next(s for s in cam.storages() if s.storage_id == simseq.SD_STORAGE)
        assert sd.free_space_bytes == sd.max_capacity and cam.object_handles(simseq.SD_STORAGE) == []
        assert (
            cam.transport.transaction(OP.GetThumb, (999,), check=False).code
            == ptp.ResponseCode.InvalidObjectHandle
        )


def test_power_down_disconnects_after_its_answer() -> None:
    with hil.virtual_camera() as (vs, cam):
        assert cam.transport.transaction(OP.PowerDown).ok
        assert not vs.plugged


def test_urls() -> None:
    with Sequoia.open("sim://sequoia?latency=0&mbps=0&serial=PITEST000000000042&chunk=4096&timeout=3") as cam:
        assert cam.device_info().serial_number == "PITEST000000000042" and cam.chunk_size == 4096
    keep = VirtualSequoia(name="urltest", image_source=hil.sized_source(100, 100))
    with Sequoia.open("sim://sequoia?id=urltest") as cam:
        cam.capture(timeout=2)
    with Sequoia.open("sim://sequoia?id=urltest") as cam:
        assert len(cam.object_handles()) == 8  # 3 folders + 5 files from the first open
    assert simseq.lookup("urltest") is keep
    with pytest.raises(ValueError, match="unknown parameters"):
        Sequoia.open("sim://sequoia?latencyy=1")
    with pytest.raises(ValueError):
        Sequoia.open("sim://sequoia?latency=abc")
    with pytest.raises(ValueError, match="scheme"):
        Sequoia.open("ftp://camera")
    with pytest.raises(ValueError, match="unknown image source 'nocolon'"):
        Sequoia.open("sim://sequoia?source=nocolon")
    with Sequoia.open("sim://sequoia?source=small") as cam:
        assert [o.compressed_size for o in cam.capture(timeout=2).objects] == [48_000] + [24_000] * 4


def test_a_url_naming_code_is_refused() -> None:
    """A URL (from a configuration file) names image sources by their registered name, never code to import."""
    assert "this" not in sys.modules  # the standard library's Zen module, imported by nothing
    for src in ("tests.hil_mocks.sequoia:missing_band_source", "this:s", "sim.sequoia.sources"):
        with pytest.raises(ValueError, match="names code to import") as err:
            Sequoia.open(f"sim://sequoia?source={src}")
        assert "generated, small" in str(err.value)
    assert "this" not in sys.modules


def test_usb_urls() -> None:
    from device.errors import DeviceNotFound
    from device.sequoia import _usb_ids

    assert _usb_ids("usb://19cf:5039/PI040416AA7A000123") == (0x19CF, 0x5039, "PI040416AA7A000123")
    assert _usb_ids("usb://") == (0x19CF, 0x5039, None)
    with pytest.raises(ValueError, match="VID:PID"):
        Sequoia.open("usb://zz")
    with pytest.raises(ValueError, match="unknown parameters"):
        Sequoia.open("usb://19cf:5039?latency=1")
    with pytest.raises(DeviceNotFound):  # no Sequoia on this machine (or no libusb): our error, not pyusb's
        Sequoia.open("usb://19cf:5039/NO-SUCH-SERIAL")


def test_a_found_pyusb_device_is_enough() -> None:
    import usb.core

    vs = VirtualSequoia()
    dev = usb.core.find(idVendor=0x19CF, idProduct=0x5039, backend=vs.backend)
    with Sequoia(dev) as cam:
        assert cam.device_info().model == "Sequoia"


def test_files_on_the_card_outlive_the_camera(tmp_path: Path) -> None:
    """With ``card_dir`` a new camera process (after a power cut) finds the files the last one took."""
    card = tmp_path / "card"
    with hil.virtual_camera(card_dir=card, image_source=hil.sized_source(700, 300)) as (vs, cam):
        first = cam.capture(timeout=2)
        before = vs.files()
        bodies = {o.filename: vs.file_bytes(o.filename) for o in first.objects}
    (card / "sd" / "DCIM" / "0000SET" / "000" / "IMG_torn_RGB.JPG.tmp").write_bytes(b"half")
    with hil.virtual_camera(card_dir=card, image_source=hil.sized_source(700, 300)) as (vs, cam):
        assert sorted(vs.files()) == sorted(before)  # the torn write is not a file
        for name, body in bodies.items():
            info = cam.find_object(name)
            assert info is not None and cam.object_info(info.handle).filename == name
            assert vs.file_bytes(name) == body
        sd = next(s for s in cam.storages() if s.storage_id == simseq.SD_STORAGE)
        assert sd.max_capacity - sd.free_space_bytes == 700 + 4 * 300
        second = cam.capture(timeout=2)  # a boot opens a new set
        assert [p.split("/")[1] for p, _ in vs.files()][::5] == ["0000SET", "0001SET"]
        on_card = card / "sd" / next(p for p, _ in vs.files() if p.startswith("DCIM/0001SET/"))
        assert on_card.name == second.objects[0].filename and on_card.stat().st_size == 700
        cam.transport.transaction(OP.DeleteObject, (second.handles[0], 0))
        assert not on_card.exists()
        cam.transport.transaction(OP.FormatStore, (simseq.SD_STORAGE,))
    assert not any((card / "sd").iterdir())  # formatting empties the card
    with Sequoia.open(f"sim://sequoia?card={card}&sd=1") as cam:
        assert cam.object_handles(simseq.SD_STORAGE) == []
