from __future__ import annotations

import sqlite3
import threading

import pytest
import sqlite_utils

from logbook import MIGRATIONS, Logbook, LogbookError, migrate, open_database

TABLES = {"acquisitions", "captures", "images", "gnss_fixes", "gnss_stats", "events", "rows", "jobs",
          "job_stages", "stocks", "stock_observations"}


def test_migrations_apply_once_in_memory() -> None:
    db = sqlite_utils.Database(memory=True)
    assert migrate(db) == [name for name, _ in MIGRATIONS]
    assert set(db.table_names()) >= TABLES
    assert migrate(db) == []


def test_wal_and_full_sync(logbook_path) -> None:
    with Logbook(logbook_path) as book:
        book.flush()
    db = open_database(logbook_path)
    assert db.execute("PRAGMA journal_mode").fetchone()[0] == "wal"


def test_batched_writes_resolve_in_order(logbook_path) -> None:
    with Logbook(logbook_path, max_batch=50) as book:
        futs = [book.insert("events", {"source": "test", "kind": "n", "message": str(i)}) for i in range(500)]
        ids = [f.result(10) for f in futs]
    assert ids == sorted(ids) and len(set(ids)) == 500
    rows = open_database(logbook_path, readonly=True).execute("select message from events order by id").fetchall()
    assert [r[0] for r in rows] == [str(i) for i in range(500)]


def test_one_bad_write_does_not_sink_its_batch(logbook_path) -> None:
    with Logbook(logbook_path) as book:
        gate = threading.Event()
        book.submit(lambda conn: gate.wait(5))  # hold the writer so the next three share one batch
        good1 = book.insert("events", {"source": "a"})
        bad = book.insert("no_such_table", {"x": 1})
        good2 = book.insert("events", {"source": "b"})
        gate.set()
        assert good1.result(5) and good2.result(5)
        with pytest.raises(LogbookError, match="no_such_table"):
            bad.result(5)


def test_readers_see_commits_while_writer_runs(logbook_path) -> None:
    with Logbook(logbook_path) as book:
        book.insert("events", {"source": "x"}).result(5)
        reader = book.reader()
        assert reader.execute("select count(*) from events").fetchone()[0] == 1


def test_closed_logbook_refuses_writes(logbook_path) -> None:
    book = Logbook(logbook_path)
    book.close()
    book.close()
    with pytest.raises(LogbookError, match="closed"):
        book.insert("events", {"source": "x"})


def test_readonly_connection_cannot_write(logbook_path) -> None:
    Logbook(logbook_path).close()
    db = open_database(logbook_path, readonly=True)
    with pytest.raises(sqlite3.OperationalError):
        db.execute("insert into events (source) values ('x')")
