"""The processing job queue in the logbook: queue, claim, progress, stages, retry with back-off.

Claims are single SQL statements, so two workers (or a worker and a Dask submitter) never take the same
job. Times are ISO 8601 UTC strings, comparable as text.
"""

from __future__ import annotations

import datetime as dt
import sqlite3
from dataclasses import dataclass
from typing import Any

from logbook.acquisitions import AcquisitionState
from logbook.times import utc_iso

STAGE_STATES = ("running", "done", "failed")


def now_iso(offset_s: float = 0.0) -> str:
    """Now (plus ``offset_s``) as the logbook writes times."""
    return utc_iso(dt.datetime.now(dt.UTC) + dt.timedelta(seconds=offset_s))


@dataclass(frozen=True)
class Job:
    id: int
    acquisition_id: int
    state: str
    attempts: int
    stage: str | None

    @classmethod
    def from_row(cls, row: sqlite3.Row | dict[str, Any]) -> Job:
        return cls(row["id"], row["acquisition_id"], row["state"], row["attempts"] or 0, row["stage"])


def queue(conn: sqlite3.Connection, acquisition_id: int) -> int:
    """Queue a job for an acquisition unless one is queued, running or done; return its id."""
    existing = conn.execute(
        "SELECT id FROM jobs WHERE acquisition_id=? AND state IN ('queued','running','done') ORDER BY id DESC",
        (acquisition_id,),
    ).fetchone()
    if existing:
        return int(existing[0])
    cur = conn.execute(
        "INSERT INTO jobs (acquisition_id, state, progress, attempts, created_at) VALUES (?, 'queued', 0, 0, ?)",
        (acquisition_id, now_iso()),
    )
    return int(cur.lastrowid or 0)


def queue_closed(conn: sqlite3.Connection) -> list[int]:
    """Queue a job for every closed acquisition that has none yet (the daemon's close is enough)."""
    rows = conn.execute(
        "SELECT id FROM acquisitions WHERE state=? AND id NOT IN (SELECT acquisition_id FROM jobs)",
        (AcquisitionState.CLOSED,),
    ).fetchall()
    return [queue(conn, r[0]) for r in rows]


def claim(conn: sqlite3.Connection, worker: str) -> Job | None:
    """Take the oldest queued job whose back-off has passed, atomically."""
    row = conn.execute(
        """UPDATE jobs SET state='running', worker=?, attempts=attempts+1, started_at=coalesce(started_at, ?),
                  heartbeat_at=?, error=NULL
           WHERE id = (SELECT id FROM jobs WHERE state='queued'
                       AND (next_attempt_at IS NULL OR next_attempt_at <= ?) ORDER BY id LIMIT 1)
           RETURNING id, acquisition_id, state, attempts, stage""",
        (worker, now_iso(), now_iso(), now_iso()),
    ).fetchone()
    return Job.from_row(row) if row else None


def claim_id(conn: sqlite3.Connection, job_id: int, worker: str) -> Job | None:
    row = conn.execute(
        """UPDATE jobs SET state='running', worker=?, attempts=attempts+1, started_at=coalesce(started_at, ?),
                  heartbeat_at=?, error=NULL WHERE id=? AND state='queued'
           RETURNING id, acquisition_id, state, attempts, stage""",
        (worker, now_iso(), now_iso(), job_id),
    ).fetchone()
    return Job.from_row(row) if row else None


def running(conn: sqlite3.Connection) -> list[tuple[int, str | None, str | None]]:
    """(id, worker, heartbeat_at) of the jobs marked running."""
    return [tuple(r) for r in conn.execute("SELECT id, worker, heartbeat_at FROM jobs WHERE state='running'")]


def requeue(conn: sqlite3.Connection, job_ids: list[int]) -> int:
    """Jobs left 'running' by a worker that died go back to the queue, their finished stages kept and the
    interrupted attempt not counted."""
    n = 0
    for job_id in job_ids:
        n += conn.execute(
            "UPDATE jobs SET state='queued', attempts=max(attempts-1, 0), message='resumed after interruption' "
            "WHERE id=? AND state='running'",
            (job_id,),
        ).rowcount
        conn.execute("UPDATE job_stages SET state='failed', message='interrupted' WHERE job_id=? AND state='running'",
                     (job_id,))
    return n


def progress(conn: sqlite3.Connection, job_id: int, stage: str, fraction: float, message: str) -> None:
    conn.execute(
        "UPDATE jobs SET stage=?, progress=?, message=?, heartbeat_at=? WHERE id=?",
        (stage, max(0.0, min(1.0, fraction)), message, now_iso(), job_id),
    )


def stage_started(conn: sqlite3.Connection, job_id: int, stage: str) -> None:
    conn.execute(
        "INSERT INTO job_stages (job_id, stage, state, started_at) VALUES (?, ?, 'running', ?) "
        "ON CONFLICT (job_id, stage) DO UPDATE SET state='running', started_at=excluded.started_at, message=NULL",
        (job_id, stage, now_iso()),
    )


def stage_finished(
    conn: sqlite3.Connection, job_id: int, stage: str, seconds: float, output: str, message: str | None = None
) -> None:
    conn.execute(
        "UPDATE job_stages SET state='done', finished_at=?, seconds=?, output=?, message=? WHERE job_id=? AND stage=?",
        (now_iso(), seconds, output, message, job_id, stage),
    )


def done_stages(conn: sqlite3.Connection, job_id: int) -> dict[str, str]:
    rows = conn.execute("SELECT stage, output FROM job_stages WHERE job_id=? AND state='done'", (job_id,))
    return {r[0]: r[1] for r in rows}


def finish(conn: sqlite3.Connection, job_id: int) -> None:
    conn.execute(
        "UPDATE jobs SET state='done', progress=1, message='done', finished_at=?, heartbeat_at=? WHERE id=?",
        (now_iso(), now_iso(), job_id),
    )


def fail(
    conn: sqlite3.Connection, job_id: int, stage: str | None, error: str, max_attempts: int, backoff_s: float
) -> str:
    """Record a failure: back to the queue after ``backoff_s * 2**(attempts-1)``, or 'failed' for good."""
    attempts = conn.execute("SELECT attempts FROM jobs WHERE id=?", (job_id,)).fetchone()[0] or 0
    if stage:
        conn.execute(
            "UPDATE job_stages SET state='failed', finished_at=?, message=? WHERE job_id=? AND stage=?",
            (now_iso(), error[:2000], job_id, stage),
        )
    if attempts >= max_attempts:
        conn.execute(
            "UPDATE jobs SET state='failed', error=?, message=?, finished_at=? WHERE id=?",
            (error[:4000], f"failed in {stage or 'setup'} after {attempts} attempts", now_iso(), job_id),
        )
        return "failed"
    delay = backoff_s * 2 ** max(attempts - 1, 0)
    conn.execute(
        "UPDATE jobs SET state='queued', error=?, message=?, next_attempt_at=? WHERE id=?",
        (error[:4000], f"retry {attempts + 1}/{max_attempts} in {delay:.0f} s", now_iso(delay), job_id),
    )
    return "queued"
