"""The driver's and the office's pages and their assets, all shipped in ``server/static/``.

Pages carry no data, only code; they load without a token (a browser cannot send one when it opens a page)
and ask for one, kept in localStorage, for every API call. Assets are served from a fixed list made at
import, so no part of a request path ever becomes a file path.
"""

from __future__ import annotations

from pathlib import Path

from fastapi import APIRouter
from fastapi.responses import FileResponse, RedirectResponse

from server.errors import ApiError

STATIC = Path(__file__).resolve().parents[1] / "static"
MEDIA_TYPES = {
    ".html": "text/html; charset=utf-8",
    ".js": "text/javascript; charset=utf-8",
    ".css": "text/css; charset=utf-8",
    ".svg": "image/svg+xml",
    ".png": "image/png",
}
ASSETS: dict[str, Path] = (
    {p.name: p for p in sorted(STATIC.iterdir()) if p.is_file() and p.suffix in MEDIA_TYPES}
    if STATIC.is_dir()
    else {}
)

router = APIRouter(include_in_schema=False)


def _asset(name: str) -> FileResponse:
    path = ASSETS.get(name)
    if path is None:
        raise ApiError(404, "no such page")
    return FileResponse(path, media_type=MEDIA_TYPES[path.suffix], headers={"Cache-Control": "no-cache"})


@router.get("/")
def index() -> RedirectResponse:
    return RedirectResponse("/driver")


@router.get("/driver")
def driver_page() -> FileResponse:
    return _asset("driver.html")


@router.get("/office")
def office_page() -> FileResponse:
    return _asset("office.html")


@router.get("/static/{name}")
def static_asset(name: str) -> FileResponse:
    return _asset(name)
