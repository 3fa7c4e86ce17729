"""Serving the data directory's files: byte ranges (RFC 9110) and cached JPEG thumbnails."""

from __future__ import annotations

import base64
import logging
import os
import re
import tempfile
from pathlib import Path

from starlette.responses import FileResponse
from starlette.types import Receive, Scope, Send

from server.errors import ApiError

logger = logging.getLogger(__name__)

MAX_RANGES = 100
_DIGITS = re.compile(r"[0-9]{1,19}")
_IMG_SRC = re.compile(r'src="([A-Za-z0-9_-]{1,64}\.png)"')
ByteRange = tuple[int, int]  # [start, end)


def parse_range(header: str | None, size: int) -> list[ByteRange] | None:
    """The byte ranges a ``Range`` header asks of a ``size``-byte file, ``[start, end)`` each.

    ``None`` means send the whole file: no header, or one we must ignore (not ``bytes=``, malformed, too
    many parts), as RFC 9110 section 14.2 lets a server do. Raises ``ApiError(416)`` when it is well formed
    but no range overlaps the file.
    """
    if not header:
        return None
    unit, eq, spec = header.partition("=")
    if not eq or unit.strip().lower() != "bytes":
        return None
    parts = [p.strip() for p in spec.split(",")]
    if len(parts) > MAX_RANGES:
        return None
    ranges: list[ByteRange] = []
    for part in parts:
        if not part:
            continue
        first, dash, last = (s.strip() for s in part.partition("-"))
        if not dash:
            return None
        if not first:  # suffix: the last N bytes
            if not _DIGITS.fullmatch(last):
                return None
            n = int(last)
            if n > 0 and size > 0:
                ranges.append((max(0, size - n), size))
            continue
        if not _DIGITS.fullmatch(first) or (last and not _DIGITS.fullmatch(last)):
            return None
        start = int(first)
        if last and int(last) < start:
            return None
        if start < size:
            ranges.append((start, min(int(last) + 1, size) if last else size))
    if not ranges:
        raise ApiError(
            416,
            f"no requested range within the file's {size} bytes",
            headers={"Content-Range": f"bytes */{size}"},
        )
    return ranges


class DataFileResponse(FileResponse):
    """A file response whose Range handling follows :func:`parse_range`.

    The request's ``Range`` is replaced by its normalised form (or dropped when ignored) before Starlette's
    own range support streams the parts, so a header we accept can never turn into a plain-text error.
    """

    def __init__(self, path: Path, *, ranges: list[ByteRange] | None, **kwargs: object) -> None:
        super().__init__(path, **kwargs)  # type: ignore[arg-type]
        self.ranges = ranges

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        drop = {b"range"} if self.ranges is not None else {b"range", b"if-range"}
        headers = [(k, v) for k, v in scope["headers"] if k.lower() not in drop]
        if self.ranges is not None:
            spec = ",".join(f"{start}-{end - 1}" for start, end in self.ranges)
            headers.append((b"range", f"bytes={spec}".encode()))
        await super().__call__({**scope, "headers": headers}, receive, send)


class ThumbnailError(Exception):
    """The file is not an image we can decode."""


def thumbnail(source: Path, cache_dir: Path, *, key: str, size: int) -> Path:
    """A JPEG of ``source`` at most ``size`` pixels on its long side, made once and kept in ``cache_dir``.

    ``key`` names the file's content (its sha256, else mtime and size), so a changed file gets a new
    thumbnail. 16-bit band TIFFs are stretched between their 1st and 99th percentiles.
    """
    dest = cache_dir / f"{key}-{size}.jpg"
    if dest.is_file():
        return dest
    data = render_thumbnail(source.read_bytes(), size)
    cache_dir.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=cache_dir, prefix=".tmp-", suffix=".jpg")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.replace(tmp, dest)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return dest


def render_thumbnail(data: bytes, size: int) -> bytes:
    import cv2  # heavy: only when a thumbnail is made
    import numpy as np

    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if img is None or img.size == 0:
        raise ThumbnailError("not a decodable image")
    if img.ndim == 3 and img.shape[2] == 4:
        img = img[:, :, :3]
    if img.dtype != np.uint8:
        lo, hi = (float(v) for v in np.percentile(img, (1, 99)))
        scale = 255.0 / (hi - lo) if hi > lo else 0.0
        img = np.clip((img.astype(np.float32) - lo) * scale, 0, 255).astype(np.uint8)
    h, w = img.shape[:2]
    factor = size / max(h, w)
    if factor < 1:
        img = cv2.resize(
            img, (max(1, round(w * factor)), max(1, round(h * factor))), interpolation=cv2.INTER_AREA
        )
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 80])
    if not ok:
        raise ThumbnailError("JPEG encoding failed")
    return bytes(buf.tobytes())


def inline_images(page: str, folder: Path) -> str:
    """An HTML page whose ``src="name.png"`` plots beside it in ``folder`` become data URIs, so the page
    stands alone in a browser that fetched it with a token (its relative links would fetch without one).
    Only plain names are looked up, never a path."""

    def data_uri(match: re.Match[str]) -> str:
        path = folder / match.group(1)
        if not path.is_file():
            return match.group(0)
        return f'src="data:image/png;base64,{base64.b64encode(path.read_bytes()).decode()}"'

    return _IMG_SRC.sub(data_uri, page)
