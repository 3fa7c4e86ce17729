"""The real driver against the virtual receiver on a pty, logging into a real SQLite file; unplug, replug."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from pathlib import Path

import pytest

from device.gnss import Fix, Gap, GnssError, GnssReceiver
from logbook.db import Logbook, connect
from logbook.gnss import FixLogger, fixes, gaps, stats
from logbook.times import utc_iso
from sim.gnss import PtyReceiver, VirtualReceiver
from sim.gnss_errors import metric


def wait_for(predicate: Callable[[], bool], timeout: float = 10.0) -> None:
    """Poll a condition that has no event of its own (what a pty has written, what a reader has seen)."""
    deadline = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError("condition not met in time")
        time.sleep(0.01)


class Recorder:
    """The callbacks the daemon would pass: log each fix and gap, and let the test wait on them."""

    def __init__(self, fixlog: FixLogger) -> None:
        self.fixlog = fixlog
        self.fixes: list[Fix] = []
        self.gap = threading.Event()
        self.states: list[tuple[bool, float]] = []
        self.lock = threading.Lock()

    def on_fix(self, fix: Fix) -> None:
        self.fixlog.add(fix)
        with self.lock:
            self.fixes.append(fix)

    def on_gap(self, gap: Gap) -> None:
        self.fixlog.gap(gap)
        self.gap.set()

    def on_state(self, connected: bool) -> None:
        self.states.append((connected, time.monotonic()))

    def count(self) -> int:
        with self.lock:
            return len(self.fixes)


def test_unplug_replug_reconnects_records_the_gap_and_loses_nothing_after(tmp_path: Path) -> None:
    db = tmp_path / "logbook.sqlite"
    sim = PtyReceiver(VirtualReceiver(rate_hz=20, errors=metric(4)), link_dir=tmp_path).start()
    book = Logbook(db)
    fixlog = FixLogger(book)
    rec = Recorder(fixlog)
    rx = GnssReceiver(
        sim.port, on_fix=rec.on_fix, on_gap=rec.on_gap, on_state=rec.on_state,
        reconnect_min_s=0.05, reconnect_max_s=0.2,
    )  # fmt: skip
    try:
        rx.start()
        assert rx.wait_connected(5.0)
        wait_for(lambda: rec.count() >= 15)

        sim.unplug()  # mid-stream, like a pulled cable
        wait_for(lambda: not rx.connected)
        dropped = len(sim.written())
        wait_for(lambda: len(sim.written()) >= dropped + 6)  # epochs pass while nobody listens
        assert rx.counts["reconnects"] == 0
        sim.replug()
        assert rec.gap.wait(5.0)
        assert rx.connected and rx.connected_mono is not None
        reconnected = rx.connected_mono
        wait_for(lambda: sum(w.mono > reconnected for w in sim.written()) >= 15)

        sim.stop()  # silence on a plugged line: the idle flush hands over the last epoch
        last = sim.written()[-1]
        wait_for(lambda: rx.latest is not None and rx.latest.utc == last.utc)
    finally:
        rx.close()
        fixlog.close(rx.counts)
        book.close()
        sim.close()

    conn = connect(db, readonly=True)
    rows = fixes(conn, fixlog.session)
    logged = [r["utc"] for r in rows]
    assert len(logged) == len(set(logged)), "one row per epoch"
    assert logged == sorted(logged)
    assert all(r["lat"] is not None and r["quality"] == 1 and r["sigma_lat_m"] for r in rows)
    assert all(r["recv_wall"].endswith("Z") and r["sentences"] == 4 for r in rows)

    written = sim.written()
    after = [w.utc for w in written if w.written and w.mono > reconnected]
    missing_after = sorted(set(after) - set(logged))
    assert not missing_after, f"fixes lost after the reconnect: {missing_after}"

    first_connect = rec.states[0][1]
    before = [w.utc for w in written if w.written and first_connect < w.mono < reconnected]
    assert len(set(before) - set(logged)) <= 2, "at most the epochs in flight at the unplug"
    assert not any(w.written for w in written if w.utc not in logged and w.mono > reconnected)

    (gap,) = gaps(conn, fixlog.session)
    assert gap["duration_s"] > 0 and gap["url"] == sim.port and gap["attempts"] >= 1
    assert gap["last_fix_utc"] in logged
    s = stats(conn, fixlog.session)
    assert s["reconnects"] == 1 and s["gaps"] == 1 and s["fixes"] == len(rows)
    assert s["checksum"] == s["malformed"] == 0


def test_absent_port_is_retried_until_it_appears(tmp_path: Path) -> None:
    sim = PtyReceiver(VirtualReceiver(rate_hz=20), link_dir=tmp_path)
    got = threading.Event()
    rx = GnssReceiver(sim.port, on_fix=lambda f: got.set(), reconnect_min_s=0.05, reconnect_max_s=0.1)
    try:
        rx.start()  # the receiver is not plugged in yet: no exception, the thread keeps trying
        assert not rx.connected and rx.last_error
        sim.start()
        assert got.wait(5.0) and rx.connected
    finally:
        rx.close()
        sim.close()
    rx.close()  # safe twice


def test_sim_url_through_the_driver() -> None:
    got: list[Fix] = []
    done = threading.Event()

    def on_fix(fix: Fix) -> None:
        got.append(fix)
        if len(got) >= 5:
            done.set()

    with GnssReceiver("sim://gnss?rate=20&errors=rtk&seed=1", on_fix=on_fix):
        assert done.wait(5.0)
    fix = got[0]
    assert fix.quality == 4 and abs(fix.lat - 46.78) < 1e-3 and abs(fix.lon - 6.64) < 1e-3  # type: ignore[operator]
    assert fix.time is not None and fix.sigma_lat_m == 0.014
    assert all(b.recv_mono >= a.recv_mono for a, b in zip(got, got[1:], strict=False))


def test_bad_url_is_a_clear_error() -> None:
    from device.errors import DeviceError

    with pytest.raises(DeviceError, match="nosuch"):  # GnssError is one of the drivers' errors
        GnssReceiver("nosuch://x").start()
    with pytest.raises(GnssError, match="option"):
        GnssReceiver("sim://gnss?colour=red").start()


def test_socket_url_reconnects_when_the_server_comes_back() -> None:
    """socket:// (an NMEA-over-TCP bridge): the peer closing is a lost port, its return a reconnect."""
    import socket

    server = socket.create_server(("127.0.0.1", 0))
    port = server.getsockname()[1]
    rx_sim = VirtualReceiver(rate_hz=20)
    got: list[Fix] = []
    stop = threading.Event()
    sent: list[str] = []

    def serve() -> None:
        k = 0
        for target in (5, 10):  # two connections: the second after the driver reconnects
            conn, _ = server.accept()
            with conn:
                while len(got) < target and not stop.is_set():  # stream, as a bridge does, at 20 Hz
                    epoch = rx_sim.epoch(k)
                    conn.sendall(epoch.data)
                    sent.append(utc_iso(epoch.time))
                    k += 1
                    stop.wait(0.05)
        server.close()

    thread = threading.Thread(target=serve, daemon=True)
    thread.start()
    gap = threading.Event()
    rx = GnssReceiver(
        f"socket://127.0.0.1:{port}", on_fix=got.append, on_gap=lambda g: gap.set(),
        reconnect_min_s=0.05, reconnect_max_s=0.1,
    )  # fmt: skip
    try:
        rx.start()
        assert gap.wait(10.0)
        wait_for(lambda: len(got) >= 10)
    finally:
        stop.set()
        rx.close()
        thread.join(5.0)
    utcs = [f.utc for f in got]
    assert utcs == sorted(set(utcs)) and set(utcs) <= set(sent)
    assert rx.counts["reconnects"] == 1 and all(f.has_position for f in got)


def test_spy_url_logs_the_traffic(tmp_path: Path) -> None:
    spy_log = tmp_path / "spy.txt"
    done = threading.Event()
    got: list[Fix] = []

    def on_fix(fix: Fix) -> None:
        got.append(fix)
        if len(got) >= 3:
            done.set()

    sim = PtyReceiver(VirtualReceiver(rate_hz=20), link_dir=tmp_path)
    with sim, GnssReceiver(f"spy://{sim.port}?file={spy_log}", on_fix=on_fix):
        assert done.wait(5.0)
    assert "GGA" in spy_log.read_text()


def test_log_command_until_its_duration(tmp_path: Path) -> None:
    import json

    from click.testing import CliRunner

    from vinemap.cli import main

    db = tmp_path / "log.sqlite"
    result = CliRunner().invoke(
        main, ["gnss", "log", "--port", "sim://gnss?rate=20&errors=metric", "--db", str(db), "--duration", "1",
               "--baudrate", "9600"],
    )  # fmt: skip
    assert result.exit_code == 0, result.output
    out = json.loads(result.stdout.splitlines()[-1])
    conn = connect(db, readonly=True)
    rows = fixes(conn, out["session"])
    assert len(rows) == out["summary"]["fixes"] >= 10
    assert stats(conn, out["session"])["parsed"] == out["summary"]["parsed"]
    assert "connected" in result.stderr
