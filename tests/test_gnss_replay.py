"""Replay gpsd's regression logs through ``vinemap gnss replay`` and diff the fixes against gpsd's decoding.

For every ``fixtures/gpsd/*.log``: of the epochs (distinct times) where a gpsd TPV carries a time and
mode >= 2, at least 98 % are among our fixes with lat/lon within 1e-7 degrees; no positioned fix of ours
is invented (at a time gpsd decodes, it has gpsd's position; at another time, its position is one gpsd
reports); the garbled logs pass with their bad lines counted.
"""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

import pytest
from click.testing import CliRunner

from device.gnss import PARTITION, parse_lines
from tests.conftest import FIXTURES
from vinemap.cli import main

TOL = 1e-7 + 1e-12  # "equal to 1e-7 degrees"; the 1e-12 absorbs the decimal printing of gpsd's 9 digits
KEYS = {
    "utc", "lat", "lon", "alt", "quality", "sats", "hdop", "speed_mps", "course_deg",
    "sigma_lat_m", "sigma_lon_m", "sigma_alt_m", "date_source",
}  # fmt: skip
ISO_UTC = re.compile(r"\d{4}-\d\d-\d\dT\d\d:\d\d:\d\d\.\d{3}Z")
LOGS = sorted(p.name for p in (FIXTURES / "gpsd").glob("*.log")) if (FIXTURES / "gpsd").is_dir() else ["absent"]


def _replay(log: Path, *extra: str) -> tuple[list[dict[str, Any]], dict[str, int]]:
    result = CliRunner().invoke(main, ["gnss", "replay", str(log), "--jsonl", *extra])
    assert result.exit_code == 0, result.output
    lines = [json.loads(line) for line in result.stdout.splitlines()]
    assert lines and set(lines[-1]) == {"summary"}, "the last line is the summary"
    return lines[:-1], lines[-1]["summary"]


def _gpsd(chk: Path) -> list[dict[str, Any]]:
    records = [json.loads(line) for line in chk.read_text().splitlines() if line.startswith("{")]
    return [r for r in records if r.get("class") == "TPV"]


def _close(fix: dict[str, Any], lat: float, lon: float) -> bool:
    return abs(fix["lat"] - lat) <= TOL and abs(fix["lon"] - lon) <= TOL


@pytest.mark.parametrize("name", LOGS)
def test_replay_matches_gpsd(fixtures: Path, name: str) -> None:
    log = fixtures / "gpsd" / name
    ours, counts = _replay(log)
    tpv = _gpsd(log.with_name(name + ".chk"))

    epochs = {r["time"]: (r["lat"], r["lon"]) for r in tpv if "time" in r and r.get("mode", 0) >= 2}
    no_fix_times = {r["time"] for r in tpv if "time" in r and r.get("mode", 0) < 2} - set(epochs)
    positions = [(r["lat"], r["lon"]) for r in tpv if r.get("mode", 0) >= 2 and "lat" in r]
    by_utc = {f["utc"]: f for f in ours}

    found = [t for t, (lat, lon) in epochs.items() if by_utc.get(t, {}).get("lat") is not None
             and _close(by_utc[t], lat, lon)]  # fmt: skip
    if epochs:
        assert len(found) >= 0.98 * len(epochs), f"{name}: {len(found)}/{len(epochs)} gpsd epochs found"

    for fix in ours:
        assert set(fix) == KEYS
        assert ISO_UTC.fullmatch(fix["utc"]) and fix["date_source"] == "gnss", f"{name}: {fix}"
        if fix["lat"] is None:
            assert fix["lon"] is None and fix["alt"] is None
            continue
        if fix["utc"] in epochs:
            assert _close(fix, *epochs[fix["utc"]]), f"{name}: {fix} differs from gpsd {epochs[fix['utc']]}"
        else:
            assert fix["utc"] not in no_fix_times, f"{name}: invented fix {fix} where gpsd has none"
            assert any(_close(fix, lat, lon) for lat, lon in positions), f"{name}: invented fix {fix}"

    assert counts["frames"] == counts["header"] + counts["garbage"] + counts["sentences"]
    assert counts["sentences"] == sum(counts[k] for k in PARTITION)
    assert counts["fixes"] == len(ours)
    assert counts["fixes_no_position"] == sum(f["lat"] is None for f in ours)


def test_garbled_and_truncated_logs_are_counted(fixtures: Path) -> None:
    _, cold = _replay(fixtures / "gpsd" / "gp-320fw-2019-04-07-coldboot.log")
    assert cold["checksum"] >= 10 and cold["truncated"] >= 3 and cold["garbage"] >= 1
    _, ublox = _replay(fixtures / "gpsd" / "ublox-8.log")
    assert ublox["garbage"] >= 1, "the binary UBX noise before the first $"
    assert ublox["truncated"] >= 1, "the incomplete last line"
    assert ublox["header"] >= 5


def test_demo_mode_is_counted_and_no_fix(fixtures: Path) -> None:
    log = fixtures / "gpsd" / "garmin-geko201.log"
    ours, counts = _replay(log)
    assert counts["demo_mode"] > 0 and counts["proprietary"] > 0
    assert ours and all(f["lat"] is None and f["quality"] == 8 for f in ours)
    kept, _ = _replay(log, "--accept-simulated")
    assert all(f["lat"] is not None and f["quality"] == 8 for f in kept)


def test_both_decoders_agree_on_every_log(fixtures: Path) -> None:
    for log in sorted((fixtures / "gpsd").glob("*.log")):
        fast, c_fast = parse_lines(log.open("rb"), engine="fast")
        ref, c_ref = parse_lines(log.open("rb"), engine="pynmea2")
        assert fast == ref, log.name
        assert c_fast["parsed"] == c_ref["parsed"] and c_fast["fixes"] == c_ref["fixes"], log.name


def test_pynmea2_malformed_examples(fixtures: Path) -> None:
    ours, counts = _replay(fixtures / "pynmea2" / "data.log")
    assert counts["garbage"] == 1  # "foobar"
    assert counts["unknown"] >= 2  # RTE, MWV from an "II" talker
    assert counts["sentences"] == sum(counts[k] for k in PARTITION)
    # no date anywhere in that log: its one epoch is dated from the host clock, and says so
    assert len(ours) == 1 and ours[0]["utc"].endswith("T18:43:53.070Z") and ISO_UTC.fullmatch(ours[0]["utc"])
    assert ours[0]["date_source"] == "host" and counts["host_dated"] == 1
    assert abs(ours[0]["lat"] - -(19 + 29.045 / 60)) < 1e-12 and abs(ours[0]["lon"] - (24 + 10.506 / 60)) < 1e-12


def test_replay_writes_the_logbook(fixtures: Path, tmp_path: Path) -> None:
    from logbook.db import connect

    db = tmp_path / "replay.sqlite"
    result = CliRunner().invoke(main, ["gnss", "replay", str(fixtures / "gpsd" / "nmea-rtk.log"), "--db", str(db)])
    assert result.exit_code == 0, result.output
    summary = json.loads(result.stdout.splitlines()[-1])["summary"]
    conn = connect(db, readonly=True)
    rows = conn.execute("SELECT utc, quality, sentences FROM gnss_fixes ORDER BY id").fetchall()
    assert len(rows) == summary["fixes"] == 122
    assert {r["quality"] for r in rows} >= {2, 4}, "the log goes from DGPS to RTK fixed"
    assert rows[0]["utc"] == "2020-03-18T13:28:19.600Z" and rows[0]["sentences"] == 2
    stats = dict(conn.execute("SELECT kind, count FROM gnss_stats").fetchall())
    assert stats["parsed"] == summary["parsed"] and stats["fixes"] == 122
