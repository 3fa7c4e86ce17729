"""The capture daemon: owns the camera and the GNSS receiver, records rows into the logbook.

States (:class:`State`), every transition an ``events`` row (source ``capture``, kind ``state``) and an
``sd_notify`` STATUS::

    idle -> starting -> recording -> finishing -> idle
              |            |            |
              +-> error <--+------------+          error -> idle (stop) | starting (start)
    recording/finishing -> idle only on shutdown: the acquisition is then marked interrupted

Threads: the GNSS receiver's reader (fixes -> logbook, track -> trigger policy), the trigger loop (polls
:class:`~capture.trigger.TriggerPolicy`, captures, commits each capture before the next trigger), the
downloader, the camera link (reopens a lost camera), the control socket, the optional button, a supervisor
(liveness of every loop for the watchdog, GNSS counts, disk space, closing a finished acquisition).

Each capture row holds: host trigger time (wall and monotonic), camera transaction id, the fix at trigger
time (interpolated between the fixes around it once the next one arrives, extrapolated from the last two
until then) with quality, age and horizontal sigma, raw sunshine values, status mask, temperatures,
angles, and one ``images`` row per file announced.

A power cut leaves acquisitions in ``recording``/``finishing``: at the next start they become
``interrupted`` (resumable: ``vinemap start --resume``) and their files still on the camera are downloaded.
"""

from __future__ import annotations

import bisect
import contextlib
import datetime as dt
import json
import logging
import math
import sqlite3
import sys
import threading
import time
import uuid as uuidlib
from collections import deque
from collections.abc import Callable
from concurrent.futures import Future
from dataclasses import dataclass, field, replace
from enum import StrEnum
from pathlib import Path
from typing import Any

from capture.button import Button
from capture.camera import CameraGap, CameraLink, Opener, wall_now
from capture.control import ControlClient, ControlError, ControlServer
from capture.downloader import Downloader, free_bytes, is_disk_full
from capture.settings import CaptureSettings
from capture.systemd import Notifier, Watchdog
from capture.trigger import LocalFrame, TrackPoint, Trigger, TriggerPolicy, default_spacing_m
from device.errors import DeviceDisconnected, DeviceError, StoreFull, Unsupported
from device.gnss import Fix, Gap, GnssError, GnssReceiver, interpolate
from device.sequoia import Capture, Sequoia
from device.settings import CameraSettings, GnssSettings
from logbook import jobs
from logbook.db import Logbook, LogbookError
from logbook.gnss import FixLogger

logger = logging.getLogger(__name__)


class State(StrEnum):
    IDLE = "idle"
    STARTING = "starting"
    RECORDING = "recording"
    FINISHING = "finishing"
    ERROR = "error"


TRANSITIONS: dict[State, frozenset[State]] = {
    State.IDLE: frozenset({State.STARTING}),
    State.STARTING: frozenset({State.RECORDING, State.ERROR, State.IDLE}),
    State.RECORDING: frozenset({State.FINISHING, State.ERROR, State.IDLE}),
    State.FINISHING: frozenset({State.IDLE, State.ERROR}),
    State.ERROR: frozenset({State.IDLE, State.STARTING}),
}
ROLES = ("reference", "target")


class CaptureError(Exception):
    """The daemon cannot do what was asked (no camera, disk full, wrong state)."""


class TransitionError(CaptureError):
    """A state change the machine does not allow."""


@dataclass(frozen=True)
class Transition:
    old: State
    new: State
    message: str
    at_mono: float
    at_wall: str


class StateMachine:
    """The daemon's state; ``to()`` checks the transition and tells ``on_change`` (logbook, systemd)."""

    def __init__(self, on_change: Callable[[Transition], object] | None = None) -> None:
        self.state = State.IDLE
        self.message = ""
        self.since_mono = time.monotonic()
        self.history: deque[Transition] = deque(maxlen=200)
        self.on_change = on_change
        self._cond = threading.Condition(threading.RLock())

    def to(self, new: State, message: str = "") -> Transition:
        with self._cond:
            if new not in TRANSITIONS[self.state]:
                raise TransitionError(f"no transition {self.state} -> {new}")
            tr = Transition(self.state, new, message, time.monotonic(), wall_now())
            logger.info("state %s -> %s%s", tr.old, tr.new, f": {message}" if message else "")
            if self.on_change is not None:
                try:
                    self.on_change(tr)  # queued before anyone can see the new state: events stay in order
                except Exception:
                    logger.exception("state change not recorded")
            self.state, self.message, self.since_mono = new, message, tr.at_mono
            self.history.append(tr)
            self._cond.notify_all()
        return tr

    def wait_for(self, states: set[State], timeout: float | None = None) -> bool:
        with self._cond:
            return self._cond.wait_for(lambda: self.state in states, timeout)


@dataclass
class DaemonConfig:
    capture: CaptureSettings = field(default_factory=CaptureSettings)  # type: ignore[arg-type]
    camera: CameraSettings = field(default_factory=CameraSettings)  # type: ignore[arg-type]
    gnss: GnssSettings = field(default_factory=GnssSettings)  # type: ignore[arg-type]
    logbook_path: Path = Path("/var/lib/vinemap/logbook.sqlite")
    logbook_max_batch: int = 2000

    @property
    def spacing_m(self) -> float:
        c = self.capture
        if c.trigger_distance_m is not None:
            return c.trigger_distance_m
        return default_spacing_m(c.overlap, c.distance_to_row_m, c.fov_deg)


@dataclass
class Acquisition:
    id: int
    uuid: str
    row: str | None
    role: str
    data_dir: Path
    next_seq: int = 0
    captures: int = 0
    failed_triggers: int = 0  # captures the camera did not deliver (timeout, busy, error)
    missed: int = 0  # triggers due while the camera was away (all gaps)
    missed_gap: int = 0  # the same, in the current gap
    resumed: bool = False


@dataclass
class FixAt:
    """The fix at a trigger time, as a capture row stores it."""

    lat: float | None
    lon: float | None
    alt: float | None
    quality: int
    age_s: float | None
    sigma_h_m: float | None
    utc: str | None
    method: str  # interpolated, extrapolated, nearest, none


def _sigma_h(f: Fix) -> float | None:
    if f.sigma_lat_m is None or f.sigma_lon_m is None:
        return None
    return math.hypot(f.sigma_lat_m, f.sigma_lon_m)


def fix_at(fixes: list[Fix], t_mono: float, max_extrapolation_s: float, max_span_s: float = 1.0) -> FixAt:
    """The position at host time ``t_mono`` from fixes in receive order.

    Between two positioned fixes at most ``max_span_s`` apart: ``device.gnss.interpolate`` ("interpolated",
    age = time to the nearer one). Past the newest: extrapolated from the last two at their velocity for up
    to ``max_extrapolation_s`` ("extrapolated", age = time since the newest). When the receiver reported no
    fix at that time: the last position with quality 0 ("lost"). Else the nearest fix ("nearest").
    """
    pts = [f for f in fixes if f.has_position]
    if not pts:
        return FixAt(None, None, None, 0, None, None, None, "none")
    before = [f for f in fixes if f.recv_mono <= t_mono]
    keys = [f.recv_mono for f in pts]
    i = bisect.bisect_left(keys, t_mono)
    if before and not before[-1].has_position:
        j = max(i - 1, 0)
        f = pts[j]
        return FixAt(f.lat, f.lon, f.alt, 0, abs(t_mono - keys[j]), _sigma_h(f), f.utc, "lost")
    if i < len(pts) and keys[i] == t_mono:
        f = pts[i]
        return FixAt(f.lat, f.lon, f.alt, f.quality, 0.0, _sigma_h(f), f.utc, "interpolated")
    if 0 < i < len(pts) and keys[i] - keys[i - 1] <= max_span_s:
        f = interpolate(pts[i - 1 : i + 1], t_mono)
        age = min(t_mono - keys[i - 1], keys[i] - t_mono)
        return FixAt(f.lat, f.lon, f.alt, f.quality, age, _sigma_h(f), f.utc, "interpolated")
    if i == 0:
        f = pts[0]
        return FixAt(f.lat, f.lon, f.alt, f.quality, keys[0] - t_mono, _sigma_h(f), f.utc, "nearest")
    last = pts[i - 1]
    age = t_mono - last.recv_mono
    prev = pts[i - 2] if i >= 2 else None
    if prev is not None and age <= max_extrapolation_s and 0 < last.recv_mono - prev.recv_mono <= max_span_s:
        span = last.recv_mono - prev.recv_mono
        assert last.lat is not None and last.lon is not None and prev.lat is not None and prev.lon is not None
        w = age / span
        lat = last.lat + (last.lat - prev.lat) * w
        lon = last.lon + (last.lon - prev.lon) * w
        alt = last.alt + (last.alt - prev.alt) * w if last.alt is not None and prev.alt is not None else last.alt
        when = last.time + dt.timedelta(seconds=age) if last.time is not None else None
        utc = when.isoformat(timespec="milliseconds").replace("+00:00", "Z") if when else last.utc
        return FixAt(lat, lon, alt, last.quality, age, _sigma_h(last), utc, "extrapolated")
    return FixAt(last.lat, last.lon, last.alt, last.quality, age, _sigma_h(last), last.utc, "nearest")


def _iso(t: dt.datetime | None = None) -> str:
    t = t or dt.datetime.now(dt.UTC)
    return t.isoformat(timespec="milliseconds").replace("+00:00", "Z")


_GRADES = (("rtk", {4, 5}), ("dgps", {2, 3}), ("gps", {1, 6}))


def gnss_grade(qualities: set[int | None]) -> str:
    """The best grade among GGA qualities: rtk (4 fixed, 5 float), dgps (2, 3), gps (1, 6 DR), else none."""
    for grade, codes in _GRADES:
        if qualities & codes:
            return grade
    return "none"


def band_of(name: str) -> str:
    """``IMG_180101_120000_0001_RGB.JPG`` -> ``RGB``."""
    stem = name.rsplit(".", 1)[0]
    return stem.rsplit("_", 1)[-1].upper() if "_" in stem else stem.upper()


class Daemon:
    """The capture daemon. ``start()`` opens everything and returns once READY; ``close()`` shuts down
    (a recording row is marked interrupted). ``handle()`` serves the control socket."""

    def __init__(
        self,
        config: DaemonConfig,
        *,
        open_camera: Opener | None = None,
        notifier: Notifier | None = None,
        serve_socket: bool = True,
    ) -> None:
        self.config = config
        self.settings = config.capture
        self.spacing_m = config.spacing_m
        self.data_dir = Path(self.settings.data_dir)
        self.notifier = notifier or Notifier()
        self.watchdog = Watchdog(self.notifier)
        self.sm = StateMachine(self._on_transition)
        self.serve_socket = serve_socket
        self.logbook: Logbook | None = None
        self.gnss: GnssReceiver | None = None
        self.fixlog: FixLogger | None = None
        self.link = CameraLink(
            open_camera or self._open_camera,
            sensors=config.camera.sensors,
            keep_sensors_on=config.camera.keep_sensors_on,
            reconnect_min_s=self.settings.camera_reconnect_min_s,
            reconnect_max_s=self.settings.camera_reconnect_max_s,
            on_connect=self._on_camera_connect,
            on_alive=lambda: self.watchdog.checkin("camera"),
        )
        self.downloader: Downloader | None = None
        self.control: ControlServer | None = None
        self.button: Button | None = None
        self.acq: Acquisition | None = None
        self.last_acq: dict[str, Any] | None = None  # summary of the last acquisition this run let go of
        self.policy = self._new_policy()
        self.latencies: deque[float] = deque(maxlen=100_000)  # trigger -> committed, seconds
        self.lateness: deque[float] = deque(maxlen=100_000)  # due -> trigger sent, seconds
        self.phases: deque[tuple[float, float, float]] = deque(maxlen=100_000)  # capture, readings, commit
        self.geotag_enabled = self.settings.geotag
        self._max_span_s = 2 * self.settings.fix_timeout_s  # no interpolation across a fix loss
        self._clock_synced_mono: float | None = None
        self.fix_lost = False
        self._fixes: deque[Fix] = deque(maxlen=600)
        self._frame: LocalFrame | None = None
        self._refine: list[tuple[int, float]] = []  # (capture id, trigger mono) awaiting the next fix
        self._track = threading.Condition()
        self._ctl = threading.RLock()
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._failures_in_row = 0
        self._gnss_bytes = -1
        self._last_fix_mono = 0.0
        self._started = False
        self._closed = False

    # -- life cycle -----------------------------------------------------------------------------------
    def start(self) -> Daemon:
        """Logbook, recovery, devices, loops, control socket; READY=1 once the devices are open (or the
        ready timeout passed: STATUS names what is missing)."""
        if self._started:
            return self
        self._started = True
        # the trigger loop must get the interpreter back fast from the downloader and the GNSS parser:
        # hand the GIL over every 1 ms instead of 5
        sys.setswitchinterval(min(sys.getswitchinterval(), 0.001))
        self.data_dir.mkdir(parents=True, exist_ok=True)
        self.logbook = Logbook(self.config.logbook_path, max_batch=self.config.logbook_max_batch)
        self._recover()
        self.fixlog = FixLogger(self.logbook)
        for name in ("trigger", "download", "camera", "supervisor", "logbook", "gnss"):
            self.watchdog.register(name)
        g = self.config.gnss
        try:
            self.gnss = GnssReceiver(
                g.port, baudrate=g.baudrate, on_fix=self._on_fix, on_gap=self._on_gnss_gap,
                reconnect_min_s=g.reconnect_min_s, reconnect_max_s=g.reconnect_max_s, silence_s=g.silence_s,
                accept_simulated=g.accept_simulated,
            ).start()  # fmt: skip
        except GnssError as err:
            self._event("gnss", "error", f"GNSS receiver unusable: {err}", {"port": g.port})
            logger.error("GNSS receiver unusable (%s): triggering by time only", err)
            self.gnss = None
        self.link.start()
        self.downloader = Downloader(
            self.logbook, self.data_dir, self.link,
            retries=self.settings.download_retries,
            min_free_bytes=int(self.settings.min_free_mb * 1e6),
            on_disk_full=self._on_disk_full, on_event=self._event_raw,
            on_alive=lambda: self.watchdog.checkin("download"), on_done=self._on_file_done,
        ).start()  # fmt: skip
        self._spawn(self._trigger_loop, "trigger")
        self._spawn(self._supervisor, "supervisor")
        if self.serve_socket:
            self.control = ControlServer(self.settings.socket, self.handle).start()
            self.watchdog.register("control")
        if self.settings.button_device:
            self.button = Button(
                self.settings.button_device, self.toggle, key=self.settings.button_key,
                on_alive=lambda: self.watchdog.checkin("button"),
            ).start()  # fmt: skip
            self.watchdog.register("button")
        deadline = time.monotonic() + self.settings.ready_timeout_s
        if self.gnss is not None:
            self.gnss.wait_connected(max(0.0, deadline - time.monotonic()))
        self.link.opened_once.wait(max(0.0, deadline - time.monotonic()))
        self.notifier.ready(self.status_line())
        self.watchdog.start()
        self._event("capture", "ready", self.status_line(), {"spacing_m": self.spacing_m})
        logger.info("capture daemon ready: %s (spacing %.3f m)", self.status_line(), self.spacing_m)
        return self

    def close(self) -> None:
        """Shut down: a recording or finishing row is flushed and marked interrupted (resumable)."""
        if self._closed:
            return
        self._closed = True
        self.notifier.stopping("shutting down")
        if self.button is not None:
            self.button.close()
        if self.control is not None:
            self.control.close()
        with self._ctl:
            if self.sm.state in (State.RECORDING, State.FINISHING, State.STARTING) and self.acq is not None:
                left = self._pending_files(self.acq.id)
                self._set_acquisition(
                    self.acq.id, "interrupted",
                    f"daemon stopped while {self.sm.state}; {left} files still on the camera; resumable",
                )  # fmt: skip
                self.sm.to(State.IDLE, "shutdown: acquisition interrupted")
                self.acq = None
        self._stop.set()
        with self._track:
            self._track.notify_all()
        for t in self._threads:
            t.join()
        if self.downloader is not None:
            self.downloader.close()
        if self.gnss is not None:
            self.gnss.close()
        self.link.close()
        if self.fixlog is not None and self.logbook is not None:
            with contextlib.suppress(Exception):
                self.fixlog.close(self.gnss.counts if self.gnss else None)
        self.watchdog.close()
        if self.logbook is not None:
            self.logbook.close()
        self.notifier.close()

    def __enter__(self) -> Daemon:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _spawn(self, fn: Callable[[], None], name: str) -> None:
        t = threading.Thread(target=fn, name=name, daemon=True)
        t.start()
        self._threads.append(t)

    def _open_camera(self) -> Sequoia:
        return Sequoia.open(self.config.camera.url, chunk_size=self.settings.download_chunk_bytes)

    def _new_policy(self) -> TriggerPolicy:
        s = self.settings
        return TriggerPolicy(
            self.spacing_m, min_interval_s=s.min_interval_s, fallback_interval_s=s.fallback_interval_s,
            standstill_mps=s.standstill_mps, fix_timeout_s=s.fix_timeout_s, max_extrapolation_s=s.max_extrapolation_s,
        )  # fmt: skip

    # -- recovery after a power cut -------------------------------------------------------------------
    def _recover(self) -> None:
        assert self.logbook is not None
        msg = "the daemon stopped while recording (power cut or crash); resumable with vinemap start --resume"

        def op(conn: sqlite3.Connection) -> list[tuple[int, str, int]]:
            rows = conn.execute(
                "SELECT id, state, (SELECT count(*) FROM images i WHERE i.acquisition_id=a.id AND downloaded=0) "
                "FROM acquisitions a WHERE state IN ('recording', 'finishing', 'starting')"
            ).fetchall()
            for acq_id, _state, _left in rows:
                conn.execute(
                    "UPDATE acquisitions SET state='interrupted', state_message=? WHERE id=?", (msg, acq_id)
                )
            return [(int(r[0]), str(r[1]), int(r[2])) for r in rows]

        for acq_id, was, left in self.logbook.submit(op).result(30):
            logger.warning("acquisition %d was %s at the last stop: interrupted, %d files to fetch", acq_id, was, left)
            self._event(
                "capture", "interrupted", f"acquisition {acq_id} was {was} when the daemon stopped; "
                f"{left} files still to download", {"was": was, "files_left": left}, acq_id,
            )  # fmt: skip

    # -- logbook helpers ------------------------------------------------------------------------------
    def _event(self, source: str, kind: str, message: str, data: dict[str, Any] | None = None,
               acq_id: int | None = None) -> Future[int] | None:
        if self.logbook is None:
            return None
        record = {
            "at_wall": wall_now(), "at_mono": time.monotonic(), "source": source, "kind": kind,
            "acquisition_id": acq_id if acq_id is not None else (self.acq.id if self.acq else None),
            "message": message, "data": json.dumps(data or {}, default=str),
        }  # fmt: skip
        try:
            return self.logbook.insert("events", record)
        except LogbookError as err:
            logger.error("event not recorded (%s): %s", err, message)
            return None

    def _event_raw(self, source: str, kind: str, message: str, data: dict[str, Any], acq: int | None) -> None:
        self._event(source, kind, message, data, acq)

    def _set_acquisition(self, acq_id: int, state: str, message: str, **extra: Any) -> None:
        assert self.logbook is not None
        try:
            self.logbook.update("acquisitions", acq_id, {"state": state, "state_message": message, **extra}).result(10)
        except (LogbookError, TimeoutError) as err:
            logger.error("acquisition %d not marked %s (%s): %s", acq_id, state, err, message)

    def _pending_files(self, acq_id: int) -> int:
        assert self.logbook is not None and self.downloader is not None
        db = self.logbook.reader()
        try:
            return self.downloader.pending(db.conn, acq_id)
        finally:
            db.conn.close()

    def _on_transition(self, tr: Transition) -> None:
        line = self.status_line(tr.new, tr.message)
        self.notifier.status(line)
        self._event("capture", "state", f"{tr.old} -> {tr.new}" + (f": {tr.message}" if tr.message else ""),
                    {"from": tr.old.value, "to": tr.new.value, "message": tr.message})

    # -- control --------------------------------------------------------------------------------------
    def handle(self, request: dict[str, Any]) -> dict[str, Any]:
        cmd = request.get("cmd")
        try:
            if cmd == "status":
                return self.status()
            if cmd == "ping":
                return {"pong": True}
            if cmd == "start":
                return self.start_recording(request.get("row"), request.get("role"), request.get("resume"))
            if cmd == "stop":
                return self.stop_recording(force=bool(request.get("force")))
        except CaptureError as err:
            raise ControlError(str(err)) from err
        raise ControlError(f"unknown command {cmd!r} (start, stop, status)")

    def toggle(self) -> None:
        """The physical key: Start when idle (or after an error), Stop when recording."""
        try:
            if self.sm.state in (State.IDLE, State.ERROR):
                self.start_recording(None, None, None)
            elif self.sm.state == State.RECORDING:
                self.stop_recording()
        except CaptureError as err:
            logger.warning("button: %s", err)

    def start_recording(self, row: Any = None, role: str | None = None, resume: Any = None) -> dict[str, Any]:
        """Open an acquisition (or continue an interrupted one with ``resume``: True for the latest, or
        an id) and start triggering. Returns once recording, or raises ``CaptureError``."""
        if role is not None and role not in ROLES:
            raise CaptureError(f"role must be reference or target, not {role!r}")
        row_name = None if row is None or str(row).strip() == "" else str(row).strip()
        with self._ctl:
            if self.sm.state not in (State.IDLE, State.ERROR):
                raise CaptureError(f"cannot start: the daemon is {self.sm.state}")
            self.sm.to(State.STARTING, f"row {row_name}" if row_name else "")
            try:
                acq = self._open_acquisition(row_name, role, resume)
            except CaptureError as err:
                self.sm.to(State.ERROR, str(err))
                raise
            with self._track:
                self.policy = self._new_policy()
                self._seed_policy()
                self.acq = acq
                if self.fixlog is not None:
                    self.fixlog.acquisition_id = acq.id
                self.fix_lost = False
            if self.downloader is not None:
                if self.settings.download == "after":
                    self.downloader.pause()
                else:
                    self.downloader.resume()
            what = f"{'resumed' if acq.resumed else 'recording'} row {acq.row or '?'} ({acq.role}), acquisition {acq.id}"
            self.sm.to(State.RECORDING, what)
            with self._track:
                self._track.notify_all()
        return {"state": self.sm.state.value, "acquisition": self._acq_summary()}

    def _seed_policy(self) -> None:
        """Feed the new policy the last second of track, so it knows speed and fix at once."""
        if not self._fixes:
            return
        horizon = self._fixes[-1].recv_mono - 1.0
        for fix in self._fixes:
            if fix.recv_mono >= horizon:
                self.policy.update(self._track_point(fix))

    def _track_point(self, fix: Fix) -> TrackPoint:
        if not fix.has_position:
            return TrackPoint(fix.recv_mono, None, None)
        assert fix.lat is not None and fix.lon is not None
        if self._frame is None:
            self._frame = LocalFrame(fix.lat, fix.lon)
        x, y = self._frame.to_local(fix.lat, fix.lon)
        return TrackPoint(fix.recv_mono, x, y, fix.speed_mps)

    def _open_acquisition(self, row: str | None, role: str | None, resume: Any) -> Acquisition:
        assert self.logbook is not None
        if not self.link.wait_connected(self.settings.start_timeout_s):
            raise CaptureError(f"camera not connected ({self.link.last_error or 'no device'})")
        free = free_bytes(self.data_dir)
        if free < self.settings.min_free_mb * 1e6:
            raise CaptureError(
                f"disk full: {free / 1e6:.1f} MB free in {self.data_dir} (min_free_mb {self.settings.min_free_mb:g})"
            )
        if self.downloader is not None and not self.downloader.clear_disk_full():
            raise CaptureError(f"{self.downloader.disk_full}; free some space in {self.data_dir} first")
        if self._clock_synced_mono is None or time.monotonic() - self._clock_synced_mono > 600:
            self._sync_clock()  # at once to the nearest second, then to the millisecond beside recording
            self._sync_clock_soon()
        db = self.logbook.reader()
        try:
            if resume not in (None, False):
                return self._resume_acquisition(db.conn, resume, row, role)
            if role is None:
                role = self._default_role(db.conn, row)
        finally:
            db.conn.close()
        uid = str(uuidlib.uuid4())
        record = {
            "uuid": uid, "row": row, "row_assigned_by": "driver" if row else None, "role": role,
            "state": "recording", "data_dir": uid, "started_at": _iso(), "started_mono": time.monotonic(),
        }  # fmt: skip
        try:
            acq_id = self.logbook.insert("acquisitions", record).result(10)
        except LogbookError as err:
            raise CaptureError(f"logbook write failed: {err}") from err
        (self.data_dir / uid).mkdir(parents=True, exist_ok=True)
        self._event("capture", "start", f"acquisition {acq_id} row {row} {role}", {
            "uuid": uid, "spacing_m": self.spacing_m, "download": self.settings.download,
            "min_interval_s": self.settings.min_interval_s, "camera": self.link.serial,
        }, acq_id)  # fmt: skip
        return Acquisition(acq_id, uid, row, role, self.data_dir / uid)

    def _resume_acquisition(self, conn: sqlite3.Connection, resume: Any, row: str | None,
                            role: str | None) -> Acquisition:
        assert self.logbook is not None
        if resume is True or str(resume).lower() in ("true", "latest", "1", "yes"):
            found = conn.execute(
                "SELECT id FROM acquisitions WHERE state IN ('interrupted', 'error') ORDER BY id DESC LIMIT 1"
            ).fetchone()
        else:
            found = conn.execute(
                "SELECT id FROM acquisitions WHERE id=? AND state IN ('interrupted', 'error')", (int(resume),)
            ).fetchone()
        if found is None:
            raise CaptureError("no interrupted acquisition to resume")
        a = conn.execute("SELECT id, uuid, row, role FROM acquisitions WHERE id=?", (found[0],)).fetchone()
        seq = conn.execute("SELECT coalesce(max(seq) + 1, 0), count(*) FROM captures WHERE acquisition_id=?",
                           (a[0],)).fetchone()  # fmt: skip
        if (row is not None and row != a[2]) or (role is not None and role != a[3]):
            raise CaptureError(f"acquisition {a[0]} is row {a[2]} ({a[3]}): resume it as it is")
        self._set_acquisition(a[0], "recording", f"resumed at capture {seq[0]}")
        self._event("capture", "resume", f"acquisition {a[0]} resumed at capture {seq[0]}", {"seq": seq[0]}, a[0])
        (self.data_dir / a[1]).mkdir(parents=True, exist_ok=True)
        return Acquisition(a[0], a[1], a[2], a[3], self.data_dir / a[1], next_seq=int(seq[0]),
                           captures=int(seq[1]), resumed=True)  # fmt: skip

    @staticmethod
    def _default_role(conn: sqlite3.Connection, row: str | None) -> str:
        """The first closed pass of a named row is its reference; later ones are targets."""
        if row is None:
            return "target"
        ref = conn.execute(
            "SELECT 1 FROM acquisitions WHERE row=? AND role='reference' AND state IN ('closed', 'recording', "
            "'finishing', 'interrupted') LIMIT 1", (row,),
        ).fetchone()  # fmt: skip
        return "target" if ref else "reference"

    def stop_recording(self, force: bool = False) -> dict[str, Any]:
        """Stop triggering; the acquisition closes once every file is downloaded and checked. ``force``
        while finishing gives up waiting (the acquisition is then interrupted, files keep downloading)."""
        with self._ctl:
            state = self.sm.state
            if state == State.ERROR:
                if self.acq is not None:
                    self._retire("error", self.sm.message)
                self.sm.to(State.IDLE, "error acknowledged")
                return {"state": self.sm.state.value}
            if state == State.FINISHING and force and self.acq is not None:
                left = self._pending_files(self.acq.id)
                self._set_acquisition(self.acq.id, "interrupted", f"stop forced with {left} files still on the camera")
                self._retire("interrupted", f"stop forced with {left} files still on the camera")
                self.sm.to(State.IDLE, f"stop forced, {left} files left")
                return {"state": self.sm.state.value, "files_left": left}
            if state != State.RECORDING or self.acq is None:
                raise CaptureError(f"not recording (the daemon is {state})")
            acq = self.acq
            self._set_acquisition(acq.id, "finishing", "stopped; downloading", stopped_at=_iso())
            self.sm.to(State.FINISHING, f"acquisition {acq.id}: {acq.captures} captures, downloading")
            self._event("capture", "stop", f"acquisition {acq.id} stopped", self._acq_counts(), acq.id)
            if self.downloader is not None:
                self.downloader.resume()
                self.downloader.wake()
        self._maybe_finish()
        return {"state": self.sm.state.value, "acquisition": self._acq_summary()}

    def _maybe_finish(self) -> None:
        with self._ctl:
            acq = self.acq
            if self.sm.state != State.FINISHING or acq is None or self.downloader is None or self.logbook is None:
                return
            if self._pending_files(acq.id):
                return
            given_up = [why for iid, why in self.downloader.given_up.items() if self._image_acq(iid) == acq.id]
            msg = f"{acq.captures} captures" + (f", {len(given_up)} files missing" if given_up else ", all files checked")

            def op(conn: sqlite3.Connection) -> int:
                qualities = {r[0] for r in conn.execute(
                    "SELECT DISTINCT fix_quality FROM captures WHERE acquisition_id=?", (acq.id,))}  # fmt: skip
                conn.execute(
                    "UPDATE acquisitions SET state='closed', state_message=?, closed_at=?, gnss_grade=? WHERE id=?",
                    (msg, _iso(), gnss_grade(qualities), acq.id),
                )
                return jobs.queue(conn, acq.id)

            try:
                job = self.logbook.submit(op).result(10)
            except LogbookError as err:
                self._fail(f"logbook write failed closing acquisition {acq.id}: {err}")
                return
            self._event("capture", "closed", f"acquisition {acq.id} closed: {msg}",
                        {**self._acq_counts(), "job": job, "missing": given_up}, acq.id)
            self._retire("closed", msg, job=job)
            self.sm.to(State.IDLE, f"acquisition {acq.id} closed: {msg}; job {job} queued")

    def _retire(self, state: str, message: str, **extra: Any) -> None:
        """The current acquisition is over (for this run): keep its summary for status, let go of it."""
        summary = self._acq_summary()
        if summary is not None:
            self.last_acq = {**summary, "state": state, "message": message, **extra}
        self.acq = None
        if self.fixlog is not None:
            self.fixlog.acquisition_id = None

    def _image_acq(self, image_id: int) -> int | None:
        assert self.logbook is not None
        db = self.logbook.reader()
        try:
            row = db.execute("SELECT acquisition_id FROM images WHERE id=?", [image_id]).fetchone()
            return int(row[0]) if row else None
        finally:
            db.conn.close()

    def _fail(self, message: str) -> None:
        """Stop recording into the error state with ``message`` (disk full, camera store full, logbook)."""
        with self._ctl:
            if self.sm.state not in (State.RECORDING, State.STARTING, State.FINISHING):
                return
            if self.acq is not None:
                self._set_acquisition(self.acq.id, "error", message, stopped_at=_iso())
            self.sm.to(State.ERROR, message)
        logger.error("recording stopped: %s", message)

    def _on_disk_full(self, message: str) -> None:
        self._event("disk", "full", message, {"data_dir": str(self.data_dir)})
        self._fail(message)

    def _on_file_done(self, acq_id: int) -> None:
        acq = self.acq
        if acq is not None and acq_id == acq.id and self.sm.state == State.FINISHING:
            self._maybe_finish()

    # -- status ---------------------------------------------------------------------------------------
    def status_line(self, state: State | None = None, message: str | None = None) -> str:
        state = state or self.sm.state
        message = self.sm.message if message is None else message
        cam = "camera ok" if self.link.connected else f"camera missing ({self.link.last_error or 'not found'})"
        if self.gnss is None:
            gnss = "GNSS unusable"
        elif not self.gnss.connected:
            gnss = "GNSS port lost"
        else:
            latest = self.gnss.latest
            gnss = f"GNSS q{latest.quality}" if latest is not None else "GNSS no fix yet"
        return f"{state}{': ' + message if message else ''}; {cam}; {gnss}"

    def _acq_counts(self) -> dict[str, Any]:
        acq = self.acq
        c = self.policy.counts.as_dict()
        return {
            "captures": acq.captures if acq else 0, "failed_triggers": acq.failed_triggers if acq else 0,
            "missed_triggers": acq.missed if acq else 0, "trigger_counts": c,
        }  # fmt: skip

    def _acq_summary(self) -> dict[str, Any] | None:
        acq = self.acq
        if acq is None:
            return None
        return {"id": acq.id, "uuid": acq.uuid, "row": acq.row, "role": acq.role, "resumed": acq.resumed,
                **self._acq_counts()}  # fmt: skip

    def status(self) -> dict[str, Any]:
        latest = self.gnss.latest if self.gnss else None
        now = time.monotonic()
        lat = sorted(self.latencies)
        pending = None
        if self.logbook is not None and self.downloader is not None:
            with contextlib.suppress(Exception):
                pending = self._pending_files(self.acq.id) if self.acq else None
        dl = self.downloader
        return {
            "state": self.sm.state.value,
            "message": self.sm.message,
            "since_s": round(now - self.sm.since_mono, 3),
            "status": self.status_line(),
            "acquisition": self._acq_summary(),
            "last_acquisition": self.last_acq,
            "files_pending": pending,
            "camera": {"connected": self.link.connected, "serial": self.link.serial, "error": self.link.last_error,
                       "gaps": len(self.link.gaps), "geotag": self.geotag_enabled and self.link.geotag_supported},
            "gnss": {
                "connected": bool(self.gnss and self.gnss.connected),
                "fix_lost": self.fix_lost,
                "quality": latest.quality if latest else None,
                "age_s": round(now - latest.recv_mono, 3) if latest else None,
                "lat": latest.lat if latest else None, "lon": latest.lon if latest else None,
                "speed_mps": latest.speed_mps if latest else None,
                "counts": self.gnss.counts if self.gnss else {},
            },
            "trigger": {"spacing_m": self.spacing_m, "min_interval_s": self.settings.min_interval_s,
                        "counts": self.policy.counts.as_dict(),
                        "latency_p50_ms": _pct_ms(lat, 0.5), "latency_p99_ms": _pct_ms(lat, 0.99)},
            "downloads": {
                "mode": self.settings.download, "paused": dl.paused if dl else None,
                "files": dl.stats.files if dl else 0, "bytes": dl.stats.bytes if dl else 0,
                "resumed": dl.stats.resumed if dl else 0, "given_up": dl.stats.given_up if dl else 0,
                "disk_full": dl.disk_full if dl else None,
            },
            "disk_free_mb": round(free_bytes(self.data_dir) / 1e6, 1),
        }  # fmt: skip

    # -- GNSS -----------------------------------------------------------------------------------------
    def _on_fix(self, fix: Fix) -> None:
        if self.fixlog is not None:
            try:
                self.fixlog.add(fix)
            except LogbookError as err:
                logger.error("fix not logged: %s", err)
        refine: list[tuple[int, float]] = []
        fixes: list[Fix] = []
        with self._track:
            self._fixes.append(fix)
            self._last_fix_mono = fix.recv_mono
            self.policy.update(self._track_point(fix))
            if fix.has_position and self._refine:
                refine = [r for r in self._refine if r[1] <= fix.recv_mono]
                horizon = fix.recv_mono - 5.0
                self._refine = [r for r in self._refine if fix.recv_mono < r[1] and r[1] > horizon]
                fixes = list(self._fixes) if refine else []
            self._track.notify_all()
        for cid, t in refine:
            f = fix_at(fixes, t, self.settings.max_extrapolation_s, self._max_span_s)
            if f.method == "interpolated" and self.logbook is not None:
                with contextlib.suppress(LogbookError):
                    self.logbook.update("captures", cid, {
                        "lat": f.lat, "lon": f.lon, "alt": f.alt, "fix_quality": f.quality,
                        "fix_age_s": f.age_s, "sigma_h_m": f.sigma_h_m,
                    })  # fmt: skip

    def _on_gnss_gap(self, gap: Gap) -> None:
        if self.fixlog is not None:
            with contextlib.suppress(LogbookError):
                self.fixlog.acquisition_id = self.acq.id if self.acq else None
                self.fixlog.gap(gap)

    def gnss_now(self) -> dt.datetime | None:
        """GNSS time now: the latest dated fix carried forward on the monotonic clock."""
        latest = None
        with self._track:
            for f in reversed(self._fixes):
                if f.time is not None:
                    latest = f
                    break
        if latest is None or latest.time is None:
            return None
        return latest.time + dt.timedelta(seconds=time.monotonic() - latest.recv_mono)

    def _sync_clock(self, precise: bool = False) -> bool:
        """Camera clock <- GNSS time. PTP's DateTime has whole seconds: ``precise`` waits (outside the gate,
        up to a second) for GNSS time to reach a whole second and sets it then (error ~ ms); otherwise the
        nearest second is set at once (error <= 0.5 s). True if set."""
        if not self.settings.clock_sync:
            return False
        when = self.gnss_now()
        if when is None:
            logger.info("no GNSS time yet: camera clock left as is")
            return False
        if precise:
            if self._stop.wait(1.0 - when.microsecond / 1e6):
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
        self._clock_synced_mono = time.monotonic()
        logger.info("camera clock set to GNSS time %s%s", stamp.isoformat(), "" if precise else " (nearest second)")
        return True

    def _sync_clock_soon(self) -> None:
        """A precise clock sync on a thread of its own (it waits for a whole GNSS second)."""
        threading.Thread(target=self._sync_clock, args=(True,), name="clock-sync", daemon=True).start()

    # -- camera ---------------------------------------------------------------------------------------
    def _on_camera_connect(self, cam: Sequoia, gap: CameraGap | None) -> None:
        self._sync_clock(precise=True)
        if gap is None:
            self._event("camera", "connected", f"camera {self.link.serial} connected",
                        {"serial": self.link.serial, "geotag": self.link.geotag_supported})
            return
        acq = self.acq
        missed = 0
        if acq is not None:
            missed, acq.missed_gap = acq.missed_gap, 0
        data = {"duration_s": round(gap.duration_s, 3), "reason": gap.reason, "start_wall": gap.start_wall,
                "end_wall": gap.end_wall, "start_mono": gap.start_mono, "end_mono": gap.end_mono,
                "attempts": gap.attempts, "missed_triggers": missed}  # fmt: skip
        self._event("camera", "gap", f"camera away for {gap.duration_s:.2f} s ({gap.reason}); "
                    f"{missed} triggers missed", data)
        if self.downloader is not None:
            self.downloader.wake()

    # -- the trigger loop -----------------------------------------------------------------------------
    def _trigger_loop(self) -> None:
        while not self._stop.is_set():
            self.watchdog.checkin("trigger")
            with self._track:
                if self.sm.state != State.RECORDING:
                    self._track.wait(0.25)
                    continue
                now = time.monotonic()
                wake = self.policy.next_check(now)
                if wake > now:
                    self._track.wait(min(wake - now, 0.25))  # a new fix wakes it early
                    now = time.monotonic()
                trig = self.policy.poll(now)
                lost = self.policy.fix_lost(now)
            if lost != self.fix_lost:
                self._fix_lost_changed(lost)
            if trig is not None and self.sm.state == State.RECORDING:
                self._fire(trig)

    def _fix_lost_changed(self, lost: bool) -> None:
        self.fix_lost = lost
        counts = self.policy.counts.as_dict()
        if lost:
            self._event("gnss", "fix_lost", "GNSS fix lost: triggering by time", {"trigger_counts": counts})
        else:
            self._event("gnss", "fix_back", "GNSS fix back: triggering by distance", {"trigger_counts": counts})

    def _fire(self, trig: Trigger) -> None:
        acq = self.acq
        if acq is None:
            return
        if not self.link.connected:
            with self._track:
                self.policy.fired(time.monotonic(), trig)
            acq.missed += 1
            acq.missed_gap += 1
            return
        free = free_bytes(self.data_dir)
        if free < self.settings.min_free_mb * 1e6:
            self._on_disk_full(
                f"disk full: {free / 1e6:.1f} MB free in {self.data_dir} (min_free_mb {self.settings.min_free_mb:g})"
            )
            return
        timeout = self.settings.capture_timeout_s or self.config.camera.timeout_s
        t_mono = time.monotonic()
        t_wall = wall_now()
        try:
            with self.link.gate.urgent():
                cam = self.link.camera
                if cam is None or not self.link.connected:
                    raise DeviceDisconnected("camera not open")
                self._push_geotag(cam)
                t_mono = time.monotonic()
                t_wall = wall_now()
                cap = cam.capture(timeout)
                t_captured = time.monotonic()
                readings = self._readings(cam)
                t_read = time.monotonic()
        except DeviceDisconnected as err:
            self.link.lost(err)
            with self._track:
                self.policy.fired(t_mono, trig)
            acq.missed += 1
            acq.missed_gap += 1
            return
        except StoreFull as err:
            with self._track:
                self.policy.fired(t_mono, trig)
            self._event("camera", "store_full", str(err), {})
            self._fail(f"camera storage full: {err}")
            return
        except DeviceError as err:
            with self._track:
                self.policy.fired(t_mono, trig)
            acq.failed_triggers += 1
            self._failures_in_row += 1
            self._event("camera", "error", f"capture failed: {type(err).__name__}: {err}",
                        {"due_mono": trig.due_mono, "trigger_mono": t_mono, "reason": trig.reason})
            if self._failures_in_row >= 3:
                self._failures_in_row = 0
                self.link.lost(f"{type(err).__name__} three times in a row: reopening")
            return
        self._failures_in_row = 0
        with self._track:
            self.policy.fired(t_mono, trig)
            distance = self.policy.distance_at(t_mono)
            fixes = list(self._fixes)
        self.lateness.append(t_mono - trig.due_mono)
        try:
            self._commit_capture(acq, trig, cap, readings, t_mono, t_wall, fixes, distance)
        except (LogbookError, TimeoutError) as err:
            msg = f"logbook disk full: {err}" if is_disk_full(err) else f"logbook write failed: {err}"
            self._fail(msg)
            return
        done = time.monotonic()
        self.latencies.append(done - t_mono)
        self.phases.append((t_captured - t_mono, t_read - t_captured, done - t_read))
        if self.downloader is not None and self.settings.download == "during":
            self.downloader.wake()

    def _push_geotag(self, cam: Sequoia) -> None:
        if not (self.geotag_enabled and self.link.geotag_supported):
            return
        latest = self.gnss.latest if self.gnss else None
        if latest is None or not latest.has_position or latest.time is None:
            return
        now = time.monotonic()
        when = latest.time + dt.timedelta(seconds=now - latest.recv_mono)
        try:
            cam.set_geotag(replace(latest, time=when))
        except Unsupported:
            self.geotag_enabled = False
            logger.info("camera refused SetGeotag: geotags off")
        except ValueError as err:
            logger.debug("no geotag: %s", err)

    def _readings(self, cam: Sequoia) -> dict[str, Any]:
        out: dict[str, Any] = {}
        for key, fn in (("sunshine", cam.sunshine), ("status_mask", cam.status),
                        ("temperatures", cam.temperatures), ("angles", cam.angles)):  # fmt: skip
            try:
                out[key] = fn()
            except DeviceDisconnected:
                raise
            except DeviceError as err:
                logger.debug("%s not read: %s", key, err)
                out[key] = None
        return out

    def _commit_capture(self, acq: Acquisition, trig: Trigger, cap: Capture, readings: dict[str, Any],
                        t_mono: float, t_wall: str, fixes: list[Fix], distance: float) -> int:
        assert self.logbook is not None
        f = fix_at(fixes, t_mono, self.settings.max_extrapolation_s, self._max_span_s)
        seq = acq.next_seq
        objects = list(zip(cap.handles, cap.objects, strict=False))
        camera_time = objects[0][1].capture_date if objects else None
        record = {
            "acquisition_id": acq.id, "seq": seq, "trigger_wall": t_wall, "trigger_mono": t_mono,
            "trigger_reason": trig.reason, "transaction_id": cap.transaction_id, "camera_time": camera_time,
            "lat": f.lat, "lon": f.lon, "alt": f.alt, "fix_quality": f.quality, "fix_age_s": f.age_s,
            "sigma_h_m": f.sigma_h_m, "distance_m": distance,
            "sunshine": _json(readings.get("sunshine")), "status_mask": readings.get("status_mask"),
            "temperatures": _json(readings.get("temperatures")), "angles": _json(readings.get("angles")),
            "objects": len(objects), "state": "announced" if objects else "downloaded",
        }  # fmt: skip
        images = []
        seen: set[str] = set()
        for i, (handle, info) in enumerate(objects):
            band = band_of(info.filename)
            if band in seen:
                band = f"{band}{i}"
            seen.add(band)
            images.append({
                "acquisition_id": acq.id, "band": band, "object_handle": handle, "name": info.filename,
                "path": f"{acq.uuid}/{info.filename}", "size": info.compressed_size, "bytes_done": 0,
                "downloaded": 0,
            })  # fmt: skip
        cols = list(record)
        sql = f"INSERT INTO captures ({', '.join(cols)}) VALUES ({', '.join('?' * len(cols))})"
        values = [record[c] for c in cols]
        img_cols = ["capture_id", *images[0]] if images else []
        img_sql = f"INSERT INTO images ({', '.join(img_cols)}) VALUES ({', '.join('?' * len(img_cols))})"

        def op(conn: sqlite3.Connection) -> int:
            cid = int(conn.execute(sql, values).lastrowid or 0)
            if images:
                conn.executemany(img_sql, [[cid, *im.values()] for im in images])
            return cid

        cid = self.logbook.submit(op).result(10)  # committed before the next trigger
        acq.next_seq += 1
        acq.captures += 1
        if f.method in ("extrapolated", "nearest") and f.lat is not None:
            with self._track:
                self._refine.append((cid, t_mono))
        return cid

    # -- the supervisor -------------------------------------------------------------------------------
    def _supervisor(self) -> None:
        noop: Future[Any] | None = None
        last_counts = 0.0
        last_ping = 0.0
        client = ControlClient(self.settings.socket, timeout=2.0)
        while not self._stop.wait(0.5):
            now = time.monotonic()
            self.watchdog.checkin("supervisor")
            if self.logbook is not None and (noop is None or noop.done()):
                if noop is not None and noop.exception() is None:
                    self.watchdog.checkin("logbook")
                with contextlib.suppress(LogbookError):
                    noop = self.logbook.submit(lambda conn: None)
            if self.gnss is None:
                self.watchdog.checkin("gnss")
            else:
                n = self.gnss.counts.get("bytes", 0)
                if n != self._gnss_bytes or not self.gnss.connected:
                    self.watchdog.checkin("gnss")  # reading, or busy reopening the port
                self._gnss_bytes = n
                if now - last_counts >= 5.0 and self.fixlog is not None:
                    last_counts = now
                    with contextlib.suppress(LogbookError):
                        self.fixlog.write_counts(self.gnss.counts)
            if self.control is not None and now - last_ping >= 2.0:
                last_ping = now
                with contextlib.suppress(ControlError):
                    client.request("ping")
                    self.watchdog.checkin("control")
            if self.sm.state == State.RECORDING:
                free = free_bytes(self.data_dir)
                if free < self.settings.min_free_mb * 1e6:
                    self._on_disk_full(
                        f"disk full: {free / 1e6:.1f} MB free in {self.data_dir} "
                        f"(min_free_mb {self.settings.min_free_mb:g})"
                    )
            elif self.sm.state == State.FINISHING:
                self._maybe_finish()


def _json(value: Any) -> str | None:
    return None if value is None else json.dumps(list(value) if isinstance(value, tuple) else value)


def _pct_ms(sorted_values: list[float], q: float) -> float | None:
    if not sorted_values:
        return None
    i = min(len(sorted_values) - 1, max(0, math.ceil(q * len(sorted_values)) - 1))
    return round(sorted_values[i] * 1000, 3)
