"""The fix at a trigger time, as a capture row stores it, from the fixes received around it."""

from __future__ import annotations

import bisect
import datetime as dt
import math
from dataclasses import dataclass

from device.gnss import Fix, interpolate
from logbook.times import utc_iso


@dataclass
class FixAt:
    """The fix at a trigger time, as a capture row stores it."""

    lat: float | None
    lon: float | None
    alt: float | None
    quality: int
    age_s: float | None
    sigma_h_m: float | None
    utc: str | None
    method: str  # interpolated, extrapolated, nearest, none


def _sigma_h(f: Fix) -> float | None:
    if f.sigma_lat_m is None or f.sigma_lon_m is None:
        return None
    return math.hypot(f.sigma_lat_m, f.sigma_lon_m)


def fix_at(fixes: list[Fix], t_mono: float, max_extrapolation_s: float, max_span_s: float = 1.0) -> FixAt:
    """The position at host time ``t_mono`` from fixes in receive order.

    Between two positioned fixes at most ``max_span_s`` apart: ``device.gnss.interpolate`` ("interpolated",
    age = time to the nearer one). Past the newest: extrapolated from the last two at their velocity for up
    to ``max_extrapolation_s`` ("extrapolated", age = time since the newest). When the receiver reported no
    fix at that time: the last position with quality 0 ("lost"). Else the nearest fix ("nearest").
    """
    pts = [f for f in fixes if f.has_position]
    if not pts:
        return FixAt(None, None, None, 0, None, None, None, "none")
    before = [f for f in fixes if f.recv_mono <= t_mono]
    keys = [f.recv_mono for f in pts]
    i = bisect.bisect_left(keys, t_mono)
    if before and not before[-1].has_position:
        j = max(i - 1, 0)
        f = pts[j]
        return FixAt(f.lat, f.lon, f.alt, 0, abs(t_mono - keys[j]), _sigma_h(f), f.utc, "lost")
    if i < len(pts) and keys[i] == t_mono:
        f = pts[i]
        return FixAt(f.lat, f.lon, f.alt, f.quality, 0.0, _sigma_h(f), f.utc, "interpolated")
    if 0 < i < len(pts) and keys[i] - keys[i - 1] <= max_span_s:
        f = interpolate(pts[i - 1 : i + 1], t_mono)
        age = min(t_mono - keys[i - 1], keys[i] - t_mono)
        return FixAt(f.lat, f.lon, f.alt, f.quality, age, _sigma_h(f), f.utc, "interpolated")
    if i == 0:
        f = pts[0]
        return FixAt(f.lat, f.lon, f.alt, f.quality, keys[0] - t_mono, _sigma_h(f), f.utc, "nearest")
    last = pts[i - 1]
    age = t_mono - last.recv_mono
    prev = pts[i - 2] if i >= 2 else None
    if prev is not None and age <= max_extrapolation_s and 0 < last.recv_mono - prev.recv_mono <= max_span_s:
        return _extrapolated(prev, last, age)
    return FixAt(last.lat, last.lon, last.alt, last.quality, age, _sigma_h(last), last.utc, "nearest")


def _extrapolated(prev: Fix, last: Fix, age: float) -> FixAt:
    """``last`` carried ``age`` seconds on at the velocity from ``prev`` to it."""
    span = last.recv_mono - prev.recv_mono
    assert last.lat is not None and last.lon is not None and prev.lat is not None and prev.lon is not None
    w = age / span
    lat = last.lat + (last.lat - prev.lat) * w
    lon = last.lon + (last.lon - prev.lon) * w
    alt = last.alt + (last.alt - prev.alt) * w if last.alt is not None and prev.alt is not None else last.alt
    utc = utc_iso(last.time + dt.timedelta(seconds=age)) if last.time is not None else last.utc
    return FixAt(lat, lon, alt, last.quality, age, _sigma_h(last), utc, "extrapolated")
