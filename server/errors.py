"""One JSON error shape for every error the server answers, from a 404 of the router to a 500.

``{"error": {"status": 404, "code": "not_found", "message": "...", "details": null}}``: handlers for our own
:class:`ApiError`, Starlette's ``HTTPException`` (unknown paths, wrong methods, the body limit), request
validation (422; a path parameter that does not parse names no resource, so it is a 404) and any other
exception (500, logged with its traceback, never shown to the client).
"""

from __future__ import annotations

import logging
from typing import Any

from fastapi import FastAPI, Request
from fastapi.encoders import jsonable_encoder
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from pydantic import BaseModel, Field
from starlette.exceptions import HTTPException as StarletteHTTPException

logger = logging.getLogger(__name__)

CODES = {
    400: "bad_request",
    401: "unauthorized",
    403: "forbidden",
    404: "not_found",
    405: "method_not_allowed",
    409: "conflict",
    413: "payload_too_large",
    416: "range_not_satisfiable",
    422: "validation_error",
    500: "internal_error",
    503: "unavailable",
}


class ErrorDetail(BaseModel):
    """One problem found in a request (validation errors list one per field)."""

    loc: list[str | int] = Field(description='Where: e.g. ["query", "limit"].')
    msg: str = Field(description="What is wrong, in words.")
    type: str = Field(description="Machine-readable kind of problem.")


class ErrorBody(BaseModel):
    """What went wrong."""

    status: int = Field(description="The HTTP status code, repeated.")
    code: str = Field(
        description="Stable machine-readable code, e.g. not_found, forbidden, validation_error."
    )
    message: str = Field(description="Human-readable explanation.")
    details: list[ErrorDetail] | None = Field(
        default=None, description="Per-field problems, for validation errors."
    )


class ErrorResponse(BaseModel):
    """The one shape of every error response."""

    error: ErrorBody = Field(description="The error.")


class ApiError(Exception):
    """An error answered with the shared shape; ``code`` defaults from the status."""

    def __init__(
        self, status: int, message: str, *, code: str | None = None, headers: dict[str, str] | None = None
    ) -> None:
        super().__init__(message)
        self.status = status
        self.message = message
        self.code = code or CODES.get(status, "error")
        self.headers = headers


def error_response(
    status: int,
    message: str,
    *,
    code: str | None = None,
    details: list[ErrorDetail] | None = None,
    headers: dict[str, str] | None = None,
) -> JSONResponse:
    body = ErrorResponse(
        error=ErrorBody(
            status=status, code=code or CODES.get(status, "error"), message=message, details=details
        )
    )
    return JSONResponse(body.model_dump(mode="json"), status_code=status, headers=headers)


# Documented on every route (FastAPI would otherwise describe 422 with its own, different, shape).
ERROR_RESPONSES: dict[int | str, dict[str, Any]] = {
    status: {"model": ErrorResponse, "description": description}
    for status, description in (
        (400, "Malformed request (undecodable body, bad Content-Length)."),
        (401, "Missing or unknown bearer token."),
        (403, "The token's role may not do this."),
        (404, "No such resource."),
        (413, "Request body too large."),
        (422, "Invalid parameters or body."),
        (500, "Internal error (logged on the server)."),
    )
}


def install(app: FastAPI) -> None:
    app.add_exception_handler(ApiError, _api_error)
    app.add_exception_handler(StarletteHTTPException, _http_error)
    app.add_exception_handler(RequestValidationError, _validation_error)
    app.add_exception_handler(Exception, _internal_error)


async def _api_error(request: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, ApiError)
    return error_response(exc.status, exc.message, code=exc.code, headers=exc.headers)


async def _http_error(request: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, StarletteHTTPException)
    message = exc.detail if isinstance(exc.detail, str) else str(exc.detail)
    return error_response(exc.status_code, message, headers=dict(exc.headers or {}))


async def _validation_error(request: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, RequestValidationError)
    details = [
        ErrorDetail(
            loc=[p if isinstance(p, int) else str(p) for p in e.get("loc", ())],
            msg=str(e.get("msg", "")),
            type=str(e.get("type", "")),
        )
        for e in jsonable_encoder(exc.errors())
    ]
    if details and all(d.loc[:1] == ["path"] for d in details):
        return error_response(404, f"no such resource: {request.url.path}", details=details)
    return error_response(422, "invalid request", details=details)


async def _internal_error(request: Request, exc: Exception) -> JSONResponse:
    logger.error("%s %s failed", request.method, request.url.path, exc_info=exc)
    return error_response(500, "internal error; see the server log")
