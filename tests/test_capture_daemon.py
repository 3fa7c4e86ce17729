"""The capture daemon against the virtual Sequoia and a virtual receiver on a pty (time-scaled rows)."""

from __future__ import annotations

import contextlib
import datetime as dt
import hashlib
import json
import os
import sqlite3
import subprocess
import time
from pathlib import Path

import pytest

from bench.support.capture_rig import Row, rig, wait_until
from capture.control import ControlClient, ControlError
from capture.machine import TRANSITIONS, CaptureError, State, StateMachine, TransitionError
from capture.position import fix_at
from capture.recorder import band_of
from device.gnss import Fix


# -- pure parts ------------------------------------------------------------------------------------------
def test_state_machine_allows_only_listed_transitions() -> None:
    seen = []
    sm = StateMachine(seen.append)
    with pytest.raises(TransitionError):
        sm.to(State.RECORDING)
    for new in (State.STARTING, State.RECORDING, State.FINISHING, State.IDLE, State.STARTING, State.ERROR,
                State.IDLE):  # fmt: skip
        sm.to(new, f"to {new}")
    assert [(t.old, t.new) for t in seen][:4] == [
        (State.IDLE, State.STARTING), (State.STARTING, State.RECORDING),
        (State.RECORDING, State.FINISHING), (State.FINISHING, State.IDLE),
    ]  # fmt: skip
    assert sm.state == State.IDLE and seen[-1].message == "to idle"
    assert all(State.ERROR in TRANSITIONS[s] for s in (State.STARTING, State.RECORDING, State.FINISHING))
    assert TRANSITIONS[State.IDLE] == {State.STARTING}


def _fix(mono: float, lat: float | None, lon: float | None = 6.64, q: int = 4) -> Fix:
    t = dt.datetime(2026, 5, 4, 10, 0, tzinfo=dt.UTC) + dt.timedelta(seconds=mono)
    return Fix(
        utc=t.isoformat(), time=t, lat=lat, lon=lon if lat is not None else None, alt=400.0 if lat else None,
        quality=q if lat is not None else 0, sats=12, hdop=0.8, speed_mps=1.0, course_deg=0.0,
        sigma_lat_m=0.01, sigma_lon_m=0.02, sigma_alt_m=0.03, recv_mono=mono, recv_wall=t.isoformat(),
    )  # fmt: skip


def test_fix_at_interpolates_extrapolates_and_knows_a_loss() -> None:
    fixes = [_fix(10.0, 46.0), _fix(10.1, 46.0001), _fix(10.2, 46.0002)]
    f = fix_at(fixes, 10.125, 0.5)
    assert f.method == "interpolated" and f.lat == pytest.approx(46.000125) and f.age_s == pytest.approx(0.025)
    assert f.quality == 4 and f.sigma_h_m == pytest.approx((0.01**2 + 0.02**2) ** 0.5)
    f = fix_at(fixes, 10.25, 0.5)
    assert f.method == "extrapolated" and f.lat == pytest.approx(46.00025) and f.age_s == pytest.approx(0.05)
    assert fix_at(fixes, 11.0, 0.5).method == "nearest"
    lost = [*fixes, _fix(10.3, None)]
    f = fix_at(lost, 10.35, 0.5)
    assert f.method == "lost" and f.quality == 0 and f.lat == pytest.approx(46.0002)
    gap = [_fix(10.0, 46.0), _fix(14.0, 46.001)]  # no interpolation across a 4 s hole
    assert fix_at(gap, 12.0, 0.5, max_span_s=1.0).method == "nearest"
    assert fix_at([], 1.0, 0.5).method == "none"


def test_gnss_grade_is_the_best_quality_seen() -> None:
    from logbook.acquisitions import gnss_grade

    assert gnss_grade({1, 4, 0}) == "rtk" and gnss_grade({5}) == "rtk" and gnss_grade({2, 1}) == "dgps"
    assert gnss_grade({1}) == "gps" and gnss_grade({0, None, 8}) == "none" and gnss_grade(set()) == "none"


def test_band_of_file_names() -> None:
    assert band_of("IMG_180101_120000_0001_RGB.JPG") == "RGB"
    assert band_of("IMG_180101_120000_0001_nir.tif") == "NIR"


def _sha(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def _check_files(r, images) -> None:
    for im in images:
        assert im["downloaded"] == 1, im["name"]
        data = (r.daemon.data_dir / im["path"]).read_bytes()
        assert len(data) == im["size"] and _sha(data) == im["sha256"] == _sha(r.vs.file_bytes(im["name"]))


# -- the daemon on the rig -------------------------------------------------------------------------------
def test_short_row_through_the_control_socket() -> None:
    row = Row(length_m=15, scale=2.0)  # x2: a busy 2-core host still triggers within half a spacing
    with rig(row) as r:
        client = ControlClient(r.daemon.settings.socket)
        assert client.status()["state"] == "idle"
        reply = client.start(row="7")
        assert reply["state"] == "recording" and reply["acquisition"]["role"] == "reference"
        with pytest.raises(ControlError, match="cannot start"):
            client.start(row="7")
        r.drive()
        stopped = client.stop()
        assert stopped["state"] in ("finishing", "idle")
        wait_until(lambda: client.status()["state"] == "idle", 30, "the acquisition to close")
        st = client.status()
        caps, images = r.captures(), r.images()
        db = r.db()
        acq = db.execute("SELECT * FROM acquisitions").fetchone()
        job = db.execute("SELECT state FROM jobs WHERE acquisition_id=?", (acq["id"],)).fetchone()
        db.close()
        expected = 15 / 0.5 + 1
        assert abs(len(caps) - expected) <= 1, str([(round(r.feed.truth(c["trigger_mono"]), 2), c["trigger_reason"]) for c in caps])
        assert [c["seq"] for c in caps] == list(range(len(caps)))
        assert all(c["objects"] == 5 and c["state"] == "downloaded" for c in caps)
        assert len(images) == 5 * len(caps) and {im["band"] for im in images} == {"RGB", "GRE", "RED", "REG", "NIR"}
        _check_files(r, images)
        assert all(im["path"].startswith(acq["uuid"] + "/") for im in images)
        assert acq["state"] == "closed" and acq["row"] == "7" and job["state"] == "queued"
        assert acq["gnss_grade"] == "rtk" and acq["stopped_at"] and acq["closed_at"]
        c = caps[len(caps) // 2]
        assert c["fix_quality"] == 4 and c["fix_age_s"] < 0.1 and c["transaction_id"] > 0
        assert len(json.loads(c["sunshine"])) == 8 and c["status_mask"] is not None
        assert len(json.loads(c["temperatures"])) >= 1 and len(json.loads(c["angles"])) == 3
        assert c["trigger_wall"].endswith("Z") and c["camera_time"]
        states = [json.loads(e["data"])["to"] for e in r.events("capture", "state")]
        assert states == ["starting", "recording", "finishing", "idle"]
        assert st["trigger"]["latency_p99_ms"] is not None and st["downloads"]["files"] == len(images)


def test_start_refused_without_camera_then_error_acknowledged() -> None:
    def no_camera():
        from device.errors import DeviceNotFound

        raise DeviceNotFound("no Sequoia on the bus")

    with rig(Row(length_m=5), open_camera=no_camera, start_timeout_s=0.2, ready_timeout_s=0.3) as r:
        with pytest.raises(CaptureError, match="camera not connected.*no Sequoia"):
            r.daemon.start_recording("1")
        assert r.daemon.sm.state == State.ERROR and "camera not connected" in r.daemon.sm.message
        r.daemon.stop_recording()
        assert r.daemon.sm.state == State.IDLE
        with pytest.raises(CaptureError, match="not recording"):
            r.daemon.stop_recording()
        with pytest.raises(CaptureError, match="role"):
            r.daemon.start_recording("1", "sideways")


def test_camera_unplugged_mid_row_reconnects_and_records_the_gap() -> None:
    row = Row(length_m=32)
    away_s = 5.0 / row.scale  # 5 s of the unscaled row
    with rig(row) as r:
        r.daemon.start_recording("3", "target")
        r.drive(until_m=11)
        before = len(r.captures())
        r.vs.unplug()
        t_unplug = time.monotonic()
        wait_until(lambda: not r.daemon.link.connected, 5, "the daemon to notice")
        time.sleep(away_s)  # the cable stays out this long: a duration, not a condition
        r.vs.replug()
        wait_until(lambda: r.daemon.link.connected, 10, "the camera to come back")
        r.drive()
        r.finish()
        caps, images = r.captures(), r.images()
        gaps = r.events("camera", "gap")
        assert len(gaps) == 1, [e["message"] for e in r.events()]
        gap = json.loads(gaps[0]["data"])
        assert away_s * 0.9 <= gap["duration_s"] <= away_s + 2.0
        # the row went on while the camera was away: about 5 s x 1.25 m/s / 0.5 m triggers were missed
        assert gap["missed_triggers"] >= 5
        after = [c for c in caps if c["trigger_mono"] > t_unplug + gap["duration_s"]]
        assert before >= 20 and len(after) >= 20
        assert r.daemon.acq is None and r.daemon.sm.state == State.IDLE
        stop = json.loads(r.events("capture", "stop")[0]["data"])
        assert stop["missed_triggers"] == gap["missed_triggers"]
        # the camera keeps its files across the replug: every announced file came down, checksums right
        _check_files(r, images)
        truth = [r.feed.truth(c["trigger_mono"]) for c in caps]
        hole = max(b - a for a, b in zip(truth, truth[1:], strict=False))
        assert hole >= away_s * 1.0 * row.scale * 0.8  # the gap shows in the track, nothing invented


def test_garbage_on_the_gnss_line_and_a_lost_fix(tmp_path: Path) -> None:
    row = Row(length_m=30)
    with rig(row, tmp=tmp_path) as r:
        r.daemon.start_recording("5")
        r.feed.go()
        for _ in range(10):
            r.feed.garbage(b"\x00\xff\xfe$GPGGA,12,garbage*7Z\r\n\x13\x37 noise $GNRMC,,V,,,,,,,,,,N*00\r\n")
            time.sleep(0.05)  # spread over the row: the receiver's pace, not a condition
        r.drive(until_m=10)
        r.feed.lose_fix(2.0 / row.scale)  # 2 s of the unscaled row without a fix
        r.drive(until_m=20)
        for _ in range(5):
            r.feed.garbage(b"$GNGGA,\xc3\x28,broken,line,without,checksum\r\n" + os.urandom(64))
            time.sleep(0.02)
        r.drive()
        r.finish()
        caps = r.captures()
        reasons = [c["trigger_reason"] for c in caps]
        assert reasons.count("time") >= 2 and reasons.count("distance") >= 40
        lost_caps = [c for c in caps if c["trigger_reason"] == "time"]
        assert all(c["fix_quality"] == 0 and c["fix_age_s"] > 0 for c in lost_caps)
        assert [e["kind"] for e in r.events("gnss") if e["kind"] in ("fix_lost", "fix_back")] == ["fix_lost", "fix_back"]
        counts = r.daemon.gnss.counts
        assert counts["garbage"] + counts["checksum"] + counts["malformed"] + counts["truncated"] > 0
        assert r.daemon.sm.state == State.IDLE and r.daemon.gnss.connected
        stop = json.loads(r.events("capture", "stop")[0]["data"])
        assert stop["trigger_counts"]["time"] == reasons.count("time") and stop["trigger_counts"]["fix_lost"] == 1
    # the counts by kind reach the logbook (written every 5 s and at shutdown)
    with sqlite3.connect(tmp_path / "logbook.sqlite") as db:
        stats = dict(db.execute("SELECT kind, count FROM gnss_stats").fetchall())
    assert stats["garbage"] == counts["garbage"] and stats["fixes"] > 100


def test_interrupted_downloads_resume_in_the_next_daemon(tmp_path: Path) -> None:
    from device.ptp import OperationCode

    row = Row(length_m=8)
    # downloads after Stop, so the first GetPartialObject is the first chunk of the first file: the cable
    # comes out 2000 bytes into its second chunk
    with rig(row, tmp=tmp_path, download="after") as a:
        a.daemon.start_recording("9")
        a.drive()
        assert a.daemon.downloader.stats.files == 0
        a.vs.unplug(on_operation=OperationCode.GetPartialObject, after_in_bytes=16 * 1024 + 2000)
        a.daemon.stop_recording()
        assert a.daemon.sm.state == State.FINISHING
        wait_until(lambda: not a.daemon.link.connected, 10, "the unplug to strike")
        first = a.images()
        committed = a.captures()
    # daemon A is gone (a shutdown while finishing: the acquisition is interrupted, resumable)
    parts = sorted((tmp_path / "data").rglob("*.part"))
    assert [p.name for p in parts] == [first[0]["name"] + ".part"]
    assert parts[0].stat().st_size == 16 * 1024  # whole chunks only
    pending = [im for im in first if not im["downloaded"]]
    assert pending
    a.vs.replug()
    with rig(row, tmp=tmp_path, reuse=a) as b:
        db = b.db()
        acq = db.execute("SELECT * FROM acquisitions").fetchone()
        db.close()
        assert acq["state"] == "interrupted" and "resumable" in acq["state_message"]
        wait_until(lambda: all(im["downloaded"] for im in b.images()), 60, "the pending files")
        assert b.daemon.downloader.stats.resumed == 1
        images = b.images()
        _check_files(b, images)
        def record(c) -> dict:
            return {k: c[k] for k in c.keys() if k != "state"}  # noqa: SIM118 (sqlite3.Row iterates values)

        assert [record(c) for c in b.captures()] == [record(c) for c in committed]  # untouched by the restart
        assert not list((tmp_path / "data").rglob("*.part"))
        # resume the row itself: same acquisition, capture numbers go on
        reply = b.daemon.start_recording(resume=True)
        assert reply["acquisition"]["id"] == acq["id"] and reply["acquisition"]["resumed"]
        b.drive(until_m=3)
        b.finish()
        caps = b.captures()
        assert [c["seq"] for c in caps] == list(range(len(caps))) and len(caps) > len(committed)
        db = b.db()
        final = db.execute("SELECT state FROM acquisitions").fetchone()
        db.close()
        assert final["state"] == "closed"
        _check_files(b, b.images())


@contextlib.contextmanager
def small_disk(path: Path, size: str):
    """A tmpfs of ``size`` at ``path`` (root only); skips with the reason where mounting is refused."""
    path.mkdir(parents=True, exist_ok=True)
    res = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(path)],
                         capture_output=True, text=True)  # fmt: skip
    if res.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs ({res.stderr.strip() or res.returncode}): disk-full needs root")
    try:
        yield path
    finally:
        subprocess.run(["umount", "-l", str(path)], check=False)


def _integrity(tmp: Path) -> str:
    with contextlib.closing(sqlite3.connect(tmp / "logbook.sqlite")) as db:
        return db.execute("PRAGMA integrity_check").fetchone()[0]


@pytest.mark.parametrize("min_free_mb", [0.5, 0.0], ids=["free-space-guard", "ENOSPC"])
def test_disk_full_stops_recording_cleanly(tmp_path: Path, min_free_mb: float,
                                          monkeypatch: pytest.MonkeyPatch) -> None:  # fmt: skip
    row = Row(length_m=15)  # 2 MB hold ~14 captures (7 m)
    if not min_free_mb:
        # the downloader's space check blind (as with another writer filling the disk between its check and
        # the write): the write itself hits ENOSPC on the real tmpfs
        import capture.downloader

        monkeypatch.setattr(capture.downloader, "free_bytes", lambda path: 1 << 40)
    with small_disk(tmp_path / "data", "2m"), rig(row, tmp=tmp_path, min_free_mb=min_free_mb) as r:
        r.daemon.start_recording("11")
        r.feed.go()
        assert r.daemon.sm.wait_for({State.ERROR}, 60), r.daemon.status_line()
        st = r.daemon.status()
        assert st["state"] == "error" and "disk full" in st["message"] and "disk full" in st["status"]
        at_error = r.captures()
        images = r.images()
        r.drive()  # the row goes on: nothing more is recorded
        key = ("id", "seq", "trigger_mono", "transaction_id")
        assert [tuple(c[k] for k in key) for c in r.captures()] == [tuple(c[k] for k in key) for c in at_error]
        db = r.db()
        acq = db.execute("SELECT * FROM acquisitions").fetchone()
        db.close()
        assert acq["state"] == "error" and "disk full" in acq["state_message"]
        assert r.events("disk", "full") and r.events("capture", "state")[-1]["message"].startswith("recording -> error")
        done = [im for im in images if im["downloaded"]]
        assert len(done) >= 20
        _check_files(r, done)  # what was committed is intact
        assert not [p for p in (tmp_path / "data").rglob("*") if p.is_file() and not p.name.endswith(".part")
                    and p.relative_to(tmp_path / "data").as_posix() not in {im["path"] for im in done}]
        with pytest.raises(CaptureError, match="disk full"):  # a new start is refused while it stays full
            r.daemon.start_recording("12")
    assert _integrity(tmp_path) == "ok"


def test_systemd_ready_status_and_watchdog_only_while_every_loop_lives(monkeypatch: pytest.MonkeyPatch) -> None:
    import socket
    import tempfile
    import threading

    path = str(Path(tempfile.mkdtemp(prefix="vmsd")) / "notify")
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(path)
    sock.settimeout(5)
    monkeypatch.setenv("NOTIFY_SOCKET", path)
    monkeypatch.setenv("WATCHDOG_USEC", "600000")  # pings every 0.3 s
    monkeypatch.delenv("WATCHDOG_PID", raising=False)

    def recv_until(pred, timeout=10.0) -> list[str]:
        got, deadline = [], time.monotonic() + timeout
        while time.monotonic() < deadline:
            msg = sock.recv(4096).decode()
            got.append(msg)
            if pred(msg):
                return got
        raise AssertionError(f"not seen in {got}")

    with rig(Row(length_m=5)) as r:
        ready = recv_until(lambda m: m.startswith("READY=1"))[-1]
        assert "STATUS=idle" in ready and "camera ok" in ready
        recv_until(lambda m: m == "WATCHDOG=1")
        r.daemon.start_recording("2")
        seen = recv_until(lambda m: m.startswith("STATUS=recording"))
        assert any(m.startswith("STATUS=starting") for m in seen)
        # wedge one loop (the logbook writer): the pings stop until it lives again
        gate = threading.Event()
        r.daemon.logbook.submit(lambda conn: gate.wait(10))
        wait_until(lambda: r.daemon.watchdog.withheld > 0, 10, "the watchdog to withhold its ping")
        assert "logbook" in r.daemon.watchdog.stale()
        sock.settimeout(0.1)
        with contextlib.suppress(TimeoutError):
            while True:
                sock.recv(4096)  # drain what was sent before the wedge
        time.sleep(0.7)  # more than two ping periods: none may come while wedged
        wedged = []
        with contextlib.suppress(TimeoutError):
            while True:
                wedged.append(sock.recv(4096).decode())
        assert "WATCHDOG=1" not in wedged, wedged
        gate.set()
        sock.settimeout(5)
        recv_until(lambda m: m == "WATCHDOG=1")
        r.daemon.stop_recording()
        recv_until(lambda m: m.startswith("STATUS=idle"))
    sock.close()


def test_button_starts_and_stops(tmp_path: Path) -> None:
    from capture.button import EV_KEY, encode

    fifo = tmp_path / "event7"
    os.mkfifo(fifo)
    with rig(Row(length_m=5), button_device=str(fifo), button_key="KEY_F5") as r:
        fd = os.open(fifo, os.O_WRONLY)
        try:
            os.write(fd, encode(EV_KEY, 63, 1) + encode(EV_KEY, 63, 0))  # KEY_F5
            assert r.daemon.sm.wait_for({State.RECORDING}, 10)
            r.drive()
            time.sleep(0.6)  # the key's debounce (0.5 s) since the first press
            os.write(fd, encode(EV_KEY, 63, 1) + encode(EV_KEY, 63, 0))
            assert r.daemon.sm.wait_for({State.IDLE}, 30)
        finally:
            os.close(fd)
        assert len(r.captures()) >= 5 and r.daemon.last_acq["state"] == "closed"


@pytest.mark.parametrize("geotag", [True, False], ids=["firmware-with-SetGeotag", "firmware-1.2.0"])
def test_gnss_time_to_the_camera_clock_and_geotags_where_supported(geotag: bool) -> None:
    from device.ptp import OperationCode

    wrong = dt.datetime(2019, 1, 1, tzinfo=dt.UTC)  # the camera's clock after a flat battery
    with rig(Row(length_m=6), camera={"geotag": geotag, "start_time": wrong}) as r:
        r.daemon.start_recording("1")
        gnss = r.daemon.gnss_now()
        assert gnss is not None and abs((r.vs.now() - gnss).total_seconds()) <= 0.55  # nearest second at once
        # then to the millisecond, at a whole GNSS second (PTP DateTime has whole seconds)
        wait_until(lambda: abs((r.vs.now() - r.daemon.gnss_now()).total_seconds()) < 0.05, 3, "a precise clock")
        r.drive()
        r.finish()
        caps = r.captures()
        sent = [op for op, _tid, _p in r.vs.commands]
        if geotag:
            assert len(r.vs.geotags) == len(caps) and sent.count(OperationCode.SetGeotag) == len(caps)
            g, c = r.vs.geotags[-1], caps[-1]
            assert abs(g.latitude_e7 / 1e7 - c["lat"]) < 1e-5 and abs(g.longitude_e7 / 1e7 - c["lon"]) < 1e-5
        else:
            assert r.vs.geotags == [] and OperationCode.SetGeotag not in sent
        assert all(c["camera_time"].startswith(gnss.strftime("%Y%m%d")) for c in caps)
