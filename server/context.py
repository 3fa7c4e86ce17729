"""What every request handler shares: settings, the logbook (readers and one writer), the daemon, files.

``create_app`` builds one :class:`ServerContext`; its lifespan opens and closes it. Handlers get it through
the ``Ctx`` dependency alias and a read connection through ``Reader``.
"""

from __future__ import annotations

import logging
import sqlite3
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated

from fastapi import Depends, Request

from capture.control import ControlClient, ControlError
from logbook import Logbook, connect
from server.errors import ApiError
from server.settings import ServerSettings

logger = logging.getLogger(__name__)

THUMBNAIL_DIR = ".thumbnails"  # below the data directory


class ReaderPool:
    """Read-only connections lent to one request at a time and kept for the next.

    FastAPI may run a request's dependencies and its handler on different pool threads, so a connection is
    leased for the whole request rather than tied to a thread. WAL lets the readers read while the capture
    daemon and the worker write.
    """

    def __init__(self, path: Path) -> None:
        self.path = path
        self._idle: list[sqlite3.Connection] = []
        self._lock = threading.Lock()
        self._closed = False

    @contextmanager
    def lease(self) -> Iterator[sqlite3.Connection]:
        with self._lock:
            if self._closed:
                raise RuntimeError("reader pool closed")
            conn = self._idle.pop() if self._idle else None
        if conn is None:
            conn = connect(self.path, readonly=True)
        try:
            yield conn
        finally:
            if conn.in_transaction:
                conn.rollback()
            with self._lock:
                keep = not self._closed
                if keep:
                    self._idle.append(conn)
            if not keep:
                conn.close()

    def close(self) -> None:
        with self._lock:
            self._closed = True
            conns, self._idle = self._idle, []
        for conn in conns:
            conn.close()


@dataclass
class ServerContext:
    """The server's state; ``open()`` in the lifespan, ``close()`` after it."""

    settings: ServerSettings
    logbook_path: Path
    data_dir: Path
    control_socket: Path
    work_dir: Path | None = None  # the worker's stage outputs (reports, stock crops); None: not served
    writer: Logbook | None = field(default=None, init=False)
    readers: ReaderPool | None = field(default=None, init=False)
    _opened: int = field(default=0, init=False, repr=False)

    def __post_init__(self) -> None:
        self.logbook_path = Path(self.logbook_path)
        self.data_dir = Path(self.data_dir)
        self.control_socket = Path(self.control_socket)
        self.work_dir = Path(self.work_dir) if self.work_dir is not None else None

    def open(self) -> None:
        """Open the logbook; nested opens (several lifespans of one app, as test clients do) share it."""
        self._opened += 1
        if self._opened > 1:
            return
        # The writer migrates the schema, so the server may start before the capture daemon ever ran.
        self.writer = Logbook(self.logbook_path)
        self.readers = ReaderPool(self.logbook_path)
        self.data_dir.mkdir(parents=True, exist_ok=True)
        logger.info(
            "serving logbook %s, data %s, daemon socket %s, %d token(s)",
            self.logbook_path,
            self.data_dir,
            self.control_socket,
            len(self.settings.tokens),
        )

    def close(self) -> None:
        self._opened = max(0, self._opened - 1)
        if self._opened:
            return
        if self.readers is not None:
            self.readers.close()
            self.readers = None
        if self.writer is not None:
            self.writer.close()
            self.writer = None

    @contextmanager
    def reader(self) -> Iterator[sqlite3.Connection]:
        """A read connection for the caller alone until the block ends."""
        if self.readers is None:
            raise RuntimeError("server context not open (use the app's lifespan)")
        with self.readers.lease() as conn:
            yield conn

    def write(self) -> Logbook:
        if self.writer is None:
            raise RuntimeError("server context not open (use the app's lifespan)")
        return self.writer

    def control(self, timeout: float) -> ControlClient:
        return ControlClient(self.control_socket, timeout=timeout)

    @property
    def thumbnail_dir(self) -> Path:
        return self.data_dir / THUMBNAIL_DIR

    def data_file(self, relative: str | None) -> Path:
        """The file a logbook path names, only if it lies inside the data directory and exists.

        Paths come from the logbook, never from a request; even so an absolute path, ``..`` or a symlink
        leading out of the data directory is refused (404) before anything is opened.
        """
        return _file_under(self.data_dir, relative)

    def work_file(self, relative: str | None) -> Path:
        """The same for a path relative to the worker's directory (reports, stock crops)."""
        if self.work_dir is None:
            raise ApiError(404, "the worker's files are not served here (no work directory configured)")
        return _file_under(self.work_dir, relative)


def _file_under(root_dir: Path, relative: str | None) -> Path:
    if not relative:
        raise ApiError(404, "no file recorded")
    root = root_dir.resolve()
    try:
        candidate = (root / relative).resolve(strict=True)
    except (OSError, RuntimeError, ValueError) as err:
        raise ApiError(404, "file not found") from err
    if not candidate.is_relative_to(root) or not candidate.is_file():
        logger.warning("refused file outside %s or not a file: %r", root, relative)
        raise ApiError(404, "file not found")
    return candidate


def control_error(err: ControlError) -> ApiError:
    """503 when the daemon cannot be reached, 409 when it refused the command."""
    if isinstance(err.__cause__, OSError):
        return ApiError(503, str(err), code="daemon_unreachable")
    return ApiError(409, f"capture daemon refused: {err}", code="daemon_refused")


def _context(request: Request) -> ServerContext:
    ctx: ServerContext = request.app.state.ctx
    return ctx


def _reader(request: Request) -> Iterator[sqlite3.Connection]:
    with _context(request).reader() as conn:
        yield conn


Ctx = Annotated[ServerContext, Depends(_context)]
Reader = Annotated[sqlite3.Connection, Depends(_reader)]
