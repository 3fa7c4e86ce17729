"""PTP over USB (device/usb.py) against the virtual Sequoia's pyusb backend: real containers and endpoints."""

from __future__ import annotations

import hashlib
import threading
from collections.abc import Iterator

import pytest
import usb.core
import usb.util

from device import ptp
from device.errors import (
    DeviceDisconnected,
    DeviceNotFound,
    DeviceStalled,
    DeviceTimeout,
    OperationFailed,
    ProtocolError,
)
from device.usb import PtpUsb, find_devices, ptp_endpoints
from sim.sequoia import UsbLayout, VirtualSequoia
from tests.hil_mocks import sequoia as hil

OP = ptp.OperationCode


@pytest.fixture
def vs() -> VirtualSequoia:
    return VirtualSequoia(image_source=hil.sized_source(3000, 1012))


@pytest.fixture
def link(vs: VirtualSequoia) -> Iterator[PtpUsb]:
    t = PtpUsb.open(0x19CF, 0x5039, backend=vs.backend, timeout_s=1.0, read_size=1024)
    t.open_session(1)
    yield t
    t.close()


def _capture(t: PtpUsb) -> list[int]:
    resp = t.transaction(OP.InitiateCapture, (0, 0))
    handles: list[int] = []
    while True:
        ev = t.next_event(2.0)
        assert ev is not None, "CaptureComplete never came"
        assert ev.transaction_id == resp.transaction_id
        if ev.code == ptp.EventCode.CaptureComplete:
            return handles
        info = ptp.ObjectInfo.decode(t.transaction(OP.GetObjectInfo, ev.params).data or b"")
        if not info.is_folder:
            handles.append(ev.params[0])


def test_found_by_ids_class_and_serial(vs: VirtualSequoia) -> None:
    assert len(find_devices(0x19CF, 0x5039, backend=vs.backend)) == 1
    assert len(find_devices(backend=vs.backend)) == 1  # any still-image device
    assert len(find_devices(serial=vs.serial, backend=vs.backend)) == 1
    assert find_devices(0x19CF, 0x5040, backend=vs.backend) == []
    with pytest.raises(DeviceNotFound, match="serial NOPE"):
        PtpUsb.open(0x19CF, 0x5039, "NOPE", backend=vs.backend)


def test_descriptors_are_real_usb_descriptors(vs: VirtualSequoia) -> None:
    dev = usb.core.find(idVendor=0x19CF, idProduct=0x5039, backend=vs.backend)
    assert dev is not None
    assert (dev.manufacturer, dev.product, dev.serial_number) == ("Parrot", "Sequoia", vs.serial)
    intf = dev.get_active_configuration()[(0, 0)]
    assert (intf.bInterfaceClass, intf.bInterfaceSubClass, intf.bInterfaceProtocol) == (6, 1, 1)
    eps = ptp_endpoints(dev)
    assert (eps.bulk_in, eps.bulk_out, eps.interrupt_in, eps.in_packet) == (0x81, 0x02, 0x83, 512)
    raw = bytes(dev.ctrl_transfer(0x80, 6, 0x0100, 0, 18))  # GET_DESCRIPTOR(device)
    assert raw[0] == 18 and int.from_bytes(raw[8:10], "little") == 0x19CF
    cfg = bytes(dev.ctrl_transfer(0x80, 6, 0x0200, 0, 255))
    assert len(cfg) == int.from_bytes(cfg[2:4], "little") == 39 and cfg[9 + 5] == 6


def test_endpoints_come_from_descriptors_not_assumptions() -> None:
    vs = VirtualSequoia(layout=UsbLayout(bulk_in=0x82, bulk_out=0x01, interrupt_in=0x85, bulk_packet=64))
    with PtpUsb.open(0x19CF, 0x5039, backend=vs.backend, read_size=1000) as t:
        assert (t.endpoints.bulk_in, t.endpoints.bulk_out, t.endpoints.interrupt_in) == (0x82, 0x01, 0x85)
        t.open_session(3)
        info = ptp.DeviceInfo.decode(t.transaction(OP.GetDeviceInfo).data or b"")
        assert info.model == "Sequoia"
        assert len(_capture(t)) == 5  # full-speed packets, many transfers per container


def test_transaction_ids(vs: VirtualSequoia, link: PtpUsb) -> None:
    for _ in range(3):
        link.transaction(OP.GetStorageIDs)
    ops = [(op, tid) for op, tid, _ in vs.commands]
    assert ops[0] == (OP.OpenSession, 0)
    assert [tid for _, tid in ops[1:]] == [1, 2, 3]


def test_device_info_works_outside_a_session(vs: VirtualSequoia) -> None:
    with PtpUsb.open(backend=vs.backend) as t:
        resp = t.transaction(OP.GetDeviceInfo)
        assert (
            resp.transaction_id == 0 and ptp.DeviceInfo.decode(resp.data or b"").vendor_extension_id == 0x1B
        )
        with pytest.raises(OperationFailed) as info:
            t.transaction(OP.GetStorageIDs)
        assert info.value.code == ptp.ResponseCode.SessionNotOpen


def test_open_session_twice_recovers(vs: VirtualSequoia, link: PtpUsb) -> None:
    link.session_id = None  # a host that lost track (e.g. restarted) while the camera kept its session
    link.open_session(1)
    assert link.transaction(OP.GetStorageIDs).ok


def test_data_phase_across_transfers_and_zero_length_packets(vs: VirtualSequoia) -> None:
    # A 1012-byte object makes a 1024-byte data container: two whole packets, then a zero-length packet.
    # With a 1024-byte read buffer the transfer ends on a full buffer and the ZLP arrives on its own.
    with PtpUsb.open(backend=vs.backend, read_size=1024) as t:
        t.open_session(1)
        handles = _capture(t)
        sizes = {
            h: ptp.ObjectInfo.decode(t.transaction(OP.GetObjectInfo, (h,)).data or b"").compressed_size
            for h in handles
        }
        band = next(h for h, s in sizes.items() if s == 1012)
        rgb = next(h for h, s in sizes.items() if s == 3000)
        for h in (band, rgb, band):
            data = t.transaction(OP.GetObject, (h,)).data or b""
            assert len(data) == sizes[h]
        assert t.transaction(OP.GetStorageIDs).ok  # the stream is still in step


def test_sink_gets_views_without_copies(vs: VirtualSequoia, link: PtpUsb) -> None:
    handles = _capture(link)
    pieces: list[int] = []
    digest = hashlib.sha256()

    def sink(view: memoryview) -> None:
        assert isinstance(view, memoryview)
        pieces.append(len(view))
        digest.update(view)

    resp = link.transaction(OP.GetPartialObject, (handles[0], 0, 3000), sink=sink)
    assert resp.data is None and resp.params == (3000,) and sum(pieces) == 3000 and len(pieces) > 1
    assert digest.hexdigest() == hashlib.sha256(vs.objects[handles[0]].data).hexdigest()


def test_host_to_device_data_phase(vs: VirtualSequoia, link: PtpUsb) -> None:
    link.transaction(
        OP.SetDevicePropValue, (ptp.PropertyCode.PhotoSensorEnableMask,), data=ptp.pack_value(6, 3)
    )
    value = link.transaction(OP.GetDevicePropValue, (ptp.PropertyCode.PhotoSensorEnableMask,)).data
    assert value == (3).to_bytes(4, "little")


def test_timeout_when_the_device_hangs(vs: VirtualSequoia, link: PtpUsb) -> None:
    vs.hang_next()
    with pytest.raises(DeviceTimeout):
        link.transaction(OP.GetStorageIDs, timeout_s=0.2)
    assert link.transaction(OP.GetStorageIDs).ok


def test_stale_response_is_skipped(vs: VirtualSequoia, link: PtpUsb) -> None:
    link.transaction(OP.GetStorageIDs)
    hil.stale_response(vs, transaction_id=1)
    assert link.transaction(OP.GetStorageIDs).ok


@pytest.mark.parametrize("kind", ["header", "length", "tid", "truncate"])
def test_corrupt_containers_raise_and_the_link_recovers(vs: VirtualSequoia, link: PtpUsb, kind: str) -> None:
    hil.corrupt_next_container(vs, kind)
    with pytest.raises(ProtocolError) as info:
        link.transaction(OP.GetDeviceInfo)
    assert info.value.offset is not None
    if kind == "truncate":
        assert "truncated" in str(info.value)
    assert ptp.DeviceInfo.decode(link.transaction(OP.GetDeviceInfo).data or b"").model == "Sequoia"


def test_garbage_on_bulk_in(vs: VirtualSequoia, link: PtpUsb) -> None:
    hil.garbage(vs)
    with pytest.raises(ProtocolError):
        link.transaction(OP.GetStorageIDs)
    assert link.transaction(OP.GetStorageIDs).ok


@pytest.mark.parametrize("which", ["in", "out"])
def test_stall_is_cleared_and_reported(vs: VirtualSequoia, link: PtpUsb, which: str) -> None:
    (hil.stall_bulk_in if which == "in" else hil.stall_bulk_out)(vs)
    with pytest.raises(DeviceStalled):
        link.transaction(OP.GetStorageIDs)
    assert link.device_status() == (ptp.ResponseCode.OK, [])
    assert link.transaction(OP.GetStorageIDs).ok


def test_stalled_event_endpoint_keeps_delivering(vs: VirtualSequoia, link: PtpUsb) -> None:
    hil.stall_events(vs)
    assert len(_capture(link)) == 5


def test_device_reset_reopens_the_session(vs: VirtualSequoia, link: PtpUsb) -> None:
    link.reset()
    assert link.session_id == 1 and vs._session == 1
    assert link.transaction(OP.GetStorageIDs).ok


def test_unplug_then_reopen(vs: VirtualSequoia, link: PtpUsb) -> None:
    vs.unplug()
    with pytest.raises(DeviceDisconnected):
        link.transaction(OP.GetStorageIDs)
    assert not link.connected
    with pytest.raises(DeviceDisconnected):
        link.next_event(1.0)
    with pytest.raises(DeviceDisconnected, match="did not come back"):
        link.reopen(timeout_s=0.3, poll_s=0.05)
    hil.replug_later(vs, 0.2)
    link.reopen(timeout_s=5.0, poll_s=0.05)
    assert link.connected and vs._session == 1
    assert len(_capture(link)) == 5


def test_unplug_while_waiting_for_an_answer(vs: VirtualSequoia, link: PtpUsb) -> None:
    vs.hang_next()
    threading.Timer(0.1, vs.unplug).start()
    with pytest.raises(DeviceDisconnected):
        link.transaction(OP.GetStorageIDs, timeout_s=5.0)


def test_close_is_safe_twice_and_final(vs: VirtualSequoia) -> None:
    t = PtpUsb.open(backend=vs.backend)
    t.open_session(1)
    t.close()
    t.close()
    assert vs._session is None  # CloseSession was sent
    with pytest.raises(DeviceDisconnected):
        t.transaction(OP.GetDeviceInfo)


def test_bad_arguments(vs: VirtualSequoia, link: PtpUsb) -> None:
    with pytest.raises(ValueError):
        link.transaction(OP.GetObjectHandles, (1, 2, 3, 4, 5, 6))
    with pytest.raises(ValueError):
        PtpUsb(usb.core.find(backend=vs.backend), timeout_s=0)
