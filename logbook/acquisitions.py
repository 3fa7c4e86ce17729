"""Acquisitions in the logbook: their states, and the capture daemon's reads and writes of them.

An acquisition is one pass along a row. The daemon writes it ``recording`` at Start, ``finishing`` at Stop,
``closed`` once every file is down (and a processing job queued), ``error`` when
recording had to stop, ``interrupted`` when the daemon stopped under it (resumable). Each function takes a
connection (a ``Logbook.submit`` operation or a reader's); states are :class:`AcquisitionState` values,
which compare equal to the strings stored.
"""

from __future__ import annotations

import sqlite3
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from enum import StrEnum
from typing import Any


class AcquisitionState(StrEnum):
    STARTING = "starting"  # never written (a new row is written recording); open-state queries still name it
    RECORDING = "recording"
    FINISHING = "finishing"
    CLOSED = "closed"
    INTERRUPTED = "interrupted"
    ERROR = "error"


OPEN_STATES = (AcquisitionState.STARTING, AcquisitionState.RECORDING, AcquisitionState.FINISHING)
RESUMABLE_STATES = (AcquisitionState.INTERRUPTED, AcquisitionState.ERROR)


def marks(values: Iterable[object]) -> str:
    """``?, ?, ?``: one SQL placeholder per value (for ``IN (...)``)."""
    return ", ".join("?" for _ in values)


_GRADES = (("rtk", {4, 5}), ("dgps", {2, 3}), ("gps", {1, 6}))


def gnss_grade(qualities: set[int | None]) -> str:
    """The best grade among GGA qualities: rtk (4 fixed, 5 float), dgps (2, 3), gps (1, 6 DR), else none."""
    for grade, codes in _GRADES:
        if qualities & codes:
            return grade
    return "none"


@dataclass(frozen=True)
class Resumable:
    """An interrupted (or stopped in error) acquisition, and where its captures continue."""

    id: int
    uuid: str
    row: str | None
    role: str
    next_seq: int
    captures: int


def interrupt_open(conn: sqlite3.Connection, message: str) -> list[tuple[int, str, int]]:
    """Mark every open acquisition interrupted (the daemon stopped while recording it); return (id, state
    it was in, files still to download) of each."""
    rows = conn.execute(
        "SELECT id, state, (SELECT count(*) FROM images i WHERE i.acquisition_id=a.id AND downloaded=0) "
        f"FROM acquisitions a WHERE state IN ({marks(OPEN_STATES)})",
        OPEN_STATES,
    ).fetchall()
    for acq_id, _state, _left in rows:
        conn.execute(
            "UPDATE acquisitions SET state=?, state_message=? WHERE id=?",
            (AcquisitionState.INTERRUPTED, message, acq_id),
        )
    return [(int(r[0]), str(r[1]), int(r[2])) for r in rows]


def resumable(conn: sqlite3.Connection, acquisition_id: int | None = None) -> Resumable | None:
    """The acquisition ``acquisition_id`` (the latest when ``None``) if it is interrupted or in error."""
    where = f"state IN ({marks(RESUMABLE_STATES)})"
    if acquisition_id is None:
        found = conn.execute(
            f"SELECT id FROM acquisitions WHERE {where} ORDER BY id DESC LIMIT 1", RESUMABLE_STATES
        ).fetchone()
    else:
        found = conn.execute(
            f"SELECT id FROM acquisitions WHERE id=? AND {where}", (acquisition_id, *RESUMABLE_STATES)
        ).fetchone()
    if found is None:
        return None
    a = conn.execute("SELECT id, uuid, row, role FROM acquisitions WHERE id=?", (found[0],)).fetchone()
    seq = conn.execute(
        "SELECT coalesce(max(seq) + 1, 0), count(*) FROM captures WHERE acquisition_id=?", (a[0],)
    ).fetchone()
    return Resumable(int(a[0]), str(a[1]), a[2], str(a[3]), int(seq[0]), int(seq[1]))


def default_role(conn: sqlite3.Connection, row: str | None) -> str:
    """The first pass of a named row (closed, or not yet) is its reference; later ones are targets."""
    if row is None:
        return "target"
    counted = (
        AcquisitionState.CLOSED, AcquisitionState.RECORDING, AcquisitionState.FINISHING,
        AcquisitionState.INTERRUPTED,
    )  # fmt: skip
    ref = conn.execute(
        f"SELECT 1 FROM acquisitions WHERE row=? AND role='reference' AND state IN ({marks(counted)}) LIMIT 1",
        (row, *counted),
    ).fetchone()
    return "target" if ref else "reference"


def insert_capture(conn: sqlite3.Connection, record: Mapping[str, Any], images: Sequence[Mapping[str, Any]]) -> int:
    """Insert a capture row and its images rows (keys of the first; ``capture_id`` is added); its id."""
    cols = list(record)
    sql = f"INSERT INTO captures ({', '.join(cols)}) VALUES ({marks(cols)})"
    cid = int(conn.execute(sql, [record[c] for c in cols]).lastrowid or 0)
    if images:
        img_cols = ["capture_id", *images[0]]
        img_sql = f"INSERT INTO images ({', '.join(img_cols)}) VALUES ({marks(img_cols)})"
        conn.executemany(img_sql, [[cid, *im.values()] for im in images])
    return cid


def close(conn: sqlite3.Connection, acquisition_id: int, message: str, closed_at: str) -> None:
    """Close an acquisition, its GNSS grade from its captures (queue its job in the same transaction)."""
    qualities = {
        r[0] for r in conn.execute("SELECT DISTINCT fix_quality FROM captures WHERE acquisition_id=?", (acquisition_id,))
    }
    conn.execute(
        "UPDATE acquisitions SET state=?, state_message=?, closed_at=?, gnss_grade=? WHERE id=?",
        (AcquisitionState.CLOSED, message, closed_at, gnss_grade(qualities), acquisition_id),
    )


def of_image(conn: sqlite3.Connection, image_id: int) -> int | None:
    """The acquisition an image belongs to."""
    row = conn.execute("SELECT acquisition_id FROM images WHERE id=?", [image_id]).fetchone()
    return int(row[0]) if row else None
