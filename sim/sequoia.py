"""A virtual Parrot Sequoia: a pyusb backend with real descriptors and a stateful PTP responder.

``usb.core.find(idVendor=0x19cf, idProduct=0x5039, backend=VirtualSequoia().backend)`` finds a device with
one still-image interface (bulk-IN, bulk-OUT, interrupt-IN) that speaks ISO 15740 bytes through the codec in
``device.ptp``, the only module of ours imported here. Behind it: a session, transaction ids, storages with
folders and files named as the real camera names them, five files per InitiateCapture with ObjectAdded
events carrying the capture's transaction id then CaptureComplete, the Parrot vendor operations with their
documented payloads, and device properties with descriptions. Its DeviceInfo is the one a real Sequoia
(firmware 1.2.0) reports (libgphoto2's ``parrot-sequoia.txt``).

Its files live in memory, or with ``card_dir`` also on disk (``internal/`` and ``sd/`` under it, loaded at
start), so they outlive the process as a real camera's memory and SD card outlive a power cut.
Timings default to instant; ``capture_latency_s`` and ``usb_mb_per_s`` make them realistic. Faults for the
hardware-in-the-loop tests: ``unplug``/``replug``, ``stall``, ``busy``, ``store_full``, ``corrupt_next``,
``drop_next_event``, ``hang_next``, ``inject``. The driver reaches it by URL, ``sim://sequoia?...`` (see ``backend_from_url``).
"""

from __future__ import annotations

import contextlib
import errno
import importlib
import io
import logging
import os
import struct
import threading
import time
import weakref
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Any
from urllib.parse import parse_qsl, urlsplit

import usb.backend
from usb.core import USBError, USBTimeoutError

import device.ptp as ptp

logger = logging.getLogger(__name__)

VENDOR_ID = 0x19CF
PRODUCT_ID = 0x5039

# -- what a real Sequoia (firmware 1.2.0) reports in its DeviceInfo, in its order --------------------------

OPERATIONS: tuple[int, ...] = (
    0x1001, 0x1002, 0x1003, 0x1004, 0x1005, 0x1006, 0x1007, 0x1008, 0x1009, 0x100A, 0x100B, 0x100E,
    0x100F, 0x1013, 0x1014, 0x1015, 0x1016, 0x1017, 0x1018, 0x101B, 0x101C,
    0x9201, 0x9202, 0x9203, 0x9204, 0x9205, 0x9206, 0x9207, 0x9208, 0x9209, 0x920A,
    0x9210, 0x9211, 0x9212, 0x9213, 0x9214, 0x9215, 0x9216,
)  # fmt: skip
EVENTS: tuple[int, ...] = (0x4002, 0x4003, 0x4004, 0x4005, 0x4007, 0x400A, 0x400D, 0xC201, 0xC202)
PROPERTIES: tuple[int, ...] = (
    0x5002, 0x5003, 0x5004, 0x5005, 0x5007, 0x5008, 0x5009, 0x500A, 0x500C, 0x5011, 0x5013, 0x501A,
    0x501C, 0x501B, 0xD212, 0xD201, 0xD202, 0xD203, 0xD204, 0xD205, 0xD206, 0xD207, 0xD208, 0xD20A,
    0xD215, 0xD214, 0xD216, 0xD217, 0xD218, 0xD219,
)  # fmt: skip
MANUFACTURER = "Parrot S.A."
MODEL = "Sequoia"
FIRMWARE = "1.2.0"
VENDOR_EXTENSION_ID = 0x1B
VENDOR_EXTENSION_VERSION = 100
VENDOR_EXTENSION_DESC = "parrot.com: 1.0;"
STANDARD_VERSION = 100
FUNCTIONAL_MODE = 0
# Not in the libgphoto2 dump: what the camera writes.
CAPTURE_FORMATS = (ptp.ObjectFormat.EXIF_JPEG, ptp.ObjectFormat.TIFF)
IMAGE_FORMATS = (ptp.ObjectFormat.Association, ptp.ObjectFormat.EXIF_JPEG, ptp.ObjectFormat.TIFF)
DEFAULT_SERIAL = "PISIMULATED0000001"  # the real pattern is PIXXXXXXXXXX00nnnn

BANDS = ("RGB", "GRE", "RED", "REG", "NIR")
INTERNAL_STORAGE = 0x00010001
SD_STORAGE = 0x00020001
_CARD_FOLDERS = {INTERNAL_STORAGE: "internal", SD_STORAGE: "sd"}  # under ``card_dir``
# Operations whose command is followed by a host-to-device data phase.
HOST_DATA_OPS = {
    ptp.OperationCode.SetDevicePropValue,
    ptp.OperationCode.SetGeotag,
    ptp.OperationCode.SendFirmwareUpdate,
}

ImageSource = Callable[[int, datetime], dict[str, bytes]]
# Told (capture index as given to the image source, {band: file name}) once a capture's files are stored.
FilesListener = Callable[[int, dict[str, str]], None]
R = ptp.ResponseCode

# -- device properties: (code, datatype, writable, default, form, range-or-enum, description) ---------------

_U8, _U16, _U32, _STR = ptp.DataType.UINT8, ptp.DataType.UINT16, ptp.DataType.UINT32, ptp.DataType.STR
_NONE, _RANGE, _ENUM = ptp.FormFlag.NONE, ptp.FormFlag.RANGE, ptp.FormFlag.ENUM
PROPERTY_TABLE: tuple[tuple[int, int, bool, Any, int, Any, str], ...] = (
    (0x5002, _U16, False, 0, _ENUM, (0,), "FunctionalMode: 0 standard"),
    (0x5003, _STR, False, "4608x3456", _ENUM, ("4608x3456",), "ImageSize of the RGB camera"),
    (0x5004, _U8, False, 95, _NONE, None, "CompressionSetting: JPEG quality of the RGB image"),
    (0x5005, _U16, False, 2, _ENUM, (2,), "WhiteBalance: 2 automatic"),
    (0x5007, _U16, False, 220, _NONE, None, "FNumber x100: f/2.2"),
    (0x5008, _U32, False, 488, _NONE, None, "FocalLength in 0.01 mm: 4.88 mm RGB lens"),
    (0x5009, _U16, False, 0xFFFF, _NONE, None, "FocusDistance: fixed focus at infinity"),
    (0x500A, _U16, False, 1, _ENUM, (1,), "FocusMode: 1 manual (fixed)"),
    (0x500C, _U16, False, 2, _ENUM, (2,), "FlashMode: 2 off"),
    (0x5011, _STR, True, "", _NONE, None, "DateTime YYYYMMDDThhmmss (UTC): names the files"),
    (0x5013, _U16, True, 1, _ENUM, (1, 3, 0x8002, 0x8003),
     "StillCaptureMode: 1 single, 3 timelapse, 0x8002 every GPSInterval, 0x8003 OverlapRate"),
    (0x501A, _U32, True, 0, _NONE, None, "TimelapseNumber: 0 unlimited"),
    (0x501C, _U16, False, 1, _ENUM, (1,), "FocusMeteringMode"),
    (0x501B, _U32, True, 1000, _RANGE, (500, 3_600_000, 100), "TimelapseInterval in ms"),
    (0xD212, _U32, True, 500, _RANGE, (100, 100_000, 1), "GPSInterval in cm (StillCaptureMode 0x8002)"),
    (0xD201, _U32, True, 31, _RANGE, (1, 31, 1),
     "PhotoSensorEnableMask: bit0 RGB, bit1 green, bit2 red, bit3 red-edge, bit4 NIR"),
    (0xD202, _U32, True, 0, _ENUM, (0, 1), "PhotoSensorsKeepOn: 1 keeps the sensors powered"),
    (0xD203, _STR, False, "1280x960", _ENUM, ("1280x960",), "MultispectralImageSize"),
    (0xD204, _U32, False, 8, _ENUM, (8,), "MainBitDepth of the RGB image"),
    (0xD205, _U32, False, 16, _ENUM, (10, 16), "MultispectralBitDepth of the band TIFFs"),
    (0xD206, _U32, True, 0, _ENUM, (0, 1), "HeatingEnable"),
    (0xD207, _U32, True, 0, _ENUM, (0, 1), "WifiStatus: 1 access point on"),
    (0xD208, _STR, True, "Sequoia_0001", _NONE, None, "WifiSSID"),
    (0xD20A, _STR, True, "", _NONE, None, "WifiPassphrase"),
    (0xD215, _U32, True, 2, _ENUM, (1, 2), "MultisensorsExposureProgramMode: 1 manual, 2 auto"),
    (0xD214, _U32, True, 1000, _RANGE, (50, 100_000, 1), "MultisensorsExposureTime in us (manual mode)"),
    (0xD216, _U32, True, 100, _RANGE, (100, 3200, 1), "MultisensorsExposureIndex (ISO, manual mode)"),
    (0xD217, _U32, False, 2, _RANGE, (0, 3, 1), "MultisensorsIrradianceGain index of the sunshine sensor"),
    (0xD218, _U32, False, 100, _RANGE, (1, 1000, 1), "MultisensorsIrradianceIntegrationTime in ms"),
    (0xD219, _U32, True, 80, _RANGE, (1, 99, 1), "OverlapRate in percent (StillCaptureMode 0x8003)"),
)  # fmt: skip
PROPERTY_DESCRIPTIONS: dict[int, str] = {row[0]: row[6] for row in PROPERTY_TABLE}


def device_info(serial: str = DEFAULT_SERIAL, *, geotag: bool = False) -> ptp.DeviceInfo:
    """The DeviceInfo of the virtual camera (with SetGeotag 0x9400 only for ``geotag=True``)."""
    ops = OPERATIONS + ((ptp.OperationCode.SetGeotag,) if geotag else ())
    return ptp.DeviceInfo(
        standard_version=STANDARD_VERSION,
        vendor_extension_id=VENDOR_EXTENSION_ID,
        vendor_extension_version=VENDOR_EXTENSION_VERSION,
        vendor_extension_desc=VENDOR_EXTENSION_DESC,
        functional_mode=FUNCTIONAL_MODE,
        operations_supported=tuple(int(o) for o in ops),
        events_supported=EVENTS,
        device_properties_supported=PROPERTIES,
        capture_formats=tuple(int(f) for f in CAPTURE_FORMATS),
        image_formats=tuple(int(f) for f in IMAGE_FORMATS),
        manufacturer=MANUFACTURER,
        model=MODEL,
        device_version=FIRMWARE,
        serial_number=serial,
    )


# -- the default image source ---------------------------------------------------------------------------


def default_image_source(seq_index: int, when: datetime) -> dict[str, bytes]:
    """Small generated images: an RGB JPEG and four 16-bit band TIFFs, different for each capture."""
    import cv2
    import numpy as np
    import tifffile

    rng = np.random.default_rng(seq_index)
    yy, xx = np.mgrid[0:120, 0:160]
    rgb = np.stack(
        [(xx + 7 * seq_index) % 256, (yy * 2) % 256, rng.integers(0, 256, size=(120, 160))], axis=-1
    )
    ok, jpeg = cv2.imencode(".jpg", rgb.astype(np.uint8), [cv2.IMWRITE_JPEG_QUALITY, 90])
    if not ok:
        raise RuntimeError("cv2 could not encode the RGB JPEG")
    out = {"RGB": jpeg.tobytes()}
    for i, band in enumerate(BANDS[1:]):
        img = ((xx[:48, :64] * 300 + yy[:48, :64] * 200 + 1000 * i + seq_index) % 65536).astype(np.uint16)
        buf = io.BytesIO()
        tifffile.imwrite(buf, img)
        out[band] = buf.getvalue()
    return out


# -- USB descriptors ------------------------------------------------------------------------------------


class _Desc:
    """A descriptor as pyusb wants it: fields as attributes."""

    def __init__(self, **fields: Any) -> None:
        self.__dict__.update(fields)

    def __getattr__(self, name: str) -> Any:
        raise AttributeError(name)


@dataclass(frozen=True)
class UsbLayout:
    bulk_in: int = 0x81
    bulk_out: int = 0x02
    interrupt_in: int = 0x83
    bulk_packet: int = 512  # high speed
    interrupt_packet: int = 64
    interface: int = 0


def _device_descriptor(layout: UsbLayout, address: int) -> _Desc:
    return _Desc(
        bLength=18, bDescriptorType=1, bcdUSB=0x0200, bDeviceClass=0, bDeviceSubClass=0, bDeviceProtocol=0,
        bMaxPacketSize0=64, idVendor=VENDOR_ID, idProduct=PRODUCT_ID, bcdDevice=0x0120, iManufacturer=1,
        iProduct=2, iSerialNumber=3, bNumConfigurations=1, address=address, bus=1, port_number=1,
        port_numbers=(1,), speed=3,
    )  # fmt: skip


def _endpoint_descriptors(layout: UsbLayout) -> list[_Desc]:
    def ep(addr: int, attrs: int, size: int, interval: int) -> _Desc:
        return _Desc(
            bLength=7, bDescriptorType=5, bEndpointAddress=addr, bmAttributes=attrs, wMaxPacketSize=size,
            bInterval=interval, bRefresh=0, bSynchAddress=0, extra_descriptors=[],
        )  # fmt: skip

    return [
        ep(layout.bulk_in, 0x02, layout.bulk_packet, 0),
        ep(layout.bulk_out, 0x02, layout.bulk_packet, 0),
        ep(layout.interrupt_in, 0x03, layout.interrupt_packet, 4),
    ]


def _raw_descriptors(layout: UsbLayout, strings: Sequence[str]) -> dict[tuple[int, int], bytes]:
    """GET_DESCRIPTOR answers: (type, index) -> bytes, built from the same fields."""
    d = _device_descriptor(layout, 0)
    device = struct.pack(
        "<BBHBBBBHHHBBBB", 18, 1, d.bcdUSB, 0, 0, 0, 64, VENDOR_ID, PRODUCT_ID, d.bcdDevice, 1, 2, 3, 1
    )
    eps = b"".join(
        struct.pack("<BBBBHB", 7, 5, e.bEndpointAddress, e.bmAttributes, e.wMaxPacketSize, e.bInterval)
        for e in _endpoint_descriptors(layout)
    )
    intf = struct.pack("<BBBBBBBBB", 9, 4, layout.interface, 0, 3, 6, 1, 1, 0)
    total = 9 + len(intf) + len(eps)
    config = struct.pack("<BBHBBBBB", 9, 2, total, 1, 1, 0, 0xC0, 250) + intf + eps
    out = {(1, 0): device, (2, 0): config, (3, 0): bytes([4, 3, 0x09, 0x04])}
    for i, text in enumerate(strings, start=1):
        raw = text.encode("utf-16-le")
        out[(3, i)] = bytes([2 + len(raw), 3]) + raw
    return out


# -- camera state ---------------------------------------------------------------------------------------


@dataclass
class _Object:
    handle: int
    storage_id: int
    parent: int
    fmt: int
    name: str
    data: bytes = b""
    captured: str = ""
    association: bool = False

    def info(self) -> ptp.ObjectInfo:
        return ptp.ObjectInfo(
            storage_id=self.storage_id,
            object_format=self.fmt,
            compressed_size=len(self.data),
            filename=self.name,
            parent_object=self.parent,
            association_type=ptp.AssociationType.GenericFolder if self.association else 0,
            capture_date=self.captured,
            modification_date=self.captured,
        )


@dataclass
class _Storage:
    storage_id: int
    storage_type: int
    description: str
    capacity: int
    used: int = 0
    handles: list[int] = field(default_factory=list)
    dcim: int | None = None  # handle of DCIM
    set_folder: int | None = None  # handle of the current NNNNSET
    sub_folder: int | None = None  # handle of the current MMM under it
    sets: int = 0
    subs: int = 0
    counter: int = 0  # NNNN: restarts in each folder

    @property
    def free(self) -> int:
        return max(0, self.capacity - self.used)

    def info(self) -> ptp.StorageInfo:
        return ptp.StorageInfo(
            storage_type=self.storage_type,
            filesystem_type=ptp.FilesystemType.GenericHierarchical,
            access_capability=ptp.AccessCapability.ReadWrite,
            max_capacity=self.capacity,
            free_space_bytes=self.free,
            free_space_images=self.free // 16_000_000,
            description=self.description,
            volume_label="",
            storage_id=self.storage_id,
        )


@dataclass
class _Message:
    """One container queued on bulk-IN, as segments (no copy of object data until the host reads it)."""

    segments: list[memoryview]
    total: int
    pos: int = 0

    def copy_into(self, dst: memoryview, n: int) -> None:
        done = 0
        skip = self.pos
        for seg in self.segments:
            if skip >= len(seg):
                skip -= len(seg)
                continue
            k = min(len(seg) - skip, n - done)
            dst[done : done + k] = seg[skip : skip + k]
            done += k
            skip = 0
            if done == n:
                break
        self.pos += n


@dataclass
class _PendingCapture:
    tid: int
    storage: _Storage
    when: datetime
    files: dict[str, bytes]
    due: float
    store_full: bool = False
    index: int = -1  # the image source's seq_index


def _usb_error(code: int) -> USBError:
    names = {-4: ("No such device (it may have been disconnected)", errno.ENODEV),
             -9: ("Pipe error", errno.EPIPE), -8: ("Overflow", errno.EOVERFLOW),
             -10: ("Interrupted", errno.EINTR)}  # fmt: skip
    text, err = names[code]
    return USBError(text, code, err)


def _timeout_error() -> USBTimeoutError:
    return USBTimeoutError("Operation timed out", -7, errno.ETIMEDOUT)


class VirtualSequoia:
    """The virtual camera. ``.backend`` is its pyusb backend; the fault methods act on the next transfers."""

    def __init__(
        self,
        image_source: ImageSource | None = None,
        capture_latency_s: float = 0.0,
        usb_mb_per_s: float | None = None,
        *,
        serial: str = DEFAULT_SERIAL,
        geotag: bool = False,
        sd_card: bool = True,
        internal_capacity: int = 64 * 10**9,
        sd_capacity: int = 32 * 10**9,
        start_time: datetime | None = None,
        folder_size: int = 200,
        layout: UsbLayout | None = None,
        sunshine_source: Callable[[datetime], Sequence[int]] | None = None,
        name: str | None = None,
        files_listener: FilesListener | None = None,
        card_dir: str | Path | None = None,
    ) -> None:
        if capture_latency_s < 0:
            raise ValueError("capture_latency_s must be >= 0")
        if usb_mb_per_s is not None and usb_mb_per_s <= 0:
            raise ValueError("usb_mb_per_s must be positive (or None for instant)")
        if folder_size < 1:
            raise ValueError("folder_size must be >= 1")
        self.image_source: ImageSource = image_source or default_image_source
        self.capture_latency_s = capture_latency_s
        self.usb_mb_per_s = usb_mb_per_s
        self.serial = serial
        self.layout = layout or UsbLayout()
        self.folder_size = folder_size
        self.sunshine_source = sunshine_source
        self.files_listener = files_listener
        self.info = device_info(serial, geotag=geotag)
        self._info_bytes = self.info.encode()
        self._raw = _raw_descriptors(self.layout, ("Parrot", MODEL, serial))
        self._cond = threading.Condition(threading.RLock())
        self._clock = (start_time or datetime.now(UTC), time.monotonic())
        self.storages: dict[int, _Storage] = {
            INTERNAL_STORAGE: _Storage(
                INTERNAL_STORAGE, ptp.StorageType.FixedRAM, "Internal memory", internal_capacity
            )
        }
        if sd_card:
            self.storages[SD_STORAGE] = _Storage(
                SD_STORAGE, ptp.StorageType.RemovableRAM, "SD card", sd_capacity
            )
        self.objects: dict[int, _Object] = {}
        self._next_handle = 1
        self.card_dir = Path(card_dir) if card_dir is not None else None
        if self.card_dir is not None:
            self._load_card(self.card_dir)
        self._props = {
            code: ptp.DevicePropDesc(
                code, dtype, writable, default, default, form,
                rng if form == _RANGE else None, rng if form == _ENUM else None,
            )
            for code, dtype, writable, default, form, rng, _text in PROPERTY_TABLE
        }  # fmt: skip
        # sensor readings (settable by tests and by the synthetic vineyard)
        self.position = (46.778_500, 6.641_200, 437.20)  # lat, lon, alt m
        self.attitude = (92.5, -3.25, 1.5)  # yaw, pitch, roll deg
        self.temperatures_mc = [46_250, 44_800, 41_500, -300_000, 39_250, 38_900]  # WiFi off: invalid
        self.gyro_urad_s = (120, -340, 55)
        self.accel_um_s2 = (-12_000, 31_000, 9_806_650)
        self.magneto_nt = (21_000, -1_500, 42_000)
        self.status_bits = int(
            ptp.ParrotStatus.BodySensorsInitDone
            | ptp.ParrotStatus.AuxiliarySensorsInitDone
            | ptp.ParrotStatus.CameraRunning
            | ptp.ParrotStatus.AuxiliaryConnected
            | ptp.ParrotStatus.AuxiliaryGpsRunning
        )
        self.geotags: list[ptp.Geotag] = []
        self.commands: deque[tuple[int, int, tuple[int, ...]]] = deque(maxlen=10_000)  # (op, tid, params)
        self.captures = 0
        # transport state
        self._connected = True
        self._address = 1
        self._claimed = False
        self._session: int | None = None
        self._out = bytearray()
        self._awaiting_data: tuple[int, int, tuple[int, ...]] | None = None
        self._in: deque[_Message] = deque()
        self._events: deque[tuple[float, bytes]] = deque()
        self._pending: list[_PendingCapture] = []
        self._halted: set[int] = set()
        self._in_ready_at = 0.0
        self._power_down = False
        # faults
        self._unplug_after: int | None = None
        self._unplug_on: int | None = None
        self._unplug_after_armed: int | None = None
        self._stall_on: list[tuple[int, int]] = []  # (operation, endpoint), in order
        self._busy: list[tuple[int | None, int]] = []
        self._store_full_event = False
        self._corrupt: deque[str] = deque()
        self._drop: deque[int | None] = deque()
        self._hang = 0
        self.backend = SequoiaBackend(self)
        if name is not None:
            _REGISTRY[name] = self

    # -- the camera clock

    def now(self) -> datetime:
        base, mono = self._clock
        return base + timedelta(seconds=time.monotonic() - mono)

    def set_clock(self, when: datetime) -> None:
        with self._cond:
            self._clock = (when.astimezone(UTC), time.monotonic())

    def set_position(self, lat: float, lon: float, alt_m: float) -> None:
        self.position = (lat, lon, alt_m)

    # -- faults

    def unplug(self, *, after_in_bytes: int | None = None, on_operation: int | None = None) -> None:
        """Pull the cable now, or once ``after_in_bytes`` more bytes went to the host, or when the
        command ``on_operation`` arrives (then ``after_in_bytes`` counts from that command)."""
        with self._cond:
            if on_operation is not None:
                self._unplug_on = int(on_operation)
                self._unplug_after_armed = after_in_bytes
            elif after_in_bytes is not None:
                self._unplug_after = after_in_bytes
            else:
                self._disconnect()

    def replug(self) -> None:
        """Plug the cable back: a new USB address, no session; files and handles are kept. The camera
        boots again, so the next capture opens a new NNNNSET folder."""
        with self._cond:
            if self._connected:
                return
            self._connected = True
            self._address += 1
            self._reset_transport()
            for st in self.storages.values():
                st.set_folder = st.sub_folder = None
            self._cond.notify_all()

    @property
    def plugged(self) -> bool:
        return self._connected

    def stall(self, endpoint: int, *, on_operation: int | None = None) -> None:
        """Halt ``endpoint`` now (or when the command ``on_operation`` arrives) until the host clears it."""
        with self._cond:
            if on_operation is None:
                self._halted.add(endpoint)
            else:
                self._stall_on.append((int(on_operation), endpoint))
            self._cond.notify_all()

    def busy(self, n: int = 1, operation: int | None = ptp.OperationCode.InitiateCapture) -> None:
        """Answer DeviceBusy to the next ``n`` commands of ``operation`` (None: of any operation)."""
        with self._cond:
            self._busy.append((None if operation is None else int(operation), n))

    def store_full(self, *, event: bool = False) -> None:
        """Fill every storage. The next InitiateCapture answers StoreFull, or with ``event=True`` it is
        accepted and a StoreFull event with its transaction id comes instead of files."""
        with self._cond:
            if event:
                self._store_full_event = True
            else:
                for st in self.storages.values():
                    st.capacity = st.used

    def corrupt_next(self, kind: str = "header") -> None:
        """Garble the next container on bulk-IN: ``header`` (bad type), ``length`` (shorter than a
        header), ``tid`` (a transaction never sent) or ``truncate`` (data phase cut in half)."""
        if kind not in ("header", "length", "tid", "truncate"):
            raise ValueError(f"unknown corruption {kind!r}")
        with self._cond:
            self._corrupt.append(kind)

    def hang_next(self, n: int = 1) -> None:
        """Swallow the next ``n`` commands without any answer (a firmware that hangs mid-command)."""
        with self._cond:
            self._hang += n

    def inject(self, raw: bytes) -> None:
        """Queue raw bytes on bulk-IN, as one transfer (garbage, or a stale container)."""
        with self._cond:
            self._in.append(_Message([memoryview(bytes(raw))], len(raw)))
            self._cond.notify_all()

    def drop_next_event(self, code: int | None = None) -> None:
        """Lose the next event (of ``code`` if given) instead of sending it."""
        with self._cond:
            self._drop.append(code)

    # -- inspection

    def files(self) -> list[tuple[str, int]]:
        """(path, size) of every file, in creation order."""
        with self._cond:
            return [(self._path(o), len(o.data)) for o in self.objects.values() if not o.association]

    def file_bytes(self, name: str) -> bytes:
        with self._cond:
            for o in self.objects.values():
                if o.name == name:
                    return o.data
        raise KeyError(name)

    def _path(self, obj: _Object) -> str:
        parts = [obj.name]
        parent = obj.parent
        while parent and parent in self.objects:
            parts.append(self.objects[parent].name)
            parent = self.objects[parent].parent
        return "/".join(reversed(parts))

    # -- transport (called by SequoiaBackend with the lock held)

    def _disconnect(self) -> None:
        if not self._connected:
            return
        logger.info("virtual Sequoia unplugged")
        self._connected = False
        self._reset_transport()
        self._cond.notify_all()

    def _reset_transport(self) -> None:
        self._session = None
        self._out.clear()
        self._awaiting_data = None
        self._in.clear()
        self._events.clear()
        self._pending.clear()
        self._halted.clear()
        self._claimed = False

    def _check(self, handle: Any) -> None:
        if not self._connected or handle is None or handle.address != self._address:
            raise _usb_error(-4)

    def _queue_in(self, *segments: bytes | memoryview) -> None:
        views = [memoryview(s) for s in segments]
        if self._corrupt:
            kind = self._corrupt.popleft()
            head = bytearray(views[0][: ptp.HEADER_SIZE])
            length, ctype, code, tid = ptp.HEADER.unpack(head)
            if kind == "header":
                ptp.HEADER.pack_into(head, 0, length, 0x7777, code, tid)
            elif kind == "length":
                ptp.HEADER.pack_into(head, 0, 6, ctype, code, tid)
            elif kind == "tid":
                ptp.HEADER.pack_into(head, 0, length, ctype, code, tid + 0x10000)
            views[0] = memoryview(bytes(head) + bytes(views[0][ptp.HEADER_SIZE :]))
            if kind == "truncate":  # keep the announced length, send half of the payload
                payload = sum(len(v) for v in views) - ptp.HEADER_SIZE
                cut = ptp.HEADER_SIZE + payload // 2
                joined = b"".join(bytes(v) for v in views)[:cut]
                if len(joined) % self.layout.bulk_packet == 0:
                    joined = joined[:-1]  # end on a short packet, as a device that gave up does
                views = [memoryview(joined)]
            logger.info("virtual Sequoia corrupts the next container (%s)", kind)
        self._in.append(_Message(views, sum(len(v) for v in views)))
        self._cond.notify_all()

    def _queue_event(self, code: int, tid: int, *params: int, due: float | None = None) -> None:
        if self._drop and self._drop[0] in (None, code):
            self._drop.popleft()
            logger.info("virtual Sequoia drops event %s", ptp.code_name(code))
            return
        self._events.append((time.monotonic() if due is None else due, ptp.event(code, tid, *params)))
        self._cond.notify_all()

    def _bulk_read(self, handle: Any, ep: int, buff: Any, timeout_ms: int) -> int:
        with self._cond:
            self._check(handle)
            if ep != self.layout.bulk_in:
                raise _usb_error(-9)
            deadline = None if timeout_ms == 0 else time.monotonic() + timeout_ms / 1000
            while True:
                self._check(handle)
                if ep in self._halted:
                    self._in.clear()  # the device cancels the transaction it was in
                    raise _usb_error(-9)
                self._advance()
                if self._in:
                    break
                left = None if deadline is None else deadline - time.monotonic()
                if left is not None and left <= 0:
                    raise _timeout_error()
                due = self._next_due_in()
                self._cond.wait(due if left is None else min(left, due))
            msg = self._in[0]
            avail = msg.total - msg.pos
            n = min(len(buff), avail)
            packet = self.layout.bulk_packet
            if n < avail and len(buff) % packet:
                raise _usb_error(-8)  # the device's next packet does not fit: libusb reports overflow
            if self._unplug_after is not None:
                if n > self._unplug_after:
                    self._unplug_after = None
                    self._disconnect()
                    raise _usb_error(-4)
                self._unplug_after -= n
            if n:
                msg.copy_into(memoryview(buff).cast("B"), n)
            if msg.pos >= msg.total:
                self._in.popleft()
                if n == len(buff) and msg.total % packet == 0:
                    self._in.appendleft(_Message([], 0))  # its zero-length packet is still to come
                if self._power_down and not self._in:
                    self._power_down = False
                    self._disconnect()  # PowerDown: off once its answer is out
            wait = 0.0
            if self.usb_mb_per_s and n:
                now = time.monotonic()
                self._in_ready_at = max(now, self._in_ready_at) + n / (self.usb_mb_per_s * 1e6)
                wait = self._in_ready_at - now
        if wait > 0:
            time.sleep(wait)  # emulated wire time: nothing to await
        return n

    def _bulk_write(self, handle: Any, ep: int, data: Any) -> int:
        with self._cond:
            self._check(handle)
            if ep != self.layout.bulk_out or ep in self._halted:
                raise _usb_error(-9)
            self._out += bytes(data)
            while len(self._out) >= 4:
                length = struct.unpack_from("<I", self._out)[0]
                if length < ptp.HEADER_SIZE:
                    logger.warning(
                        "virtual Sequoia: garbage from the host (%d bytes) dropped", len(self._out)
                    )
                    self._out.clear()
                    break
                if len(self._out) < length:
                    break
                raw = bytes(self._out[:length])
                del self._out[:length]
                self._on_container(raw)
                if not self._connected:
                    break
            return len(data)

    def _intr_read(self, handle: Any, ep: int, buff: Any, timeout_ms: int) -> int:
        with self._cond:
            deadline = None if timeout_ms == 0 else time.monotonic() + timeout_ms / 1000
            while True:
                self._check(handle)
                if not self._claimed:
                    raise _usb_error(-10)
                if ep in self._halted:
                    raise _usb_error(-9)
                self._advance()
                now = time.monotonic()
                if self._events and self._events[0][0] <= now:
                    break
                left = None if deadline is None else deadline - now
                if left is not None and left <= 0:
                    raise _timeout_error()
                waits = [w for w in (left, self._next_due_in()) if w is not None]
                if self._events:
                    waits.append(self._events[0][0] - now)
                self._cond.wait(max(0.0, min(waits)) if waits else None)
            _due, raw = self._events.popleft()
            n = min(len(buff), len(raw))
            memoryview(buff).cast("B")[:n] = raw[:n]
            return n

    def _next_due_in(self) -> float:
        if not self._pending:
            return 3600.0
        return max(0.0, min(p.due for p in self._pending) - time.monotonic())

    def _ctrl(self, handle: Any, request_type: int, request: int, value: int, index: int, data: Any) -> int:
        with self._cond:
            self._check(handle)
            if request_type == 0x80 and request == 6:  # GET_DESCRIPTOR
                raw = self._raw.get((value >> 8, value & 0xFF))
                if raw is None:
                    raise _usb_error(-9)
                n = min(len(data), len(raw))
                memoryview(data).cast("B")[:n] = raw[:n]
                return n
            if request_type == 0xA1 and request == 0x67:  # PTP GetDeviceStatus
                halted = sorted(self._halted)
                raw = struct.pack(f"<HH{len(halted)}I", 4 + 4 * len(halted), R.OK, *halted)
                n = min(len(data), len(raw))
                memoryview(data).cast("B")[:n] = raw[:n]
                return n
            if request_type == 0x21 and request == 0x64:  # PTP Cancel Request
                self._in.clear()
                self._out.clear()
                self._awaiting_data = None
                return len(data) if data is not None else 0
            if request_type == 0x21 and request == 0x66:  # PTP Device Reset Request
                logger.info("virtual Sequoia: device reset request")
                claimed = self._claimed
                self._reset_transport()
                self._claimed = claimed
                return 0
            raise _usb_error(-9)  # a control request we do not know stalls endpoint 0

    # -- the PTP responder

    def _on_container(self, raw: bytes) -> None:
        try:
            c = ptp.decode_container(raw)
        except ptp.ProtocolError as err:
            logger.warning("virtual Sequoia: bad container from the host: %s", err)
            self._queue_in(ptp.response(R.GeneralError, 0))
            return
        if self._awaiting_data is not None:
            op, tid, params = self._awaiting_data
            self._awaiting_data = None
            if c.type != ptp.ContainerType.DATA or c.transaction_id != tid:
                self._queue_in(ptp.response(R.IncompleteTransfer, tid))
                if c.type == ptp.ContainerType.COMMAND:
                    self._on_container(raw)
                return
            self._respond(op, tid, params, c.payload)
            return
        if c.type != ptp.ContainerType.COMMAND:
            logger.warning(
                "virtual Sequoia: %s container where a command belongs", ptp.ContainerType(c.type).name
            )
            return
        self.commands.append((c.code, c.transaction_id, c.params))
        if c.code == self._unplug_on:
            self._unplug_on = None
            if self._unplug_after_armed is None:
                self._disconnect()
                return
            self._unplug_after, self._unplug_after_armed = self._unplug_after_armed, None
        for i, (op, ep) in enumerate(self._stall_on):
            if op == c.code:
                del self._stall_on[i]
                self._halted.add(ep)
                break
        if self._hang:
            self._hang -= 1
            logger.info("virtual Sequoia hangs on %s", ptp.code_name(c.code))
            return
        if c.code in HOST_DATA_OPS:
            self._awaiting_data = (c.code, c.transaction_id, c.params)
            return
        self._respond(c.code, c.transaction_id, c.params, None)

    def _respond(self, op: int, tid: int, params: tuple[int, ...], data: bytes | None) -> None:
        for i, (busy_op, n) in enumerate(self._busy):
            if busy_op in (None, op) and op not in (
                ptp.OperationCode.GetDeviceInfo,
                ptp.OperationCode.OpenSession,
            ):
                self._busy[i] = (busy_op, n - 1)
                if n <= 1:
                    del self._busy[i]
                self._queue_in(ptp.response(R.DeviceBusy, tid))
                return
        try:
            code, rparams, payload = self._execute(op, tid, params, data)
        except ptp.ProtocolError as err:  # a host dataset we cannot read
            logger.warning("virtual Sequoia: %s: %s", ptp.code_name(op), err)
            code, rparams, payload = R.InvalidParameter, (), None
        if payload is not None:
            segs = payload if isinstance(payload, list) else [payload]
            size = sum(len(s) for s in segs)
            self._queue_in(ptp.data_header(op, tid, size), *segs)
        self._queue_in(ptp.response(code, tid, *rparams))
        if op == ptp.OperationCode.PowerDown and code == R.OK:
            self._power_down = True

    def _execute(
        self, op: int, tid: int, params: tuple[int, ...], data: bytes | None
    ) -> tuple[int, tuple[int, ...], bytes | list[memoryview] | None]:
        P = ptp.OperationCode
        p = list(params) + [0] * 5
        self._advance()
        if op == P.GetDeviceInfo:
            return R.OK, (), self._info_bytes
        if op == P.OpenSession:
            if p[0] == 0:
                return R.InvalidParameter, (), None
            if self._session is not None:
                return R.SessionAlreadyOpen, (self._session,), None
            self._session = p[0]
            return R.OK, (), None
        if self._session is None:
            return R.SessionNotOpen, (), None
        handler = _HANDLERS.get(op)
        if handler is None:
            logger.info("virtual Sequoia: %s not implemented", ptp.code_name(op))
            return R.OperationNotSupported, (), None
        return handler(self, tid, p, data)

    # standard operations

    def _op_close_session(self, tid: int, p: list[int], data: bytes | None) -> Any:
        self._session = None
        return R.OK, (), None

    def _op_storage_ids(self, tid: int, p: list[int], data: bytes | None) -> Any:
        return R.OK, (), ptp.pack_array("I", list(self.storages))

    def _op_storage_info(self, tid: int, p: list[int], data: bytes | None) -> Any:
        st = self.storages.get(p[0])
        if st is None:
            return R.InvalidStorageID, (), None
        return R.OK, (), st.info().encode()

    def _select(self, storage_id: int, fmt: int, parent: int) -> list[int] | int:
        if storage_id != 0xFFFFFFFF and storage_id not in self.storages:
            return R.InvalidStorageID
        if parent not in (0, 0xFFFFFFFF) and parent not in self.objects:
            return R.InvalidParentObject
        out = []
        for h, o in self.objects.items():
            if storage_id != 0xFFFFFFFF and o.storage_id != storage_id:
                continue
            if fmt and o.fmt != fmt:
                continue
            if parent == 0xFFFFFFFF and o.parent != 0:
                continue
            if parent not in (0, 0xFFFFFFFF) and o.parent != parent:
                continue
            out.append(h)
        return out

    def _op_num_objects(self, tid: int, p: list[int], data: bytes | None) -> Any:
        sel = self._select(p[0], p[1], p[2])
        return (sel, (), None) if isinstance(sel, int) else (R.OK, (len(sel),), None)

    def _op_object_handles(self, tid: int, p: list[int], data: bytes | None) -> Any:
        sel = self._select(p[0], p[1], p[2])
        return (sel, (), None) if isinstance(sel, int) else (R.OK, (), ptp.pack_array("I", sel))

    def _op_object_info(self, tid: int, p: list[int], data: bytes | None) -> Any:
        o = self.objects.get(p[0])
        if o is None:
            return R.InvalidObjectHandle, (), None
        return R.OK, (), o.info().encode()

    def _op_object(self, tid: int, p: list[int], data: bytes | None) -> Any:
        o = self.objects.get(p[0])
        if o is None or o.association:
            return R.InvalidObjectHandle, (), None
        return R.OK, (), [memoryview(o.data)]

    def _op_partial_object(self, tid: int, p: list[int], data: bytes | None) -> Any:
        o = self.objects.get(p[0])
        if o is None or o.association:
            return R.InvalidObjectHandle, (), None
        offset, count = p[1], p[2]
        if offset > len(o.data):
            return R.InvalidParameter, (), None
        view = memoryview(o.data)[offset : offset + count]
        return R.OK, (len(view),), [view]

    def _op_thumb(self, tid: int, p: list[int], data: bytes | None) -> Any:
        if p[0] not in self.objects:
            return R.InvalidObjectHandle, (), None
        return R.NoThumbnailPresent, (), None

    def _op_delete(self, tid: int, p: list[int], data: bytes | None) -> Any:
        targets = list(self.objects) if p[0] == 0xFFFFFFFF else [p[0]]
        if p[0] != 0xFFFFFFFF and p[0] not in self.objects:
            return R.InvalidObjectHandle, (), None
        for h in targets:
            self._remove(h)
        return R.OK, (), None

    def _remove(self, handle: int) -> None:
        o = self.objects.get(handle)
        if o is None:
            return
        for child in [h for h, c in self.objects.items() if c.parent == handle]:
            self._remove(child)  # children first, while their paths on the card are whole
        if self.card_dir is not None:
            path = self._on_card(o)
            if o.association:
                with contextlib.suppress(OSError):
                    path.rmdir()
            else:
                path.unlink(missing_ok=True)
        del self.objects[handle]
        st = self.storages[o.storage_id]
        st.used -= len(o.data)
        st.handles.remove(handle)
        for attr in ("dcim", "set_folder", "sub_folder"):
            if getattr(st, attr) == handle:
                setattr(st, attr, None)

    def _op_format(self, tid: int, p: list[int], data: bytes | None) -> Any:
        st = self.storages.get(p[0])
        if st is None:
            return R.InvalidStorageID, (), None
        for h in list(st.handles):
            self._remove(h)
        st.sets = st.subs = st.counter = 0
        return R.OK, (), None

    def _op_power_down(self, tid: int, p: list[int], data: bytes | None) -> Any:
        return R.OK, (), None  # _respond powers down once the answer is read

    def _op_initiate_capture(self, tid: int, p: list[int], data: bytes | None) -> Any:
        if any(not c.store_full and c.due > time.monotonic() for c in self._pending):
            return R.DeviceBusy, (), None
        if p[1] not in (0, ptp.ObjectFormat.EXIF_JPEG, ptp.ObjectFormat.TIFF):
            return R.InvalidObjectFormatCode, (), None
        if p[0]:
            st = self.storages.get(p[0])
            if st is None:
                return R.InvalidStorageID, (), None
        else:
            st = self.storages.get(SD_STORAGE) or self.storages[INTERNAL_STORAGE]
        due = time.monotonic() + self.capture_latency_s
        if self._store_full_event:
            self._store_full_event = False
            for s in self.storages.values():
                s.capacity = s.used
            self._pending.append(_PendingCapture(tid, st, self.now(), {}, due, store_full=True))
            return R.OK, (), None
        if st.free == 0:
            return R.StoreFull, (), None
        when = self.now()
        mask = int(self._props[ptp.PropertyCode.PhotoSensorEnableMask].current)
        produced = self.image_source(self.captures, when)
        files = {}
        for bit, band in enumerate(BANDS):
            if not mask & (1 << bit):
                continue
            blob = produced.get(band)
            if blob is None:
                logger.warning(
                    "virtual Sequoia: image source gave no %s image for capture %d", band, self.captures
                )
                continue
            files[band] = bytes(blob)
        if sum(len(b) for b in files.values()) > st.free:
            return R.StoreFull, (), None
        self.captures += 1
        self._pending.append(_PendingCapture(tid, st, when, files, due, index=self.captures - 1))
        return R.OK, (), None

    def _advance(self) -> None:
        """Materialise the captures whose latency has passed: folders, files, events."""
        if not self._pending:
            return
        now = time.monotonic()
        for cap in [c for c in self._pending if c.due <= now]:
            self._pending.remove(cap)
            if cap.store_full:
                self._queue_event(ptp.EventCode.StoreFull, cap.tid, cap.storage.storage_id)
                continue
            folder = self._folder_for_capture(cap.storage, cap.tid)
            stamp = cap.when.strftime("%y%m%d_%H%M%S")
            date = ptp.format_datetime(cap.when)
            number = cap.storage.counter
            cap.storage.counter += 1
            names: dict[str, str] = {}
            for band, blob in cap.files.items():
                ext, fmt = (
                    ("JPG", ptp.ObjectFormat.EXIF_JPEG) if band == "RGB" else ("TIF", ptp.ObjectFormat.TIFF)
                )
                name = f"IMG_{stamp}_{number:04d}_{band}.{ext}"
                obj = self._add_object(cap.storage, folder, fmt, name, blob, date)
                self._queue_event(ptp.EventCode.ObjectAdded, cap.tid, obj.handle)
                names[band] = name
            self._queue_event(ptp.EventCode.CaptureComplete, cap.tid)
            if self.files_listener is not None:
                try:
                    self.files_listener(cap.index, names)
                except Exception:  # a listener's bug must not break the camera
                    logger.exception("virtual Sequoia: files listener failed for capture %d", cap.index)

    def _add_object(self, st: _Storage, parent: int, fmt: int, name: str, blob: bytes, date: str, *,
                    persist: bool = True) -> _Object:
        obj = _Object(
            self._next_handle,
            st.storage_id,
            parent,
            fmt,
            name,
            blob,
            date,
            fmt == ptp.ObjectFormat.Association,
        )
        self._next_handle += 1
        self.objects[obj.handle] = obj
        st.handles.append(obj.handle)
        st.used += len(blob)
        if self.card_dir is not None and persist:
            self._write_card(obj)
        return obj

    # -- the card on disk (``card_dir``)

    def _on_card(self, obj: _Object) -> Path:
        assert self.card_dir is not None
        return self.card_dir / _CARD_FOLDERS[obj.storage_id] / self._path(obj)

    def _write_card(self, obj: _Object) -> None:
        path = self._on_card(obj)
        if obj.association:
            path.mkdir(parents=True, exist_ok=True)
            return
        tmp = path.with_name(path.name + ".tmp")
        tmp.write_bytes(obj.data)
        os.replace(tmp, path)  # a file is on the card whole or not at all

    def _load_card(self, card: Path) -> None:
        """The files a previous run left under ``card``: objects with new handles (PTP handles last one
        session), folders before their files; the next capture opens a new NNNNSET, as after a boot."""
        for storage_id, folder in _CARD_FOLDERS.items():
            st = self.storages.get(storage_id)
            root = card / folder
            if st is None or not root.is_dir():
                continue
            parents = {root: 0}
            for path in sorted(root.rglob("*")):
                if path.name.endswith(".tmp"):
                    path.unlink()  # torn by the cut: the camera never finished writing it
                    continue
                stamp = datetime.fromtimestamp(path.stat().st_mtime, UTC)
                parent = parents[path.parent]
                if path.is_dir():
                    obj = self._add_object(st, parent, ptp.ObjectFormat.Association, path.name, b"",
                                           ptp.format_datetime(stamp), persist=False)  # fmt: skip
                    parents[path] = obj.handle
                    if path.parent == root and path.name == "DCIM":
                        st.dcim = obj.handle
                    elif path.parent.name == "DCIM" and path.name[:4].isdigit():
                        st.sets = max(st.sets, int(path.name[:4]) + 1)
                    continue
                fmt = ptp.ObjectFormat.EXIF_JPEG if path.suffix.upper() == ".JPG" else ptp.ObjectFormat.TIFF
                self._add_object(st, parent, fmt, path.name, path.read_bytes(), ptp.format_datetime(stamp),
                                 persist=False)  # fmt: skip

    def _folder_for_capture(self, st: _Storage, tid: int) -> int:
        """DCIM/NNNNSET/MMM: a set per boot, a sub-folder every ``folder_size`` captures (NNNN restarts)."""
        date = ptp.format_datetime(self.now())
        assoc = ptp.ObjectFormat.Association
        if st.dcim is None:
            st.dcim = self._add_object(st, 0, assoc, "DCIM", b"", date).handle
            self._queue_event(ptp.EventCode.ObjectAdded, tid, st.dcim)
        if st.set_folder is None:
            st.set_folder = self._add_object(st, st.dcim, assoc, f"{st.sets:04d}SET", b"", date).handle
            st.sets += 1
            st.subs = 0
            st.sub_folder = None
            self._queue_event(ptp.EventCode.ObjectAdded, tid, st.set_folder)
        if st.sub_folder is None or st.counter >= self.folder_size:
            st.sub_folder = self._add_object(st, st.set_folder, assoc, f"{st.subs:03d}", b"", date).handle
            st.subs += 1
            st.counter = 0
            self._queue_event(ptp.EventCode.ObjectAdded, tid, st.sub_folder)
        return st.sub_folder

    def _op_terminate_capture(self, tid: int, p: list[int], data: bytes | None) -> Any:
        return R.CaptureAlreadyTerminated, (), None

    # properties

    def _prop(self, code: int) -> ptp.DevicePropDesc | None:
        desc = self._props.get(code)
        if desc is not None and code == ptp.PropertyCode.DateTime:
            desc = replace(desc, current=ptp.format_datetime(self.now()))
        return desc

    def _op_prop_desc(self, tid: int, p: list[int], data: bytes | None) -> Any:
        desc = self._prop(p[0])
        return (R.DevicePropNotSupported, (), None) if desc is None else (R.OK, (), desc.encode())

    def _op_prop_value(self, tid: int, p: list[int], data: bytes | None) -> Any:
        desc = self._prop(p[0])
        if desc is None:
            return R.DevicePropNotSupported, (), None
        return R.OK, (), ptp.pack_value(desc.datatype, desc.current)

    def _op_set_prop(self, tid: int, p: list[int], data: bytes | None) -> Any:
        desc = self._props.get(p[0])
        if desc is None:
            return R.DevicePropNotSupported, (), None
        if not desc.writable:
            return R.AccessDenied, (), None
        reader = ptp.Reader(data or b"", what="property value")
        value = reader.value(desc.datatype)
        if reader.remaining():
            return R.InvalidDevicePropFormat, (), None
        if not desc.allows(value):
            return R.InvalidDevicePropValue, (), None
        if p[0] == ptp.PropertyCode.DateTime:
            try:
                when = ptp.parse_datetime(value)
            except ptp.ProtocolError:
                return R.InvalidDevicePropValue, (), None
            if when is None:
                return R.InvalidDevicePropValue, (), None
            self._clock = (when, time.monotonic())
            return R.OK, (), None
        self._props[p[0]] = replace(desc, current=value)
        return R.OK, (), None

    def _op_reset_prop(self, tid: int, p: list[int], data: bytes | None) -> Any:
        codes = list(self._props) if p[0] == 0xFFFFFFFF else [p[0]]
        for code in codes:
            desc = self._props.get(code)
            if desc is None:
                return R.DevicePropNotSupported, (), None
            self._props[code] = replace(desc, current=desc.factory_default)
        return R.OK, (), None

    # Parrot vendor operations

    def _op_sunshine(self, tid: int, p: list[int], data: bytes | None) -> Any:
        if self.sunshine_source is not None:
            values = [int(v) for v in self.sunshine_source(self.now())]
        else:
            t = self.now().timestamp()
            wobble = 1.0 + 0.01 * ((int(t * 5) % 7) - 3) / 3
            base = (1520, 1210, 1730, 1980, 1490, 1180, 1700, 1950)
            values = [round(v * wobble) for v in base]
        return R.OK, (), ptp.pack_array("I", values)

    def _op_temperatures(self, tid: int, p: list[int], data: bytes | None) -> Any:
        return R.OK, (), ptp.pack_array("i", self.temperatures_mc)

    def _imu_ok(self, p: list[int]) -> bool:
        return p[0] in (0, 1)  # body and auxiliary (sunshine sensor) IMUs

    def _angles_udeg(self) -> list[int]:
        return [round(a * 1e6) for a in self.attitude]

    def _op_angles(self, tid: int, p: list[int], data: bytes | None) -> Any:
        if not self._imu_ok(p):
            return R.InvalidParameter, (), None
        return R.OK, (), ptp.pack_array("i", self._angles_udeg())

    def _op_gps(self, tid: int, p: list[int], data: bytes | None) -> Any:
        return R.OK, (), ptp.pack_array("i", ptp.encode_gps(*self.position))

    def _op_gyro(self, tid: int, p: list[int], data: bytes | None) -> Any:
        return (
            (R.OK, (), ptp.pack_array("i", self.gyro_urad_s))
            if self._imu_ok(p)
            else (R.InvalidParameter, (), None)
        )

    def _op_accel(self, tid: int, p: list[int], data: bytes | None) -> Any:
        return (
            (R.OK, (), ptp.pack_array("i", self.accel_um_s2))
            if self._imu_ok(p)
            else (R.InvalidParameter, (), None)
        )

    def _op_magneto(self, tid: int, p: list[int], data: bytes | None) -> Any:
        return (
            (R.OK, (), ptp.pack_array("i", self.magneto_nt))
            if self._imu_ok(p)
            else (R.InvalidParameter, (), None)
        )

    def _op_imu(self, tid: int, p: list[int], data: bytes | None) -> Any:
        if not self._imu_ok(p):
            return R.InvalidParameter, (), None
        values = [*self.gyro_urad_s, *self.accel_um_s2, *self.magneto_nt, *self._angles_udeg()]
        return R.OK, (), ptp.pack_array("i", values)

    def _op_status(self, tid: int, p: list[int], data: bytes | None) -> Any:
        bits = self.status_bits | (ptp.ParrotStatus.SnapshotRequested if self._pending else 0)
        return R.OK, (), struct.pack("<I", int(bits))

    def _op_ok(self, tid: int, p: list[int], data: bytes | None) -> Any:
        return R.OK, (), None

    def _op_magneto_status(self, tid: int, p: list[int], data: bytes | None) -> Any:
        return R.OK, (), struct.pack("<I", 1)  # CalibrationOk

    def _op_geotag(self, tid: int, p: list[int], data: bytes | None) -> Any:
        if not self.info.supports(ptp.OperationCode.SetGeotag):
            return R.OperationNotSupported, (), None
        self.geotags.append(ptp.Geotag.decode(data or b""))
        return R.OK, (), None


_P = ptp.OperationCode
_HANDLERS: dict[int, Callable[..., Any]] = {
    _P.CloseSession: VirtualSequoia._op_close_session,
    _P.GetStorageIDs: VirtualSequoia._op_storage_ids,
    _P.GetStorageInfo: VirtualSequoia._op_storage_info,
    _P.GetNumObjects: VirtualSequoia._op_num_objects,
    _P.GetObjectHandles: VirtualSequoia._op_object_handles,
    _P.GetObjectInfo: VirtualSequoia._op_object_info,
    _P.GetObject: VirtualSequoia._op_object,
    _P.GetThumb: VirtualSequoia._op_thumb,
    _P.DeleteObject: VirtualSequoia._op_delete,
    _P.InitiateCapture: VirtualSequoia._op_initiate_capture,
    _P.FormatStore: VirtualSequoia._op_format,
    _P.PowerDown: VirtualSequoia._op_power_down,
    _P.GetDevicePropDesc: VirtualSequoia._op_prop_desc,
    _P.GetDevicePropValue: VirtualSequoia._op_prop_value,
    _P.SetDevicePropValue: VirtualSequoia._op_set_prop,
    _P.ResetDevicePropValue: VirtualSequoia._op_reset_prop,
    _P.TerminateOpenCapture: VirtualSequoia._op_terminate_capture,
    _P.GetPartialObject: VirtualSequoia._op_partial_object,
    _P.GetSunshineValues: VirtualSequoia._op_sunshine,
    _P.GetTemperatureValues: VirtualSequoia._op_temperatures,
    _P.GetAngleValues: VirtualSequoia._op_angles,
    _P.GetGpsValues: VirtualSequoia._op_gps,
    _P.GetGyroscopeValues: VirtualSequoia._op_gyro,
    _P.GetAccelerometerValues: VirtualSequoia._op_accel,
    _P.GetMagnetometerValues: VirtualSequoia._op_magneto,
    _P.GetImuValues: VirtualSequoia._op_imu,
    _P.GetStatusMask: VirtualSequoia._op_status,
    _P.EjectStorage: VirtualSequoia._op_ok,
    _P.StartMagnetoCalib: VirtualSequoia._op_ok,
    _P.StopMagnetoCalib: VirtualSequoia._op_ok,
    _P.MagnetoCalibStatus: VirtualSequoia._op_magneto_status,
    _P.SetGeotag: VirtualSequoia._op_geotag,
}


# -- the pyusb backend ----------------------------------------------------------------------------------


class _DevId:
    def __init__(self, address: int) -> None:
        self.address = address


class _Handle:
    def __init__(self, address: int) -> None:
        self.address = address


class SequoiaBackend(usb.backend.IBackend):
    """pyusb ``IBackend`` over one ``VirtualSequoia``: enumeration, descriptors and transfers."""

    def __init__(self, camera: VirtualSequoia) -> None:
        super().__init__()
        self.camera = camera

    def enumerate_devices(self) -> Any:
        cam = self.camera
        if cam._connected:
            yield _DevId(cam._address)

    def get_parent(self, dev: Any) -> None:
        return None

    def get_device_descriptor(self, dev: Any) -> _Desc:
        return _device_descriptor(self.camera.layout, dev.address)

    def get_configuration_descriptor(self, dev: Any, config: int) -> _Desc:
        if config != 0:
            raise IndexError(config)
        return _Desc(
            bLength=9, bDescriptorType=2, wTotalLength=39, bNumInterfaces=1, bConfigurationValue=1,
            iConfiguration=0, bmAttributes=0xC0, bMaxPower=250, extra_descriptors=[],
        )  # fmt: skip

    def get_interface_descriptor(self, dev: Any, intf: int, alt: int, config: int) -> _Desc:
        if config != 0 or intf != 0 or alt != 0:
            raise IndexError((intf, alt, config))
        return _Desc(
            bLength=9, bDescriptorType=4, bInterfaceNumber=self.camera.layout.interface, bAlternateSetting=0,
            bNumEndpoints=3, bInterfaceClass=6, bInterfaceSubClass=1, bInterfaceProtocol=1, iInterface=0,
            extra_descriptors=[],
        )  # fmt: skip

    def get_endpoint_descriptor(self, dev: Any, ep: int, intf: int, alt: int, config: int) -> _Desc:
        eps = _endpoint_descriptors(self.camera.layout)
        if config != 0 or intf != 0 or alt != 0 or not 0 <= ep < len(eps):
            raise IndexError((ep, intf, alt, config))
        return eps[ep]

    def open_device(self, dev: Any) -> _Handle:
        with self.camera._cond:
            if not self.camera._connected or dev.address != self.camera._address:
                raise _usb_error(-4)
            return _Handle(dev.address)

    def close_device(self, dev_handle: Any) -> None:
        with self.camera._cond:
            self.camera._cond.notify_all()

    def set_configuration(self, dev_handle: Any, config_value: int) -> None:
        self.camera._check(dev_handle)
        if config_value != 1:
            raise _usb_error(-9)

    def get_configuration(self, dev_handle: Any) -> int:
        self.camera._check(dev_handle)
        return 1

    def set_interface_altsetting(self, dev_handle: Any, intf: int, altsetting: int) -> None:
        self.camera._check(dev_handle)
        if altsetting != 0:
            raise _usb_error(-9)

    def claim_interface(self, dev_handle: Any, intf: int) -> None:
        with self.camera._cond:
            self.camera._check(dev_handle)
            self.camera._claimed = True

    def release_interface(self, dev_handle: Any, intf: int) -> None:
        with self.camera._cond:
            self.camera._claimed = False
            self.camera._cond.notify_all()  # wakes a reader blocked on the interrupt endpoint

    def bulk_write(self, dev_handle: Any, ep: int, intf: int, data: Any, timeout: int) -> int:
        return self.camera._bulk_write(dev_handle, ep, data)

    def bulk_read(self, dev_handle: Any, ep: int, intf: int, buff: Any, timeout: int) -> int:
        return self.camera._bulk_read(dev_handle, ep, buff, timeout)

    def intr_read(self, dev_handle: Any, ep: int, intf: int, buff: Any, timeout: int) -> int:
        return self.camera._intr_read(dev_handle, ep, buff, timeout)

    def ctrl_transfer(
        self,
        dev_handle: Any,
        bmRequestType: int,
        bRequest: int,
        wValue: int,
        wIndex: int,
        data: Any,
        timeout: int,
    ) -> int:
        return self.camera._ctrl(dev_handle, bmRequestType, bRequest, wValue, wIndex, data)

    def clear_halt(self, dev_handle: Any, ep: int) -> None:
        with self.camera._cond:
            self.camera._check(dev_handle)
            self.camera._halted.discard(ep)
            self.camera._cond.notify_all()

    def reset_device(self, dev_handle: Any) -> None:
        with self.camera._cond:
            self.camera._check(dev_handle)
            self.camera._reset_transport()

    def is_kernel_driver_active(self, dev_handle: Any, intf: int) -> bool:
        return False

    def detach_kernel_driver(self, dev_handle: Any, intf: int) -> None:
        return None

    def attach_kernel_driver(self, dev_handle: Any, intf: int) -> None:
        return None


# -- URLs -----------------------------------------------------------------------------------------------

_REGISTRY: weakref.WeakValueDictionary[str, VirtualSequoia] = weakref.WeakValueDictionary()


def lookup(name: str) -> VirtualSequoia | None:
    """The virtual camera registered under ``name`` (``VirtualSequoia(name=...)`` or a URL's ``id``)."""
    return _REGISTRY.get(name)


def _load_callable(spec: str) -> Callable[..., Any]:
    module, _, attr = spec.partition(":")
    if not module or not attr:
        raise ValueError(f"image source {spec!r}: expected 'package.module:callable'")
    return getattr(importlib.import_module(module), attr)  # type: ignore[no-any-return]


def from_url(url: str) -> VirtualSequoia:
    """``sim://sequoia?id=&latency=&mbps=&serial=&geotag=&sd=&folder_size=&start=&card=&source=module:callable``.

    ``latency`` in seconds per capture, ``mbps`` in MB/s of bulk-IN (0: instant), ``start`` an ISO camera
    clock, ``card`` a folder holding the camera's files on disk (``card_dir``), ``source`` an image source by
    import path. With ``id`` the camera is kept under that name, so
    a later open (a reconnect, another process part) finds the same files; without it each call makes a
    fresh camera. ``scenario=PATH`` (instead of ``source``) films a ``sim.scenario`` drive of the
    synthetic vineyard, with its sunshine and truth records (``sim.scenario.make_camera``).
    """
    parts = urlsplit(url)
    if parts.scheme != "sim" or parts.netloc != "sequoia":
        raise ValueError(f"not a virtual Sequoia URL: {url!r}")
    q = dict(parse_qsl(parts.query, keep_blank_values=True))
    known = {"id", "latency", "mbps", "serial", "geotag", "sd", "folder_size", "start", "card", "source", "scenario"}
    unknown = set(q) - known
    if unknown:
        raise ValueError(f"{url!r}: unknown parameters {sorted(unknown)} (known: {sorted(known)})")
    name = q.get("id") or None
    if name is not None and (cam := lookup(name)) is not None:
        return cam
    try:
        mbps = float(q.get("mbps", "0") or 0)
        kwargs: dict[str, Any] = {
            "capture_latency_s": float(q.get("latency", "0") or 0),
            "usb_mb_per_s": mbps or None,
            "serial": q.get("serial") or DEFAULT_SERIAL,
            "geotag": q.get("geotag", "0") in ("1", "true", "yes"),
            "sd_card": q.get("sd", "1") not in ("0", "false", "no"),
            "folder_size": int(q.get("folder_size", "200")),
        }
        if q.get("card"):
            kwargs["card_dir"] = q["card"]
        if q.get("start"):
            kwargs["start_time"] = datetime.fromisoformat(q["start"].replace("Z", "+00:00")).astimezone(UTC)
    except ValueError as err:
        raise ValueError(f"{url!r}: {err}") from err
    if q.get("scenario"):
        if q.get("source"):
            raise ValueError(f"{url!r}: scenario and source are exclusive")
        # by name: the scenario module pulls in the renderer, needed only here
        make_camera = importlib.import_module("sim.scenario").make_camera
        return make_camera(q["scenario"], name=name, **kwargs)  # type: ignore[no-any-return]
    if q.get("source"):
        kwargs["image_source"] = _load_callable(q["source"])
    return VirtualSequoia(name=name, **kwargs)


def backend_from_url(url: str) -> SequoiaBackend:
    """The pyusb backend of the camera named by a ``sim://sequoia?...`` URL (used by ``device.sequoia``)."""
    return from_url(url).backend
