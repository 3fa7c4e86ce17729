"""The supervisor: the liveness of every loop for the watchdog, GNSS counts, disk space while recording,
and closing an acquisition once its files are down (a thread, one turn every half second)."""

from __future__ import annotations

import contextlib
import threading
import time
from collections.abc import Callable
from concurrent.futures import Future
from pathlib import Path
from typing import Any

from capture.control import ControlClient, ControlError
from capture.downloader import low_disk
from capture.machine import State, StateMachine
from capture.systemd import Watchdog
from device.gnss import GnssReceiver
from logbook.db import Logbook, LogbookError
from logbook.gnss import FixLogger

COUNTS_EVERY_S = 5.0  # GNSS counts by kind written this often
PING_EVERY_S = 2.0  # the control socket asked this often


class Supervisor:
    """Checks in for the loops it can see from outside: the logbook writer (a no-op committed), the GNSS
    reader (bytes arriving, or busy reopening the port), the control socket (``socket``: it answers a
    ping; ``None`` when not served). While recording, a full disk calls ``on_disk_full``; while finishing,
    ``on_finishing`` may close the acquisition."""

    def __init__(
        self,
        watchdog: Watchdog,
        sm: StateMachine,
        stop: threading.Event,
        *,
        logbook: Logbook | None,
        gnss: GnssReceiver | None,
        fixlog: FixLogger | None,
        socket: Path | None,
        data_dir: Path,
        min_free_mb: float,
        on_disk_full: Callable[[str], object],
        on_finishing: Callable[[], object],
    ) -> None:
        self.watchdog, self.sm, self.stop = watchdog, sm, stop
        self.logbook, self.gnss, self.fixlog = logbook, gnss, fixlog
        self.client = ControlClient(socket, timeout=2.0) if socket is not None else None
        self.data_dir, self.min_free_mb = data_dir, min_free_mb
        self.on_disk_full, self.on_finishing = on_disk_full, on_finishing
        self._noop: Future[Any] | None = None
        self._gnss_bytes = -1
        self._last_counts = 0.0
        self._last_ping = 0.0

    def run(self) -> None:
        while not self.stop.wait(0.5):
            self.tick(time.monotonic())

    def tick(self, now: float) -> None:
        self.watchdog.checkin("supervisor")
        self._logbook_alive()
        self._gnss_alive(now)
        if self.client is not None and now - self._last_ping >= PING_EVERY_S:
            self._last_ping = now
            with contextlib.suppress(ControlError):
                self.client.request("ping")
                self.watchdog.checkin("control")
        if self.sm.state == State.RECORDING:
            full = low_disk(self.data_dir, self.min_free_mb)
            if full is not None:
                self.on_disk_full(full)
        elif self.sm.state == State.FINISHING:
            self.on_finishing()

    def _logbook_alive(self) -> None:
        """The writer is alive when the no-op queued last turn came back."""
        if self.logbook is None or not (self._noop is None or self._noop.done()):
            return
        if self._noop is not None and self._noop.exception() is None:
            self.watchdog.checkin("logbook")
        with contextlib.suppress(LogbookError):
            self._noop = self.logbook.submit(lambda conn: None)

    def _gnss_alive(self, now: float) -> None:
        if self.gnss is None:
            self.watchdog.checkin("gnss")
            return
        n = self.gnss.counts.get("bytes", 0)
        if n != self._gnss_bytes or not self.gnss.connected:
            self.watchdog.checkin("gnss")  # reading, or busy reopening the port
        self._gnss_bytes = n
        if now - self._last_counts >= COUNTS_EVERY_S and self.fixlog is not None:
            self._last_counts = now
            with contextlib.suppress(LogbookError):
                self.fixlog.write_counts(self.gnss.counts)
