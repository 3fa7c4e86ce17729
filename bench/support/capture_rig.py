"""A test rig for the capture daemon: a row driven faster than real time, its NMEA on a pty, a virtual
Sequoia with small files, and the daemon settings scaled to match.

Time scaling: the tractor really drives ``scale`` times faster (1-1.5 m/s becomes 4-6 m/s at scale 4) and
the receiver sends ``10 * scale`` epochs a second, so along the row everything is where it would be at
10 Hz and 1-1.5 m/s (a fix every 10-15 cm, a capture every 0.5 m), while the clock-bound settings (minimum
interval, fix timeout, fallback interval) are divided by ``scale``. Speeds, NMEA times and the daemon's
monotonic clock all agree, so the daemon code runs unchanged.
"""

from __future__ import annotations

import bisect
import contextlib
import datetime as dt
import math
import shutil
import sqlite3
import tempfile
import threading
import time
import uuid
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from capture.daemon import DaemonConfig
from capture.settings import CaptureSettings
from device.settings import CameraSettings, GnssSettings
from sim import nmea
from sim.gnss import SerialPty
from sim.gnss_errors import EARTH_RADIUS_M, ErrorModel
from sim.sequoia import small_source

ORIGIN = (46.78, 6.64, 435.0)
BANDS = ("RGB", "GRE", "RED", "REG", "NIR")


def sized_source(rgb_bytes: int, band_bytes: int, *, distinct: bool = True) -> Callable[[int, dt.datetime], dict[str, bytes]]:
    """Like :func:`small_source` with chosen sizes (a real Sequoia: RGB ~6 MB, bands ~2.4 MB); each file is
    the band's body behind its own 8-byte head, so building a capture costs one copy, not a generation.
    ``distinct=False`` hands out the same bytes for every capture (no copy at all: a benchmark's camera
    then costs only its PTP conversation)."""
    bodies = {}
    for i, band in enumerate(BANDS):
        size = rgb_bytes if band == "RGB" else band_bytes
        pattern = bytes((i * 7 + k) % 251 for k in range(251))
        bodies[band] = (pattern * (size // 251 + 1))[: max(size - 8, 0)]

    same = {band: (b"\xff\xd8\xff\xe0" if band == "RGB" else b"II*\x00") + bytes(4) + body
            for band, body in bodies.items()}  # fmt: skip

    def source(seq: int, when: dt.datetime) -> dict[str, bytes]:
        if not distinct:
            return same
        return {
            band: (b"\xff\xd8\xff\xe0" if band == "RGB" else b"II*\x00") + seq.to_bytes(4, "little") + body
            for band, body in bodies.items()
        }

    return source


@dataclass
class Row:
    """A straight row driven at a speed varying between ``v_min`` and ``v_max`` (unscaled m/s), braking
    to a stop over the last ``brake_m`` (a tractor does not stop dead)."""

    length_m: float = 100.0
    v_min: float = 1.0
    v_max: float = 1.5
    period_s: float = 40.0  # of the speed variation, unscaled
    scale: float = 4.0
    heading_deg: float = 35.0
    origin: tuple[float, float, float] = ORIGIN
    brake_m: float = 1.0

    def __post_init__(self) -> None:
        # integrate once on a fine grid (unscaled time), then interpolate
        step = 0.001
        ts, ds, vs = [0.0], [0.0], [self._cruise(0.0)]
        brake_v: float | None = None
        brake_d = 0.0
        while ds[-1] < self.length_m and len(ts) < 10_000_000:
            tau = ts[-1] + step
            left = self.length_m - ds[-1]
            if brake_v is None and left <= self.brake_m:
                brake_v, brake_d = vs[-1], ds[-1]
            if brake_v is not None:
                frac = max(0.0, (self.length_m - ds[-1]) / max(self.length_m - brake_d, 1e-9))
                v = max(brake_v * math.sqrt(frac), 0.05)  # constant deceleration
            else:
                v = self._cruise(tau)
            ts.append(tau)
            ds.append(min(ds[-1] + v * step, self.length_m))
            vs.append(v)
        vs[-1] = 0.0
        self._ts, self._ds, self._vs = ts, ds, vs

    def _cruise(self, tau: float) -> float:
        mid, amp = (self.v_min + self.v_max) / 2, (self.v_max - self.v_min) / 2
        return mid + amp * math.sin(2 * math.pi * tau / self.period_s)

    def _at(self, t: float, values: list[float]) -> float:
        tau = t * self.scale
        if tau <= 0:
            return values[0] if values is self._ds else 0.0
        if tau >= self._ts[-1]:
            return values[-1]
        i = bisect.bisect_right(self._ts, tau)
        a, b = self._ts[i - 1], self._ts[i]
        w = (tau - a) / (b - a)
        return values[i - 1] + (values[i] - values[i - 1]) * w

    def distance(self, t: float) -> float:
        """Metres along the row ``t`` real seconds after the start of motion."""
        return self._at(t, self._ds)

    def speed(self, t: float) -> float:
        """Real m/s."""
        return self._at(t, self._vs) * self.scale

    def duration(self) -> float:
        """Real seconds to the end of the row."""
        return self._ts[-1] / self.scale

    def position(self, d: float) -> tuple[float, float, float]:
        lat0, lon0, alt = self.origin
        h = math.radians(self.heading_deg)
        m_lat = math.radians(1.0) * EARTH_RADIUS_M
        m_lon = m_lat * math.cos(math.radians(lat0))
        return lat0 + d * math.cos(h) / m_lat, lon0 + d * math.sin(h) / m_lon, alt

    def along(self, lat: float, lon: float) -> float:
        """Metres along the row of a position (its projection on the row's axis)."""
        lat0, lon0, _ = self.origin
        m_lat = math.radians(1.0) * EARTH_RADIUS_M
        dn = (lat - lat0) * m_lat
        de = (lon - lon0) * m_lat * math.cos(math.radians(lat0))
        h = math.radians(self.heading_deg)
        return dn * math.cos(h) + de * math.sin(h)


class NmeaFeeder:
    """A receiver on a pty: epochs at ``rate_hz`` real, positions from the row once ``go()`` was called.

    Faults: ``garbage(bytes)`` (written between epochs), ``lose_fix(seconds)`` (quality-0 epochs, no
    position), ``unplug()``/``replug()``. ``go_mono`` is when motion began (truth at any monotonic time).
    """

    def __init__(self, row: Row, *, rate_hz: float | None = None, errors: ErrorModel | None = None,
                 talker: str = "GN") -> None:  # fmt: skip
        self.row = row
        self.rate_hz = rate_hz or 10.0 * row.scale
        self.errors = errors
        self.talker = talker
        self.pty = SerialPty(prefix="vinemap-rig-")
        self.port = self.pty.port
        self.go_mono: float | None = None
        self.epochs = 0
        self.garbage_bytes = 0
        self.no_fix_epochs = 0
        self._garbage: list[bytes] = []
        self._no_fix_until = 0.0
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._t0 = dt.datetime.now(dt.UTC)
        self._m0 = time.monotonic()

    # -- plug -----------------------------------------------------------------------------------------
    def replug(self) -> None:
        self.pty.replug()

    def unplug(self) -> None:
        self.pty.unplug()

    # -- faults and motion ----------------------------------------------------------------------------
    def go(self) -> float:
        self.go_mono = time.monotonic()
        return self.go_mono

    def truth(self, mono: float) -> float:
        """Metres along the row at host monotonic time ``mono``."""
        return 0.0 if self.go_mono is None else self.row.distance(mono - self.go_mono)

    def finished(self) -> bool:
        return self.go_mono is not None and time.monotonic() - self.go_mono >= self.row.duration()

    def garbage(self, data: bytes) -> None:
        with self._lock:
            self._garbage.append(data)

    def lose_fix(self, seconds: float) -> None:
        self._no_fix_until = time.monotonic() + seconds

    # -- run ------------------------------------------------------------------------------------------
    def start(self) -> NmeaFeeder:
        self.replug()
        self._thread = threading.Thread(target=self._run, name="rig-gnss", daemon=True)
        self._thread.start()
        return self

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
        self.pty.close()

    def __enter__(self) -> NmeaFeeder:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _run(self) -> None:
        k = 0
        while not self._stop.is_set():
            due = self._m0 + k / self.rate_hz
            if self._stop.wait(max(0.0, due - time.monotonic())):
                return
            now = time.monotonic()
            self._write(self._epoch(now))
            k += 1

    def _epoch(self, mono: float) -> bytes:
        when = self._t0 + dt.timedelta(seconds=mono - self._m0)
        t = 0.0 if self.go_mono is None else mono - self.go_mono
        d = self.row.distance(t)
        lat, lon, alt = self.row.position(d)
        speed = self.row.speed(t)
        t_s = mono - self._m0
        if mono < self._no_fix_until or (self.errors is not None and not self.errors.available(t_s)):
            self.no_fix_epochs += 1
            lines = nmea.epoch_sentences(when, None, None, None, quality=0, sats=0, hdop=None, talker=self.talker)
        else:
            quality = 4
            sig: tuple[float | None, float | None, float | None] = (0.01, 0.01, 0.02)
            if self.errors is not None:
                lat, lon, alt = self.errors.apply(lat, lon, alt, t_s)
                quality = self.errors.quality
                sig = self.errors.sigma()
            lines = nmea.epoch_sentences(
                when, lat, lon, alt, quality=quality, sats=14, hdop=0.7, speed_mps=speed,
                course_deg=self.row.heading_deg, sigma_lat_m=sig[0], sigma_lon_m=sig[1], sigma_alt_m=sig[2],
                talker=self.talker,
            )  # fmt: skip
        data = "".join(lines).encode()
        with self._lock:
            junk, self._garbage = b"".join(self._garbage), []
        if junk:
            self.garbage_bytes += len(junk)
            data = junk + data
        self.epochs += 1
        return data

    def _write(self, data: bytes) -> None:
        with contextlib.suppress(OSError):  # a full buffer or nobody reading: the epoch is lost, as on a UART
            self.pty.write(data)


def _short_dir() -> Path:
    """A directory whose socket paths stay under AF_UNIX's 107 bytes (pytest's tmp_path may not)."""
    return Path(tempfile.mkdtemp(prefix="vm"))


def config_for(tmp: Path, gnss_port: str, camera_url: str, *, scale: float = 4.0, spacing_m: float = 0.5,
               **capture: object) -> DaemonConfig:  # fmt: skip
    """Daemon settings for the rig: paths under ``tmp``, clock-bound settings divided by ``scale``."""
    base: dict[str, object] = {
        "data_dir": tmp / "data", "socket": _short_dir() / "capture.sock", "trigger_distance_m": spacing_m,
        "min_interval_s": 0.25 / scale, "fallback_interval_s": 1.0 / scale, "fix_timeout_s": max(0.5 / scale, 0.3),
        "max_extrapolation_s": 0.5 / scale, "standstill_mps": 0.15 * scale, "min_free_mb": 1.0,
        "camera_reconnect_min_s": 0.05, "camera_reconnect_max_s": 0.2, "ready_timeout_s": 5.0,
        "start_timeout_s": 5.0, "download_chunk_bytes": 16 * 1024,
    }  # fmt: skip
    base.update(capture)
    return DaemonConfig(
        capture=CaptureSettings.model_validate(base),
        camera=CameraSettings.model_validate({"url": camera_url, "timeout_s": 2.0}),
        gnss=GnssSettings.model_validate(
            {"port": gnss_port, "reconnect_min_s": 0.05, "reconnect_max_s": 0.2, "silence_s": 1.0}
        ),
        logbook_path=tmp / "logbook.sqlite",
    )


def wait_until(cond: Callable[[], object], timeout: float, what: str = "condition", poll: float = 0.02) -> None:
    """Poll ``cond`` until true (the state lives in another thread or process: nothing to await)."""
    deadline = time.monotonic() + timeout
    while not cond():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout} s waiting for {what}")
        time.sleep(poll)


def percentile(values: list[float], q: float) -> float:
    s = sorted(values)
    return s[min(len(s) - 1, max(0, math.ceil(q * len(s)) - 1))]


@dataclass
class Rig:
    """A running daemon on the rig: the virtual camera ``vs``, the receiver ``feed``, the ``daemon``."""

    vs: Any
    feed: NmeaFeeder
    daemon: Any
    tmp: Path
    row: Row
    camera_id: str

    def db(self) -> sqlite3.Connection:
        """A read-only connection, after the daemon's queued writes are committed."""
        if self.daemon.logbook is not None and not self.daemon._closed:
            self.daemon.logbook.flush(30)
        conn = sqlite3.connect(f"file:{self.tmp / 'logbook.sqlite'}?mode=ro", uri=True, timeout=30)
        conn.row_factory = sqlite3.Row
        return conn

    def captures(self) -> list[sqlite3.Row]:
        with contextlib.closing(self.db()) as db:
            return db.execute("SELECT * FROM captures ORDER BY acquisition_id, seq").fetchall()

    def images(self) -> list[sqlite3.Row]:
        with contextlib.closing(self.db()) as db:
            return db.execute("SELECT * FROM images ORDER BY id").fetchall()

    def events(self, source: str | None = None, kind: str | None = None) -> list[sqlite3.Row]:
        with contextlib.closing(self.db()) as db:
            rows = db.execute("SELECT * FROM events ORDER BY id").fetchall()
        return [r for r in rows if (source is None or r["source"] == source) and (kind is None or r["kind"] == kind)]

    def drive(self, until_m: float | None = None, timeout: float = 120.0) -> None:
        """Start the tractor and wait until it passed ``until_m`` (the row's end by default)."""
        if self.feed.go_mono is None:
            self.feed.go()
        if until_m is None:
            wait_until(self.feed.finished, timeout, "the end of the row")
        else:
            wait_until(lambda: self.feed.truth(time.monotonic()) >= until_m, timeout, f"{until_m} m")

    def finish(self, timeout: float = 60.0) -> None:
        """Stop and wait for the acquisition to close."""
        from capture.daemon import State

        self.daemon.stop_recording()
        assert self.daemon.sm.wait_for({State.IDLE, State.ERROR}, timeout), self.daemon.status_line()


@contextlib.contextmanager
def rig(row: Row | None = None, *, camera: dict[str, Any] | None = None, errors: ErrorModel | None = None,
        tmp: Path | None = None, open_camera: Any = None, reuse: Rig | None = None,
        **capture: Any) -> Iterator[Rig]:  # fmt: skip
    """A virtual Sequoia (``camera`` kwargs; or the camera of ``reuse``, an earlier rig: a camera that
    outlives a daemon), a receiver on a pty driving ``row``, and a started daemon."""
    from capture.daemon import Daemon
    from sim.sequoia import VirtualSequoia
    from vinemap.devices import register_virtual_devices

    register_virtual_devices()  # the daemon opens sim:// URLs, as under the CLI
    row = row or Row()
    own = tmp is None
    base = Path(tempfile.mkdtemp(prefix="vmrig")) if tmp is None else tmp
    if reuse is not None:
        vs, name = reuse.vs, reuse.camera_id
    else:
        name = f"rig-{uuid.uuid4().hex[:8]}"
        vs = VirtualSequoia(**{"image_source": small_source, "name": name, **(camera or {})})
    feed = NmeaFeeder(row, errors=errors).start()
    daemon = None
    try:
        cfg = config_for(base, feed.port, f"sim://sequoia?id={name}", scale=row.scale, **capture)
        daemon = Daemon(cfg, open_camera=open_camera).start()
        wait_until(lambda: daemon.gnss_now() is not None, 10, "a first fix")
        yield Rig(vs, feed, daemon, base, row, name)
    finally:
        if daemon is not None:
            daemon.close()
        feed.close()
        if own:
            shutil.rmtree(base, ignore_errors=True)
