"""Parrot Sequoia over PTP: capture, download, sunshine sensor, status and the Parrot vendor operations.

``Sequoia.open(url)`` picks the backend by URL, as pyserial does:

- ``usb://19cf:5039`` or ``usb://19cf:5039/SERIAL``: a real camera through pyusb's default (libusb) backend;
- any scheme registered in ``device.schemes`` for cameras: ``sim://sequoia?latency=0&mbps=0&...``, the
  virtual Sequoia (a pyusb backend shipped in ``sim.sequoia``, registered by the shell, ``vinemap.devices``,
  so that the driver room imports nothing of ours).

Driver options may be appended to either as query parameters: ``timeout`` (seconds per USB transfer) and
``chunk`` (GetPartialObject bytes per transaction). The same code drives both devices.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field
from datetime import UTC, datetime, timedelta
from typing import Protocol
from urllib.parse import parse_qsl, urlencode, urlsplit

import usb.core

from device import ptp, schemes
from device.errors import (
    CameraBusy,
    DeviceDisconnected,
    DeviceError,
    DeviceTimeout,
    ProtocolError,
    StoreFull,
)
from device.ptp_camera import DEFAULT_CHUNK, Download, PtpCamera
from device.usb import PtpUsb, raise_for_response

logger = logging.getLogger(__name__)

SEQUOIA_VENDOR = 0x19CF
SEQUOIA_PRODUCT = 0x5039
BANDS = ("RGB", "GRE", "RED", "REG", "NIR")
# PhotoSensorEnableMask bit per sensor. Undocumented; this order is the likely one (SEQUOIA.md).
SENSOR_BITS = {band: 1 << i for i, band in enumerate(BANDS)}
ALL_SENSORS = 0x1F
_DRIVER_KEYS = {"timeout", "chunk"}


@dataclass(frozen=True)
class Capture:
    """One InitiateCapture: its transaction, the file handles it produced (folders skipped)."""

    transaction_id: int
    handles: list[int]
    started_mono: float
    completed_mono: float
    objects: list[ptp.ObjectInfo] = field(default_factory=list)  # same order as handles
    complete_event: bool = True  # False when CaptureComplete never came and the handles were recovered


class GeotagFix(Protocol):
    """What ``set_geotag`` reads from a GNSS fix (``device.gnss.Fix`` has these attributes)."""

    @property
    def time(self) -> datetime | None: ...
    @property
    def lat(self) -> float | None: ...
    @property
    def lon(self) -> float | None: ...
    @property
    def alt(self) -> float | None: ...
    @property
    def sats(self) -> int | None: ...
    @property
    def speed_mps(self) -> float | None: ...
    @property
    def course_deg(self) -> float | None: ...
    @property
    def sigma_lat_m(self) -> float | None: ...
    @property
    def sigma_lon_m(self) -> float | None: ...
    @property
    def sigma_alt_m(self) -> float | None: ...


# Geotag validity bits: undocumented by Parrot; we set one bit per group of fields we fill.
GEOTAG_POSITION, GEOTAG_ALTITUDE, GEOTAG_ACCURACY, GEOTAG_SPEED = 1, 2, 4, 8


def geotag_from_fix(fix: GeotagFix) -> ptp.Geotag:
    """The SetGeotag dataset of a GNSS fix; a fix without time or position is a ``ValueError``."""
    if fix.time is None or fix.lat is None or fix.lon is None:
        raise ValueError("a geotag needs the fix's date-time, latitude and longitude")
    mask = GEOTAG_POSITION
    alt_mm = 0
    if fix.alt is not None:
        mask |= GEOTAG_ALTITUDE
        alt_mm = round(fix.alt * 1000)
    acc_xy = acc_z = 0
    if fix.sigma_lat_m is not None and fix.sigma_lon_m is not None:
        mask |= GEOTAG_ACCURACY
        acc_xy = round(math.hypot(fix.sigma_lat_m, fix.sigma_lon_m) * 1000)
        acc_z = round((fix.sigma_alt_m or 0.0) * 1000)
    north = east = 0
    if fix.speed_mps is not None and fix.course_deg is not None:
        mask |= GEOTAG_SPEED
        north = round(fix.speed_mps * math.cos(math.radians(fix.course_deg)) * 1000)
        east = round(fix.speed_mps * math.sin(math.radians(fix.course_deg)) * 1000)
    stamp = fix.time.astimezone(UTC)
    micros = (stamp - datetime(1970, 1, 1, tzinfo=UTC)) // timedelta(microseconds=1)
    return ptp.Geotag(
        validity_mask=mask,
        timestamp=micros,
        latitude_e7=round(fix.lat * 1e7),
        longitude_e7=round(fix.lon * 1e7),
        altitude_mm=alt_mm,
        satellites=fix.sats or 0,
        accuracy_xy_mm=acc_xy,
        accuracy_z_mm=acc_z,
        north_speed_mm_s=north,
        east_speed_mm_s=east,
    )


def _parse_url(url: str) -> tuple[str, dict[str, str], dict[str, str]]:
    """(scheme, driver options, the rest of the query) of a camera URL."""
    parts = urlsplit(url)
    query = dict(parse_qsl(parts.query, keep_blank_values=True))
    driver = {k: v for k, v in query.items() if k in _DRIVER_KEYS}
    rest = {k: v for k, v in query.items() if k not in _DRIVER_KEYS}
    return parts.scheme, driver, rest


def _usb_ids(url: str) -> tuple[int, int, str | None]:
    parts = urlsplit(url)
    ident = parts.netloc or f"{SEQUOIA_VENDOR:04x}:{SEQUOIA_PRODUCT:04x}"
    try:
        vid_s, pid_s = ident.split(":")
        vendor, product = int(vid_s, 16), int(pid_s, 16)
    except ValueError as err:
        raise ValueError(f"camera URL {url!r}: expected usb://VID:PID[/SERIAL] in hex") from err
    serial = parts.path.strip("/") or None
    return vendor, product, serial


class Sequoia(PtpCamera):
    """A Parrot Sequoia over one ``PtpUsb`` transport; a session is opened on construction."""

    def __init__(
        self, transport: PtpUsb | usb.core.Device, *, session_id: int = 1, chunk_size: int = DEFAULT_CHUNK
    ) -> None:
        self._known_handles: set[int] | None = None
        self._sensor_mask: int | None = None
        self._keep_on: bool | None = None
        self._store_full = False
        super().__init__(transport, session_id=session_id, chunk_size=chunk_size)

    @classmethod
    def open(cls, url: str, *, timeout_s: float | None = None, chunk_size: int | None = None) -> Sequoia:
        """Open the camera named by ``url`` (see the module doc)."""
        scheme, opts, rest = _parse_url(url)
        timeout = float(opts.get("timeout", timeout_s or 5.0))
        chunk = int(opts.get("chunk", chunk_size or DEFAULT_CHUNK))
        read_size = chunk + 512
        if scheme == "usb":
            if rest:
                raise ValueError(
                    f"camera URL {url!r}: unknown parameters {sorted(rest)} (known: timeout, chunk)"
                )
            vendor, product, serial = _usb_ids(url)
            transport = PtpUsb.open(vendor, product, serial, timeout_s=timeout, read_size=read_size)
        else:  # a registered scheme (the virtual Sequoia's sim://) gives the pyusb backend
            parts = urlsplit(url)
            backend = schemes.open_url(
                "camera", f"{parts.scheme}://{parts.netloc}{parts.path}?{urlencode(rest)}", "camera URL"
            )
            transport = PtpUsb.open(
                SEQUOIA_VENDOR, SEQUOIA_PRODUCT, backend=backend, timeout_s=timeout, read_size=read_size
            )
        return cls(transport, chunk_size=chunk)

    def _after_reconnect(self) -> None:
        super()._after_reconnect()
        self._known_handles = None
        if self._sensor_mask is not None:
            self.set_sensors(self._sensor_mask)
        if self._keep_on is not None:
            self.keep_sensors_on(self._keep_on)

    # -- sensors

    def set_sensors(self, mask: int) -> None:
        """PhotoSensorEnableMask 0xD201: bit per sensor (``SENSOR_BITS``), 31 = all five."""
        if not 1 <= mask <= ALL_SENSORS:
            raise ValueError(f"sensor mask must be 1..31, got {mask}")
        self.set_property(ptp.PropertyCode.PhotoSensorEnableMask, mask)
        self._sensor_mask = mask

    def keep_sensors_on(self, on: bool = True) -> None:
        """PhotoSensorsKeepOn 0xD202: keep the sensors powered so InitiateCapture answers faster."""
        self.set_property(ptp.PropertyCode.PhotoSensorsKeepOn, 1 if on else 0)
        self._keep_on = on

    def _expected_files(self) -> int | None:
        if self._sensor_mask is None:
            try:
                self._sensor_mask = int(self.get_property(ptp.PropertyCode.PhotoSensorEnableMask))
            except DeviceError as err:
                logger.debug("cannot read the sensor mask: %s", err)
                return None
        return bin(self._sensor_mask).count("1")

    # -- capture

    def capture(self, timeout: float = 10.0, *, storage_id: int = 0, object_format: int = 0) -> Capture:
        """InitiateCapture, then the ObjectAdded handles of this transaction until CaptureComplete.

        Busy answers are retried until ``timeout``; StoreFull (answer or event) raises ``StoreFull``.
        A lost event is recovered from the object list when the files are all there.
        """
        if timeout <= 0:
            raise ValueError("timeout must be positive")
        started = time.monotonic()
        deadline = started + timeout
        self._drain_stale_events()
        if self._store_full:
            raise StoreFull("the camera reported StoreFull earlier")
        expected = self._expected_files()
        if self._known_handles is None:
            self._known_handles = set(self.object_handles())
        tid = self._initiate(storage_id, object_format, deadline)
        handles: list[int] = []
        objects: list[ptp.ObjectInfo] = []
        complete = False
        while True:
            now = time.monotonic()
            wait = deadline - now
            if expected is not None and len(handles) >= expected:
                wait = min(wait, 1.0)  # all files are in: CaptureComplete should follow at once
            ev = self._t.next_event(max(0.0, wait)) if wait > 0 else None
            if ev is None:
                break
            if ev.transaction_id != tid:
                logger.debug(
                    "event %s of transaction %d ignored during capture %d",
                    ptp.code_name(ev.code),
                    ev.transaction_id,
                    tid,
                )
                self._note_unsolicited(ev)
                continue
            if ev.code == ptp.EventCode.ObjectAdded and ev.params:
                info = self.object_info(ev.params[0])
                self._known_handles.add(ev.params[0])
                if info.is_folder:
                    logger.debug("capture %d created folder %s", tid, info.filename)
                    continue
                handles.append(ev.params[0])
                objects.append(info)
            elif ev.code == ptp.EventCode.CaptureComplete:
                complete = True
                break
            elif ev.code == ptp.EventCode.StoreFull:
                self._store_full = True
                raise StoreFull(f"capture {tid}: the camera's storage is full", code=ev.code)
        if not complete or (expected is not None and len(handles) < expected):
            handles, objects = self._recover_handles(tid, handles, objects, expected, complete)
        return Capture(tid, handles, started, time.monotonic(), objects, complete)

    def _initiate(self, storage_id: int, object_format: int, deadline: float) -> int:
        delay = 0.02
        while True:
            resp = self._t.transaction(
                ptp.OperationCode.InitiateCapture, (storage_id, object_format), check=False
            )
            if resp.code != ptp.ResponseCode.DeviceBusy:
                break
            if time.monotonic() + delay > deadline:
                raise CameraBusy("InitiateCapture: the camera stayed busy until the timeout", code=resp.code)
            logger.debug("InitiateCapture: busy, retrying in %.2f s", delay)
            time.sleep(delay)  # nothing to await: the camera only says busy
            delay = min(delay * 2, 0.5)
        if resp.code == ptp.ResponseCode.StoreFull:
            self._store_full = True
            raise StoreFull("InitiateCapture: the camera's storage is full", code=resp.code)
        raise_for_response(resp)
        return resp.transaction_id

    def _recover_handles(
        self,
        tid: int,
        handles: list[int],
        objects: list[ptp.ObjectInfo],
        expected: int | None,
        complete: bool,
    ) -> tuple[list[int], list[ptp.ObjectInfo]]:
        assert self._known_handles is not None
        new = [h for h in self.object_handles() if h not in self._known_handles and h not in handles]
        for h in new:
            self._known_handles.add(h)
            info = self.object_info(h)
            if not info.is_folder:
                handles.append(h)
                objects.append(info)
        if expected is not None and len(handles) == expected:
            logger.warning(
                "capture %d: %s; recovered %d files from the object list",
                tid,
                "an ObjectAdded event was lost" if complete else "CaptureComplete never came",
                len(handles),
            )
            return handles, objects
        if expected is None and complete:
            return handles, objects
        raise DeviceTimeout(
            f"capture {tid}: {len(handles)} of {expected if expected is not None else '?'} files"
            f"{'' if complete else ' and no CaptureComplete'} before the timeout"
        )

    def _drain_stale_events(self) -> None:
        for ev in self._t.drain_events():
            self._note_unsolicited(ev)

    def _note_unsolicited(self, ev: ptp.Event) -> None:
        if ev.code == ptp.EventCode.StoreFull:
            self._store_full = True
        elif ev.code == ptp.EventCode.ObjectAdded and ev.params and self._known_handles is not None:
            self._known_handles.add(ev.params[0])
        logger.debug("unsolicited event %s tid=%d %s", ptp.code_name(ev.code), ev.transaction_id, ev.params)

    # -- Parrot vendor operations

    def _vendor_array(self, op: int, fmt: str, params: tuple[int, ...] = ()) -> tuple[int, ...]:
        self._require(op)
        resp = self._retry_read(op, params)
        return ptp.unpack_array(resp.data or b"", fmt, ptp.code_name(op))

    def sunshine(self) -> list[int]:
        """GetSunshineValues 0x9201: the raw u32 of each sunshine channel (8 on the Sequoia)."""
        return list(self._vendor_array(ptp.OperationCode.GetSunshineValues, "I"))

    def temperatures(self) -> list[float | None]:
        """GetTemperatureValues 0x9202 in degrees C; None where the camera reports an invalid value."""
        return ptp.temperatures_c(self._vendor_array(ptp.OperationCode.GetTemperatureValues, "i"))

    def angles(self, imu: int = 0) -> tuple[float, float, float]:
        """GetAngleValues 0x9203: (yaw, pitch, roll) in degrees (signed microdegrees on the wire)."""
        v = self._vendor_array(ptp.OperationCode.GetAngleValues, "i", (imu,))
        if len(v) < 3:
            raise ProtocolError(f"GetAngleValues: 3 values expected, got {len(v)}")
        return v[0] / 1e6, v[1] / 1e6, v[2] / 1e6

    def gps(self) -> tuple[float, float, float]:
        """GetGPSValues 0x9204: (lat, lon, altitude m), signed as the manual says."""
        return ptp.decode_gps(self._vendor_array(ptp.OperationCode.GetGpsValues, "i"))

    def gyroscope(self, imu: int = 0) -> tuple[float, float, float]:
        """0x9205 in rad/s (urad/s on the wire)."""
        return _xyz(self._vendor_array(ptp.OperationCode.GetGyroscopeValues, "i", (imu,)), 1e-6)

    def accelerometer(self, imu: int = 0) -> tuple[float, float, float]:
        """0x9206 in m/s^2 (um/s^2 on the wire)."""
        return _xyz(self._vendor_array(ptp.OperationCode.GetAccelerometerValues, "i", (imu,)), 1e-6)

    def magnetometer(self, imu: int = 0) -> tuple[float, float, float]:
        """0x9207 in microtesla (nT on the wire)."""
        return _xyz(self._vendor_array(ptp.OperationCode.GetMagnetometerValues, "i", (imu,)), 1e-3)

    def imu(self, imu: int = 0) -> tuple[int, ...]:
        """0x9208 raw: gyro xyz, accel xyz, magneto xyz, angles yaw/pitch/roll (wire units)."""
        return self._vendor_array(ptp.OperationCode.GetImuValues, "i", (imu,))

    def status(self) -> int:
        """GetStatusMask 0x9209: u32 status bits (``ptp.ParrotStatus``)."""
        self._require(ptp.OperationCode.GetStatusMask)
        raw = self._retry_read(ptp.OperationCode.GetStatusMask).data or b""
        r = ptp.Reader(raw, what="StatusMask")
        if len(raw) == 8 and r.u32() == 1:  # tolerate a one-element array
            return r.u32()
        return r.u32()

    def set_geotag(self, fix: GeotagFix) -> None:
        """SetGeotag 0x9400 from a GNSS fix; ``Unsupported`` where the firmware lacks it (1.2.0 does)."""
        self._require(ptp.OperationCode.SetGeotag)
        payload = geotag_from_fix(fix).encode()
        self._t.transaction(ptp.OperationCode.SetGeotag, data=payload)


def _xyz(values: tuple[int, ...], scale: float) -> tuple[float, float, float]:
    if len(values) < 3:
        raise ProtocolError(f"3 values expected, got {len(values)}")
    return values[0] * scale, values[1] * scale, values[2] * scale


__all__ = [
    "ALL_SENSORS",
    "BANDS",
    "SENSOR_BITS",
    "Capture",
    "DeviceDisconnected",
    "Download",
    "GeotagFix",
    "Sequoia",
    "geotag_from_fix",
]
