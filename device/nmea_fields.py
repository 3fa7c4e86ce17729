"""Field decoding of NMEA 0183 sentences, shared by both decoders of :mod:`device.nmea` (gpsd's rules)."""

from __future__ import annotations

import datetime as dt
import math
from collections.abc import Sequence


def num(s: str) -> float | None:
    if not s:
        return None
    v = float(s)
    return v if math.isfinite(v) else None


def integer(s: str) -> int | None:
    return int(s) if s else None


def time_of_day(s: str) -> int | None:
    """``hhmmss[.sss]`` -> microseconds of the day; None when empty or malformed (gpsd's checks)."""
    if len(s) < 6 or not s[:6].isdigit():
        return None
    h, m, sec = int(s[0:2]), int(s[2:4]), int(s[4:6])
    if h > 23 or m > 59 or sec > 60:
        return None
    us = 0
    if len(s) > 6:
        frac = s[7:]
        if s[6] != "." or (frac and not frac.isdigit()):
            return None
        if frac:
            us = int(frac[:6].ljust(6, "0"))
    return ((h * 60 + m) * 60 + sec) * 1_000_000 + us


def _coord(value: str, hemi: str, limit: float, positive: str, negative: str) -> float | None:
    """``(d)ddmm.mmmm`` + hemisphere -> signed degrees (gpsd: integer minutes first, then the fraction)."""
    if not value or not hemi:
        return None
    dot = value.find(".")
    if dot < 1 or not value[:dot].isdigit() or (dot + 1 < len(value) and not value[dot + 1 :].isdigit()):
        return None
    whole = int(value[:dot])
    deg, minutes = divmod(whole, 100)
    if minutes >= 60:
        return None
    out = (deg * 60 + minutes + float("0" + value[dot:])) / 60.0
    if out > limit:
        return None
    if hemi == positive:
        return out
    if hemi == negative:
        return -out
    return None


def lat(value: str, hemi: str) -> float | None:
    return _coord(value, hemi, 90.0, "N", "S")


def lon(value: str, hemi: str) -> float | None:
    return _coord(value, hemi, 180.0, "E", "W")


def ddmmyy(s: str) -> dt.date | None:
    if len(s) != 6 or not s.isdigit():
        return None
    yy = int(s[4:6])
    year = 2000 + yy if yy < 80 else 1900 + yy  # gpsd wraps 2080+ to the 1900s
    try:
        return dt.date(year, int(s[2:4]), int(s[0:2]))
    except ValueError:
        return None


def get(data: Sequence[str], i: int) -> str:
    return data[i] if i < len(data) else ""
