"""Connections to the logbook file and the single writer thread of a process.

Every write of a process goes through one ``Logbook`` (one thread owns the writing connection and commits
queued operations in batches); readers open their own connections (WAL lets them read while it writes).
``synchronous=FULL`` makes a committed transaction survive a power cut, not only a crash: nothing recorded
in the field may be lost.
"""

from __future__ import annotations

import contextlib
import logging
import queue
import sqlite3
import threading
from collections.abc import Callable, Iterable, Mapping, Sequence
from concurrent.futures import Future
from pathlib import Path
from typing import Any, TypeVar

import sqlite_utils

from logbook.schema import migrate

logger = logging.getLogger(__name__)
T = TypeVar("T")


class LogbookError(Exception):
    """A write that the logbook could not commit (disk full, closed logbook, constraint)."""


def connect(path: str | Path, *, readonly: bool = False, timeout: float = 30.0) -> sqlite3.Connection:
    """A connection with the logbook's pragmas; ``readonly`` opens the file without write access."""
    path = Path(path)
    if readonly:
        conn = sqlite3.connect(f"file:{path}?mode=ro", uri=True, timeout=timeout, check_same_thread=False)
    else:
        path.parent.mkdir(parents=True, exist_ok=True)
        conn = sqlite3.connect(path, timeout=timeout, check_same_thread=False, isolation_level=None)
        conn.execute("PRAGMA journal_mode=WAL")
        conn.execute("PRAGMA synchronous=FULL")
    conn.execute("PRAGMA foreign_keys=ON")
    conn.execute(f"PRAGMA busy_timeout={int(timeout * 1000)}")
    conn.row_factory = sqlite3.Row
    return conn


def open_database(path: str | Path, *, readonly: bool = False) -> sqlite_utils.Database:
    """A ``sqlite_utils.Database`` over :func:`connect`; migrated unless read-only."""
    db = sqlite_utils.Database(connect(path, readonly=readonly))
    if not readonly:
        migrate(db)
    return db


_Op = Callable[[sqlite3.Connection], Any]


class Logbook:
    """The one writer of a process: queue operations, get a ``Future`` that resolves once committed.

    Operations queued close together are committed in one transaction (``max_batch`` at most), so a 10 Hz
    GNSS stream costs a commit per batch, not per sentence. ``commit_wait`` lets callers that must know
    their record is on disk (a capture, before the next trigger) block on the future.
    """

    def __init__(self, path: str | Path, *, max_batch: int = 2000) -> None:
        self.path = Path(path)
        self.max_batch = max_batch
        self._queue: queue.Queue[tuple[_Op, Future[Any]] | None] = queue.Queue()
        self._closed = False
        self._lock = threading.Lock()
        self._conn = connect(self.path)
        migrate(sqlite_utils.Database(self._conn))
        self._thread = threading.Thread(target=self._run, name=f"logbook-writer:{self.path.name}", daemon=True)
        self._thread.start()

    # -- queueing -------------------------------------------------------------------------------------
    def submit(self, op: Callable[[sqlite3.Connection], T]) -> Future[T]:
        """Queue ``op(conn)``; it runs inside a transaction on the writer thread."""
        fut: Future[T] = Future()
        with self._lock:
            if self._closed:
                raise LogbookError(f"logbook {self.path} is closed")
            self._queue.put((op, fut))
        return fut

    def insert(self, table: str, record: Mapping[str, Any]) -> Future[int]:
        """Insert one row; the future gives its rowid."""
        cols = list(record)
        sql = f"INSERT INTO [{table}] ({', '.join(f'[{c}]' for c in cols)}) VALUES ({', '.join('?' * len(cols))})"
        values = [record[c] for c in cols]
        return self.submit(lambda conn: int(conn.execute(sql, values).lastrowid or 0))

    def insert_many(self, table: str, records: Sequence[Mapping[str, Any]]) -> Future[int]:
        """Insert rows sharing the keys of the first; the future gives the count."""
        if not records:
            done: Future[int] = Future()
            done.set_result(0)
            return done
        cols = list(records[0])
        sql = f"INSERT INTO [{table}] ({', '.join(f'[{c}]' for c in cols)}) VALUES ({', '.join('?' * len(cols))})"
        rows = [[r.get(c) for c in cols] for r in records]
        return self.submit(lambda conn: conn.executemany(sql, rows).rowcount)

    def upsert(self, table: str, record: Mapping[str, Any], pk: str | Iterable[str]) -> Future[int]:
        keys = [pk] if isinstance(pk, str) else list(pk)
        cols = list(record)
        updates = ", ".join(f"[{c}]=excluded.[{c}]" for c in cols if c not in keys) or f"[{keys[0]}]=[{keys[0]}]"
        sql = (
            f"INSERT INTO [{table}] ({', '.join(f'[{c}]' for c in cols)}) VALUES ({', '.join('?' * len(cols))}) "
            f"ON CONFLICT ({', '.join(f'[{k}]' for k in keys)}) DO UPDATE SET {updates}"
        )
        values = [record[c] for c in cols]
        return self.submit(lambda conn: int(conn.execute(sql, values).lastrowid or 0))

    def update(self, table: str, pk_value: Any, values: Mapping[str, Any], pk: str = "id") -> Future[int]:
        sets = ", ".join(f"[{c}]=?" for c in values)
        sql = f"UPDATE [{table}] SET {sets} WHERE [{pk}]=?"
        params = [*values.values(), pk_value]
        return self.submit(lambda conn: conn.execute(sql, params).rowcount)

    def execute(self, sql: str, params: Sequence[Any] | Mapping[str, Any] = ()) -> Future[int]:
        return self.submit(lambda conn: conn.execute(sql, params).rowcount)

    def flush(self, timeout: float | None = None) -> None:
        """Block until everything queued before this call is committed."""
        self.submit(lambda conn: None).result(timeout)

    def reader(self) -> sqlite_utils.Database:
        """A new read connection of the caller's own (never share it across threads)."""
        return sqlite_utils.Database(connect(self.path))

    def close(self) -> None:
        """Drain the queue, commit, stop the thread. Safe to call twice."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            self._queue.put(None)
        self._thread.join()
        self._conn.close()

    def __enter__(self) -> Logbook:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- the writer thread ----------------------------------------------------------------------------
    def _run(self) -> None:
        stop = False
        while not stop:
            item = self._queue.get()
            batch: list[tuple[_Op, Future[Any]]] = []
            if item is None:
                stop = True
            else:
                batch.append(item)
            while len(batch) < self.max_batch:
                try:
                    item = self._queue.get_nowait()
                except queue.Empty:
                    break
                if item is None:
                    stop = True
                    break
                batch.append(item)
            if batch:
                self._commit(batch)

    def _commit(self, batch: list[tuple[_Op, Future[Any]]]) -> None:
        live = [(op, fut) for op, fut in batch if fut.set_running_or_notify_cancel()]
        try:
            self._conn.execute("BEGIN IMMEDIATE")
            results = [op(self._conn) for op, _ in live]
            self._conn.execute("COMMIT")
        except sqlite3.Error as err:
            self._rollback()
            if len(live) > 1 and not _is_io_error(err):
                # one bad operation must not sink its neighbours: replay them one transaction each
                for op, fut in live:
                    self._commit_one(op, fut)
                return
            for _, fut in live:
                fut.set_exception(LogbookError(f"logbook write failed: {err}"))
            logger.error("logbook write of %d operations failed: %s", len(live), err)
            return
        except Exception as err:  # an operation raised a non-SQL error: isolate it the same way
            self._rollback()
            if len(live) > 1:
                for op, fut in live:
                    self._commit_one(op, fut)
            else:
                live[0][1].set_exception(err)
            return
        for (_, fut), result in zip(live, results, strict=True):
            fut.set_result(result)

    def _commit_one(self, op: _Op, fut: Future[Any]) -> None:
        try:
            self._conn.execute("BEGIN IMMEDIATE")
            result = op(self._conn)
            self._conn.execute("COMMIT")
        except sqlite3.Error as err:
            self._rollback()
            fut.set_exception(LogbookError(f"logbook write failed: {err}"))
        except Exception as err:
            self._rollback()
            fut.set_exception(err)
        else:
            fut.set_result(result)

    def _rollback(self) -> None:
        with contextlib.suppress(sqlite3.Error):  # nothing to roll back after a failed BEGIN
            self._conn.execute("ROLLBACK")


def _is_io_error(err: sqlite3.Error) -> bool:
    code = getattr(err, "sqlite_errorcode", None)
    return code in (sqlite3.SQLITE_FULL, sqlite3.SQLITE_IOERR, sqlite3.SQLITE_READONLY) or "disk" in str(err)
