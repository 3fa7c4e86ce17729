"""Pulling the images off the camera beside capturing (or after Stop), never in a trigger's way.

Work comes from the logbook: every ``images`` row with ``downloaded = 0`` is a file still on the camera,
oldest first, whatever acquisition it belongs to (so a restart after a power cut picks up where the last
run stopped). A file lands at ``data_dir/<images.path>`` (``<acquisition uuid>/<camera file name>``)
through ``.part`` (the driver resumes a ``.part`` after checking its tail against the camera, fsyncs and
renames only once size and sha256 of the bytes on disk are right); only then is the row marked downloaded
with its sha256, so a row that says downloaded always names a complete file.

The downloader holds the camera one chunk at a time (:class:`~capture.camera.CameraGate`) and steps aside
for every capture. It never raises into the daemon: a lost camera waits for the link, a full disk calls
``on_disk_full`` and pauses, a file that keeps failing (or that the camera no longer has) is given up for
this run and reported.
"""

from __future__ import annotations

import errno
import hashlib
import logging
import os
import sqlite3
import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from capture.camera import BackgroundHold, CameraLink
from device.errors import DeviceDisconnected, DeviceError, OperationFailed
from device.sequoia import Sequoia
from logbook.db import Logbook, LogbookError
from logbook.times import utc_iso

logger = logging.getLogger(__name__)

DISK_FULL_ERRNOS = {errno.ENOSPC, errno.EDQUOT}
PROGRESS_EVERY_BYTES = 1 << 20  # bytes_done written to the logbook about every MiB


@dataclass(frozen=True)
class PendingImage:
    id: int
    capture_id: int
    acquisition_id: int
    band: str
    name: str
    path: str
    object_handle: int | None
    size: int | None


@dataclass
class DownloadStats:
    files: int = 0
    bytes: int = 0
    resumed: int = 0  # files continued from a .part
    adopted: int = 0  # complete files found on disk (renamed before a crash, row not yet marked)
    relocated: int = 0  # files found again by name (handles changed)
    retries: int = 0
    given_up: int = 0
    yields: int = 0  # times a download stepped aside for a capture
    errors: list[str] = field(default_factory=list)


def free_bytes(path: Path) -> int:
    """Free bytes for an unprivileged writer on the filesystem holding ``path`` (or its nearest parent)."""
    p = path
    while not p.exists() and p != p.parent:
        p = p.parent
    st = os.statvfs(p)
    return st.f_bavail * st.f_frsize


def low_disk(path: Path, min_free_mb: float) -> str | None:
    """Why ``path`` is too full to record into (under ``min_free_mb`` MB free), or ``None``."""
    free = free_bytes(path)
    if free < min_free_mb * 1e6:
        return f"disk full: {free / 1e6:.1f} MB free in {path} (min_free_mb {min_free_mb:g})"
    return None


def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def is_disk_full(err: BaseException) -> bool:
    while err is not None:
        if isinstance(err, OSError) and err.errno in DISK_FULL_ERRNOS:
            return True
        if "disk" in str(err).lower() and "full" in str(err).lower():
            return True
        err = err.__cause__ or err.__context__  # type: ignore[assignment]
    return False


NOT_STARTED: dict[str, Any] = {"paused": None, "files": 0, "bytes": 0, "resumed": 0, "given_up": 0, "disk_full": None}

Event = Callable[[str, str, str, dict[str, Any], int | None], object]  # source, kind, message, data, acq


class Downloader:
    def __init__(
        self,
        logbook: Logbook,
        data_dir: Path,
        link: CameraLink,
        *,
        retries: int = 3,
        min_free_bytes: int = 0,
        on_disk_full: Callable[[str], object] | None = None,
        on_event: Event | None = None,
        on_alive: Callable[[], object] | None = None,
        on_done: Callable[[int], object] | None = None,
    ) -> None:
        self.logbook = logbook
        self.data_dir = Path(data_dir)
        self.link = link
        self.retries = retries
        self.min_free_bytes = min_free_bytes
        self.on_disk_full = on_disk_full
        self.on_event = on_event
        self.on_alive = on_alive
        self.on_done = on_done  # acquisition id of a file just finished
        self.stats = DownloadStats()
        self.given_up: dict[int, str] = {}  # image id -> why (for this run)
        self.current: PendingImage | None = None
        self._attempts: dict[int, int] = {}
        self._paused = False
        self._disk_full: str | None = None
        self._full_free = 0
        self._cond = threading.Condition()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._db: sqlite3.Connection | None = None
        self._idle = threading.Event()

    # -- control --------------------------------------------------------------------------------------
    def start(self) -> Downloader:
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, name="downloader", daemon=True)
            self._thread.start()
        return self

    def close(self) -> None:
        self._stop.set()
        self.wake()
        if self._thread is not None:
            self._thread.join()
            self._thread = None

    def wake(self) -> None:
        with self._cond:
            self._idle.clear()
            self._cond.notify_all()

    def pause(self) -> None:
        with self._cond:
            self._paused = True

    def resume(self) -> None:
        with self._cond:
            self._paused = False
            self._cond.notify_all()

    def report(self) -> dict[str, Any]:
        """The downloads part of the daemon's status."""
        s = self.stats
        return {"paused": self.paused, "files": s.files, "bytes": s.bytes, "resumed": s.resumed,
                "given_up": s.given_up, "disk_full": self.disk_full}  # fmt: skip

    @property
    def paused(self) -> bool:
        return self._paused

    @property
    def disk_full(self) -> str | None:
        return self._disk_full

    def clear_disk_full(self, min_gain_bytes: int = 1 << 20) -> bool:
        """Try again if at least ``min_gain_bytes`` were freed since the disk filled; True if cleared."""
        if self._disk_full is None:
            return True
        if free_bytes(self.data_dir) < self._full_free + min_gain_bytes:
            return False
        self._disk_full = None
        self.wake()
        return True

    def wait_idle(self, timeout: float | None = None) -> bool:
        """Until nothing downloadable is pending (given-up files excepted)."""
        return self._idle.wait(timeout)

    def pending(self, conn: sqlite3.Connection, acquisition_id: int | None = None) -> int:
        """Files not yet downloaded and not given up (of one acquisition when given)."""
        where, params = ("AND acquisition_id=?", (acquisition_id,)) if acquisition_id is not None else ("", ())
        ids = [r[0] for r in conn.execute(f"SELECT id FROM images WHERE downloaded=0 {where}", params)]
        return sum(1 for i in ids if i not in self.given_up)

    # -- the loop -------------------------------------------------------------------------------------
    def _run(self) -> None:
        self._db = self.logbook.reader().conn
        try:
            while not self._stop.is_set():
                if self.on_alive is not None:
                    self.on_alive()
                img = None
                if not self._paused and self._disk_full is None and self.link.connected:
                    img = self._next()
                    if img is None:
                        self._idle.set()
                if img is None:
                    with self._cond:
                        if not self._stop.is_set():
                            self._cond.wait(0.25)
                    continue
                self._idle.clear()
                self.current = img
                try:
                    self._one(img)
                finally:
                    self.current = None
        finally:
            self._db.close()

    def _next(self) -> PendingImage | None:
        assert self._db is not None
        rows = self._db.execute(
            "SELECT id, capture_id, acquisition_id, band, name, path, object_handle, size FROM images "
            "WHERE downloaded=0 ORDER BY id LIMIT ?",
            (len(self.given_up) + 1,),
        ).fetchall()
        for row in rows:
            if row[0] not in self.given_up:
                return PendingImage(*row)
        return None

    def _one(self, img: PendingImage) -> None:
        dest = self.data_dir / img.path
        part = dest.with_name(dest.name + ".part")
        try:
            if dest.exists() and not part.exists() and img.size is not None and dest.stat().st_size == img.size:
                # renamed into place before a crash, the row not yet marked: the driver only renames a
                # verified file, so hash it and record it
                self._commit(img, dest, img.size, sha256_file(dest), adopted=True)
                return
            need = (img.size or 0) - (part.stat().st_size if part.exists() else 0)
            free = free_bytes(self.data_dir)
            if free - need < self.min_free_bytes:
                self._full(
                    f"disk full: {free / 1e6:.2f} MB free in {self.data_dir}, {img.name} needs "
                    f"{need / 1e6:.2f} MB and {self.min_free_bytes / 1e6:.2f} MB must stay free"
                )
                return
            result = self._fetch(img, dest, part)
            if result is None:
                return
            size, sha, resumed = result
            self._commit(img, dest, size, sha, resumed=resumed)
        except DeviceDisconnected as err:
            self.link.lost(err)  # the .part stays; the file resumes once the camera is back
        except OSError as err:
            if is_disk_full(err):
                self._full(f"disk full writing {dest}: {err}")
            else:
                self._failed(img, f"{type(err).__name__}: {err}")
        except LogbookError as err:
            if is_disk_full(err):
                self._full(f"logbook disk full: {err}")
            else:
                self._failed(img, f"logbook: {err}")
        except (DeviceError, ValueError) as err:
            if is_disk_full(err):
                self._full(f"disk full writing {dest}: {err}")
            else:
                self._failed(img, f"{type(err).__name__}: {err}")

    def _fetch(self, img: PendingImage, dest: Path, part: Path) -> tuple[int, str, bool] | None:
        written = [0]

        with self.link.gate.background() as hold:
            cam = self.link.camera
            if cam is None or not self.link.connected:
                return None
            handle = self._resolve(cam, img)
            if handle is None:
                self._give_up(img, f"{img.name} is no longer on the camera")
                return None
            had = part.stat().st_size if part.exists() else 0

            def progress(done: int, total: int) -> None:
                if done - written[0] >= PROGRESS_EVERY_BYTES and done < total:
                    written[0] = done
                    self.logbook.update("images", img.id, {"bytes_done": done})
                if done >= total:
                    hold.release()  # the USB part is over: fsync, verify and rename run without it
                else:
                    before = hold.yields
                    hold.step_aside()
                    self.stats.yields += hold.yields - before
                if self.on_alive is not None:
                    self.on_alive()

            result = self._download(cam, handle, dest, progress, hold)
        if result.resumed_from:
            self.stats.resumed += 1
            logger.info("%s resumed at byte %d of %d", img.name, result.resumed_from, result.size)
        elif had:
            logger.info("%s: the .part (%d bytes) did not match the camera; downloaded again", img.name, had)
        return result.size, result.sha256, bool(result.resumed_from)

    @staticmethod
    def _download(cam: Sequoia, handle: int, dest: Path, progress: Callable[[int, int], None], hold: BackgroundHold) -> Any:
        return cam.download(handle, dest, offset=None, progress=progress)

    def _resolve(self, cam: Sequoia, img: PendingImage) -> int | None:
        """The camera's handle of the file now: handles are only valid within a session (PTP)."""
        if img.object_handle is not None:
            try:
                if cam.object_info(img.object_handle).filename == img.name:
                    return img.object_handle
            except OperationFailed as err:  # InvalidObjectHandle: renumbered or gone
                logger.info("handle %d of %s: %s", img.object_handle, img.name, err)
        info = cam.find_object(img.name)
        if info is None:
            return None
        self.stats.relocated += 1
        self.logbook.update("images", img.id, {"object_handle": info.handle})
        return info.handle

    def _commit(self, img: PendingImage, dest: Path, size: int, sha: str, *, resumed: bool = False,
                adopted: bool = False) -> None:
        now = utc_iso()

        def op(conn: sqlite3.Connection) -> int:
            conn.execute(
                "UPDATE images SET size=?, bytes_done=?, sha256=?, downloaded=1, downloaded_at=? WHERE id=?",
                (size, size, sha, now, img.id),
            )
            left = conn.execute(
                "SELECT count(*) FROM images WHERE capture_id=? AND downloaded=0", (img.capture_id,)
            ).fetchone()[0]
            if left == 0:
                conn.execute("UPDATE captures SET state='downloaded' WHERE id=?", (img.capture_id,))
            return int(left)

        self.logbook.submit(op).result(30)
        self.stats.files += 1
        self.stats.bytes += size
        if adopted:
            self.stats.adopted += 1
        self._attempts.pop(img.id, None)
        logger.debug("%s downloaded (%d bytes, sha256 %s%s)", img.name, size, sha[:12], ", resumed" if resumed else "")
        if self.on_done is not None:
            self.on_done(img.acquisition_id)

    def _failed(self, img: PendingImage, why: str) -> None:
        n = self._attempts.get(img.id, 0) + 1
        self._attempts[img.id] = n
        self.stats.retries += 1
        logger.warning("download of %s failed (%d/%d): %s", img.name, n, self.retries + 1, why)
        if n > self.retries:
            self._give_up(img, f"{img.name}: {why} ({n} attempts)")

    def _give_up(self, img: PendingImage, why: str) -> None:
        self.given_up[img.id] = why
        self.stats.given_up += 1
        self.stats.errors.append(why)
        logger.error("download given up: %s", why)
        self._event("error", f"download given up: {why}", {"image_id": img.id, "name": img.name}, img.acquisition_id)
        if self.on_done is not None:
            self.on_done(img.acquisition_id)

    def _full(self, message: str) -> None:
        if self._disk_full is None:
            self._disk_full = message
            self._full_free = free_bytes(self.data_dir)
            logger.error("%s", message)
            if self.on_disk_full is not None:
                self.on_disk_full(message)

    def _event(self, kind: str, message: str, data: dict[str, Any], acq: int | None) -> None:
        if self.on_event is not None:
            try:
                self.on_event("download", kind, message, data, acq)
            except Exception:
                logger.exception("download event not recorded")
