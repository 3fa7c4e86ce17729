"""The virtual camera: :class:`VirtualSequoia` joins its parts (USB endpoints, PTP operations, card, faults),
keeps its clock and sensors, and turns InitiateCapture into files; named cameras are found by ``lookup``."""

from __future__ import annotations

import logging
import threading
import time
import weakref
from collections import deque
from collections.abc import Callable, Sequence
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Any

import device.ptp as ptp
from sim.sequoia.backend import SequoiaBackend
from sim.sequoia.card import CardStore
from sim.sequoia.descriptors import UsbLayout, raw_descriptors
from sim.sequoia.endpoints import UsbEndpoints
from sim.sequoia.faults import FaultInjection
from sim.sequoia.identity import (
    BANDS,
    DEFAULT_SERIAL,
    INTERNAL_STORAGE,
    MODEL,
    SD_STORAGE,
    device_info,
    property_descs,
)
from sim.sequoia.operations import PtpOperations
from sim.sequoia.sources import FilesListener, ImageSource, default_image_source
from sim.sequoia.state import PendingCapture, Storage

logger = logging.getLogger(__name__)
R = ptp.ResponseCode


class VirtualSequoia(FaultInjection, PtpOperations, CardStore, UsbEndpoints):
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
        self.image_source = image_source or default_image_source
        self.capture_latency_s = capture_latency_s
        self.usb_mb_per_s = usb_mb_per_s
        self.serial = serial
        self.layout = layout or UsbLayout()
        self.folder_size = folder_size
        self.sunshine_source = sunshine_source
        self.files_listener = files_listener
        self.info = device_info(serial, geotag=geotag)
        self._info_bytes = self.info.encode()
        self._raw = raw_descriptors(self.layout, ("Parrot", MODEL, serial))
        self._cond = threading.Condition(threading.RLock())
        self._clock = (start_time or datetime.now(UTC), time.monotonic())
        self.storages = {
            INTERNAL_STORAGE: Storage(
                INTERNAL_STORAGE, ptp.StorageType.FixedRAM, "Internal memory", internal_capacity
            )
        }
        if sd_card:
            self.storages[SD_STORAGE] = Storage(
                SD_STORAGE, ptp.StorageType.RemovableRAM, "SD card", sd_capacity
            )
        self.objects = {}
        self._next_handle = 1
        self.card_dir = Path(card_dir) if card_dir is not None else None
        if self.card_dir is not None:
            self._load_card(self.card_dir)
        self._props = property_descs()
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
        self.geotags = []
        self.commands = deque(maxlen=10_000)  # (op, tid, params)
        self.captures = 0
        # transport state
        self._connected = True
        self._address = 1
        self._claimed = False
        self._session = None
        self._out = bytearray()
        self._awaiting_data = None
        self._in = deque()
        self._events = deque()
        self._pending = []
        self._halted = set()
        self._in_ready_at = 0.0
        self._power_down = False
        # faults
        self._unplug_after = None
        self._unplug_on = None
        self._unplug_after_armed = None
        self._stall_on = []  # (operation, endpoint), in order
        self._busy = []
        self._store_full_event = False
        self._corrupt = deque()
        self._drop = deque()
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

    # -- captures: InitiateCapture accepted now, its files stored once the latency has passed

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
            self._pending.append(PendingCapture(tid, st, self.now(), {}, due, store_full=True))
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
        self._pending.append(PendingCapture(tid, st, when, files, due, index=self.captures - 1))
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


_REGISTRY: weakref.WeakValueDictionary[str, VirtualSequoia] = weakref.WeakValueDictionary()


def lookup(name: str) -> VirtualSequoia | None:
    """The virtual camera registered under ``name`` (``VirtualSequoia(name=...)`` or a URL's ``id``)."""
    return _REGISTRY.get(name)

