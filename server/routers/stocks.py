"""Stocks: persistent vine stocks as GeoJSON, one stock, its history across acquisitions and its crops."""

from __future__ import annotations

from typing import Annotated, Any, Literal

from fastapi import APIRouter, Path, Query
from fastapi.responses import FileResponse, Response

from logbook import api_queries as q
from logbook import stock_views
from server.auth import CanRead
from server.context import Ctx, Reader
from server.errors import ERROR_RESPONSES
from server.models import (
    StockCollection,
    StockFeature,
    StockHistory,
    StockImage,
    StockImages,
    StockObservation,
)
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


@router.get("/{stock_id}/images", response_model=StockImages, summary="A stock's best views per date (crops)")
def stock_images(_: CanRead, conn: Reader, stock_id: Annotated[int, id_path("Stock")]) -> StockImages:
    if q.get_stock(conn, stock_id) is None:
        raise not_found("stock", stock_id)
    items = [StockImage.from_record(r) for r in stock_views.of_stock(conn, stock_id)]
    return StockImages(stock_id=stock_id, items=items)


_CROP_TYPES = {"rgb": ("rgb_path", "image/jpeg"), "ndvi": ("ndvi_path", "image/png")}
_CROP_RESPONSES: dict[int | str, dict[str, Any]] = {
    200: {
        "description": "The crop: JPEG (rgb) or PNG (ndvi).",
        "content": {t: {"schema": {"type": "string", "format": "binary"}} for _, t in _CROP_TYPES.values()},
    }
}


@router.get(
    "/{stock_id}/images/{view_id}/{kind}",
    response_class=Response,
    response_model=None,
    responses=_CROP_RESPONSES,
    summary="One crop file (made once by the worker)",
)
def stock_image_file(
    _: CanRead,
    ctx: Ctx,
    conn: Reader,
    stock_id: Annotated[int, id_path("Stock")],
    view_id: Annotated[int, id_path("View")],
    kind: Annotated[Literal["rgb", "ndvi"], Path(description="rgb: the RGB crop; ndvi: the NDVI crop.")],
) -> Response:
    rec = stock_views.one(conn, stock_id, view_id)
    if rec is None:
        raise not_found(f"view of stock {stock_id}", view_id)
    column, media_type = _CROP_TYPES[kind]
    path = ctx.work_file(rec[column])
    return FileResponse(path, media_type=media_type, headers={"Cache-Control": "private, max-age=3600"})
