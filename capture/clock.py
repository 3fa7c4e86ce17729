"""The camera's clock set from GNSS time (at Start when stale, and after every reconnect).

PTP's DateTime has whole seconds: a precise sync waits (outside the camera gate, up to a second) for GNSS
time to reach a whole second and sets it then (error ~ ms); a quick one sets the nearest second at once
(error <= 0.5 s).
"""

from __future__ import annotations

import datetime as dt
import logging
import threading
import time
from collections.abc import Callable

from capture.camera import CameraLink
from device.errors import DeviceDisconnected, DeviceError

logger = logging.getLogger(__name__)

STALE_S = 600.0  # a sync older than this is redone at the next Start


class ClockSync:
    """Camera clock <- GNSS time; ``gnss_now`` gives GNSS time now (``None`` before the first dated fix)."""

    def __init__(self, link: CameraLink, gnss_now: Callable[[], dt.datetime | None], *, enabled: bool,
                 stop: threading.Event) -> None:  # fmt: skip
        self.link = link
        self.gnss_now = gnss_now
        self.enabled = enabled
        self.stop = stop
        self.synced_mono: float | None = None

    @property
    def stale(self) -> bool:
        return self.synced_mono is None or time.monotonic() - self.synced_mono > STALE_S

    def sync(self, precise: bool = False) -> bool:
        """Set the camera clock (``precise``: on a whole GNSS second); True if set."""
        if not self.enabled:
            return False
        when = self.gnss_now()
        if when is None:
            logger.info("no GNSS time yet: camera clock left as is")
            return False
        if precise:
            if self.stop.wait(1.0 - when.microsecond / 1e6):
                return False
            when = self.gnss_now() or when
        stamp = (when + dt.timedelta(microseconds=500_000)).replace(microsecond=0)
        try:
            with self.link.gate.urgent():
                if self.link.camera is None or not self.link.connected:
                    return False
                self.link.camera.set_datetime(stamp)
        except DeviceDisconnected as err:
            self.link.lost(err)
            return False
        except (DeviceError, ValueError) as err:
            logger.warning("camera clock not set: %s", err)
            return False
        self.synced_mono = time.monotonic()
        logger.info("camera clock set to GNSS time %s%s", stamp.isoformat(), "" if precise else " (nearest second)")
        return True

    def sync_soon(self) -> None:
        """A precise sync on a thread of its own (it waits for a whole GNSS second)."""
        threading.Thread(target=self.sync, args=(True,), name="clock-sync", daemon=True).start()
