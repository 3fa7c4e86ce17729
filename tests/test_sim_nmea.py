"""sim/nmea.py and sim/gnss_errors.py: what the virtual receiver writes comes back through the real parser."""

from __future__ import annotations

import datetime as dt
import json
import math
from pathlib import Path

import numpy as np
import pynmea2
import pytest
from click.testing import CliRunner

from device.gnss import parse_lines
from sim import gnss_errors, nmea
from sim.gnss import PtyReceiver, VirtualReceiver, straight_row, velocity
from sim.protocol_sim import receiver_from_url
from vinemap.cli import main

T0 = dt.datetime(2026, 5, 4, 23, 59, 59, 950000, tzinfo=dt.UTC)


def _roundtrip(lines: list[str]) -> list:
    fixes, counts = parse_lines([line.encode() for line in lines])
    assert counts["parsed"] == len(lines) and counts["checksum"] == counts["malformed"] == 0
    return fixes


@pytest.mark.parametrize(
    ("lat", "lon"), [(46.78, 6.64), (-45.877591, 170.500125), (0.0, -0.0000001), (46.9999999999, -179.99999999)]
)
def test_epoch_roundtrips_through_the_parser(lat: float, lon: float) -> None:
    lines = nmea.epoch_sentences(
        T0, lat, lon, 435.25, quality=4, sats=14, hdop=0.7, speed_mps=1.2, course_deg=35.5,
        sigma_lat_m=0.014, sigma_lon_m=0.016, sigma_alt_m=0.031,
    )  # fmt: skip
    assert [line[3:6] for line in lines] == ["GGA", "RMC", "GST", "VTG"]
    for line in lines:
        assert line.endswith("\r\n")
        pynmea2.parse(line.strip(), check=True)  # checksums are right
    (fix,) = _roundtrip(lines)
    assert abs(fix.lat - lat) < 2e-9 and abs(fix.lon - lon) < 2e-9  # 7 decimals of minutes
    assert fix.alt == 435.25 and fix.quality == 4 and fix.sats == 14 and fix.hdop == 0.7
    assert fix.sigma_lat_m == 0.014 and fix.sigma_lon_m == 0.016 and fix.sigma_alt_m == 0.031
    assert abs(fix.speed_mps - 1.2) < 1e-3 and fix.course_deg == 35.5
    assert fix.utc == "2026-05-04T23:59:59.950Z" and fix.time == T0


def test_rounding_carries_into_the_next_day() -> None:
    lines = nmea.epoch_sentences(T0 + dt.timedelta(microseconds=45_000), 46.78, 6.64, 400.0)
    (fix,) = _roundtrip(lines)
    assert fix.utc == "2026-05-05T00:00:00.000Z"


def test_no_fix_epoch_writes_empty_fields() -> None:
    lines = nmea.epoch_sentences(T0, None, None, None, quality=0, sats=0, hdop=None)
    assert "GST" not in "".join(lines)
    (fix,) = _roundtrip(lines)
    assert fix.lat is None and fix.quality == 0 and fix.time == T0


def test_checksum_is_the_xor_of_the_body() -> None:
    assert nmea.checksum("GPGGA,,,,,,0,,,,M,,M,,") == "66"  # from a real Hemisphere log
    with pytest.raises(ValueError):
        nmea.epoch_sentences(dt.datetime(2026, 1, 1), 1.0, 2.0, 3.0)


def test_error_models_are_reproducible_and_sized() -> None:
    m = gnss_errors.metric(5, bias_m=2.0, walk=1.0)
    forward = [m.offset(t) for t in np.arange(0, 300, 0.1)]
    again = gnss_errors.metric(5, bias_m=2.0, walk=1.0)
    backward = [again.offset(t) for t in np.arange(0, 300, 0.1)[::-1]][::-1]
    assert forward == backward, "a pure function of time, whatever the call order"
    h = np.array([math.hypot(e, n) for e, n, _ in forward])
    assert 0.5 < float(np.median(h)) < 5.0 and m.quality == 1
    assert gnss_errors.metric(5, dgps=True).quality == 2

    r = gnss_errors.rtk(1)
    e = np.array([r.offset(t)[:2] for t in np.arange(0, 60, 0.1)])
    assert r.quality == 4 and 0.005 < float(np.std(e)) < 0.03  # about 2 cm
    assert max(r.sigma()) < 0.05

    d = gnss_errors.rtk(1, dropouts=[(10.0, 12.0)])
    assert d.available(9.99) and not d.available(10.0) and not d.available(11.9) and d.available(12.0)
    drops = gnss_errors.random_dropouts(3, 600, per_minute=1.0)
    assert drops and all(0 <= a < b <= 600 for a, b in drops)
    with pytest.raises(ValueError):
        gnss_errors.metric(1, bias_m=-1)


def test_virtual_receiver_log_replays(tmp_path: Path) -> None:
    rx = VirtualReceiver(
        rate_hz=20, errors=gnss_errors.metric(2, dropouts=[(1.0, 1.5)]),
        start=dt.datetime(2026, 5, 4, 10, 0, tzinfo=dt.UTC),
    )  # fmt: skip
    path = tmp_path / "gnss.nmea"
    assert rx.write_log(path, 3.0) == 60
    result = CliRunner().invoke(main, ["gnss", "replay", str(path), "--jsonl"])
    assert result.exit_code == 0, result.output
    *fixes, summary = [json.loads(line) for line in result.stdout.splitlines()]
    assert len(fixes) == 60 and summary["summary"]["checksum"] == 0
    assert sum(f["lat"] is None for f in fixes) == 10, "0.5 s of dropout at 20 Hz"
    assert fixes[0]["utc"] == "2026-05-04T10:00:00.000Z" and fixes[1]["utc"] == "2026-05-04T10:00:00.050Z"
    speed, course = velocity(straight_row(heading_deg=35.0, speed_mps=1.2), 10.0)
    assert abs(speed - 1.2) < 1e-5 and abs(course - 35.0) < 1e-3
    assert all(abs(f["speed_mps"] - 1.2) < 1e-2 for f in fixes if f["lat"] is not None)


def test_trajectory_may_be_any_callable() -> None:
    def circle(t: float) -> tuple[float, float, float]:
        return 46.78 + 1e-4 * math.sin(t / 10), 6.64 + 1e-4 * math.cos(t / 10), 430.0

    rx = VirtualReceiver(circle, rate_hz=1, errors=gnss_errors.ErrorModel(seed=0, quality=4))
    e = rx.epoch(5)
    assert e.reported == pytest.approx(circle(5.0)) and e.truth == circle(5.0)
    with pytest.raises(ValueError):
        VirtualReceiver(rate_hz=50)


def test_sim_url_options() -> None:
    rx, realtime = receiver_from_url("sim://gnss?rate=5&errors=metric&bias=3&seed=2&realtime=0&heading=90")
    assert rx.rate_hz == 5 and rx.errors.quality == 1 and not realtime
    for bad in ("sim://gnss?rate=100", "sim://gnss?colour=red", "sim://camera", "sim://gnss?errors=huge"):
        with pytest.raises(ValueError):
            receiver_from_url(bad)


def test_pty_receiver_unplug_replug_keeps_the_link(tmp_path: Path) -> None:
    pty = PtyReceiver(VirtualReceiver(rate_hz=20), link_dir=tmp_path)
    pty.replug()
    first = Path(pty.port).resolve()
    assert pty.plugged and first.exists()
    pty.unplug()
    assert not pty.plugged and not Path(pty.port).exists()
    pty.replug()
    assert Path(pty.port).exists()
    pty.close()
