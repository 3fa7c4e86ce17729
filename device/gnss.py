"""The GNSS receiver: NMEA 0183 over any pyserial URL, one :class:`Fix` per epoch.

:class:`GnssReceiver` is a thread that owns the port (``serial.serial_for_url``: a device path, a pty,
``socket://``, ``spy://``, our ``sim://gnss?...``), feeds a :class:`~device.nmea.NmeaParser` (pyserial
``threaded`` style: transport apart from protocol) and reopens the port with back-off when it is lost,
reporting the :class:`Gap`. :func:`interpolate` gives the position at a host monotonic time, for matching
capture timestamps to fixes. The receiver adds ``reconnects``, ``gaps``, ``silences`` and
``callback_errors`` to the parser's counts.
"""

from __future__ import annotations

import bisect
import contextlib
import logging
import threading
import time
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from typing import Any

import serial

from device import schemes
from device.errors import GnssError
from device.nmea import COUNT_KINDS, PARTITION, Engine, Fix, NmeaParser, parse_lines, utc_text, wall_now

__all__ = [
    "COUNT_KINDS", "PARTITION", "Engine", "Fix", "Gap", "GnssError", "GnssReceiver", "NmeaParser",
    "interpolate", "parse_lines",
]  # fmt: skip

logger = logging.getLogger(__name__)


@dataclass(frozen=True, slots=True)
class Gap:
    """A time without the receiver: from the loss of the port to its reopening."""

    url: str
    reason: str
    start_mono: float
    start_wall: str
    end_mono: float
    end_wall: str
    attempts: int  # reopen attempts, the successful one included
    last_fix_utc: str | None

    @property
    def duration_s(self) -> float:
        return self.end_mono - self.start_mono


# -- time matching -----------------------------------------------------------------------------------------
def interpolate(fixes: Sequence[Fix], t_mono: float) -> Fix:
    """The position at host monotonic time ``t_mono``, linear between the two positioned fixes around it.

    ``fixes`` are in receive order. Outside their span the nearest positioned fix is returned unchanged
    (no extrapolation; its ``recv_mono`` tells the caller how old it is). Inside, the result carries
    ``recv_mono = t_mono``, the interpolated GNSS time, the worse quality and sigmas of the pair.
    Raises ``ValueError`` when no fix has a position.
    """
    pts = [f for f in fixes if f.lat is not None and f.lon is not None]
    if not pts:
        raise ValueError("no positioned fix to interpolate from")
    keys = [f.recv_mono for f in pts]
    i = bisect.bisect_left(keys, t_mono)
    if i < len(pts) and keys[i] == t_mono:
        return pts[i]
    if i == 0:
        return pts[0]
    if i >= len(pts):
        return pts[-1]
    a, b = pts[i - 1], pts[i]
    span = b.recv_mono - a.recv_mono
    w = (t_mono - a.recv_mono) / span if span > 0 else 0.0
    near = a if w < 0.5 else b
    when = a.time + (b.time - a.time) * w
    return replace(
        near,
        utc=utc_text(when),
        time=when,
        lat=_lerp(a.lat, b.lat, w),
        lon=_lerp_lon(a.lon, b.lon, w),
        alt=_lerp(a.alt, b.alt, w),
        quality=_worse_quality(a.quality, b.quality),
        sigma_lat_m=_max(a.sigma_lat_m, b.sigma_lat_m),
        sigma_lon_m=_max(a.sigma_lon_m, b.sigma_lon_m),
        sigma_alt_m=_max(a.sigma_alt_m, b.sigma_alt_m),
        recv_mono=t_mono,
        tod_us=((when.hour * 60 + when.minute) * 60 + when.second) * 1_000_000 + when.microsecond,
        date_source=a.date_source if a.date_source == b.date_source else "host",
    )


def _lerp(a: float | None, b: float | None, w: float) -> float | None:
    if a is None or b is None:
        return a if w < 0.5 else b
    return a + (b - a) * w


def _lerp_lon(a: float | None, b: float | None, w: float) -> float | None:
    if a is None or b is None:
        return _lerp(a, b, w)
    d = (b - a + 180.0) % 360.0 - 180.0  # across the antimeridian the short way
    return (a + d * w + 180.0) % 360.0 - 180.0


def _max(a: float | None, b: float | None) -> float | None:
    return None if a is None or b is None else max(a, b)


_QUALITY_RANK = {4: 6, 5: 5, 2: 4, 3: 4, 1: 3, 6: 2, 7: 1, 8: 1, 0: 0}


def _worse_quality(a: int, b: int) -> int:
    return a if _QUALITY_RANK.get(a, 0) <= _QUALITY_RANK.get(b, 0) else b


# -- the receiver thread -----------------------------------------------------------------------------------
class GnssReceiver:
    """A thread that owns the port, feeds the parser and reopens the port with back-off when lost.

    ``on_fix(fix)`` runs on the reader thread for every epoch; ``on_gap(gap)`` once the port is back after
    a loss (the gap's start is the moment the loss was seen). A quiet line (``epoch_idle_s`` without bytes)
    closes the open epoch so a fix is not held until the next one; ``silence_s`` without any byte counts
    as a lost port (a USB receiver that stalls), 0 disables that.
    """

    def __init__(
        self,
        url: str,
        *,
        baudrate: int = 115200,
        on_fix: Callable[[Fix], object] | None = None,
        on_gap: Callable[[Gap], object] | None = None,
        on_state: Callable[[bool], object] | None = None,
        reconnect_min_s: float = 0.2,
        reconnect_max_s: float = 5.0,
        read_timeout_s: float = 0.05,
        epoch_idle_s: float = 0.15,
        silence_s: float = 5.0,
        engine: Engine = "fast",
        accept_simulated: bool = False,
    ) -> None:
        if reconnect_min_s <= 0 or reconnect_max_s < reconnect_min_s:
            raise ValueError("need 0 < reconnect_min_s <= reconnect_max_s")
        self.url = url
        self.baudrate = baudrate
        self.on_fix = on_fix
        self.on_gap = on_gap
        self.on_state = on_state
        self.reconnect_min_s = reconnect_min_s
        self.reconnect_max_s = reconnect_max_s
        self.read_timeout_s = read_timeout_s
        self.epoch_idle_s = epoch_idle_s
        self.silence_s = silence_s
        self.gaps: list[Gap] = []
        self.connected_mono: float | None = None  # when the port was last (re)opened
        self._parser = NmeaParser(engine=engine, accept_simulated=accept_simulated)
        self._extra: Counter[str] = Counter({"reconnects": 0, "gaps": 0, "silences": 0, "callback_errors": 0})
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._connected = threading.Event()
        self._port: Any = None
        self._thread: threading.Thread | None = None
        self._latest: Fix | None = None
        self._last_error: str | None = None

    # -- public face ----------------------------------------------------------------------------------
    def start(self) -> GnssReceiver:
        """Open the port (a bad URL raises ``GnssError`` here; an absent device is retried) and read."""
        if self._thread is not None:
            return self
        try:
            self._open()
        except ValueError as err:
            raise GnssError(f"cannot open GNSS receiver {self.url!r}: {err}") from err
        except (serial.SerialException, OSError) as err:
            self._last_error = str(err)
            logger.warning("GNSS receiver %s not available yet (%s); retrying", self.url, err)
        self._thread = threading.Thread(target=self._run, name=f"gnss:{self.url}", daemon=True)
        self._thread.start()
        return self

    def close(self) -> None:
        """Stop reading, emit the open epoch, close the port. Safe to call twice."""
        self._stop.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join()
        self._thread = None
        if self._port is not None:
            self._emit(self._locked_flush())
            self._close_port()

    def __enter__(self) -> GnssReceiver:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def connected(self) -> bool:
        return self._connected.is_set()

    def wait_connected(self, timeout: float | None = None) -> bool:
        return self._connected.wait(timeout)

    @property
    def latest(self) -> Fix | None:
        return self._latest

    @property
    def last_error(self) -> str | None:
        return self._last_error

    @property
    def counts(self) -> dict[str, int]:
        with self._lock:
            out = dict(self._parser.counts)
        out.update(self._extra)
        return out

    # -- the thread -----------------------------------------------------------------------------------
    def _run(self) -> None:
        delay = self.reconnect_min_s
        lost: tuple[float, str, str] | None = None  # (mono, wall, reason) of a loss not yet reported
        attempts = 0
        last_data = time.monotonic()
        while not self._stop.is_set():
            if self._port is None:
                attempts += 1
                try:
                    self._open()
                except Exception as err:  # noqa: BLE001 - a device that fails to open is retried, whatever it raised
                    self._last_error = f"{type(err).__name__}: {err}"
                    logger.debug("reopen %s failed (%s); next try in %.2f s", self.url, err, delay)
                    self._stop.wait(delay)
                    delay = min(delay * 2.0, self.reconnect_max_s)
                    continue
                delay = self.reconnect_min_s
                last_data = time.monotonic()
                if lost is not None:
                    self._report_gap(lost, attempts)
                    lost = None
                attempts = 0
            try:
                data = self._port.read(self._port.in_waiting or 1)
            except Exception as err:  # noqa: BLE001 - whatever the port raises, it is lost; the reader lives on
                lost = self._lose(f"read failed: {type(err).__name__}: {err}")
                continue
            now = time.monotonic()
            if data:
                last_data = now
                with self._lock:
                    fixes = self._parser.feed(data, now, wall_now())
                self._emit(fixes)
            else:
                if self._parser.epoch_open and now - last_data >= self.epoch_idle_s:
                    self._emit(self._locked_flush_epoch())
                if self.silence_s and now - last_data >= self.silence_s:
                    self._extra["silences"] += 1
                    lost = self._lose(f"no data for {now - last_data:.1f} s")
        self._connected.clear()

    def _open(self) -> None:
        # registered schemes (the virtual receiver's sim://) first, then pyserial's own URLs and paths
        port = schemes.serial_for_url(self.url, baudrate=self.baudrate, timeout=self.read_timeout_s)
        self._port = port
        self.connected_mono = time.monotonic()
        self._connected.set()
        self._last_error = None
        logger.info("GNSS receiver %s open", self.url)
        self._notify_state(True)

    def _lose(self, reason: str) -> tuple[float, str, str]:
        logger.warning("GNSS receiver %s lost: %s", self.url, reason)
        self._last_error = reason
        self._emit(self._locked_flush())  # the epoch in progress is complete as far as it goes
        self._close_port()
        self._connected.clear()
        self._notify_state(False)
        return time.monotonic(), wall_now(), reason

    def _report_gap(self, lost: tuple[float, str, str], attempts: int) -> None:
        start_mono, start_wall, reason = lost
        gap = Gap(
            url=self.url,
            reason=reason,
            start_mono=start_mono,
            start_wall=start_wall,
            end_mono=time.monotonic(),
            end_wall=wall_now(),
            attempts=attempts,
            last_fix_utc=self._latest.utc if self._latest else None,
        )
        self.gaps.append(gap)
        self._extra["reconnects"] += 1
        self._extra["gaps"] += 1
        logger.info("GNSS receiver %s back after %.2f s", self.url, gap.duration_s)
        if self.on_gap is not None:
            try:
                self.on_gap(gap)
            except Exception:  # a consumer's bug must not stop the reader
                self._extra["callback_errors"] += 1
                logger.exception("on_gap callback failed")

    def _close_port(self) -> None:
        port, self._port = self._port, None
        if port is not None:
            with contextlib.suppress(serial.SerialException, OSError):
                port.close()

    def _locked_flush(self) -> list[Fix]:
        with self._lock:
            return self._parser.flush()

    def _locked_flush_epoch(self) -> list[Fix]:
        with self._lock:
            return self._parser.flush_epoch()

    def _emit(self, fixes: list[Fix]) -> None:
        for fix in fixes:
            self._latest = fix
            if self.on_fix is not None:
                try:
                    self.on_fix(fix)
                except Exception:  # a consumer's bug must not stop the reader
                    self._extra["callback_errors"] += 1
                    logger.exception("on_fix callback failed")

    def _notify_state(self, connected: bool) -> None:
        if self.on_state is not None:
            try:
                self.on_state(connected)
            except Exception:
                self._extra["callback_errors"] += 1
                logger.exception("on_state callback failed")
