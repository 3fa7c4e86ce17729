"""Parrot vendor payloads: temperatures, the GPS values' degrees-minutes-microseconds, and SetGeotag."""

from __future__ import annotations

import struct
from collections.abc import Sequence
from dataclasses import dataclass

from device.errors import ProtocolError
from device.ptp.codec import Reader

INVALID_TEMPERATURE_MILLI_C = -273150


def temperatures_c(values: Sequence[int]) -> list[float | None]:
    """GetTemperatureValues (i32 millidegree C) to degrees C; below absolute zero means invalid: None."""
    return [v / 1000.0 if v >= INVALID_TEMPERATURE_MILLI_C else None for v in values]


def _dms(deg: int, minutes: int, usec: int) -> float:
    # The manual gives signed i32s; the sign may sit on any non-zero part (e.g. -0 deg 30 min).
    sign = -1.0 if (deg < 0 or minutes < 0 or usec < 0) else 1.0
    return sign * (abs(deg) + abs(minutes) / 60.0 + abs(usec) / 1e6 / 3600.0)


def decode_gps(values: Sequence[int]) -> tuple[float, float, float]:
    """GetGPSValues ``lon deg, min, sec*1e6, lat deg, min, sec*1e6, alt cm`` to (lat, lon, alt m)."""
    if len(values) < 7:
        raise ProtocolError(f"GPS values: 7 numbers expected, got {len(values)}")
    lon = _dms(values[0], values[1], values[2])
    lat = _dms(values[3], values[4], values[5])
    return lat, lon, values[6] / 100.0


def _to_dms(value: float) -> tuple[int, int, int]:
    sign = -1 if value < 0 else 1
    total_us = round(abs(value) * 3600e6)
    deg, rest = divmod(total_us, 3600 * 10**6)
    minutes, usec = divmod(rest, 60 * 10**6)
    # Put the sign on the first non-zero part so that it survives (there is no -0 in an i32).
    if deg:
        return sign * deg, minutes, usec
    if minutes:
        return 0, sign * minutes, usec
    return 0, 0, sign * usec


def encode_gps(lat: float, lon: float, alt_m: float) -> list[int]:
    """Inverse of ``decode_gps`` (used by the virtual camera)."""
    return [*_to_dms(lon), *_to_dms(lat), round(alt_m * 100)]


@dataclass(frozen=True)
class Geotag:
    """SetGeotag 0x9400 host-to-device dataset (Parrot): scaled integers as on the wire."""

    validity_mask: int
    timestamp: int  # microseconds since the Unix epoch (UTC)
    latitude_e7: int
    longitude_e7: int
    altitude_mm: int
    satellites: int
    accuracy_xy_mm: int
    accuracy_z_mm: int
    north_speed_mm_s: int = 0
    east_speed_mm_s: int = 0
    up_speed_mm_s: int = 0
    roll_mdeg: int = 0
    pitch_mdeg: int = 0
    yaw_mdeg: int = 0

    FORMAT = struct.Struct("<IqiiiIIIiiiiii")

    def encode(self) -> bytes:
        try:
            return self.FORMAT.pack(
                self.validity_mask,
                self.timestamp,
                self.latitude_e7,
                self.longitude_e7,
                self.altitude_mm,
                self.satellites,
                self.accuracy_xy_mm,
                self.accuracy_z_mm,
                self.north_speed_mm_s,
                self.east_speed_mm_s,
                self.up_speed_mm_s,
                self.roll_mdeg,
                self.pitch_mdeg,
                self.yaw_mdeg,
            )
        except struct.error as err:
            raise ValueError(f"Geotag field out of range: {err}") from err

    @classmethod
    def decode(cls, buf: bytes | memoryview) -> Geotag:
        r = Reader(buf, what="Geotag")
        return cls(*struct.unpack("<IqiiiIIIiiiiii", r.take(cls.FORMAT.size)))

