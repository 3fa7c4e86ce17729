"""GNSS rows of the logbook: fixes (``gnss_fixes``), counts by kind (``gnss_stats``), gaps (``events``).

Writes go through the process's one :class:`~logbook.db.Logbook` writer, rows built as tuples and inserted
with ``executemany`` (the ingest path must keep up with 400 receivers' worth of sentences). The logbook
room imports nothing of ours: fixes and gaps are taken by shape (:class:`FixLike`, :class:`GapLike`),
which ``device.gnss.Fix`` and ``device.gnss.Gap`` have. Every fix row has a full UTC date-time (``utc``)
and where its date came from (``date_source``: ``gnss`` or ``host``): the driver dates every epoch before
it hands it over (see ``device.nmea``).
"""

from __future__ import annotations

import datetime as dt
import json
import logging
import sqlite3
import threading
import uuid
from collections.abc import Iterable, Mapping
from concurrent.futures import Future
from typing import Any, Protocol

from logbook.db import Logbook
from logbook.times import utc_iso

logger = logging.getLogger(__name__)

FIX_COLUMNS = (
    "utc", "lat", "lon", "alt", "quality", "sats", "hdop", "speed_mps", "course_deg",
    "sigma_lat_m", "sigma_lon_m", "sigma_alt_m", "recv_mono", "recv_wall", "sentences", "date_source",
)  # fmt: skip
_INSERT_FIX = (
    f"INSERT INTO gnss_fixes (session, acquisition_id, {', '.join(FIX_COLUMNS)}) "
    f"VALUES ({', '.join('?' * (len(FIX_COLUMNS) + 2))})"
)
_UPSERT_STAT = (
    "INSERT INTO gnss_stats (session, kind, count, updated_at) VALUES (?, ?, ?, ?) "
    "ON CONFLICT (session, kind) DO UPDATE SET count = excluded.count, updated_at = excluded.updated_at"
)


class FixLike(Protocol):
    """What a fix row needs (``device.gnss.Fix`` has it)."""

    @property
    def utc(self) -> str: ...
    @property
    def lat(self) -> float | None: ...
    @property
    def lon(self) -> float | None: ...
    @property
    def alt(self) -> float | None: ...
    @property
    def quality(self) -> int: ...
    @property
    def sats(self) -> int | None: ...
    @property
    def hdop(self) -> float | None: ...
    @property
    def speed_mps(self) -> float | None: ...
    @property
    def course_deg(self) -> float | None: ...
    @property
    def sigma_lat_m(self) -> float | None: ...
    @property
    def sigma_lon_m(self) -> float | None: ...
    @property
    def sigma_alt_m(self) -> float | None: ...
    @property
    def recv_mono(self) -> float: ...
    @property
    def recv_wall(self) -> str: ...
    @property
    def sentences(self) -> int: ...
    @property
    def date_source(self) -> str: ...


class GapLike(Protocol):
    """What a gap event needs (``device.gnss.Gap`` has it)."""

    @property
    def url(self) -> str: ...
    @property
    def reason(self) -> str: ...
    @property
    def start_mono(self) -> float: ...
    @property
    def start_wall(self) -> str: ...
    @property
    def end_mono(self) -> float: ...
    @property
    def end_wall(self) -> str: ...
    @property
    def attempts(self) -> int: ...
    @property
    def last_fix_utc(self) -> str | None: ...

    @property
    def duration_s(self) -> float: ...


def new_session() -> str:
    """An id for one opening of the receiver by one process: sortable start time plus randomness."""
    return f"{dt.datetime.now(dt.UTC):%Y%m%dT%H%M%SZ}-{uuid.uuid4().hex[:8]}"


class FixLogger:
    """Fixes, counts and gaps of one receiver session into the logbook.

    ``add(fix)`` queues the fix for the writer at once by default (``max_rows=1``: a fix is committed
    within the writer's next batch, so a power cut loses at most what the writer had not yet committed);
    a bulk ingest passes a larger ``max_rows`` or uses ``add_many``. Every method is thread-safe.
    """

    def __init__(
        self,
        logbook: Logbook,
        *,
        session: str | None = None,
        acquisition_id: int | None = None,
        max_rows: int = 1,
    ) -> None:
        if max_rows < 1:
            raise ValueError("max_rows must be >= 1")
        self.logbook = logbook
        self.session = session or new_session()
        self.acquisition_id = acquisition_id
        self.max_rows = max_rows
        self.submitted = 0  # fixes handed to the writer
        self._rows: list[tuple[Any, ...]] = []
        self._lock = threading.Lock()
        self._pending: list[Future[Any]] = []

    # -- fixes ----------------------------------------------------------------------------------------
    def add(self, fix: FixLike) -> None:
        row = self._row(fix)
        with self._lock:
            self._rows.append(row)
            if len(self._rows) >= self.max_rows:
                self._submit_locked()

    def add_many(self, fixes: Iterable[FixLike]) -> Future[int] | None:
        """Queue many fixes in one operation (with any already buffered); the future gives the count."""
        rows = [self._row(f) for f in fixes]
        with self._lock:
            self._rows += rows
            return self._submit_locked()

    def commit(self) -> Future[int] | None:
        """Hand the buffered fixes to the writer now."""
        with self._lock:
            return self._submit_locked()

    def _row(self, f: FixLike) -> tuple[Any, ...]:
        return (
            self.session, self.acquisition_id, f.utc, f.lat, f.lon, f.alt, f.quality, f.sats, f.hdop,
            f.speed_mps, f.course_deg, f.sigma_lat_m, f.sigma_lon_m, f.sigma_alt_m, f.recv_mono,
            f.recv_wall, f.sentences, f.date_source,
        )  # fmt: skip

    def _submit_locked(self) -> Future[int] | None:
        if not self._rows:
            return None
        rows, self._rows = self._rows, []
        self.submitted += len(rows)
        fut = self.logbook.submit(lambda conn: conn.executemany(_INSERT_FIX, rows).rowcount)
        self._track(fut)
        return fut

    # -- counts and gaps ------------------------------------------------------------------------------
    def write_counts(self, counts: Mapping[str, int]) -> Future[int]:
        """Upsert the session's counts by kind (the latest totals replace the stored ones)."""
        now = utc_iso()
        rows = [(self.session, kind, int(n), now) for kind, n in counts.items()]
        fut = self.logbook.submit(lambda conn: conn.executemany(_UPSERT_STAT, rows).rowcount)
        with self._lock:
            self._track(fut)
        return fut

    def gap(self, gap: GapLike) -> Future[int]:
        """Record a receiver gap as an ``events`` row (source ``gnss``, kind ``gap``)."""
        record = {
            "at_wall": gap.start_wall,
            "at_mono": gap.start_mono,
            "source": "gnss",
            "kind": "gap",
            "acquisition_id": self.acquisition_id,
            "message": f"GNSS receiver {gap.url} lost for {gap.duration_s:.2f} s: {gap.reason}",
            "data": json.dumps(
                {
                    "session": self.session,
                    "url": gap.url,
                    "reason": gap.reason,
                    "start_mono": gap.start_mono,
                    "end_mono": gap.end_mono,
                    "start_wall": gap.start_wall,
                    "end_wall": gap.end_wall,
                    "duration_s": gap.duration_s,
                    "attempts": gap.attempts,
                    "last_fix_utc": gap.last_fix_utc,
                }
            ),
        }
        fut = self.logbook.insert("events", record)
        with self._lock:
            self._track(fut)
        return fut

    # -- durability -----------------------------------------------------------------------------------
    def flush(self, timeout: float | None = None) -> None:
        """Commit everything buffered or queued so far; raise the first write error, if any."""
        self.commit()
        self.logbook.flush(timeout)
        with self._lock:
            pending, self._pending = self._pending, []
        for fut in pending:
            fut.result(timeout)

    def close(self, counts: Mapping[str, int] | None = None) -> None:
        if counts is not None:
            self.write_counts(counts)
        self.flush()

    def _track(self, fut: Future[Any]) -> None:
        self._pending = [f for f in self._pending if not f.done() or f.exception() is not None]
        self._pending.append(fut)


# -- queries ------------------------------------------------------------------------------------------------
def fixes(conn: sqlite3.Connection, session: str | None = None) -> list[dict[str, Any]]:
    """The fixes of a session (all sessions when None) in receive order."""
    where, params = ("WHERE session = ?", (session,)) if session else ("", ())
    cur = conn.execute(f"SELECT * FROM gnss_fixes {where} ORDER BY id", params)
    names = [c[0] for c in cur.description]
    return [dict(zip(names, row, strict=True)) for row in cur.fetchall()]


def stats(conn: sqlite3.Connection, session: str) -> dict[str, int]:
    rows = conn.execute("SELECT kind, count FROM gnss_stats WHERE session = ?", (session,)).fetchall()
    return {str(r[0]): int(r[1]) for r in rows}


def gaps(conn: sqlite3.Connection, session: str | None = None) -> list[dict[str, Any]]:
    """The recorded gaps (``data`` decoded), oldest first; of one session when given."""
    rows = conn.execute(
        "SELECT at_wall, at_mono, message, data FROM events WHERE source = 'gnss' AND kind = 'gap' ORDER BY id"
    ).fetchall()
    out = []
    for at_wall, at_mono, message, data in rows:
        item = {"at_wall": at_wall, "at_mono": at_mono, "message": message, **json.loads(data or "{}")}
        if session is None or item.get("session") == session:
            out.append(item)
    return out
