"""The ``stock_views`` table: each stock's best views per acquisition (crops written by the worker).

A view belongs to an acquisition's stock by its ``target_index``; the persistent stock id comes from that
acquisition's observation, so a re-publish that changes identities needs no change here.
"""

from __future__ import annotations

import sqlite3
from typing import Any

COLUMNS = ("target_index", "rank", "capture_id", "image_id", "image_name", "score", "points", "box", "width",
           "height", "outline", "rgb_path", "ndvi_path", "created_at")  # fmt: skip

_SELECT = (
    "SELECT v.*, o.stock_id, o.status AS observation_status, a.started_at AS observed_at, "
    "a.role AS acquisition_role, c.seq AS capture_seq, c.trigger_wall AS captured_at FROM stock_views v "
    "JOIN stock_observations o ON o.acquisition_id = v.acquisition_id AND o.target_index = v.target_index "
    "JOIN acquisitions a ON a.id = v.acquisition_id LEFT JOIN captures c ON c.id = v.capture_id "
)


def replace(conn: sqlite3.Connection, acquisition_id: int, views: list[dict[str, Any]]) -> None:
    """The acquisition's views become ``views`` (dicts with ``COLUMNS``); inside the caller's transaction."""
    conn.execute("DELETE FROM stock_views WHERE acquisition_id=?", (acquisition_id,))
    conn.executemany(
        f"INSERT INTO stock_views (acquisition_id, {', '.join(COLUMNS)}) VALUES (?{', ?' * len(COLUMNS)})",
        [(acquisition_id, *(v.get(c) for c in COLUMNS)) for v in views],
    )


def rgb_images(conn: sqlite3.Connection, acquisition_id: int) -> dict[str, tuple[int, int]]:
    """RGB image name -> (image id, capture id) of an acquisition."""
    rows = conn.execute(
        "SELECT name, id, capture_id FROM images WHERE acquisition_id=? AND band='RGB'", (acquisition_id,)
    )
    return {r[0]: (int(r[1]), int(r[2])) for r in rows}


def of_stock(conn: sqlite3.Connection, stock_id: int) -> list[dict[str, Any]]:
    """A persistent stock's views, oldest acquisition first, best first within one."""
    rows = conn.execute(
        _SELECT + "WHERE o.stock_id = ? ORDER BY a.started_at, v.acquisition_id, v.rank", (stock_id,)
    )
    return [dict(r) for r in rows]


def one(conn: sqlite3.Connection, stock_id: int, view_id: int) -> dict[str, Any] | None:
    found = conn.execute(_SELECT + "WHERE o.stock_id = ? AND v.id = ?", (stock_id, view_id)).fetchone()
    return dict(found) if found is not None else None
