"""interpolate(fixes, t_mono): the position at a capture's host time, between the fixes around it."""

from __future__ import annotations

import datetime as dt

import pytest

from device.gnss import Fix, interpolate
from logbook.times import utc_iso

T0 = dt.datetime(2026, 5, 4, 10, 0, tzinfo=dt.UTC)


def fix(mono: float, lat: float | None, lon: float | None, quality: int = 4, sigma: float = 0.02) -> Fix:
    when = T0 + dt.timedelta(seconds=mono)
    return Fix(
        utc=utc_iso(when), time=when, lat=lat, lon=lon,
        alt=400.0 + mono, quality=quality, sats=12, hdop=0.8, speed_mps=1.2, course_deg=35.0,
        sigma_lat_m=sigma, sigma_lon_m=sigma, sigma_alt_m=2 * sigma, recv_mono=mono, recv_wall="",
        sentences=4, tod_us=36_000_000_000 + int(mono * 1e6),
    )  # fmt: skip


def test_linear_between_the_two_fixes_around() -> None:
    fixes = [fix(0.0, 46.0, 6.0), fix(0.1, 46.001, 6.002, quality=5, sigma=0.05), fix(0.2, 46.002, 6.004)]
    mid = interpolate(fixes, 0.025)
    assert mid.lat == pytest.approx(46.00025) and mid.lon == pytest.approx(6.0005)
    assert mid.alt == pytest.approx(400.025) and mid.recv_mono == 0.025
    assert mid.time == T0 + dt.timedelta(seconds=0.025) and mid.utc == "2026-05-04T10:00:00.025Z"
    assert mid.quality == 5 and mid.sigma_lat_m == 0.05, "the worse of the pair"
    assert interpolate(fixes, 0.1) is fixes[1]


def test_no_extrapolation_and_gaps_skipped() -> None:
    fixes = [fix(0.0, 46.0, 6.0), fix(0.1, None, None, quality=0), fix(0.2, 46.002, 6.004)]
    assert interpolate(fixes, -1.0) is fixes[0]
    assert interpolate(fixes, 5.0) is fixes[2]
    assert interpolate(fixes, 0.1).lat == pytest.approx(46.001), "the no-position epoch is skipped"
    with pytest.raises(ValueError):
        interpolate([fix(0.0, None, None)], 0.0)


def test_across_the_antimeridian() -> None:
    mid = interpolate([fix(0.0, 0.0, 179.9), fix(1.0, 0.0, -179.9)], 0.5)
    assert abs(abs(mid.lon or 0) - 180.0) < 1e-9  # type: ignore[arg-type]
