"""Rows as GeoJSON (first to last stock), and a row's stocks as a FeatureCollection."""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, Query
from fastapi.responses import Response

from logbook import api_queries as q
from server.auth import CanRead
from server.context import Reader
from server.errors import ERROR_RESPONSES
from server.models import LineString, RowCollection, RowFeature, RowProperties, StockCollection
from server.routers.common import (
    MAX_ID,
    RowName,
    model_response,
    natural_key,
    not_found,
    stock_feature,
    unmatched_feature,
)

router = APIRouter(prefix="/rows", tags=["rows"], responses=ERROR_RESPONSES)


@router.get("", response_model=RowCollection, summary="Every row (GeoJSON FeatureCollection)")
def list_rows(_: CanRead, conn: Reader) -> RowCollection:
    rows = sorted(q.list_rows(conn), key=lambda r: natural_key(r["name"]))
    return RowCollection(type="FeatureCollection", features=[_row_feature(r) for r in rows])


@router.get("/{row}", response_model=RowFeature, summary="One row (GeoJSON Feature)")
def get_row(_: CanRead, conn: Reader, row: RowName) -> RowFeature:
    rec = q.get_row(conn, row)
    if rec is None:
        raise not_found("row", row)
    return _row_feature(rec)


@router.get(
    "/{row}/stocks", response_model=StockCollection, summary="A row's stocks (GeoJSON FeatureCollection)"
)
def row_stocks(
    _: CanRead,
    conn: Reader,
    row: RowName,
    acquisition_id: Annotated[
        int | None,
        Query(ge=1, le=MAX_ID, description="Show this acquisition's observations, and its unmatched stocks."),
    ] = None,
) -> Response:
    if q.get_row(conn, row) is None:
        raise not_found("row", row)
    return model_response(collection(conn, row=row, acquisition_id=acquisition_id))


def collection(conn: Any, *, row: str | None, acquisition_id: int | None) -> StockCollection:
    """Persistent stocks (with their latest or given observation), plus the acquisition's unmatched ones."""
    records, total = q.list_stocks(conn, row=row, acquisition_id=acquisition_id)
    features = [stock_feature(r) for r in records]
    if acquisition_id is not None:
        acq = q.get_acquisition(conn, acquisition_id)
        crs = q.row_crs(conn, acq["row"] if acq else row)
        features += [
            unmatched_feature(r, crs)
            for r in q.unmatched_observations(conn, acquisition_id)
            if row is None or r.get("row") == row
        ]
    return StockCollection(type="FeatureCollection", features=features, total=total)


def _row_feature(rec: dict[str, Any]) -> RowFeature:
    ends = rec.get("ends") or []
    geometry = LineString(type="LineString", coordinates=[list(p) for p in ends]) if len(ends) >= 2 else None
    return RowFeature(type="Feature", id=rec["name"], geometry=geometry, properties=RowProperties(**rec))
