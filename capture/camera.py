"""The camera as the daemon holds it: one Sequoia, shared by the trigger loop and the downloader, that
comes back by itself after an unplug.

:class:`CameraGate` gives the trigger loop priority over the USB: the downloader holds the camera one
GetPartialObject chunk at a time and steps aside between chunks whenever a capture is waiting, so a trigger
waits at most one chunk, never a whole file. :class:`CameraLink` owns the connection: a thread opens the
camera, reopens it after a loss with back-off, restores its settings, and reports each outage as a
:class:`CameraGap`.
"""

from __future__ import annotations

import contextlib
import logging
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass

from device import ptp
from device.errors import DeviceDisconnected, DeviceError, DeviceNotFound
from device.sequoia import Sequoia
from logbook.times import utc_iso

logger = logging.getLogger(__name__)


class CameraGate:
    """A lock with two classes of holders: ``urgent`` (captures) goes before ``background`` (downloads)."""

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self._held = False
        self._urgent_waiting = 0

    @contextlib.contextmanager
    def urgent(self) -> Iterator[None]:
        with self._cond:
            self._urgent_waiting += 1
            try:
                while self._held:
                    self._cond.wait()
            finally:
                self._urgent_waiting -= 1
            self._held = True
        try:
            yield
        finally:
            self._release()

    @contextlib.contextmanager
    def background(self) -> Iterator[BackgroundHold]:
        hold = BackgroundHold(self)
        hold.acquire()
        try:
            yield hold
        finally:
            hold.release()

    @property
    def urgent_waiting(self) -> bool:
        return self._urgent_waiting > 0

    def _acquire_background(self) -> None:
        with self._cond:
            while self._held or self._urgent_waiting:
                self._cond.wait()
            self._held = True

    def _release(self) -> None:
        with self._cond:
            self._held = False
            self._cond.notify_all()


class BackgroundHold:
    """A downloader's hold on the gate: ``step_aside()`` between chunks, ``release()`` once done with USB."""

    def __init__(self, gate: CameraGate) -> None:
        self.gate = gate
        self.held = False
        self.yields = 0

    def acquire(self) -> None:
        if not self.held:
            self.gate._acquire_background()
            self.held = True

    def release(self) -> None:
        if self.held:
            self.held = False
            self.gate._release()

    def step_aside(self) -> None:
        """Let a waiting capture through, then take the camera back."""
        if self.held and self.gate.urgent_waiting:
            self.release()
            self.yields += 1
            self.acquire()


@dataclass(frozen=True)
class CameraGap:
    """A time without the camera while the daemon wanted it."""

    reason: str
    start_mono: float
    start_wall: str
    end_mono: float
    end_wall: str
    attempts: int

    @property
    def duration_s(self) -> float:
        return self.end_mono - self.start_mono


Opener = Callable[[], Sequoia]


class CameraLink:
    """Keeps one Sequoia open: ``camera`` is usable while ``connected``; ``lost(err)`` hands it back for
    reopening. ``on_connect(camera, gap)`` runs on the link's thread after every (re)open (take the gate
    to use the camera there)."""

    def __init__(
        self,
        opener: Opener,
        *,
        sensors: int = 31,
        keep_sensors_on: bool = True,
        reconnect_min_s: float = 0.2,
        reconnect_max_s: float = 2.0,
        on_connect: Callable[[Sequoia, CameraGap | None], object] | None = None,
        on_alive: Callable[[], object] | None = None,
    ) -> None:
        self.opener = opener
        self.sensors = sensors
        self.keep_sensors_on = keep_sensors_on
        self.reconnect_min_s = reconnect_min_s
        self.reconnect_max_s = reconnect_max_s
        self.on_connect = on_connect
        self.on_alive = on_alive
        self.gate = CameraGate()
        self.camera: Sequoia | None = None
        self.geotag_supported = False
        self.serial: str | None = None
        self.last_error: str | None = None
        self.gaps: list[CameraGap] = []
        self.opened_once = threading.Event()
        self._connected = threading.Event()
        self._cond = threading.Condition()
        self._stop = threading.Event()
        self._lost_at: tuple[float, str, str] | None = None
        self._thread: threading.Thread | None = None

    @property
    def connected(self) -> bool:
        return self._connected.is_set()

    def wait_connected(self, timeout: float | None) -> bool:
        return self._connected.wait(timeout)

    def start(self) -> CameraLink:
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, name="camera-link", daemon=True)
            self._thread.start()
        return self

    def lost(self, err: BaseException | str) -> None:
        """The camera failed under a user (disconnect, or a session beyond repair): reopen it."""
        with self._cond:
            if not self._connected.is_set():
                return
            self._connected.clear()
            self.last_error = str(err)
            self._lost_at = (time.monotonic(), utc_iso(), str(err))
            logger.warning("camera lost: %s", err)
            self._cond.notify_all()

    def close(self) -> None:
        self._stop.set()
        with self._cond:
            self._cond.notify_all()
        if self._thread is not None:
            self._thread.join()
            self._thread = None
        self._connected.clear()
        cam, self.camera = self.camera, None
        if cam is not None:
            with self.gate.urgent():
                cam.close()

    # -- the thread -----------------------------------------------------------------------------------
    def _alive(self) -> None:
        if self.on_alive is not None:
            self.on_alive()

    def _run(self) -> None:
        delay = self.reconnect_min_s
        attempts = 0
        while not self._stop.is_set():
            self._alive()
            if self._connected.is_set():
                with self._cond:
                    self._cond.wait(0.5)
                continue
            attempts += 1
            try:
                with self.gate.urgent():
                    self._open()
            except (DeviceError, ValueError, OSError) as err:
                self.last_error = str(err)
                logger.debug("camera open failed (%s); next try in %.2f s", err, delay)
                self._stop.wait(delay)
                delay = min(delay * 2, self.reconnect_max_s)
                continue
            gap = None
            if self._lost_at is not None:
                start_mono, start_wall, reason = self._lost_at
                gap = CameraGap(reason, start_mono, start_wall, time.monotonic(), utc_iso(), attempts)
                self.gaps.append(gap)
                self._lost_at = None
                logger.info("camera back after %.2f s (%d attempts)", gap.duration_s, attempts)
            delay = self.reconnect_min_s
            attempts = 0
            self.opened_once.set()
            self._connected.set()
            if self.on_connect is not None and self.camera is not None:
                try:
                    self.on_connect(self.camera, gap)
                except DeviceDisconnected as err:
                    self.lost(err)
                except Exception:
                    logger.exception("camera on_connect failed")

    def _open(self) -> None:
        cam = self.camera
        if cam is not None:
            try:
                cam.reconnect(timeout_s=0.2)  # the same transport: a replugged camera keeps its files
            except DeviceDisconnected as err:
                if "closed" not in str(err):
                    raise
                cam = None  # the transport is gone for good: open afresh
            except DeviceNotFound:
                raise
        if cam is None:
            cam = self.opener()
            self.camera = cam
            try:
                cam.set_sensors(self.sensors)
                if self.keep_sensors_on:
                    cam.keep_sensors_on(True)
            except DeviceDisconnected:
                raise
            except DeviceError as err:  # a camera without these properties still captures
                logger.warning("camera settings not applied: %s", err)
        info = cam.device_info()
        self.geotag_supported = info.supports(ptp.OperationCode.SetGeotag)
        self.serial = info.serial_number
        self.last_error = None
        logger.info("camera %s %s (serial %s) open", info.model, info.device_version, info.serial_number)
