"""Which row an acquisition belongs to, and which acquisition is a row's reference map.

The row entered by the driver at Start wins. Otherwise the acquisition's track is compared with every
row's reference track: the nearest row is taken, with its margin (distance to the second nearest minus
distance to the nearest). Where the margin is under twice the receiver's horizontal error the GNSS cannot
settle it, and the acquisition is flagged for the office to confirm.
"""

from __future__ import annotations

import sqlite3
from dataclasses import dataclass

import numpy as np

from processing.geo import SIGMA_BY_QUALITY, WGS84, transform, utm_crs

SIGMA_BY_GRADE = {"rtk": 0.03, "dgps": 0.7, "gps": 2.0}


@dataclass(frozen=True)
class Assignment:
    row: str | None
    by: str  # driver, track, new
    margin_m: float | None
    needs_confirmation: bool


def sigma_for_quality(quality: int | None) -> float:
    return SIGMA_BY_QUALITY.get(quality or 0, (5.0, 8.0))[0]


def reference_of(conn: sqlite3.Connection, row: str) -> sqlite3.Row | None:
    """The reference acquisition of ``row`` (columns id, row), or None before the row has one."""
    return conn.execute(
        "SELECT a.id AS id, r.name AS row FROM rows r JOIN acquisitions a ON a.id = r.reference_acquisition_id "
        "WHERE r.name=?",
        (row,),
    ).fetchone()


def assign(conn: sqlite3.Connection, acq: sqlite3.Row, lonlat: list[tuple[float, float]], grade: str) -> Assignment:
    if acq["row"]:
        return Assignment(str(acq["row"]), "driver", None, False)
    refs = conn.execute("SELECT name, reference_acquisition_id FROM rows WHERE reference_acquisition_id IS NOT NULL")
    tracks = {r[0]: _track(conn, r[1]) for r in refs}
    tracks = {k: v for k, v in tracks.items() if len(v) >= 2}
    if not tracks or not lonlat:
        return Assignment(f"auto-{acq['uuid'][:8]}", "new", None, True)
    crs = utm_crs(*lonlat[len(lonlat) // 2])
    mine = _xy(lonlat, crs)
    distances = sorted((float(np.median(_distance_to_polyline(mine, _xy(t, crs)))), name) for name, t in tracks.items())
    best_d, best = distances[0]
    margin = distances[1][0] - best_d if len(distances) > 1 else float("inf")
    sigma = SIGMA_BY_GRADE.get(grade, 5.0)
    unsure = margin < 2.0 * sigma or best_d > 3.0 + 2.0 * sigma
    return Assignment(best, "track", None if margin == float("inf") else margin, unsure)


def _track(conn: sqlite3.Connection, acquisition_id: int) -> list[tuple[float, float]]:
    rows = conn.execute(
        "SELECT lon, lat FROM captures WHERE acquisition_id=? AND lat IS NOT NULL ORDER BY seq", (acquisition_id,)
    )
    return [(r[0], r[1]) for r in rows]


def _xy(lonlat: list[tuple[float, float]], crs) -> np.ndarray:  # noqa: ANN001 - a pyproj CRS
    pts = np.array([[lon, lat, 0.0] for lon, lat in lonlat], dtype=float)
    return transform(pts, WGS84, crs)[:, :2]


def _distance_to_polyline(points: np.ndarray, line: np.ndarray) -> np.ndarray:
    """Distance of each point to the nearest segment of ``line``."""
    a, b = line[:-1], line[1:]
    ab = b - a
    length2 = np.maximum((ab**2).sum(axis=1), 1e-12)
    ap = points[:, None, :] - a[None, :, :]
    t = np.clip((ap * ab[None]).sum(axis=2) / length2[None], 0.0, 1.0)
    nearest = a[None] + t[..., None] * ab[None]
    return np.sqrt(((points[:, None, :] - nearest) ** 2).sum(axis=2)).min(axis=1)
