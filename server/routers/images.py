"""Images: metadata, the file itself (with byte ranges) and cached JPEG thumbnails.

Files are found by image id in the logbook, never by a path from the request, and only inside the data
directory (``ServerContext.data_file``).
"""

from __future__ import annotations

import logging
from typing import Annotated, Any, Literal

from fastapi import APIRouter, Query, Request
from fastapi.responses import FileResponse, Response

from logbook import api_queries as q
from server.auth import CanRead
from server.context import Ctx, Reader
from server.errors import ERROR_RESPONSES, ApiError, ErrorResponse
from server.files import DataFileResponse, ThumbnailError, parse_range, thumbnail
from server.models import Image, ImagePage
from server.routers.common import MAX_ID, AcquisitionFilterId, Limit, Offset, id_path, not_found

logger = logging.getLogger(__name__)
router = APIRouter(prefix="/images", tags=["images"], responses=ERROR_RESPONSES)

Band = Literal["RGB", "GRE", "RED", "REG", "NIR"]
MEDIA_TYPES = {".jpg": "image/jpeg", ".jpeg": "image/jpeg", ".tif": "image/tiff", ".tiff": "image/tiff"}
_BINARY = {"schema": {"type": "string", "format": "binary"}}
_FILE_TYPES = {t: _BINARY for t in ("image/jpeg", "image/tiff", "application/octet-stream")}
_FILE_RESPONSES: dict[int | str, dict[str, Any]] = {
    200: {"description": "The whole file.", "content": _FILE_TYPES},
    206: {"description": "The ranges asked.", "content": {**_FILE_TYPES, "multipart/byteranges": _BINARY}},
    409: {"model": ErrorResponse, "description": "Not downloaded from the camera yet."},
    416: {"model": ErrorResponse, "description": "No requested range lies within the file."},
}
_THUMB_RESPONSES: dict[int | str, dict[str, Any]] = {
    200: {"description": "JPEG thumbnail.", "content": {"image/jpeg": _BINARY}},
    409: {"model": ErrorResponse, "description": "Not downloaded yet, or not a decodable image."},
}


@router.get("", response_model=ImagePage, summary="List image files")
def list_images(
    _: CanRead,
    conn: Reader,
    acquisition_id: AcquisitionFilterId = None,
    capture_id: Annotated[int | None, Query(ge=1, le=MAX_ID, description="Only this capture's.")] = None,
    band: Annotated[Band | None, Query(description="Only this band.")] = None,
    limit: Limit = 100,
    offset: Offset = 0,
) -> ImagePage:
    items, total = q.list_images(
        conn, acquisition_id=acquisition_id, capture_id=capture_id, band=band, limit=limit, offset=offset
    )
    return ImagePage(items=[Image.from_record(r) for r in items], total=total, limit=limit, offset=offset)


@router.get("/{image_id}", response_model=Image, summary="One image's metadata")
def get_image(_: CanRead, conn: Reader, image_id: Annotated[int, id_path("Image")]) -> Image:
    return Image.from_record(_image(conn, image_id))


@router.get(
    "/{image_id}/file",
    response_class=Response,
    response_model=None,
    responses=_FILE_RESPONSES,
    summary="Download the file (Range requests supported)",
)
def get_image_file(
    _: CanRead, ctx: Ctx, conn: Reader, request: Request, image_id: Annotated[int, id_path("Image")]
) -> Response:
    rec = _downloaded(conn, image_id)
    path = ctx.data_file(rec["path"])
    ranges = parse_range(request.headers.get("range"), path.stat().st_size)
    media_type = MEDIA_TYPES.get(path.suffix.lower(), "application/octet-stream")
    return DataFileResponse(path, ranges=ranges, media_type=media_type, filename=rec["name"])


@router.head(
    "/{image_id}/file",
    response_class=Response,
    response_model=None,
    responses=_FILE_RESPONSES,
    summary="The file's size and validators, no body (for resuming downloaders)",
)
def head_image_file(
    who: CanRead, ctx: Ctx, conn: Reader, request: Request, image_id: Annotated[int, id_path("Image")]
) -> Response:
    return get_image_file(who, ctx, conn, request, image_id)


@router.get(
    "/{image_id}/thumbnail",
    response_class=Response,
    response_model=None,
    responses=_THUMB_RESPONSES,
    summary="A JPEG thumbnail (made once, cached under the data directory)",
)
def get_thumbnail(
    _: CanRead,
    ctx: Ctx,
    conn: Reader,
    image_id: Annotated[int, id_path("Image")],
    size: Annotated[int, Query(ge=16, le=1024, description="Longest side in pixels.")] = 256,
) -> Response:
    rec = _downloaded(conn, image_id)
    path = ctx.data_file(rec["path"])
    st = path.stat()
    key = (
        f"{image_id}-{rec['sha256'][:16]}"
        if rec.get("sha256")
        else f"{image_id}-m{st.st_mtime_ns}-{st.st_size}"
    )
    try:
        thumb = thumbnail(path, ctx.thumbnail_dir, key=key, size=size)
    except ThumbnailError as err:
        raise ApiError(409, f"image {image_id}: {err}", code="not_an_image") from err
    return FileResponse(thumb, media_type="image/jpeg", headers={"Cache-Control": "private, max-age=3600"})


def _image(conn: Any, image_id: int) -> dict[str, Any]:
    rec = q.get_image(conn, image_id)
    if rec is None:
        raise not_found("image", image_id)
    return rec


def _downloaded(conn: Any, image_id: int) -> dict[str, Any]:
    rec = _image(conn, image_id)
    if not rec.get("downloaded"):
        raise ApiError(409, f"image {image_id} is not downloaded yet", code="not_downloaded")
    return rec
