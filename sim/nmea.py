"""Writing NMEA 0183 sentences: pure functions shared by the virtual receiver and the synthetic vineyard.

One epoch is written as GGA, RMC, GST, VTG (the set a survey receiver streams at 1-20 Hz), each line with a
correct checksum and ``\\r\\n``. Positions are written with 7 decimals of minutes (~0.2 mm), enough that an
RTK track survives the round trip. A position of ``None`` (no fix, a dropout) writes empty fields and
quality 0, as a receiver without a fix does.
"""

from __future__ import annotations

import datetime as dt
from functools import reduce

KNOTS_PER_MPS = 3600.0 / 1852.0
_MODE_BY_QUALITY = {0: "N", 1: "A", 2: "D", 4: "R", 5: "F", 6: "E", 8: "S"}


def checksum(body: str) -> str:
    """The two hex digits of the XOR of every character of ``body`` (the text between ``$`` and ``*``)."""
    return f"{reduce(lambda acc, ch: acc ^ ord(ch), body, 0):02X}"


def sentence(body: str) -> str:
    """``$body*CS\\r\\n``."""
    return f"${body}*{checksum(body)}\r\n"


def epoch_sentences(
    t: dt.datetime,
    lat: float | None,
    lon: float | None,
    alt: float | None,
    *,
    quality: int = 1,
    sats: int | None = 12,
    hdop: float | None = 0.8,
    speed_mps: float | None = 0.0,
    course_deg: float | None = 0.0,
    sigma_lat_m: float | None = None,
    sigma_lon_m: float | None = None,
    sigma_alt_m: float | None = None,
    talker: str = "GN",
    geoid_sep_m: float = 0.0,
) -> list[str]:
    """The GGA, RMC, GST and VTG lines of one epoch at ``t`` (aware UTC); GST only when sigmas are given."""
    if t.tzinfo is None:
        raise ValueError("epoch time must be timezone-aware (UTC)")
    t = round_time(t)
    has_fix = lat is not None and lon is not None and quality > 0
    q = quality if has_fix else 0
    hms = format_time(t)
    lat_s, ns = format_lat(lat) if has_fix and lat is not None else ("", "")
    lon_s, ew = format_lon(lon) if has_fix and lon is not None else ("", "")
    alt_s = _num(alt, 3) if has_fix else ""
    sep_s = _num(geoid_sep_m, 3) if has_fix else ""
    mode = _MODE_BY_QUALITY.get(q, "A")
    speed_kn = _num(None if speed_mps is None else speed_mps * KNOTS_PER_MPS, 3)
    speed_kmh = _num(None if speed_mps is None else speed_mps * 3.6, 3)
    course = _num(course_deg % 360.0 if course_deg is not None else None, 2)
    date = t.strftime("%d%m%y")

    lines = [
        sentence(
            f"{talker}GGA,{hms},{lat_s},{ns},{lon_s},{ew},{q},"
            f"{'' if sats is None else f'{sats:02d}'},{_num(hdop, 2)},{alt_s},{'M' if alt_s else ''},"
            f"{sep_s},{'M' if sep_s else ''},,"
        ),
        sentence(
            f"{talker}RMC,{hms},{'A' if has_fix else 'V'},{lat_s},{ns},{lon_s},{ew},"
            f"{speed_kn if has_fix else ''},{course if has_fix else ''},{date},,,{mode}"
        ),
    ]
    if sigma_lat_m is not None or sigma_lon_m is not None or sigma_alt_m is not None:
        rms = _rms(sigma_lat_m, sigma_lon_m)
        lines.append(
            sentence(
                f"{talker}GST,{hms},{_num(rms, 3)},{_num(sigma_lat_m, 3)},{_num(sigma_lon_m, 3)},0.0,"
                f"{_num(sigma_lat_m, 3)},{_num(sigma_lon_m, 3)},{_num(sigma_alt_m, 3)}"
            )
        )
    lines.append(
        sentence(
            f"{talker}VTG,{course if has_fix else ''},T,,M,{speed_kn if has_fix else ''},N,"
            f"{speed_kmh if has_fix else ''},K,{mode}"
        )
    )
    return lines


def round_time(t: dt.datetime) -> dt.datetime:
    """``t`` in UTC rounded to the centisecond that NMEA carries (the date follows the rounding)."""
    t = t.astimezone(dt.UTC)
    cs = round(t.microsecond / 10_000)
    return t.replace(microsecond=0) + dt.timedelta(microseconds=cs * 10_000)


def format_time(t: dt.datetime) -> str:
    """``hhmmss.ss`` (centiseconds: 20 Hz epochs stay distinct)."""
    t = round_time(t)
    return f"{t:%H%M%S}.{t.microsecond // 10_000:02d}"


def format_lat(lat: float) -> tuple[str, str]:
    """``ddmm.mmmmmmm`` and the hemisphere."""
    deg, minutes = _deg_min(abs(lat))
    return f"{deg:02d}{minutes:010.7f}", "N" if lat >= 0 else "S"


def format_lon(lon: float) -> tuple[str, str]:
    """``dddmm.mmmmmmm`` and the hemisphere."""
    deg, minutes = _deg_min(abs(lon))
    return f"{deg:03d}{minutes:010.7f}", "E" if lon >= 0 else "W"


def _deg_min(value: float) -> tuple[int, float]:
    deg = int(value)
    minutes = round((value - deg) * 60.0, 7)
    if minutes >= 60.0:  # rounding carried into the next degree
        deg += 1
        minutes -= 60.0
    return deg, minutes


def _num(value: float | None, decimals: int) -> str:
    return "" if value is None else f"{value:.{decimals}f}"


def _rms(a: float | None, b: float | None) -> float | None:
    vals = [v for v in (a, b) if v is not None]
    return None if not vals else (sum(v * v for v in vals) / len(vals)) ** 0.5
