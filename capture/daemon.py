"""The capture daemon: owns the camera and the GNSS receiver, records rows into the logbook.

Its states (:mod:`capture.machine`): every transition an ``events`` row (source ``capture``, kind ``state``)
and an ``sd_notify`` STATUS. The daemon opens the acquisition at Start, and closes it once its files are
down after Stop (:mod:`logbook.acquisitions` holds its reads and writes of them).

Threads: the GNSS receiver's reader (fixes -> logbook, track -> :class:`~capture.recorder.Recorder`), the
trigger loop (the recorder's: captures, each committed before the next trigger), the downloader, the
camera link (reopens a lost camera, :class:`~capture.clock.ClockSync` sets its clock from GNSS time), the
control socket, the optional button, the :class:`~capture.supervisor.Supervisor` (liveness of every loop
for the watchdog, GNSS counts, disk space, closing a finished acquisition).

A power cut leaves acquisitions in ``recording``/``finishing``: at the next start they become
``interrupted`` (resumable: ``vinemap start --resume``) and their files still on the camera are downloaded.
"""

from __future__ import annotations

import contextlib
import datetime as dt
import json
import logging
import sqlite3
import sys
import threading
import time
import uuid as uuidlib
from collections.abc import Callable
from concurrent.futures import Future
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

from capture.button import Button
from capture.camera import CameraGap, CameraLink, Opener
from capture.clock import ClockSync
from capture.control import ControlError, ControlServer
from capture.downloader import NOT_STARTED, Downloader, free_bytes, low_disk
from capture.machine import CaptureError, State, StateMachine, Transition
from capture.recorder import Acquisition, Recorder
from capture.settings import CaptureSettings
from capture.supervisor import Supervisor
from capture.systemd import Notifier, Watchdog
from capture.trigger import default_spacing_m
from device.gnss import Fix, Gap, GnssError, GnssReceiver
from device.sequoia import Sequoia
from device.settings import CameraSettings, GnssSettings
from logbook import acquisitions, jobs
from logbook.acquisitions import AcquisitionState
from logbook.db import Logbook, LogbookError
from logbook.gnss import FixLogger
from logbook.times import utc_iso

logger = logging.getLogger(__name__)

ROLES = ("reference", "target")
T = TypeVar("T")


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
        self._ctl = threading.RLock()
        self._stop = threading.Event()
        self.recorder = Recorder(
            self.settings, self.spacing_m, self.settings.capture_timeout_s or config.camera.timeout_s,
            self.link, self.sm, self._stop, current=lambda: self.acq,
            latest_fix=lambda: self.gnss.latest if self.gnss else None, on_event=self._event, on_fail=self._fail,
            on_disk_full=self._on_disk_full, on_captured=self._on_captured,
            on_alive=lambda: self.watchdog.checkin("trigger"),
        )  # fmt: skip
        self.clock = ClockSync(self.link, self.recorder.gnss_now, enabled=self.settings.clock_sync, stop=self._stop)
        self._threads: list[threading.Thread] = []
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
        self.recorder.logbook = self.logbook
        self._recover()
        self.fixlog = FixLogger(self.logbook)
        for name in ("trigger", "download", "camera", "supervisor", "logbook", "gnss"):
            self.watchdog.register(name)
        self.gnss = self._open_gnss()
        self.link.start()
        self.downloader = Downloader(
            self.logbook, self.data_dir, self.link,
            retries=self.settings.download_retries,
            min_free_bytes=int(self.settings.min_free_mb * 1e6),
            on_disk_full=self._on_disk_full, on_event=self._event,
            on_alive=lambda: self.watchdog.checkin("download"), on_done=self._on_file_done,
        ).start()  # fmt: skip
        self._spawn(self.recorder.run, "trigger")
        if self.serve_socket:
            self.control = ControlServer(self.settings.socket, self.handle).start()
            self.watchdog.register("control")
        self._spawn(self._supervisor().run, "supervisor")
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

    def _open_gnss(self) -> GnssReceiver | None:
        g = self.config.gnss
        try:
            return GnssReceiver(
                g.port, baudrate=g.baudrate, on_fix=self._on_fix, on_gap=self._on_gnss_gap,
                reconnect_min_s=g.reconnect_min_s, reconnect_max_s=g.reconnect_max_s, silence_s=g.silence_s,
                accept_simulated=g.accept_simulated,
            ).start()  # fmt: skip
        except GnssError as err:
            self._event("gnss", "error", f"GNSS receiver unusable: {err}", {"port": g.port})
            logger.error("GNSS receiver unusable (%s): triggering by time only", err)
            return None

    def _supervisor(self) -> Supervisor:
        return Supervisor(
            self.watchdog, self.sm, self._stop, logbook=self.logbook, gnss=self.gnss, fixlog=self.fixlog,
            socket=self.settings.socket if self.control is not None else None, data_dir=self.data_dir,
            min_free_mb=self.settings.min_free_mb, on_disk_full=self._on_disk_full, on_finishing=self._maybe_finish,
        )  # fmt: skip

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
                    self.acq.id, AcquisitionState.INTERRUPTED,
                    f"daemon stopped while {self.sm.state}; {left} files still on the camera; resumable",
                )  # fmt: skip
                self.sm.to(State.IDLE, "shutdown: acquisition interrupted")
                self.acq = None
        self._stop.set()
        self.recorder.wake()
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

    # -- recovery after a power cut -------------------------------------------------------------------
    def _recover(self) -> None:
        assert self.logbook is not None
        msg = "the daemon stopped while recording (power cut or crash); resumable with vinemap start --resume"
        for acq_id, was, left in self.logbook.submit(lambda conn: acquisitions.interrupt_open(conn, msg)).result(30):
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
            "at_wall": utc_iso(), "at_mono": time.monotonic(), "source": source, "kind": kind,
            "acquisition_id": acq_id if acq_id is not None else (self.acq.id if self.acq else None),
            "message": message, "data": json.dumps(data or {}, default=str),
        }  # fmt: skip
        try:
            return self.logbook.insert("events", record)
        except LogbookError as err:
            logger.error("event not recorded (%s): %s", err, message)
            return None

    def _set_acquisition(self, acq_id: int, state: AcquisitionState, message: str, **extra: Any) -> None:
        assert self.logbook is not None
        try:
            self.logbook.update("acquisitions", acq_id, {"state": state, "state_message": message, **extra}).result(10)
        except (LogbookError, TimeoutError) as err:
            logger.error("acquisition %d not marked %s (%s): %s", acq_id, state, err, message)

    def _read(self, query: Callable[[sqlite3.Connection], T]) -> T:
        """``query`` on a read connection of its own."""
        assert self.logbook is not None
        db = self.logbook.reader()
        try:
            return query(db.conn)
        finally:
            db.conn.close()

    def _pending_files(self, acq_id: int) -> int:
        dl = self.downloader
        assert dl is not None
        return self._read(lambda conn: dl.pending(conn, acq_id))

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
            with self.recorder.track:
                self.recorder.restart()
                self.acq = acq
                if self.fixlog is not None:
                    self.fixlog.acquisition_id = acq.id
            if self.downloader is not None:
                if self.settings.download == "after":
                    self.downloader.pause()
                else:
                    self.downloader.resume()
            what = f"{'resumed' if acq.resumed else 'recording'} row {acq.row or '?'} ({acq.role}), acquisition {acq.id}"
            self.sm.to(State.RECORDING, what)
            self.recorder.wake()
        return {"state": self.sm.state.value, "acquisition": self._acq_summary()}

    def _open_acquisition(self, row: str | None, role: str | None, resume: Any) -> Acquisition:
        assert self.logbook is not None
        if not self.link.wait_connected(self.settings.start_timeout_s):
            raise CaptureError(f"camera not connected ({self.link.last_error or 'no device'})")
        full = low_disk(self.data_dir, self.settings.min_free_mb)
        if full is not None:
            raise CaptureError(full)
        if self.downloader is not None and not self.downloader.clear_disk_full():
            raise CaptureError(f"{self.downloader.disk_full}; free some space in {self.data_dir} first")
        if self.clock.stale:
            self.clock.sync()  # at once to the nearest second, then to the millisecond beside recording
            self.clock.sync_soon()
        if resume not in (None, False):
            return self._read(lambda conn: self._resume_acquisition(conn, resume, row, role))
        if role is None:
            role = self._read(lambda conn: acquisitions.default_role(conn, row))
        uid = str(uuidlib.uuid4())
        record = {
            "uuid": uid, "row": row, "row_assigned_by": "driver" if row else None, "role": role,
            "state": AcquisitionState.RECORDING, "data_dir": uid, "started_at": utc_iso(),
            "started_mono": time.monotonic(),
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

    def _resume_acquisition(self, conn: sqlite3.Connection, resume: Any, row: str | None, role: str | None) -> Acquisition:
        latest = resume is True or str(resume).lower() in ("true", "latest", "1", "yes")
        a = acquisitions.resumable(conn, None if latest else int(resume))
        if a is None:
            raise CaptureError("no interrupted acquisition to resume")
        if (row is not None and row != a.row) or (role is not None and role != a.role):
            raise CaptureError(f"acquisition {a.id} is row {a.row} ({a.role}): resume it as it is")
        self._set_acquisition(a.id, AcquisitionState.RECORDING, f"resumed at capture {a.next_seq}")
        self._event("capture", "resume", f"acquisition {a.id} resumed at capture {a.next_seq}", {"seq": a.next_seq}, a.id)
        (self.data_dir / a.uuid).mkdir(parents=True, exist_ok=True)
        return Acquisition(a.id, a.uuid, a.row, a.role, self.data_dir / a.uuid, next_seq=a.next_seq,
                           captures=a.captures, resumed=True)  # fmt: skip

    def stop_recording(self, force: bool = False) -> dict[str, Any]:
        """Stop triggering; the acquisition closes once every file is downloaded and checked. ``force``
        while finishing gives up waiting (the acquisition is then interrupted, files keep downloading)."""
        with self._ctl:
            state = self.sm.state
            if state == State.ERROR:
                if self.acq is not None:
                    self._retire(AcquisitionState.ERROR, self.sm.message)
                self.sm.to(State.IDLE, "error acknowledged")
                return {"state": self.sm.state.value}
            if state == State.FINISHING and force and self.acq is not None:
                left = self._pending_files(self.acq.id)
                why = f"stop forced with {left} files still on the camera"
                self._set_acquisition(self.acq.id, AcquisitionState.INTERRUPTED, why)
                self._retire(AcquisitionState.INTERRUPTED, why)
                self.sm.to(State.IDLE, f"stop forced, {left} files left")
                return {"state": self.sm.state.value, "files_left": left}
            if state != State.RECORDING or self.acq is None:
                raise CaptureError(f"not recording (the daemon is {state})")
            acq = self.acq
            self._set_acquisition(acq.id, AcquisitionState.FINISHING, "stopped; downloading", stopped_at=utc_iso())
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
            tried = dict(self.downloader.given_up)

            def mine(conn: sqlite3.Connection) -> list[str]:
                return [why for iid, why in tried.items() if acquisitions.of_image(conn, iid) == acq.id]

            given_up = self._read(mine)
            msg = f"{acq.captures} captures" + (f", {len(given_up)} files missing" if given_up else ", all files checked")

            def op(conn: sqlite3.Connection) -> int:
                acquisitions.close(conn, acq.id, msg, utc_iso())
                return jobs.queue(conn, acq.id)

            try:
                job = self.logbook.submit(op).result(10)
            except LogbookError as err:
                self._fail(f"logbook write failed closing acquisition {acq.id}: {err}")
                return
            self._event("capture", "closed", f"acquisition {acq.id} closed: {msg}",
                        {**self._acq_counts(), "job": job, "missing": given_up}, acq.id)
            self._retire(AcquisitionState.CLOSED, msg, job=job)
            self.sm.to(State.IDLE, f"acquisition {acq.id} closed: {msg}; job {job} queued")

    def _retire(self, state: AcquisitionState, message: str, **extra: Any) -> None:
        """The current acquisition is over (for this run): keep its summary for status, let go of it."""
        summary = self._acq_summary()
        if summary is not None:
            self.last_acq = {**summary, "state": state, "message": message, **extra}
        self.acq = None
        if self.fixlog is not None:
            self.fixlog.acquisition_id = None

    def _fail(self, message: str) -> None:
        """Stop recording into the error state with ``message`` (disk full, camera store full, logbook)."""
        with self._ctl:
            if self.sm.state not in (State.RECORDING, State.STARTING, State.FINISHING):
                return
            if self.acq is not None:
                self._set_acquisition(self.acq.id, AcquisitionState.ERROR, message, stopped_at=utc_iso())
            self.sm.to(State.ERROR, message)
        logger.error("recording stopped: %s", message)

    def _on_disk_full(self, message: str) -> None:
        self._event("disk", "full", message, {"data_dir": str(self.data_dir)})
        self._fail(message)

    def _on_file_done(self, acq_id: int) -> None:
        acq = self.acq
        if acq is not None and acq_id == acq.id and self.sm.state == State.FINISHING:
            self._maybe_finish()

    def _on_captured(self) -> None:
        if self.downloader is not None and self.settings.download == "during":
            self.downloader.wake()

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
        c = self.recorder.policy.counts.as_dict()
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
        rec = self.recorder
        pending = None
        if self.logbook is not None and self.downloader is not None:
            with contextlib.suppress(Exception):
                pending = self._pending_files(self.acq.id) if self.acq else None
        return {
            "state": self.sm.state.value,
            "message": self.sm.message,
            "since_s": round(now - self.sm.since_mono, 3),
            "status": self.status_line(),
            "acquisition": self._acq_summary(),
            "last_acquisition": self.last_acq,
            "files_pending": pending,
            "camera": {"connected": self.link.connected, "serial": self.link.serial, "error": self.link.last_error,
                       "gaps": len(self.link.gaps), "geotag": rec.geotag_enabled and self.link.geotag_supported},
            "gnss": {
                "connected": bool(self.gnss and self.gnss.connected),
                "fix_lost": rec.fix_lost,
                "quality": latest.quality if latest else None,
                "age_s": round(now - latest.recv_mono, 3) if latest else None,
                "lat": latest.lat if latest else None, "lon": latest.lon if latest else None,
                "speed_mps": latest.speed_mps if latest else None,
                "counts": self.gnss.counts if self.gnss else {},
            },
            "trigger": rec.report(),
            "downloads": {"mode": self.settings.download, **(self.downloader.report() if self.downloader else NOT_STARTED)},
            "disk_free_mb": round(free_bytes(self.data_dir) / 1e6, 1),
        }  # fmt: skip

    # -- GNSS and camera ------------------------------------------------------------------------------
    def _on_fix(self, fix: Fix) -> None:
        if self.fixlog is not None:
            try:
                self.fixlog.add(fix)
            except LogbookError as err:
                logger.error("fix not logged: %s", err)
        self.recorder.on_fix(fix)

    def _on_gnss_gap(self, gap: Gap) -> None:
        if self.fixlog is not None:
            with contextlib.suppress(LogbookError):
                self.fixlog.acquisition_id = self.acq.id if self.acq else None
                self.fixlog.gap(gap)

    def gnss_now(self) -> dt.datetime | None:
        """GNSS time now (``None`` before the first dated fix): see ``Recorder.gnss_now``."""
        return self.recorder.gnss_now()

    def _on_camera_connect(self, cam: Sequoia, gap: CameraGap | None) -> None:
        self.clock.sync(precise=True)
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

