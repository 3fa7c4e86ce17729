"""Stocks: persistent vine stocks as GeoJSON, one stock, and its history across acquisitions."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Query
from fastapi.responses import Response

from logbook import api_queries as q
from server.auth import CanRead
from server.context import Reader
from server.errors import ERROR_RESPONSES
from server.models import StockCollection, StockFeature, StockHistory, StockObservation
from server.routers.common import MAX_ID, Limit, Offset, id_path, model_response, not_found, stock_feature

router = APIRouter(prefix="/stocks", tags=["stocks"], responses=ERROR_RESPONSES)


@router.get("", response_model=StockCollection, summary="Stocks (GeoJSON FeatureCollection, paged)")
def list_stocks(
    _: CanRead,
    conn: Reader,
    row: Annotated[str | None, Query(max_length=64, description="Only this row's.")] = None,
    status: Annotated[str | None, Query(max_length=32, description="Only stocks in this status.")] = None,
    acquisition_id: Annotated[
        int | None, Query(ge=1, le=MAX_ID, description="Show this acquisition's observation of each stock.")
    ] = None,
    limit: Limit = 1000,
    offset: Offset = 0,
) -> Response:
    records, total = q.list_stocks(
        conn, row=row, status=status, acquisition_id=acquisition_id, limit=limit, offset=offset
    )
    features = [stock_feature(r) for r in records]
    return model_response(StockCollection(type="FeatureCollection", features=features, total=total))


@router.get("/{stock_id}", response_model=StockFeature, summary="One stock (GeoJSON Feature)")
def get_stock(_: CanRead, conn: Reader, stock_id: Annotated[int, id_path("Stock")]) -> StockFeature:
    rec = q.get_stock(conn, stock_id)
    if rec is None:
        raise not_found("stock", stock_id)
    return stock_feature(rec)


@router.get("/{stock_id}/history", response_model=StockHistory, summary="A stock across acquisitions")
def stock_history(_: CanRead, conn: Reader, stock_id: Annotated[int, id_path("Stock")]) -> StockHistory:
    rec = q.get_stock(conn, stock_id)
    if rec is None:
        raise not_found("stock", stock_id)
    observations = [StockObservation.from_record(r) for r in q.stock_history(conn, stock_id)]
    return StockHistory(stock=stock_feature(rec), observations=observations)
