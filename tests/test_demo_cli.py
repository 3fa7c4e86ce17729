"""The demo command's own process handling (the demo itself is run by ``make demo``, not by the tests)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

pytestmark = pytest.mark.skipif(not Path("/proc/self/task").is_dir(), reason="reads child pids from /proc")


def _children(pid: int) -> set[int]:
    out: set[int] = set()
    for task in Path(f"/proc/{pid}/task").iterdir():
        out |= {int(c) for c in (task / "children").read_text().split()}
    return out


def _alive(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().split(")")[-1].split()[0] != "Z"
    except FileNotFoundError:
        return False


def test_a_terminated_demo_stops_the_daemon_it_started(tmp_path: Path) -> None:
    out = tmp_path / "demo"
    demo = subprocess.Popen([sys.executable, "-m", "vinemap", "demo", "--out", str(out), "--length", "4",
                             "--size", "160x120", "--json"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    children: set[int] = set()
    try:
        deadline = time.monotonic() + 120
        while not (out / "capture.sock").exists():  # the daemon is up once its control socket is
            assert demo.poll() is None and time.monotonic() < deadline, "the demo's capture daemon did not come up"
            time.sleep(0.1)
        children = _children(demo.pid)
        assert children
        demo.send_signal(signal.SIGTERM)
        assert demo.wait(60) == 128 + signal.SIGTERM
        assert not [c for c in children if _alive(c)]
    finally:  # leave nothing running when the test fails
        for c in children | (_children(demo.pid) if demo.poll() is None else set()):
            if _alive(c):
                os.kill(c, signal.SIGKILL)
        if demo.poll() is None:
            demo.kill()
