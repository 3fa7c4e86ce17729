"""Acquisitions: list and one (office), its report, start and stop a row (driver), promote to reference
(admin)."""

from __future__ import annotations

import logging
from typing import Annotated, Any, Literal

from fastapi import APIRouter, Body, Query
from fastapi.responses import HTMLResponse

from capture.control import ControlError
from logbook import LogbookError
from logbook import api_queries as q
from logbook.times import utc_iso
from server.auth import CanControl, CanRead, IsAdmin
from server.context import Ctx, Reader, control_error
from server.errors import ERROR_RESPONSES, ApiError, ErrorResponse
from server.files import inline_images
from server.models import Acquisition, AcquisitionPage, ControlReply, PromoteResult, StartRequest
from server.routers.common import Limit, Offset, Since, Until, id_path, not_found, utc_text

logger = logging.getLogger(__name__)
router = APIRouter(prefix="/acquisitions", tags=["acquisitions"], responses=ERROR_RESPONSES)

_DAEMON_ERRORS: dict[int | str, dict[str, Any]] = {
    409: {"model": ErrorResponse, "description": "The capture daemon refused (e.g. already recording)."},
    503: {"model": ErrorResponse, "description": "The capture daemon cannot be reached."},
}


@router.get("", response_model=AcquisitionPage, summary="List acquisitions, newest first")
def list_acquisitions(
    _: CanRead,
    conn: Reader,
    row: Annotated[str | None, Query(max_length=64, description="Only this row's.")] = None,
    role: Annotated[Literal["reference", "target"] | None, Query(description="Only this role.")] = None,
    state: Annotated[str | None, Query(max_length=32, description="Only in this state.")] = None,
    since: Since = None,
    until: Until = None,
    limit: Limit = 100,
    offset: Offset = 0,
) -> AcquisitionPage:
    f = q.AcquisitionFilter(row=row, role=role, state=state, since=utc_text(since), until=utc_text(until))
    items, total = q.list_acquisitions(conn, f, limit=limit, offset=offset)
    return AcquisitionPage(
        items=[Acquisition.from_record(r) for r in items], total=total, limit=limit, offset=offset
    )


@router.get("/{acquisition_id}", response_model=Acquisition, summary="One acquisition")
def get_acquisition(
    _: CanRead, conn: Reader, acquisition_id: Annotated[int, id_path("Acquisition")]
) -> Acquisition:
    rec = q.get_acquisition(conn, acquisition_id)
    if rec is None:
        raise not_found("acquisition", acquisition_id)
    return Acquisition.from_record(rec)


REPORT = "publish/report.html"  # the worker's report, below the acquisition's work folder (its uuid)
_REPORT_CSP = "default-src 'none'; img-src data:; style-src 'unsafe-inline'; frame-ancestors 'none'"


@router.get(
    "/{acquisition_id}/report",
    response_class=HTMLResponse,
    responses={
        200: {
            "description": "The report, its plots inlined.",
            "content": {"text/html": {"schema": {"type": "string"}}},
        }
    },
    summary="The processing report of an acquisition (HTML, one self-contained page)",
)
def get_report(
    _: CanRead, ctx: Ctx, conn: Reader, acquisition_id: Annotated[int, id_path("Acquisition")]
) -> HTMLResponse:
    rec = q.get_acquisition(conn, acquisition_id)
    if rec is None:
        raise not_found("acquisition", acquisition_id)
    try:
        path = ctx.work_file(f"{rec['uuid']}/{REPORT}")
    except ApiError as err:
        raise ApiError(404, f"acquisition {acquisition_id} has no report yet", code="no_report") from err
    page = inline_images(path.read_text(encoding="utf-8"), path.parent)
    return HTMLResponse(page, headers={"Content-Security-Policy": _REPORT_CSP, "Cache-Control": "no-cache"})


@router.post("/start", response_model=ControlReply, responses=_DAEMON_ERRORS, summary="Start recording a row")
def start(
    who: CanControl,
    ctx: Ctx,
    request: Annotated[StartRequest | None, Body(description="Row and role.")] = None,
) -> ControlReply:
    request = request or StartRequest()
    logger.info("start row=%s role=%s asked by %s (%s)", request.row, request.role, who.name, who.role)
    try:
        reply = ctx.control(ctx.settings.control_timeout_s).start(row=request.row, role=request.role)
    except ControlError as err:
        raise control_error(err) from err
    return _reply(reply)


@router.post("/stop", response_model=ControlReply, responses=_DAEMON_ERRORS, summary="Stop recording")
def stop(who: CanControl, ctx: Ctx) -> ControlReply:
    logger.info("stop asked by %s (%s)", who.name, who.role)
    try:
        reply = ctx.control(ctx.settings.control_timeout_s).stop()
    except ControlError as err:
        raise control_error(err) from err
    return _reply(reply)


@router.post(
    "/{acquisition_id}/promote",
    response_model=PromoteResult,
    responses={409: {"model": ErrorResponse, "description": "Not closed, or no row assigned."}},
    summary="Make a closed acquisition its row's reference map",
    description="Later acquisitions of the row are registered onto this one's stocks. Its stocks keep the "
    "persistent ids they already have; a stock of the old map it did not see keeps its id and takes it back "
    "when a later acquisition finds it again. Acquisitions processed before are not re-processed.",
)
def promote(
    who: IsAdmin, ctx: Ctx, conn: Reader, acquisition_id: Annotated[int, id_path("Acquisition")]
) -> PromoteResult:
    try:
        previous = (
            ctx.write().submit(lambda c: q.promote_reference(c, acquisition_id, utc_iso())).result(timeout=30)
        )
    except q.PromoteError as err:
        raise ApiError(404 if err.reason == "not_found" else 409, str(err)) from err
    except LogbookError as err:
        raise ApiError(503, f"logbook not writable: {err}") from err
    logger.info("acquisition %d promoted to reference by %s", acquisition_id, who.name)
    rec = q.get_acquisition(conn, acquisition_id)
    if rec is None:  # deleted between the write and the read: nothing sane to show
        raise not_found("acquisition", acquisition_id)
    return PromoteResult(acquisition=Acquisition.from_record(rec), previous_reference_id=previous)


def _reply(reply: dict[str, Any]) -> ControlReply:
    nested = reply.get("acquisition")
    acq = nested if isinstance(nested, dict) else {**reply, "id": reply.get("acquisition_id")}
    row, message = acq.get("row"), reply.get("message")
    return ControlReply(
        state=str(reply.get("state") or "unknown"),
        acquisition_id=_int(acq.get("id")),
        row=row if isinstance(row, str) else None,
        captures=_int(acq.get("captures")),
        message=message if isinstance(message, str) else None,
        daemon=reply,
    )


def _int(value: Any) -> int | None:
    return value if isinstance(value, int) and not isinstance(value, bool) and abs(value) < 2**63 else None
