"""The path driven in an acquisition as a GeoJSON LineString: every GNSS fix, or the capture positions."""

from __future__ import annotations

from typing import Annotated, Literal

from fastapi import APIRouter, Query
from fastapi.responses import Response

from logbook import api_queries as q
from server.auth import CanRead
from server.context import Reader
from server.errors import ERROR_RESPONSES
from server.models import LineString, TrackFeature, TrackProperties
from server.routers.common import id_path, model_response, not_found

router = APIRouter(prefix="/track", tags=["track"], responses=ERROR_RESPONSES)


@router.get("/{acquisition_id}", response_model=TrackFeature, summary="The acquisition's track (GeoJSON)")
def get_track(
    _: CanRead,
    conn: Reader,
    acquisition_id: Annotated[int, id_path("Acquisition")],
    source: Annotated[
        Literal["auto", "fixes", "captures"],
        Query(description="fixes: every GNSS fix; captures: trigger positions; auto: fixes if any."),
    ] = "auto",
    max_points: Annotated[
        int, Query(ge=2, le=100_000, description="Thin evenly to at most this many.")
    ] = 5000,
) -> Response:
    if q.get_acquisition(conn, acquisition_id) is None:
        raise not_found("acquisition", acquisition_id)
    used: Literal["fixes", "captures"] = "captures" if source == "captures" else "fixes"
    points = (
        q.track_fixes(conn, acquisition_id) if used == "fixes" else q.track_captures(conn, acquisition_id)
    )
    if source == "auto" and not points:
        used, points = "captures", q.track_captures(conn, acquisition_id)
    kept = _thin(points, max_points)
    coords = [
        [float(p["lon"]), float(p["lat"])] + ([float(p["alt"])] if p.get("alt") is not None else [])
        for p in kept
    ]
    qualities = [int(p["quality"]) for p in points if p.get("quality") is not None]
    props = TrackProperties(
        acquisition_id=acquisition_id,
        source=used,
        points=len(points),
        returned=len(kept),
        start=points[0]["utc"] if points else None,
        end=points[-1]["utc"] if points else None,
        quality_min=min(qualities) if qualities else None,
        quality_max=max(qualities) if qualities else None,
    )
    geometry = LineString(type="LineString", coordinates=coords) if len(coords) >= 2 else None
    return model_response(TrackFeature(type="Feature", geometry=geometry, properties=props))


def _thin(points: list[dict], limit: int) -> list[dict]:
    """At most ``limit`` points, evenly spaced, first and last kept."""
    n = len(points)
    if n <= limit:
        return points
    return [points[round(i * (n - 1) / (limit - 1))] for i in range(limit)]
