"""The recorder: the track from GNSS fixes, the trigger loop, and each capture committed before the next.

The GNSS reader hands every fix to :meth:`Recorder.on_fix` (track -> trigger policy). The trigger loop
(:meth:`Recorder.run`, a thread) polls :class:`~capture.trigger.TriggerPolicy`, captures, and commits the
capture before the next trigger.

Each capture row holds: host trigger time (wall and monotonic), camera transaction id, the fix at trigger
time (interpolated between the fixes around it once the next one arrives, extrapolated from the last two
until then) with quality, age and horizontal sigma, raw sunshine values, status mask, temperatures,
angles, and one ``images`` row per file announced.
"""

from __future__ import annotations

import contextlib
import datetime as dt
import json
import logging
import math
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from capture.camera import CameraLink
from capture.downloader import is_disk_full, low_disk
from capture.machine import State, StateMachine
from capture.position import fix_at
from capture.settings import CaptureSettings
from capture.trigger import LocalFrame, TrackPoint, Trigger, TriggerPolicy
from device.errors import DeviceDisconnected, DeviceError, StoreFull, Unsupported
from device.gnss import Fix
from device.sequoia import Capture, Sequoia
from logbook import acquisitions
from logbook.db import Logbook, LogbookError
from logbook.times import utc_iso

logger = logging.getLogger(__name__)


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


@dataclass(frozen=True)
class _Shot:
    """What the camera gave for one trigger, and when (host monotonic)."""

    cap: Capture
    readings: dict[str, Any]
    t_mono: float
    t_wall: str
    t_captured: float
    t_read: float


def band_of(name: str) -> str:
    """``IMG_180101_120000_0001_RGB.JPG`` -> ``RGB``."""
    stem = name.rsplit(".", 1)[0]
    return stem.rsplit("_", 1)[-1].upper() if "_" in stem else stem.upper()


Event = Callable[[str, str, str, dict[str, Any]], object]  # source, kind, message, data


class Recorder:
    """Triggers and records captures into the acquisition ``current()`` while ``sm`` is recording.

    ``track`` guards the fixes and the policy (a new fix notifies it). The daemon sets ``logbook`` once
    open. Callbacks: ``on_event`` (an events row), ``on_fail`` (recording must stop), ``on_disk_full``,
    ``on_captured`` (a capture committed), ``on_alive`` (the loop's watchdog check-in).
    """

    def __init__(
        self,
        settings: CaptureSettings,
        spacing_m: float,
        camera_timeout_s: float,
        link: CameraLink,
        sm: StateMachine,
        stop: threading.Event,
        *,
        current: Callable[[], Acquisition | None],
        latest_fix: Callable[[], Fix | None],
        on_event: Event,
        on_fail: Callable[[str], object],
        on_disk_full: Callable[[str], object],
        on_captured: Callable[[], object],
        on_alive: Callable[[], object],
    ) -> None:
        self.settings = settings
        self.spacing_m = spacing_m
        self.camera_timeout_s = camera_timeout_s
        self.link, self.sm, self.stop = link, sm, stop
        self.current, self.latest_fix = current, latest_fix
        self.on_event, self.on_fail, self.on_disk_full = on_event, on_fail, on_disk_full
        self.on_captured, self.on_alive = on_captured, on_alive
        self.data_dir = Path(settings.data_dir)
        self.logbook: Logbook | None = None
        self.policy = self.new_policy()
        self.track = threading.Condition()
        self.latencies: deque[float] = deque(maxlen=100_000)  # trigger -> committed, seconds
        self.lateness: deque[float] = deque(maxlen=100_000)  # due -> trigger sent, seconds
        self.phases: deque[tuple[float, float, float]] = deque(maxlen=100_000)  # capture, readings, commit
        self.geotag_enabled = settings.geotag
        self.fix_lost = False
        self._max_span_s = 2 * settings.fix_timeout_s  # no interpolation across a fix loss
        self._fixes: deque[Fix] = deque(maxlen=600)
        self._frame: LocalFrame | None = None
        self._refine: list[tuple[int, float]] = []  # (capture id, trigger mono) awaiting the next fix
        self._failures_in_row = 0

    def new_policy(self) -> TriggerPolicy:
        s = self.settings
        return TriggerPolicy(
            self.spacing_m, min_interval_s=s.min_interval_s, fallback_interval_s=s.fallback_interval_s,
            standstill_mps=s.standstill_mps, fix_timeout_s=s.fix_timeout_s, max_extrapolation_s=s.max_extrapolation_s,
        )  # fmt: skip

    def restart(self) -> None:
        """A new row: a fresh policy fed the last second of track, so it knows speed and fix at once."""
        with self.track:
            self.policy = self.new_policy()
            if self._fixes:
                horizon = self._fixes[-1].recv_mono - 1.0
                for fix in self._fixes:
                    if fix.recv_mono >= horizon:
                        self.policy.update(self._track_point(fix))
            self.fix_lost = False

    def report(self) -> dict[str, Any]:
        """The trigger part of the daemon's status."""
        lat = sorted(self.latencies)
        return {"spacing_m": self.spacing_m, "min_interval_s": self.settings.min_interval_s,
                "counts": self.policy.counts.as_dict(),
                "latency_p50_ms": _pct_ms(lat, 0.5), "latency_p99_ms": _pct_ms(lat, 0.99)}  # fmt: skip

    def wake(self) -> None:
        with self.track:
            self.track.notify_all()

    # -- the track ------------------------------------------------------------------------------------
    def on_fix(self, fix: Fix) -> None:
        """A fix: the policy moves on; captures whose fix was extrapolated get it interpolated."""
        refine: list[tuple[int, float]] = []
        fixes: list[Fix] = []
        with self.track:
            self._fixes.append(fix)
            self.policy.update(self._track_point(fix))
            if fix.has_position and self._refine:
                refine = [r for r in self._refine if r[1] <= fix.recv_mono]
                horizon = fix.recv_mono - 5.0
                self._refine = [r for r in self._refine if fix.recv_mono < r[1] and r[1] > horizon]
                fixes = list(self._fixes) if refine else []
            self.track.notify_all()
        for cid, t in refine:
            f = fix_at(fixes, t, self.settings.max_extrapolation_s, self._max_span_s)
            if f.method == "interpolated" and self.logbook is not None:
                with contextlib.suppress(LogbookError):
                    self.logbook.update("captures", cid, {
                        "lat": f.lat, "lon": f.lon, "alt": f.alt, "fix_quality": f.quality,
                        "fix_age_s": f.age_s, "sigma_h_m": f.sigma_h_m,
                    })  # fmt: skip

    def gnss_now(self) -> dt.datetime | None:
        """GNSS time now: the latest dated fix carried forward on the monotonic clock."""
        latest = None
        with self.track:
            for f in reversed(self._fixes):
                if f.time is not None:
                    latest = f
                    break
        if latest is None or latest.time is None:
            return None
        return latest.time + dt.timedelta(seconds=time.monotonic() - latest.recv_mono)

    def _track_point(self, fix: Fix) -> TrackPoint:
        if not fix.has_position:
            return TrackPoint(fix.recv_mono, None, None)
        assert fix.lat is not None and fix.lon is not None
        if self._frame is None:
            self._frame = LocalFrame(fix.lat, fix.lon)
        x, y = self._frame.to_local(fix.lat, fix.lon)
        return TrackPoint(fix.recv_mono, x, y, fix.speed_mps)

    # -- the trigger loop -----------------------------------------------------------------------------
    def run(self) -> None:
        while not self.stop.is_set():
            self.on_alive()
            with self.track:
                if self.sm.state != State.RECORDING:
                    self.track.wait(0.25)
                    continue
                now = time.monotonic()
                wake = self.policy.next_check(now)
                if wake > now:
                    self.track.wait(min(wake - now, 0.25))  # a new fix wakes it early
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
            self.on_event("gnss", "fix_lost", "GNSS fix lost: triggering by time", {"trigger_counts": counts})
        else:
            self.on_event("gnss", "fix_back", "GNSS fix back: triggering by distance", {"trigger_counts": counts})

    def _fired(self, t_mono: float, trig: Trigger) -> None:
        with self.track:
            self.policy.fired(t_mono, trig)

    def _missed(self, acq: Acquisition, t_mono: float, trig: Trigger) -> None:
        """A trigger due while the camera is away."""
        self._fired(t_mono, trig)
        acq.missed += 1
        acq.missed_gap += 1

    def _fire(self, trig: Trigger) -> None:
        acq = self.current()
        if acq is None:
            return
        if not self.link.connected:
            self._missed(acq, time.monotonic(), trig)
            return
        full = low_disk(self.data_dir, self.settings.min_free_mb)
        if full is not None:
            self.on_disk_full(full)
            return
        shot = self._shoot(acq, trig)
        if shot is None:
            return
        self._failures_in_row = 0
        with self.track:
            self.policy.fired(shot.t_mono, trig)
            distance = self.policy.distance_at(shot.t_mono)
            fixes = list(self._fixes)
        self.lateness.append(shot.t_mono - trig.due_mono)
        try:
            self._commit_capture(acq, trig, shot, fixes, distance)
        except (LogbookError, TimeoutError) as err:
            self.on_fail(f"logbook disk full: {err}" if is_disk_full(err) else f"logbook write failed: {err}")
            return
        done = time.monotonic()
        self.latencies.append(done - shot.t_mono)
        self.phases.append((shot.t_captured - shot.t_mono, shot.t_read - shot.t_captured, done - shot.t_read))
        self.on_captured()

    def _shoot(self, acq: Acquisition, trig: Trigger) -> _Shot | None:
        """Geotag, capture and readings, the camera held for the trigger; ``None`` when it did not deliver
        (counted and reported here)."""
        t_mono = time.monotonic()
        try:
            with self.link.gate.urgent():
                cam = self.link.camera
                if cam is None or not self.link.connected:
                    raise DeviceDisconnected("camera not open")
                self._push_geotag(cam)
                t_mono = time.monotonic()
                t_wall = utc_iso()
                cap = cam.capture(self.camera_timeout_s)
                t_captured = time.monotonic()
                readings = self._readings(cam)
                return _Shot(cap, readings, t_mono, t_wall, t_captured, time.monotonic())
        except DeviceDisconnected as err:
            self.link.lost(err)
            self._missed(acq, t_mono, trig)
        except StoreFull as err:
            self._fired(t_mono, trig)
            self.on_event("camera", "store_full", str(err), {})
            self.on_fail(f"camera storage full: {err}")
        except DeviceError as err:
            self._fired(t_mono, trig)
            acq.failed_triggers += 1
            self._failures_in_row += 1
            self.on_event("camera", "error", f"capture failed: {type(err).__name__}: {err}",
                          {"due_mono": trig.due_mono, "trigger_mono": t_mono, "reason": trig.reason})
            if self._failures_in_row >= 3:
                self._failures_in_row = 0
                self.link.lost(f"{type(err).__name__} three times in a row: reopening")
        return None

    def _push_geotag(self, cam: Sequoia) -> None:
        if not (self.geotag_enabled and self.link.geotag_supported):
            return
        latest = self.latest_fix()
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

    @staticmethod
    def _readings(cam: Sequoia) -> dict[str, Any]:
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

    def _commit_capture(self, acq: Acquisition, trig: Trigger, shot: _Shot, fixes: list[Fix], distance: float) -> int:
        assert self.logbook is not None
        f = fix_at(fixes, shot.t_mono, self.settings.max_extrapolation_s, self._max_span_s)
        objects = list(zip(shot.cap.handles, shot.cap.objects, strict=False))
        r = shot.readings
        record = {
            "acquisition_id": acq.id, "seq": acq.next_seq, "trigger_wall": shot.t_wall, "trigger_mono": shot.t_mono,
            "trigger_reason": trig.reason, "transaction_id": shot.cap.transaction_id,
            "camera_time": objects[0][1].capture_date if objects else None,
            "lat": f.lat, "lon": f.lon, "alt": f.alt, "fix_quality": f.quality, "fix_age_s": f.age_s,
            "sigma_h_m": f.sigma_h_m, "distance_m": distance,
            "sunshine": _json(r.get("sunshine")), "status_mask": r.get("status_mask"),
            "temperatures": _json(r.get("temperatures")), "angles": _json(r.get("angles")),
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
        cid = self.logbook.submit(lambda conn: acquisitions.insert_capture(conn, record, images)).result(10)
        acq.next_seq += 1  # committed before the next trigger
        acq.captures += 1
        if f.method in ("extrapolated", "nearest") and f.lat is not None:
            with self.track:
                self._refine.append((cid, shot.t_mono))
        return cid


def _json(value: Any) -> str | None:
    return None if value is None else json.dumps(list(value) if isinstance(value, tuple) else value)


def _pct_ms(sorted_values: list[float], q: float) -> float | None:
    if not sorted_values:
        return None
    i = min(len(sorted_values) - 1, max(0, math.ceil(q * len(sorted_values)) - 1))
    return round(sorted_values[i] * 1000, 3)
