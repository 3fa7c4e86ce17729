"""Captures: the camera's triggers, with their fix, sunshine and files."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter

from logbook import api_queries as q
from server.auth import CanRead
from server.context import Reader
from server.errors import ERROR_RESPONSES
from server.models import Capture, CaptureDetail, CapturePage, Image
from server.routers.common import AcquisitionFilterId, Limit, Offset, id_path, not_found

router = APIRouter(prefix="/captures", tags=["captures"], responses=ERROR_RESPONSES)


@router.get("", response_model=CapturePage, summary="List captures in acquisition and sequence order")
def list_captures(
    _: CanRead,
    conn: Reader,
    acquisition_id: AcquisitionFilterId = None,
    limit: Limit = 100,
    offset: Offset = 0,
) -> CapturePage:
    items, total = q.list_captures(conn, acquisition_id, limit=limit, offset=offset)
    return CapturePage(items=[Capture.from_record(r) for r in items], total=total, limit=limit, offset=offset)


@router.get("/{capture_id}", response_model=CaptureDetail, summary="One capture and its images")
def get_capture(_: CanRead, conn: Reader, capture_id: Annotated[int, id_path("Capture")]) -> CaptureDetail:
    rec = q.get_capture(conn, capture_id)
    if rec is None:
        raise not_found("capture", capture_id)
    capture = Capture.from_record(rec)
    images = [Image.from_record(r) for r in q.images_of_capture(conn, capture_id)]
    return CaptureDetail(**capture.model_dump(), images=images)
