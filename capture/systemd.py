"""Telling systemd the truth (``sd_notify``) without a dependency: datagrams to ``$NOTIFY_SOCKET``.

- ``READY=1`` once the devices are open (the daemon decides when),
- ``STATUS=...`` on every state change,
- ``WATCHDOG=1`` every half ``WatchdogSec``, but only while every registered loop has checked in within the
  watchdog period: a wedged capture loop stops the pings and systemd restarts the service.

Outside systemd (no ``$NOTIFY_SOCKET``) every call is a cheap no-op.
"""

from __future__ import annotations

import logging
import os
import socket
import threading
import time
from collections.abc import Mapping

logger = logging.getLogger(__name__)


class Notifier:
    """One ``sd_notify`` datagram per call; an abstract socket name starts with ``@``."""

    def __init__(self, address: str | None = None) -> None:
        self.address = address if address is not None else os.environ.get("NOTIFY_SOCKET") or None
        self._sock: socket.socket | None = None
        self._lock = threading.Lock()
        self.sent: int = 0
        self.failed: int = 0

    @property
    def enabled(self) -> bool:
        return self.address is not None

    def notify(self, **fields: str | int) -> bool:
        """``notify(READY=1, STATUS="recording")``; True if the datagram went out."""
        if not fields:
            raise ValueError("nothing to notify")
        return self.send("\n".join(f"{k}={_one_line(str(v))}" for k, v in fields.items()))

    def send(self, message: str) -> bool:
        if self.address is None:
            return False
        addr = "\0" + self.address[1:] if self.address.startswith("@") else self.address
        with self._lock:
            try:
                if self._sock is None:
                    self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
                self._sock.sendto(message.encode(), addr)
            except OSError as err:  # systemd gone or socket full: never fatal for the daemon
                self.failed += 1
                logger.debug("sd_notify to %s failed: %s", self.address, err)
                return False
            self.sent += 1
        return True

    def ready(self, status: str | None = None) -> bool:
        return self.notify(READY=1, **({"STATUS": status} if status else {}))

    def status(self, text: str) -> bool:
        return self.notify(STATUS=text)

    def stopping(self, status: str | None = None) -> bool:
        return self.notify(STOPPING=1, **({"STATUS": status} if status else {}))

    def close(self) -> None:
        with self._lock:
            if self._sock is not None:
                self._sock.close()
                self._sock = None


def _one_line(text: str) -> str:
    return " ".join(text.split())


def watchdog_period_s(env: Mapping[str, str] | None = None) -> float | None:
    """``$WATCHDOG_USEC`` in seconds, when it is meant for this process (``$WATCHDOG_PID``)."""
    env = os.environ if env is None else env
    usec = env.get("WATCHDOG_USEC")
    if not usec:
        return None
    pid = env.get("WATCHDOG_PID")
    if pid and pid.isdigit() and int(pid) != os.getpid():
        return None
    try:
        value = int(usec)
    except ValueError:
        return None
    return value / 1e6 if value > 0 else None


class Watchdog:
    """Pings ``WATCHDOG=1`` while every registered loop has checked in within ``period_s``.

    Loops call ``register(name)`` once and ``checkin(name)`` every turn (a loop waiting on a condition must
    wake at least every ``period_s / 2`` to check in). ``stale()`` names the loops that did not.
    """

    def __init__(self, notifier: Notifier, period_s: float | None = None) -> None:
        self.notifier = notifier
        self.period_s = period_s if period_s is not None else watchdog_period_s()
        self._seen: dict[str, float] = {}
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.pings = 0
        self.withheld = 0

    @property
    def enabled(self) -> bool:
        return self.period_s is not None and self.notifier.enabled

    def register(self, name: str) -> None:
        self.checkin(name)

    def unregister(self, name: str) -> None:
        with self._lock:
            self._seen.pop(name, None)

    def checkin(self, name: str) -> None:
        with self._lock:
            self._seen[name] = time.monotonic()

    def stale(self, now: float | None = None) -> list[str]:
        if self.period_s is None:
            return []
        now = time.monotonic() if now is None else now
        with self._lock:
            return sorted(n for n, t in self._seen.items() if now - t > self.period_s)

    def tick(self) -> bool:
        """One watchdog decision: ping if nobody is stale. Returns whether it pinged."""
        stale = self.stale()
        if stale:
            self.withheld += 1
            if self.withheld == 1 or self.withheld % 10 == 0:
                logger.error("watchdog withheld: loop(s) %s did not check in", ", ".join(stale))
            return False
        if self.notifier.notify(WATCHDOG=1):
            self.pings += 1
        return True

    def start(self) -> Watchdog:
        if not self.enabled or self._thread is not None:
            return self
        self._thread = threading.Thread(target=self._run, name="watchdog", daemon=True)
        self._thread.start()
        return self

    def _run(self) -> None:
        assert self.period_s is not None
        while not self._stop.wait(self.period_s / 2):
            self.tick()

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
            self._thread = None
