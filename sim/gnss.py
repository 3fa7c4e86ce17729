"""The virtual GNSS receiver: real NMEA (GGA, RMC, GST, VTG at 1-20 Hz) from a trajectory and an error model.

:class:`VirtualReceiver` is the pure part: epoch ``k`` -> its sentences (``sim.nmea``), the position moved
by the error model (``sim.gnss_errors``), no fix inside dropouts. Two ways out to a driver:
:class:`PtyReceiver` writes it in real time to a pseudo-terminal behind a stable symlink (like a udev
``/dev/gnss0``) and can be unplugged and replugged; ``sim://gnss?...`` (``sim/protocol_sim.py``) is a
pyserial port that generates it on read.
"""

from __future__ import annotations

import contextlib
import datetime as dt
import errno
import logging
import math
import os
import tempfile
import threading
import time
import tty
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

from sim import nmea
from sim.gnss_errors import EARTH_RADIUS_M, ErrorModel, rtk

logger = logging.getLogger(__name__)

Position = tuple[float, float, float]  # lat, lon (degrees), alt (m MSL)
Trajectory = Callable[[float], Position]  # seconds since the start -> true position

YVERDON = (46.78, 6.64, 435.0)


def straight_row(
    lat: float = YVERDON[0],
    lon: float = YVERDON[1],
    alt: float = YVERDON[2],
    *,
    heading_deg: float = 35.0,
    speed_mps: float = 1.2,
    length_m: float | None = None,
) -> Trajectory:
    """A tractor driving a straight row from (lat, lon) on ``heading_deg`` at ``speed_mps``; it stops at the
    row's end when ``length_m`` is given."""
    if speed_mps < 0:
        raise ValueError("speed_mps must be >= 0")
    h = math.radians(heading_deg)
    m_per_deg_lat = math.radians(1.0) * EARTH_RADIUS_M
    m_per_deg_lon = m_per_deg_lat * math.cos(math.radians(lat))

    def at(t_s: float) -> Position:
        d = speed_mps * max(t_s, 0.0)
        if length_m is not None:
            d = min(d, length_m)
        return lat + d * math.cos(h) / m_per_deg_lat, lon + d * math.sin(h) / m_per_deg_lon, alt

    return at


def velocity(trajectory: Trajectory, t_s: float, dt_s: float = 0.05) -> tuple[float, float]:
    """Speed (m/s) and course over ground (degrees true) by a central difference."""
    a, b = trajectory(max(t_s - dt_s, 0.0)), trajectory(t_s + dt_s)
    span = (t_s + dt_s) - max(t_s - dt_s, 0.0)
    dn = math.radians(b[0] - a[0]) * EARTH_RADIUS_M
    de = math.radians(b[1] - a[1]) * EARTH_RADIUS_M * math.cos(math.radians(a[0]))
    speed = math.hypot(de, dn) / span
    course = math.degrees(math.atan2(de, dn)) % 360.0 if speed > 1e-6 else 0.0
    return speed, course


@dataclass(frozen=True)
class Epoch:
    index: int
    t_s: float  # seconds since the start
    time: dt.datetime  # GNSS UTC
    truth: Position
    reported: Position | None  # None in a dropout
    sentences: list[str]

    @property
    def data(self) -> bytes:
        return "".join(self.sentences).encode("ascii")


class VirtualReceiver:
    """Epoch ``k`` at ``start + k / rate_hz``: the trajectory, the error model, the NMEA lines."""

    def __init__(
        self,
        trajectory: Trajectory | None = None,
        *,
        rate_hz: float = 10.0,
        errors: ErrorModel | None = None,
        start: dt.datetime | None = None,
        talker: str = "GN",
        sats: int = 14,
        hdop: float = 0.7,
    ) -> None:
        if not 1.0 <= rate_hz <= 20.0:
            raise ValueError(f"rate_hz must be within 1-20 Hz, not {rate_hz}")
        self.trajectory = trajectory or straight_row()
        self.rate_hz = rate_hz
        self.errors = errors if errors is not None else rtk(0)
        if start is None:
            now = dt.datetime.now(dt.UTC)
            start = now.replace(microsecond=0)
        if start.tzinfo is None:
            raise ValueError("start must be timezone-aware (UTC)")
        self.start = start.astimezone(dt.UTC)
        self.talker = talker
        self.sats = sats
        self.hdop = hdop

    def epoch(self, k: int) -> Epoch:
        t_s = k / self.rate_hz
        when = self.start + dt.timedelta(seconds=t_s)
        truth = self.trajectory(t_s)
        speed, course = velocity(self.trajectory, t_s)
        if self.errors.available(t_s):
            lat, lon, alt = self.errors.apply(*truth, t_s)
            reported: Position | None = (lat, lon, alt)
            s_lat, s_lon, s_alt = self.errors.sigma()
            lines = nmea.epoch_sentences(
                when, lat, lon, alt,
                quality=self.errors.quality, sats=self.sats, hdop=self.hdop, speed_mps=speed,
                course_deg=course, sigma_lat_m=s_lat, sigma_lon_m=s_lon, sigma_alt_m=s_alt, talker=self.talker,
            )  # fmt: skip
        else:
            reported = None
            lines = nmea.epoch_sentences(when, None, None, None, quality=0, sats=0, hdop=None, talker=self.talker)
        return Epoch(k, t_s, when, truth, reported, lines)

    def epochs(self, count: int | None = None, first: int = 0) -> Iterator[Epoch]:
        k = first
        while count is None or k < first + count:
            yield self.epoch(k)
            k += 1

    def write_log(self, path: str | Path, duration_s: float) -> int:
        """Write ``duration_s`` of epochs to an NMEA file; return the number of epochs."""
        n = int(round(duration_s * self.rate_hz))
        with open(path, "w", newline="") as fh:
            for e in self.epochs(n):
                fh.writelines(e.sentences)
        return n


@dataclass(frozen=True)
class Written:
    """One epoch as the pty side saw it: written, or dropped while unplugged or on overrun."""

    index: int
    utc: str  # ISO with milliseconds, as the driver's Fix.utc
    mono: float  # time.monotonic() of the write
    written: bool


class SerialPty:
    """A serial port as a driver sees one: a pty behind a fixed path (``port``, a symlink), which can be
    pulled (``unplug()``: the driver's reads fail, the path vanishes) and plugged again behind the same path."""

    def __init__(self, link_dir: str | Path | None = None, *, prefix: str = "vinemap-gnss-") -> None:
        self._own_dir = link_dir is None
        self._dir = Path(link_dir) if link_dir is not None else Path(tempfile.mkdtemp(prefix=prefix))
        self.port = str(self._dir / "gnss0")
        self._master: int | None = None
        self._slave: int | None = None
        self._lock = threading.Lock()

    @property
    def plugged(self) -> bool:
        return self._master is not None

    def replug(self) -> None:
        """A fresh pty behind ``port`` (no-op when plugged)."""
        with self._lock:
            if self._master is not None:
                return
            master, slave = os.openpty()
            tty.setraw(slave)  # no echo, no CR/LF translation before the driver configures it
            os.set_blocking(master, False)
            tmp = self.port + ".new"
            with contextlib.suppress(FileNotFoundError):
                os.unlink(tmp)
            os.symlink(os.ttyname(slave), tmp)
            os.replace(tmp, self.port)
            self._master, self._slave = master, slave
        logger.debug("virtual serial port plugged at %s -> %s", self.port, os.readlink(self.port))

    def unplug(self) -> None:
        """Close the pty: the driver's next read fails; reopening fails until ``replug()``."""
        with self._lock:
            if self._master is None:
                return
            with contextlib.suppress(FileNotFoundError):
                os.unlink(self.port)
            for fd in (self._master, self._slave):
                if fd is not None:
                    with contextlib.suppress(OSError):
                        os.close(fd)
            self._master = self._slave = None
        logger.debug("virtual serial port unplugged")

    def write(self, data: bytes) -> int | None:
        """Bytes written (fewer than ``data`` when the buffer is full), None while unplugged; OSError
        (EAGAIN: the buffer is full, EIO: nobody has the port open) as ``os.write`` raises it."""
        with self._lock:
            return None if self._master is None else os.write(self._master, data)

    def close(self) -> None:
        self.unplug()
        if self._own_dir:
            with contextlib.suppress(OSError):
                self._dir.rmdir()


class PtyReceiver:
    """A :class:`VirtualReceiver` writing in real time to a pty reachable at ``port`` (a symlink).

    ``unplug()`` closes the pty (the driver's read fails, as with a pulled USB cable) and removes the link;
    ``replug()`` opens a fresh pty behind the same link. ``log`` records every epoch's fate.
    """

    def __init__(self, receiver: VirtualReceiver | None = None, *, link_dir: str | Path | None = None) -> None:
        self.receiver = receiver or VirtualReceiver()
        self.pty = SerialPty(link_dir)
        self.port = self.pty.port
        self.log: list[Written] = []
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.overruns = 0

    @property
    def plugged(self) -> bool:
        return self.pty.plugged

    def replug(self) -> None:
        self.pty.replug()

    def unplug(self) -> None:
        self.pty.unplug()

    # -- run ------------------------------------------------------------------------------------------
    def start(self) -> PtyReceiver:
        self.replug()
        self._thread = threading.Thread(target=self._run, name="virtual-gnss", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        """Stop writing epochs; the pty stays plugged (a receiver that fell silent)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
            self._thread = None

    def close(self) -> None:
        self.stop()
        self.pty.close()

    def __enter__(self) -> PtyReceiver:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def written(self) -> list[Written]:
        with self._lock:
            return list(self.log)

    def _run(self) -> None:
        t0 = time.monotonic()
        for epoch in self.receiver.epochs():
            due = t0 + epoch.t_s
            if self._stop.wait(max(0.0, due - time.monotonic())):  # a device's own clock paces it
                return
            ok = self._write(epoch.data)
            with self._lock:
                self.log.append(Written(epoch.index, _iso_ms(epoch.time), time.monotonic(), ok))

    def _write(self, data: bytes) -> bool:
        try:
            n = self.pty.write(data)
        except OSError as err:
            if err.errno in (errno.EAGAIN, errno.EIO):
                self.overruns += 1
                return False
            raise
        if n is None:
            return False
        if n < len(data):
            self.overruns += 1  # the UART's buffer overflowed: the line is cut, as on real hardware
            return False
        return True


def _iso_ms(when: dt.datetime) -> str:
    """The time as the NMEA lines carry it (centiseconds), in the driver's ``Fix.utc`` format."""
    return nmea.round_time(when).isoformat(timespec="milliseconds").replace("+00:00", "Z")
