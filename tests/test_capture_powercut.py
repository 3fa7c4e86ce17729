"""Power cut: ``kill -9`` the real daemon process (``vinemap capture run`` on sim:// devices) mid-row, restart.

The virtual camera lives inside the daemon's process; its files are on disk (``card=``), as a real Sequoia
keeps its SD card, so the restarted daemon finds the files that were still on the camera at the kill and
downloads them: nothing taken is lost. Resuming a half-downloaded file from a camera that stayed up is
shown in ``test_capture_daemon.py::test_interrupted_downloads_resume_in_the_next_daemon``.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import signal
import socket
import sqlite3
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest

from bench.support.capture_rig import BANDS, small_source, wait_until

ROOT = Path(__file__).resolve().parents[1]
VINEMAP = Path(sys.executable).with_name("vinemap")
KEY = ("id", "acquisition_id", "seq", "trigger_wall", "trigger_mono", "transaction_id", "sunshine", "objects")

pytestmark = pytest.mark.skipif(not VINEMAP.exists(), reason="vinemap entry point not installed")


def _config(tmp: Path, sock_dir: Path) -> Path:
    path = tmp / "vinemap.toml"
    path.write_text(
        f"""
root = "{tmp}"
[gnss]
port = "sim://gnss?speed=3&rate=20&errors=rtk&length=400&heading=35"
silence_s = 1.0
reconnect_min_s = 0.05
[camera]
url = "sim://sequoia?id=cam&mbps=0.5&source=small&chunk=16384&card={tmp / 'card'}"
timeout_s = 2.0
[capture]
socket = "{sock_dir / 'capture.sock'}"
trigger_distance_m = 0.5
min_interval_s = 0.1
fix_timeout_s = 0.3
min_free_mb = 1.0
ready_timeout_s = 5.0
camera_reconnect_min_s = 0.05
download_chunk_bytes = 16384
"""
    )
    return path


def _db(tmp: Path) -> sqlite3.Connection:
    conn = sqlite3.connect(f"file:{tmp / 'logbook.sqlite'}?mode=ro", uri=True, timeout=30)
    conn.row_factory = sqlite3.Row
    return conn


def _query(tmp: Path, sql: str, *params: object) -> list[sqlite3.Row]:
    with contextlib.closing(_db(tmp)) as db:
        return db.execute(sql, params).fetchall()


def _expected_bytes(data: bytes, band: str) -> bytes:
    """What the camera sent: ``small_source`` is determined by the capture number it writes at byte 4."""
    seq = int.from_bytes(data[4:8], "little")
    return small_source(seq, None)[band]  # type: ignore[arg-type]


class Daemon:
    """``vinemap capture run`` as systemd would run it: NOTIFY_SOCKET bound here."""

    def __init__(self, tmp: Path, config: Path, sock_dir: Path, name: str) -> None:
        self.notify_path = str(sock_dir / f"notify-{name}")
        self.notify = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.notify.bind(self.notify_path)
        self.env = {**os.environ, "VINEMAP_CONFIG": str(config), "PYTHONPATH": str(ROOT),
                    "NOTIFY_SOCKET": self.notify_path}  # fmt: skip
        self.env.pop("WATCHDOG_USEC", None)
        self.log = open(tmp / f"daemon-{name}.log", "wb")  # noqa: SIM115
        self.proc = subprocess.Popen([str(VINEMAP), "-v", "capture", "run"], env=self.env, stdout=self.log,
                                     stderr=subprocess.STDOUT, cwd=ROOT)  # fmt: skip
        self.messages: list[str] = []

    def wait_for(self, field: str, timeout: float = 60.0) -> str:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            self.notify.settimeout(0.5)
            try:
                msg = self.notify.recv(4096).decode()
            except TimeoutError:
                if self.proc.poll() is not None:
                    raise AssertionError(f"daemon exited with {self.proc.returncode}") from None
                continue
            self.messages.append(msg)
            if field in msg.split("\n") or any(line.startswith(field) for line in msg.split("\n")):
                return msg
        raise AssertionError(f"no {field} from the daemon in {timeout} s: {self.messages}")

    def cli(self, *args: str, timeout: float = 60) -> str:
        res = subprocess.run([str(VINEMAP), *args], env=self.env, capture_output=True, text=True, timeout=timeout)
        assert res.returncode == 0, res.stdout + res.stderr
        return res.stdout

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()
        self.log.close()
        self.notify.close()


@pytest.mark.slow
def test_kill_9_mid_row_then_restart_and_resume(tmp_path: Path) -> None:
    sock_dir = Path(tempfile.mkdtemp(prefix="vmpc"))
    config = _config(tmp_path, sock_dir)
    data = tmp_path / "data"
    first = Daemon(tmp_path, config, sock_dir, "a")
    try:
        ready = first.wait_for("READY=1")
        assert "STATUS=idle" in ready
        out = first.cli("start", "--row", "4")
        assert out.startswith("recording: acquisition 1 row 4 (reference)")
        wait_until(lambda: len(_query(tmp_path, "SELECT id FROM captures")) >= 30, 90, "30 captures")
        committed = [tuple(r[k] for k in KEY) for r in _query(tmp_path, "SELECT * FROM captures ORDER BY id")]
        down = {r["id"]: r["sha256"] for r in _query(tmp_path, "SELECT id, sha256 FROM images WHERE downloaded=1")}
        os.kill(first.proc.pid, signal.SIGKILL)  # the power cut
        first.proc.wait()
        assert first.proc.returncode == -signal.SIGKILL
    finally:
        first.close()

    # on disk, right after the cut: everything committed is there, every file marked downloaded complete
    caps = [tuple(r[k] for k in KEY) for r in _query(tmp_path, "SELECT * FROM captures ORDER BY id")]
    assert caps[: len(committed)] == committed
    images = _query(tmp_path, "SELECT * FROM images ORDER BY id")
    assert len(images) == 5 * len(caps)
    for im in images:
        path = data / im["path"]
        if im["downloaded"]:
            body = path.read_bytes()
            assert hashlib.sha256(body).hexdigest() == im["sha256"] and len(body) == im["size"]
            assert body == _expected_bytes(body, im["band"])
        elif path.exists():  # renamed into place, row not yet marked: complete anyway
            assert path.read_bytes() == _expected_bytes(path.read_bytes(), im["band"])
    assert set(down) <= {im["id"] for im in images if im["downloaded"]}
    left_at_cut = [im for im in images if not im["downloaded"]]
    acq = _query(tmp_path, "SELECT * FROM acquisitions")[0]
    assert acq["state"] == "recording"  # what the cut left

    second = Daemon(tmp_path, config, sock_dir, "b")
    try:
        second.wait_for("READY=1")
        acq = _query(tmp_path, "SELECT * FROM acquisitions")[0]
        assert acq["state"] == "interrupted" and "resumable" in acq["state_message"]
        assert _query(tmp_path, "SELECT * FROM events WHERE kind='interrupted'")
        st = json.loads(second.cli("status", "--json"))
        assert st["state"] == "idle"
        human = second.cli("status")
        assert human.startswith("idle") and "camera ok" in human and "spacing 0.500 m" in human
        # the files left on the camera at the cut: found again on its card (new handles) and downloaded
        wait_until(lambda: len(_query(tmp_path, "SELECT id FROM images WHERE downloaded=1")) >= len(images)
                   or json.loads(second.cli("status", "--json"))["downloads"]["given_up"], 60,
                   "the files left at the cut to be downloaded")  # fmt: skip
        assert json.loads(second.cli("status", "--json"))["downloads"]["given_up"] == 0
        assert left_at_cut, "the cut came after every file was down: nothing left to recover"  # 0.5 MB/s: ~half
        for im in left_at_cut:
            body = (data / im["path"]).read_bytes()
            assert body == _expected_bytes(body, im["band"]) and len(body) == im["size"]
        out = second.cli("start", "--resume")
        assert out.startswith("resumed: acquisition 1 row 4")
        wait_until(lambda: len(_query(tmp_path, "SELECT id FROM captures")) >= len(caps) + 10, 60, "more captures")
        out = second.cli("stop", "--wait", "60")
        assert "idle" in out
        acq = _query(tmp_path, "SELECT * FROM acquisitions")[0]
        assert acq["state"] == "closed"
        assert "missing" not in acq["state_message"], acq["state_message"]
        final = _query(tmp_path, "SELECT * FROM captures ORDER BY id")
        assert [tuple(r[k] for k in KEY) for r in final][: len(caps)] == caps
        assert [r["seq"] for r in final] == list(range(len(final)))
        for im in _query(tmp_path, "SELECT * FROM images WHERE capture_id > ?", caps[-1][0]):
            assert im["downloaded"] == 1
            body = (data / im["path"]).read_bytes()
            assert hashlib.sha256(body).hexdigest() == im["sha256"] and body == _expected_bytes(body, im["band"])
        second.proc.send_signal(signal.SIGTERM)
        assert second.proc.wait(30) == 0
        assert any("STOPPING=1" in m for m in second.messages) or second.wait_for("STOPPING=1", 5)
    finally:
        second.close()
    assert {b for b in BANDS} == {im["band"] for im in images}
