"""A real logbook file and data directory for the server's tests, filled through ``logbook.Logbook``.

``fill()`` writes what a reference pass and a later target pass of one row leave behind once processed:
acquisitions, captures along the row with their GNSS fixes, five real image files per capture (a JPEG and
four 16-bit TIFFs, small), processing jobs with their stages, persistent stocks and their observations.
``RecordingDaemon`` is a control-socket handler standing in for the capture daemon: Start opens an
acquisition, a capture (fix and RGB file included) is committed every ``interval_s`` until Stop.

When the virtual devices and the real daemon land, a test may fill the logbook from them instead; the
server only reads what is in the file.
"""

from __future__ import annotations

import datetime as dt
import hashlib
import json
import math
import sqlite3
import threading
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import tifffile
from pyproj import Transformer

from capture.control import ControlError
from logbook import Logbook
from logbook.acquisitions import AcquisitionState
from logbook.times import utc_iso

CRS = "EPSG:32632"
ORIGIN = (540_000.0, 5_180_000.0)  # UTM 32N, near Yverdon
HEADING = math.radians(30.0)  # row direction, from east
BANDS = ("RGB", "GRE", "RED", "REG", "NIR")
STAGES = ("detect", "sfm", "georef", "dense", "stocks", "register", "reflectance", "publish")
_TO_WGS84 = Transformer.from_crs(CRS, "EPSG:4326", always_xy=True)


@dataclass
class Filled:
    data_dir: Path
    row: str
    reference_id: int
    target_id: int
    other_id: int  # a short pass of another row, no stocks
    stock_ids: list[int]
    missing_stock_id: int  # not seen by the target pass
    capture_ids: list[int]
    image_ids: list[int]
    pending_image_id: int  # announced, not downloaded
    job_ids: list[int]
    files: dict[int, Path] = field(default_factory=dict)  # image id -> file


def along(s: float, offset: float = 0.0) -> tuple[float, float]:
    """Projected position s metres along the row, offset metres to its left."""
    e = ORIGIN[0] + s * math.cos(HEADING) - offset * math.sin(HEADING)
    n = ORIGIN[1] + s * math.sin(HEADING) + offset * math.cos(HEADING)
    return e, n


def lonlat(x: float, y: float) -> tuple[float, float]:
    lon, lat = _TO_WGS84.transform(x, y)
    return float(lon), float(lat)


def jpeg(seed: int, w: int = 64, h: int = 48) -> bytes:
    rng = np.random.default_rng(seed)
    img = np.zeros((h, w, 3), np.uint8)
    img[:, :, 1] = np.linspace(40, 200, w, dtype=np.uint8)[None, :]
    img[:, :, 2] = rng.integers(0, 255, (h, w), dtype=np.uint8)
    ok, buf = cv2.imencode(".jpg", img)
    assert ok
    return bytes(buf.tobytes())


def tiff16(seed: int, w: int = 32, h: int = 24) -> bytes:
    import io

    rng = np.random.default_rng(seed)
    band = (rng.random((h, w)) * 30000 + 1000).astype(np.uint16)
    out = io.BytesIO()
    tifffile.imwrite(out, band)
    return out.getvalue()


def write_file(data_dir: Path, rel: str, data: bytes) -> tuple[int, str]:
    path = data_dir / rel
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(data)
    return len(data), hashlib.sha256(data).hexdigest()


def insert(conn: sqlite3.Connection, table: str, record: dict[str, Any]) -> int:
    cols = list(record)
    sql = f"INSERT INTO [{table}] ({', '.join(f'[{c}]' for c in cols)}) VALUES ({', '.join('?' * len(cols))})"
    return int(conn.execute(sql, [record[c] for c in cols]).lastrowid or 0)


def add_acquisition(
    conn: sqlite3.Connection,
    *,
    row: str | None,
    role: str,
    state: AcquisitionState,
    started: dt.datetime,
    grade: str,
    seconds: float,
) -> tuple[int, str]:
    acq_uuid = str(uuid.uuid4())
    closed = state == AcquisitionState.CLOSED
    acq_id = insert(
        conn,
        "acquisitions",
        {
            "uuid": acq_uuid,
            "row": row,
            "row_assigned_by": "driver" if row else None,
            "row_needs_confirmation": 0,
            "role": role,
            "state": state,
            "gnss_grade": grade,
            "data_dir": acq_uuid,
            "started_at": utc_iso(started),
            "started_mono": 1000.0,
            "stopped_at": utc_iso(started + dt.timedelta(seconds=seconds)) if closed else None,
            "closed_at": utc_iso(started + dt.timedelta(seconds=seconds + 5)) if closed else None,
        },
    )
    return acq_id, acq_uuid


def add_capture(
    conn: sqlite3.Connection,
    data_dir: Path,
    acq_id: int,
    acq_uuid: str,
    seq: int,
    when: dt.datetime,
    *,
    s: float,
    quality: int,
    bands: tuple[str, ...] = BANDS,
    pending: tuple[str, ...] = (),
) -> tuple[int, dict[str, int], dict[int, Path]]:
    """One capture s metres along the row with its files; ``pending`` bands are announced, not downloaded."""
    e, n = along(s)
    lon, lat = lonlat(e, n)
    cap_id = insert(
        conn,
        "captures",
        {
            "acquisition_id": acq_id,
            "seq": seq,
            "trigger_wall": utc_iso(when),
            "trigger_mono": 1000.0 + seq * 0.5,
            "trigger_reason": "distance",
            "transaction_id": 100 + seq,
            "camera_time": utc_iso(when),
            "lat": lat,
            "lon": lon,
            "alt": 432.0,
            "fix_quality": quality,
            "fix_age_s": 0.03,
            "sigma_h_m": 0.02 if quality == 4 else 1.2,
            "distance_m": s,
            "sunshine": json.dumps([1200 + seq, 1300, 1400, 1500, 40_000]),
            "status_mask": 0,
            "temperatures": json.dumps([41.5, 43.0, None]),
            "angles": json.dumps([30.0, 0.5, -1.0]),
            "objects": len(bands),
            "state": "downloaded" if not pending else "announced",
        },
    )
    stamp = when.strftime("%y%m%d_%H%M%S")
    ids: dict[str, int] = {}
    files: dict[int, Path] = {}
    for handle, band in enumerate(bands):
        name = f"IMG_{stamp}_{seq:04d}_{band}.{'JPG' if band == 'RGB' else 'TIF'}"
        rel = f"{acq_uuid}/images/{name}"
        done = band not in pending
        size, sha = (0, None)
        if done:
            size, sha = write_file(data_dir, rel, jpeg(seq) if band == "RGB" else tiff16(seq * 7 + handle))
        image_id = insert(
            conn,
            "images",
            {
                "capture_id": cap_id,
                "acquisition_id": acq_id,
                "band": band,
                "object_handle": 0x1000 + seq * 8 + handle,
                "name": name,
                "path": rel,
                "size": size if done else 2_400_000,
                "bytes_done": size if done else 0,
                "sha256": sha,
                "downloaded": int(done),
                "downloaded_at": utc_iso(when + dt.timedelta(seconds=2)) if done else None,
            },
        )
        ids[band] = image_id
        if done:
            files[image_id] = data_dir / rel
    return cap_id, ids, files


def add_fixes(
    conn: sqlite3.Connection,
    acq_id: int,
    t0: dt.datetime,
    seconds: float,
    *,
    speed: float,
    quality: int,
    rate_hz: float = 10,
) -> None:
    fixes = []
    for i in range(int(seconds * rate_hz) + 1):
        t = t0 + dt.timedelta(seconds=i / rate_hz)
        e, n = along(speed * i / rate_hz)
        lon, lat = lonlat(e, n)
        sigma = 0.015 if quality == 4 else 0.9
        fixes.append(
            {
                "session": f"s{acq_id}",
                "acquisition_id": acq_id,
                "utc": utc_iso(t),
                "lat": lat,
                "lon": lon,
                "alt": 432.0,
                "quality": quality,
                "sats": 18,
                "hdop": 0.7,
                "speed_mps": speed,
                "course_deg": 60.0,
                "sigma_lat_m": sigma,
                "sigma_lon_m": sigma,
                "sigma_alt_m": sigma * 2,
                "recv_mono": 1000.0 + i / rate_hz,
                "recv_wall": utc_iso(t),
                "sentences": 4,
            }
        )
    for fix in fixes:
        insert(conn, "gnss_fixes", fix)


def add_job(
    conn: sqlite3.Connection, acq_id: int, created: dt.datetime, *, done_stages: int, running: bool
) -> int:
    n = len(STAGES)
    state = "running" if running else ("done" if done_stages == n else "queued")
    current = STAGES[min(done_stages, n - 1)]
    job_id = insert(
        conn,
        "jobs",
        {
            "acquisition_id": acq_id,
            "state": state,
            "stage": current,
            "progress": (done_stages + (0.5 if running else 0)) / n,
            "message": f"{current}: working" if running else ("done" if state == "done" else "queued"),
            "attempts": 1,
            "worker": "worker-1",
            "heartbeat_at": utc_iso(created + dt.timedelta(minutes=5)),
            "created_at": utc_iso(created),
            "started_at": utc_iso(created + dt.timedelta(seconds=1)),
            "finished_at": utc_iso(created + dt.timedelta(minutes=6)) if state == "done" else None,
        },
    )
    t = created + dt.timedelta(seconds=1)
    for i, stage in enumerate(STAGES[: done_stages + (1 if running else 0)]):
        finished = i < done_stages
        insert(
            conn,
            "job_stages",
            {
                "job_id": job_id,
                "stage": stage,
                "state": "done" if finished else "running",
                "started_at": utc_iso(t),
                "finished_at": utc_iso(t + dt.timedelta(seconds=10 + i)) if finished else None,
                "seconds": 10.0 + i if finished else None,
                "output": f"work/{acq_id}/{stage}" if finished else None,
                "message": "ok" if finished else "working",
            },
        )
        t += dt.timedelta(seconds=10 + i)
    return job_id


def fill(
    lb: Logbook,
    data_dir: Path,
    *,
    row: str = "1",
    stocks: int = 12,
    captures: int = 4,
    start: dt.datetime = dt.datetime(2026, 5, 4, 9, 30, tzinfo=dt.UTC),
) -> Filled:
    """A processed reference pass and target pass of ``row``, and a short pass of another row.

    Everything is written in one transaction of the logbook's writer thread.
    """
    return lb.submit(
        lambda conn: _fill(conn, data_dir, row=row, stocks=stocks, captures=captures, start=start)
    ).result()


def _fill(
    conn: sqlite3.Connection, data_dir: Path, *, row: str, stocks: int, captures: int, start: dt.datetime
) -> Filled:
    data_dir.mkdir(parents=True, exist_ok=True)
    speed, spacing = 1.0, 0.5
    seconds = captures * spacing / speed
    capture_ids: list[int] = []
    image_ids: list[int] = []
    files: dict[int, Path] = {}
    pending = 0

    ref_id, ref_uuid = add_acquisition(
        conn, row=row, role="reference", state=AcquisitionState.CLOSED, started=start, grade="rtk", seconds=seconds
    )
    later = start + dt.timedelta(days=30, hours=1)
    tgt_id, tgt_uuid = add_acquisition(
        conn, row=row, role="target", state=AcquisitionState.CLOSED, started=later, grade="gps", seconds=seconds
    )
    for acq_id, acq_uuid, t0, quality in ((ref_id, ref_uuid, start, 4), (tgt_id, tgt_uuid, later, 1)):
        add_fixes(conn, acq_id, t0, seconds, speed=speed, quality=quality)
        for seq in range(captures):
            last_target = acq_id == tgt_id and seq == captures - 1
            cap_id, ids, made = add_capture(
                conn,
                data_dir,
                acq_id,
                acq_uuid,
                seq,
                t0 + dt.timedelta(seconds=seq * spacing / speed),
                s=seq * spacing,
                quality=quality,
                pending=("NIR",) if last_target else (),
            )
            capture_ids.append(cap_id)
            image_ids += list(ids.values())
            files.update(made)
            if last_target:
                pending = ids["NIR"]
    other_id, _ = add_acquisition(
        conn,
        row="2",
        role="target",
        state=AcquisitionState.CLOSED,
        started=start - dt.timedelta(days=3),
        grade="dgps",
        seconds=20,
    )

    insert(
        conn,
        "rows",
        {
            "name": row,
            "reference_acquisition_id": ref_id,
            "origin_x": ORIGIN[0],
            "origin_y": ORIGIN[1],
            "crs": CRS,
            "created_at": utc_iso(start + dt.timedelta(minutes=10)),
        },
    )

    stock_ids: list[int] = []
    for i in range(stocks):
        x, y = along(0.5 + i * 1.0, 1.5)
        lon, lat = lonlat(x, y)
        stock_ids.append(
            insert(
                conn,
                "stocks",
                {
                    "row": row,
                    "ordinal": i,
                    "x": x,
                    "y": y,
                    "z": 431.6,
                    "lat": lat,
                    "lon": lon,
                    "height_m": 1.1 + 0.01 * i,
                    "created_acquisition_id": ref_id,
                    "created_at": utc_iso(start + dt.timedelta(minutes=10)),
                    "status": "active",
                },
            )
        )
    missing = stock_ids[-1]
    conn.execute("UPDATE stocks SET status = 'missing' WHERE id = ?", [missing])

    observations = []
    for acq_id, base_ndvi, jitter in ((ref_id, 0.62, 0.0), (tgt_id, 0.55, 0.02)):
        for i, sid in enumerate(stock_ids):
            x, y = along(0.5 + i * 1.0, 1.5)
            seen = not (acq_id == tgt_id and sid == missing)
            transform = [1, 0, 0, jitter, 0, 1, 0, -jitter, 0, 0, 1, 0, 0, 0, 0, 1]
            observations.append(
                {
                    "acquisition_id": acq_id,
                    "stock_id": sid,
                    "target_index": i if seen else None,
                    "status": "matched" if seen else "missing",
                    "x": x + jitter if seen else None,
                    "y": y - jitter if seen else None,
                    "z": 431.6 if seen else None,
                    "transform": json.dumps(transform) if seen else None,
                    "fitness": 0.9 if seen else None,
                    "inlier_rmse": 0.006 if seen else None,
                    "inliers": 4000 + i if seen else None,
                    "residual_m": 0.01 + 0.001 * i if seen and acq_id == tgt_id else (0.0 if seen else None),
                    "ndvi": round(base_ndvi + 0.01 * (i % 5), 3) if seen else None,
                    "ndre": round(base_ndvi / 2, 3) if seen else None,
                    "diameter_m": round(0.07 + 0.002 * i + (0.003 if acq_id == tgt_id else 0.0), 4) if seen else None,
                    "reflectance": json.dumps({"GRE": 0.08, "RED": 0.05, "REG": 0.2, "NIR": 0.4}) if seen else None,
                }
            )
    x, y = along(0.5 + stocks * 1.0 + 0.5, 1.5)  # a young stock the reference did not have
    observations.append(
        {
            "acquisition_id": tgt_id,
            "stock_id": None,
            "target_index": stocks,
            "status": "new",
            "x": x,
            "y": y,
            "z": 431.5,
            "transform": None,
            "fitness": 0.7,
            "inlier_rmse": 0.008,
            "inliers": 900,
            "residual_m": None,
            "ndvi": 0.41,
            "ndre": 0.2,
            "diameter_m": 0.024,
            "reflectance": None,
        }
    )
    for obs in observations:
        insert(conn, "stock_observations", obs)

    job_ids = [
        add_job(
            conn, ref_id, start + dt.timedelta(seconds=seconds + 6), done_stages=len(STAGES), running=False
        ),
        add_job(conn, tgt_id, later + dt.timedelta(seconds=seconds + 6), done_stages=5, running=True),
    ]
    return Filled(
        data_dir=data_dir,
        row=row,
        reference_id=ref_id,
        target_id=tgt_id,
        other_id=other_id,
        stock_ids=stock_ids,
        missing_stock_id=missing,
        capture_ids=capture_ids,
        image_ids=image_ids,
        pending_image_id=pending,
        job_ids=job_ids,
        files=files,
    )


class RecordingDaemon:
    """A control-socket handler that records like the daemon: Start, a capture every ``interval_s``, Stop.

    Serve it with ``capture.control.ControlServer(path, daemon)``. Replies have the shape of the real
    daemon's (``state``, ``message``, ``acquisition: {id, row, role, captures}``, ``camera``, ``gnss``).
    """

    def __init__(self, lb: Logbook, data_dir: Path, *, interval_s: float = 0.2, speed: float = 1.2) -> None:
        self.lb = lb
        self.data_dir = data_dir
        self.interval_s = interval_s
        self.speed = speed
        self.state = "idle"
        self.acquisition_id: int | None = None
        self.row: str | None = None
        self.role: str | None = None
        self.captures = 0
        self.requests: list[dict[str, Any]] = []
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._lock = threading.Lock()

    def __call__(self, request: dict[str, Any]) -> dict[str, Any]:
        self.requests.append(request)
        cmd = request["cmd"]
        if cmd == "start":
            return self.start(request.get("row"), request.get("role") or "target")
        if cmd == "stop":
            return self.stop()
        if cmd == "status":
            return self.status()
        raise ControlError(f"unknown command {cmd!r}")

    def status(self) -> dict[str, Any]:
        """The reply's shape follows capture/daemon.py's ``Daemon.status``."""
        with self._lock:
            acquisition = None
            if self.acquisition_id is not None and self.state == "recording":
                acquisition = {
                    "id": self.acquisition_id,
                    "row": self.row,
                    "role": self.role,
                    "captures": self.captures,
                }
            return {
                "state": self.state,
                "message": f"recording row {self.row}" if self.state == "recording" else "",
                "acquisition": acquisition,
                "camera": {"connected": True, "serial": "SIM0001", "error": None},
                "gnss": {"connected": True, "fix_lost": False, "quality": 4, "age_s": 0.05, "lat": 46.78,
                         "lon": 6.64, "speed_mps": 1.2, "sats": 21, "hdop": 0.6, "sigma_h_m": 0.02},
                "disk_free_mb": 50_000.0,
            }  # fmt: skip

    def start(self, row: str | None, role: str) -> dict[str, Any]:
        with self._lock:
            if self.state == "recording":
                raise ControlError("already recording")
            started = dt.datetime.now(dt.UTC)
            acq_id, acq_uuid = self.lb.submit(
                lambda conn: add_acquisition(
                    conn, row=row, role=role, state=AcquisitionState.RECORDING, started=started, grade="rtk", seconds=0
                )
            ).result()
            self.state, self.acquisition_id, self.row, self.role, self.captures = (
                "recording",
                acq_id,
                row,
                role,
                0,
            )
            self._stop.clear()
            self._thread = threading.Thread(target=self._record, args=(acq_id, acq_uuid), daemon=True)
            self._thread.start()
        return self.status()

    def stop(self) -> dict[str, Any]:
        with self._lock:
            if self.state != "recording":
                raise ControlError("not recording")
            thread = self._thread
        self._stop.set()
        if thread is not None:
            thread.join()
        with self._lock:
            now = utc_iso()
            assert self.acquisition_id is not None
            self.lb.update(
                "acquisitions", self.acquisition_id, {"state": AcquisitionState.CLOSED, "stopped_at": now, "closed_at": now}
            )
            self.lb.flush()
            self.state = "idle"
        reply = self.status()
        reply["acquisition"] = {
            "id": self.acquisition_id,
            "row": self.row,
            "role": self.role,
            "captures": self.captures,
        }
        return reply

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join()

    def _record(self, acq_id: int, acq_uuid: str) -> None:
        seq = 0
        # pacing the simulated tractor, not waiting for a result: Event.wait doubles as the stop signal
        while not self._stop.wait(self.interval_s):
            when, s = dt.datetime.now(dt.UTC), seq * self.speed * self.interval_s

            # committed before the next trigger, as the real daemon does
            def one(
                conn: sqlite3.Connection, seq: int = seq, when: dt.datetime = when, s: float = s
            ) -> object:
                return add_capture(
                    conn, self.data_dir, acq_id, acq_uuid, seq, when, s=s, quality=4, bands=("RGB",)
                )

            self.lb.submit(one).result()
            seq += 1
            with self._lock:
                self.captures = seq
