"""The job queue: one claim per job, retries with back-off, orphans of a killed worker resumed."""

from __future__ import annotations

import threading

from logbook import Logbook, jobs


def _acquisition(book: Logbook, uuid: str, state: str = "closed") -> int:
    return book.insert(
        "acquisitions", {"uuid": uuid, "role": "target", "state": state, "started_at": jobs.now_iso()}
    ).result()


def test_closed_acquisitions_are_queued_once(logbook_path) -> None:
    with Logbook(logbook_path) as book:
        a = _acquisition(book, "a")
        _acquisition(book, "b", state="recording")
        first = book.submit(jobs.queue_closed).result()
        assert len(first) == 1
        assert book.submit(jobs.queue_closed).result() == []
        assert book.submit(lambda c: jobs.queue(c, a)).result() == first[0]


def test_two_workers_never_take_the_same_job(logbook_path) -> None:
    with Logbook(logbook_path) as book:
        for i in range(20):
            book.submit(lambda c, i=i: jobs.queue(c, _acq(c, i))).result()
    taken: list[int] = []
    lock = threading.Lock()

    def take(name: str) -> None:
        with Logbook(logbook_path) as own:  # each worker process has its own writer
            while (job := own.submit(lambda c: jobs.claim(c, name)).result()) is not None:
                with lock:
                    taken.append(job.id)

    threads = [threading.Thread(target=take, args=(f"w{k}",)) for k in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert sorted(taken) == list(range(1, 21))


def _acq(conn, i: int) -> int:
    return conn.execute(
        "INSERT INTO acquisitions (uuid, role, state, started_at) VALUES (?, 'target', 'closed', ?)",
        (f"u{i}", jobs.now_iso()),
    ).lastrowid


def test_failures_back_off_then_fail_for_good(logbook_path) -> None:
    with Logbook(logbook_path) as book:
        a = _acquisition(book, "a")
        job_id = book.submit(lambda c: jobs.queue(c, a)).result()
        for attempt in (1, 2):
            job = book.submit(lambda c: jobs.claim(c, "w")).result()
            assert job is not None and job.attempts == attempt
            book.submit(lambda c: jobs.stage_started(c, job_id, "sfm")).result()
            state = book.submit(lambda c: jobs.fail(c, job_id, "sfm", "boom", 3, 0.0)).result()
            assert state == "queued"
        job = book.submit(lambda c: jobs.claim(c, "w")).result()
        assert book.submit(lambda c: jobs.fail(c, job_id, "sfm", "boom again", 3, 0.0)).result() == "failed"
        row = book.reader().execute("SELECT state, error, message FROM jobs WHERE id=?", [job_id]).fetchone()
        assert row[0] == "failed" and "boom again" in row[1] and "sfm" in row[2]


def test_back_off_delays_the_next_claim(logbook_path) -> None:
    with Logbook(logbook_path) as book:
        a = _acquisition(book, "a")
        job_id = book.submit(lambda c: jobs.queue(c, a)).result()
        book.submit(lambda c: jobs.claim(c, "w")).result()
        book.submit(lambda c: jobs.fail(c, job_id, None, "x", 3, 3600.0)).result()
        assert book.submit(lambda c: jobs.claim(c, "w")).result() is None


def test_orphans_resume_with_their_finished_stages(logbook_path) -> None:
    with Logbook(logbook_path) as book:
        a = _acquisition(book, "a")
        job_id = book.submit(lambda c: jobs.queue(c, a)).result()
        book.submit(lambda c: jobs.claim(c, "dead-worker")).result()
        book.submit(lambda c: jobs.stage_started(c, job_id, "detect")).result()
        book.submit(lambda c: jobs.stage_finished(c, job_id, "detect", 1.0, "/w/detect")).result()
        book.submit(lambda c: jobs.stage_started(c, job_id, "sfm")).result()
        assert book.submit(jobs.running).result()[0][:2] == (job_id, "dead-worker")
        assert book.submit(lambda c: jobs.requeue(c, [job_id])).result() == 1
        job = book.submit(lambda c: jobs.claim(c, "dead-worker")).result()
        assert job is not None and job.attempts == 1
        assert book.submit(lambda c: jobs.done_stages(c, job_id)).result() == {"detect": "/w/detect"}
