"""A u-blox RTK rover's port, as real logs show it: UBX binary and NMEA on one line, GGA/GLL before the first RMC.

The stream is written as bytes here (real UBX framing and Fletcher checksums, real NMEA checksums): the
receiver is joined mid-message, its first epochs come as GGA, GSA and GLL before any RMC has given the
date, and a UBX message (NAV-PVT, RXM-RAWX) ends right before most ``$`` with no line break, its payload
holding what broke the old line framer: ``$`` bytes, a newline followed by ``#`` or ``!``, and over 512
bytes without a newline. Every checksum-valid sentence must be found and every fix, out of the parser, the
driver on a pty, the logbook and ``vinemap gnss replay``, must carry a full UTC date-time.
"""

from __future__ import annotations

import datetime as dt
import json
import os
import re
import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from device.gnss import Fix, GnssReceiver, NmeaParser
from logbook.db import Logbook, connect
from logbook.gnss import FixLogger
from sim.nmea import format_lat, format_lon, sentence
from vinemap.cli import main

ISO_UTC = re.compile(r"\d{4}-\d\d-\d\dT\d\d:\d\d:\d\d\.\d{3}Z")
START = dt.datetime(2026, 5, 4, 15, 51, 0, 750000, tzinfo=dt.UTC)  # the first epoch of the log


def ubx(cls: int, mid: int, payload: bytes) -> bytes:
    """A UBX frame: sync chars, class, id, little-endian length, payload, 8-bit Fletcher checksum."""
    body = bytes([cls, mid]) + len(payload).to_bytes(2, "little") + payload
    a = b = 0
    for byte in body:
        a = (a + byte) & 0xFF
        b = (b + a) & 0xFF
    return b"\xb5\x62" + body + bytes([a, b])


@dataclass
class Stream:
    data: bytes = b""
    sentences: int = 0  # NMEA sentences written, all with valid checksums
    epochs: list[tuple[dt.datetime, float, float]] = field(default_factory=list)  # time, lat, lon as written

    def nmea(self, body: str) -> None:
        self.data += sentence(body).encode()
        self.sentences += 1


def _payload(rng: np.random.Generator, n: int, *, tail: bytes = b"", newlines: bool = True) -> bytes:
    raw = rng.integers(0, 256, n - len(tail), dtype=np.uint8).tobytes()
    if not newlines:
        raw = raw.replace(b"\n", b"\x0b")
    return raw + tail


def rover(start: dt.datetime, epochs: int, *, rmc: Callable[[int], bool], seed: int = 0) -> Stream:
    """``epochs`` epochs at 4 Hz from ``start``: RMC (where ``rmc(k)``), VTG, GGA, GSA, GLL, with UBX
    NAV-PVT before the RMC and RXM-RAWX before the GGA, glued to the ``$`` that follows them."""
    rng = np.random.default_rng(seed)
    s = Stream()
    s.data = ubx(0x02, 0x15, _payload(rng, 400))[150:]  # joined in the middle of a message
    for k in range(epochs):
        t = start + dt.timedelta(milliseconds=250 * k)
        lat, lon = 47.2852395 + 2e-6 * k, 8.5652537 + 3e-6 * k
        lat_s, ns = format_lat(lat)
        lon_s, ew = format_lon(lon)
        hms = f"{t:%H%M%S}.{t.microsecond // 10000:02d}"
        if rmc(k):
            s.data += ubx(0x01, 0x07, _payload(rng, 92))
            s.nmea(f"GNRMC,{hms},A,{lat_s},{ns},{lon_s},{ew},0.004,77.52,{t:%d%m%y},,,R")
            s.nmea("GNVTG,77.52,T,,M,0.004,N,0.008,K,R")
        tails = [b"\n#", b"\n!", b"$GP\x01", b""]  # a comment, an AIS start, a '$' byte, nothing
        long_run = k % 5 == 2  # over 512 bytes without a newline before this GGA
        s.data += ubx(0x02, 0x15, _payload(rng, 16 + 32 * 30, tail=tails[k % 4], newlines=not long_run))
        s.nmea(f"GNGGA,{hms},{lat_s},{ns},{lon_s},{ew},4,12,0.58,499.6,M,48.0,M,1.0,0000")
        s.nmea("GNGSA,A,3,01,03,08,11,14,17,22,28,,,,,1.10,0.58,0.93")
        s.nmea(f"GNGLL,{lat_s},{ns},{lon_s},{ew},{hms},A,R")
        s.epochs.append((t, lat, lon))
    return s


def _parse(data: bytes, chunk: int = 0, **kw: object) -> tuple[list[Fix], dict[str, int]]:
    parser = NmeaParser(**kw)  # type: ignore[arg-type]
    fixes: list[Fix] = []
    step = chunk or len(data)
    for i in range(0, len(data), step):
        fixes += parser.feed(data[i : i + step], recv_mono=float(i), recv_wall="2026-05-04T15:51:01.000Z")
    return fixes + parser.flush(), dict(parser.counts)


def _utc(t: dt.datetime) -> str:
    return t.isoformat(timespec="milliseconds").replace("+00:00", "Z")


def _check_fixes(fixes: list[dict[str, object]] | list[Fix], stream: Stream) -> None:
    rows = [f if isinstance(f, dict) else {"utc": f.utc, "lat": f.lat, "lon": f.lon, "date_source": f.date_source}
            for f in fixes]  # fmt: skip
    assert [r["utc"] for r in rows] == [_utc(t) for t, _, _ in stream.epochs]
    for r, (_, lat, lon) in zip(rows, stream.epochs, strict=True):
        assert ISO_UTC.fullmatch(str(r["utc"])) and r["date_source"] == "gnss"
        assert abs(float(r["lat"]) - lat) < 3e-9 and abs(float(r["lon"]) - lon) < 3e-9  # type: ignore[arg-type]


def test_every_sentence_is_found_and_every_fix_dated() -> None:
    stream = rover(START, 40, rmc=lambda k: k >= 3)
    glued = re.findall(rb"[^\n]\$GN(?:GGA|RMC)", stream.data)
    assert len(glued) >= 70, "binary bytes right before the '$' of every GGA and RMC"
    fixes, counts = _parse(stream.data)
    assert counts["parsed"] == counts["sentences"] == stream.sentences
    assert counts["checksum"] == counts["truncated"] == counts["malformed"] == counts["unknown"] == 0
    assert counts["garbage"] >= 40, "the UBX bytes are garbage"
    assert counts["held"] == 3 and counts["host_dated"] == 0  # the GGA/GLL epochs before the first RMC
    _check_fixes(fixes, stream)
    assert all(f.quality == 4 for f in fixes)
    for chunk in (1, 7, 100, 4096):  # however the port cuts it
        again, c = _parse(stream.data, chunk)
        assert [f.utc for f in again] == [f.utc for f in fixes] and c["parsed"] == stream.sentences, chunk


@pytest.mark.parametrize("case", ["held across midnight", "midnight after the last RMC"])
def test_day_roll_over(case: str) -> None:
    t0 = dt.datetime(2026, 5, 4, 23, 59, 59, 250000, tzinfo=dt.UTC)
    if case == "held across midnight":  # GGA/GLL at 23:59:59.25-.75, the first RMC at 00:00:00.00 (the 5th)
        stream = rover(t0, 8, rmc=lambda k: k >= 3)
    else:  # RMC (the 4th) up to 23:59:59.75, then GGA/GLL only past midnight
        stream = rover(t0, 8, rmc=lambda k: k < 3)
    fixes, counts = _parse(stream.data)
    assert counts["parsed"] == stream.sentences
    _check_fixes(fixes, stream)
    assert [f.utc[:10] for f in fixes] == ["2026-05-04"] * 3 + ["2026-05-05"] * 5


def test_a_receiver_that_never_sends_a_date_is_dated_from_the_host_clock_and_says_so() -> None:
    t0 = dt.datetime(2026, 5, 4, 23, 59, 58, tzinfo=dt.UTC)
    stream = rover(t0, 12, rmc=lambda k: False)
    parser = NmeaParser(hold_s=1.0)
    # the host's clock has passed midnight (5 s ahead): the GNSS times of day are still the 4th's
    out = parser.feed(stream.data, recv_mono=0.0, recv_wall="2026-05-05T00:00:03.000Z") + parser.flush()
    assert [f.utc for f in out] == [_utc(t) for t, _, _ in stream.epochs]
    assert {f.date_source for f in out} == {"host"} and parser.counts["host_dated"] >= 5
    held = NmeaParser(hold_s=1.0)
    assert held.feed(stream.data[: len(stream.data) // 4], 0.0, "2026-05-05T00:00:03.000Z") == [], "held"


def test_driver_on_a_pty_logbook_and_replay(tmp_path: Path) -> None:
    """The same bytes through the real receiver thread on a pty into a real SQLite logbook, and the CLI."""
    stream = rover(START, 40, rmc=lambda k: k >= 3)
    db = tmp_path / "logbook.sqlite"
    master, slave = os.openpty()
    got: list[Fix] = []
    done = threading.Event()

    with Logbook(db) as book:
        fixlog = FixLogger(book)

        def on_fix(fix: Fix) -> None:
            fixlog.add(fix)
            got.append(fix)
            if len(got) == len(stream.epochs):
                done.set()

        rx = GnssReceiver(os.ttyname(slave), on_fix=on_fix, silence_s=0)
        try:
            rx.start()
            assert rx.wait_connected(10)  # pyserial has set the pty raw: the binary bytes pass unchanged
            for i in range(0, len(stream.data), 1000):
                os.write(master, stream.data[i : i + 1000])
            assert done.wait(20), f"{len(got)} of {len(stream.epochs)} fixes"
        finally:
            rx.close()
            os.close(master)
            os.close(slave)
        fixlog.close(rx.counts)
    _check_fixes(got, stream)
    assert rx.counts["parsed"] == stream.sentences
    rows = [dict(r) for r in connect(db, readonly=True).execute("SELECT utc, lat, lon, date_source FROM gnss_fixes ORDER BY id")]
    _check_fixes(rows, stream)

    log = tmp_path / "rover.ubx"
    log.write_bytes(stream.data)
    result = CliRunner().invoke(main, ["gnss", "replay", str(log), "--jsonl", "--db", str(tmp_path / "replay.sqlite")])
    assert result.exit_code == 0, result.output
    *lines, summary = [json.loads(line) for line in result.stdout.splitlines()]
    _check_fixes(lines, stream)
    assert summary["summary"]["parsed"] == stream.sentences and summary["summary"]["held"] == 3
    replayed = connect(tmp_path / "replay.sqlite", readonly=True).execute("SELECT utc, date_source FROM gnss_fixes").fetchall()
    assert [r["utc"] for r in replayed] == [x["utc"] for x in lines] and {r["date_source"] for r in replayed} == {"gnss"}
