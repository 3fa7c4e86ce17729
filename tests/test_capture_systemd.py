"""systemd integration: unit files verify, sd_notify datagrams on a real socket, the watchdog rule."""

from __future__ import annotations

import os
import re
import shutil
import socket
import subprocess
import sys
from pathlib import Path

import pytest

from capture.systemd import Notifier, Watchdog, watchdog_period_s

ROOT = Path(__file__).resolve().parents[1]
UNITS = ["vinemap-capture.service", "vinemap-worker.service"]


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze absent")
def test_units_verify(tmp_path: Path) -> None:
    # ExecStart must name an executable for verify: point it at this checkout's entry point
    exe = Path(sys.executable).with_name("vinemap")
    if not exe.exists():
        pytest.skip(f"{exe} not installed (pip install -e .)")
    units = [*UNITS, *(p.name for p in (ROOT / "systemd").glob("*.service") if p.name not in UNITS)]
    for name in units:
        text = (ROOT / "systemd" / name).read_text()
        (tmp_path / name).write_text(text.replace("/opt/vinemap/.venv/bin/vinemap", str(exe)))
    res = subprocess.run(
        ["systemd-analyze", "verify", *(str(tmp_path / n) for n in units)],
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    # verify exits 0 on unknown keys and bad values: any complaint about our files is a failure too
    ours = [ln for ln in (res.stdout + res.stderr).splitlines() if str(tmp_path) in ln or ".service" in ln]
    assert res.returncode == 0 and not ours, res.stdout + res.stderr


def test_capture_unit_is_notify_with_watchdog() -> None:
    text = (ROOT / "systemd" / "vinemap-capture.service").read_text()
    assert re.search(r"^Type=notify$", text, re.M)
    assert re.search(r"^WatchdogSec=\d+", text, re.M)
    assert re.search(r"^ExecStart=\S+/vinemap capture run$", text, re.M)
    worker = (ROOT / "systemd" / "vinemap-worker.service").read_text()
    assert re.search(r"^ExecStart=\S+/vinemap worker run$", worker, re.M)


def test_udev_rule_matches_the_sequoia() -> None:
    text = (ROOT / "systemd" / "99-vinemap-sequoia.rules").read_text()
    rules = [ln for ln in text.splitlines() if ln.strip() and not ln.startswith("#")]
    pair = re.compile(r'^\s*([A-Z_]+(?:\{[^}]+\})?)\s*(==|!=|\+=|-=|:=|=)\s*"([^"]*)"\s*$')
    labels, gotos = set(), set()
    for line in rules:
        for item in line.split(", "):
            m = pair.match(item)
            assert m, f"not KEY op \"value\": {item!r} in {line!r}"
            key, _, value = m.groups()
            if key == "LABEL":
                labels.add(value)
            if key == "GOTO":
                gotos.add(value)
    assert gotos <= labels
    assert any('ATTR{idVendor}=="19cf"' in ln and 'ATTR{idProduct}=="5039"' in ln and "MODE=" in ln for ln in rules)
    assert any("SYSTEMD_WANTS" in ln and "vinemap-capture.service" in ln for ln in rules)


def _listener(tmp_path: Path) -> tuple[socket.socket, str]:
    path = str(tmp_path / "notify.sock")
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(path)
    sock.settimeout(2)
    return sock, path


def test_notify_datagrams(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    sock, path = _listener(tmp_path)
    monkeypatch.setenv("NOTIFY_SOCKET", path)
    n = Notifier()
    assert n.enabled
    assert n.ready("devices open")
    assert sock.recv(4096) == b"READY=1\nSTATUS=devices open"
    assert n.status("recording row 3\nacquisition 7")  # one line: a newline would start a new field
    assert sock.recv(4096) == b"STATUS=recording row 3 acquisition 7"
    n.close()
    sock.close()
    assert not n.status("nobody listens")  # never raises
    assert n.failed == 1


def test_abstract_socket_name(monkeypatch: pytest.MonkeyPatch) -> None:
    name = f"vinemap-test-{os.getpid()}"
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind("\0" + name)
    sock.settimeout(2)
    assert Notifier("@" + name).notify(STATUS="x")
    assert sock.recv(100) == b"STATUS=x"
    sock.close()


def test_no_socket_is_a_no_op(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("NOTIFY_SOCKET", raising=False)
    n = Notifier()
    assert not n.enabled and not n.ready() and n.sent == 0


def test_watchdog_period_from_env() -> None:
    assert watchdog_period_s({"WATCHDOG_USEC": "10000000"}) == 10.0
    assert watchdog_period_s({"WATCHDOG_USEC": "10000000", "WATCHDOG_PID": str(os.getpid())}) == 10.0
    assert watchdog_period_s({"WATCHDOG_USEC": "10000000", "WATCHDOG_PID": "1"}) is None
    assert watchdog_period_s({}) is None
    assert watchdog_period_s({"WATCHDOG_USEC": "x"}) is None


def test_watchdog_pings_only_while_every_loop_checks_in(tmp_path: Path) -> None:
    sock, path = _listener(tmp_path)
    dog = Watchdog(Notifier(path), period_s=0.2)
    dog.register("capture")
    dog.register("download")
    assert dog.tick() and sock.recv(100) == b"WATCHDOG=1"
    dog._seen["download"] -= 1.0  # the download loop has not checked in for a second
    assert dog.stale() == ["download"]
    assert not dog.tick() and dog.withheld == 1
    sock.setblocking(False)
    with pytest.raises(BlockingIOError):
        sock.recv(100)
    dog.checkin("download")
    assert dog.tick()
    dog.unregister("download")
    dog._seen["capture"] -= 1.0
    assert dog.stale() == ["capture"]
    sock.close()


def test_watchdog_thread_pings(tmp_path: Path) -> None:
    sock, path = _listener(tmp_path)
    dog = Watchdog(Notifier(path), period_s=0.1).start()
    dog.register("loop")
    try:
        for _ in range(3):
            dog.checkin("loop")
            assert sock.recv(100) == b"WATCHDOG=1"
    finally:
        dog.close()
        sock.close()
