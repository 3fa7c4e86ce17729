"""The post-run worker: every closed acquisition is processed without anyone asking.

One loop per process, plus a thread following the row being recorded (``processing.live``): queue jobs
for closed acquisitions, claim one, prepare its folder from the logbook (``ingest``), run the stages
(``processing.pipeline``) with progress and timings in the logbook, then write the results back
(``processing.publish``). A killed worker's job is requeued on restart and resumes at the
first stage whose output is missing; a failing job is retried with back-off, then marked failed with its
error.
"""

from __future__ import annotations

import logging
import os
import socket
import threading
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path

from logbook import Logbook, jobs
from processing import ingest, publish
from processing.live import Follower
from processing.pipeline import StageRun, run_pipeline
from processing.settings import ProcessingSettings

logger = logging.getLogger(__name__)
STALE_S = 600.0  # a job whose worker on another host has been silent this long is taken over


@dataclass
class WorkerConfig:
    logbook: Path
    data_dir: Path
    settings: ProcessingSettings = field(default_factory=ProcessingSettings)  # type: ignore[arg-type]
    name: str = field(default_factory=lambda: f"{socket.gethostname()}:{os.getpid()}")
    backoff_s: float = 30.0


class Worker:
    def __init__(self, config: WorkerConfig, book: Logbook | None = None) -> None:
        self.config = config
        self.book = book or Logbook(config.logbook)
        self._own_book = book is None
        self.stopping = threading.Event()
        self._last_progress = 0.0
        self.follower = Follower(config.logbook, config.data_dir, config.settings) if config.settings.live else None
        self._follower_thread: threading.Thread | None = None

    # -- the loop -------------------------------------------------------------------------------------
    def recover(self) -> int:
        """Requeue the jobs of workers that died: same host and their process gone, or (another host)
        no heartbeat for ``STALE_S``."""
        host = socket.gethostname()
        stale = jobs.now_iso(-STALE_S)
        orphans = []
        for job_id, worker, heartbeat in self.book.submit(jobs.running).result():
            name, _, pid = (worker or "").rpartition(":")
            if name == host and pid.isdigit():
                if not _alive(int(pid)):
                    orphans.append(job_id)
            elif heartbeat is None or heartbeat < stale:
                orphans.append(job_id)
        n = self.book.submit(lambda c: jobs.requeue(c, orphans)).result()
        if n:
            logger.warning("requeued %d job(s) left running by an interrupted worker", n)
        return n

    def run_forever(self) -> None:
        self.recover()
        if self.follower is not None:
            self._follower_thread = threading.Thread(target=self.follower.run, args=(self.stopping,), name="live")
            self._follower_thread.start()
        while not self.stopping.is_set():
            if not self.run_once():
                self.stopping.wait(self.config.settings.poll_s)

    def run_once(self) -> bool:
        """Process one queued job, if any; True when a job was taken."""
        self.book.submit(jobs.queue_closed).result()
        job = self.book.submit(lambda c: jobs.claim(c, self.config.name)).result()
        if job is None:
            return False
        self.process(job)
        return True

    def close(self) -> None:
        self.stopping.set()
        if self._follower_thread is not None:
            self._follower_thread.join()
        if self._own_book:
            self.book.close()

    # -- one job --------------------------------------------------------------------------------------
    def process(self, job: jobs.Job) -> str:
        """Run one claimed job to done, queued-for-retry or failed; return that state."""
        current: list[str | None] = [None]
        try:
            reader = self.book.reader()
            try:
                plan = ingest.prepare(reader.conn, job.acquisition_id, self.config.data_dir, self.config.settings)
            finally:
                reader.conn.close()
            ctx = plan.context(self.config.settings)
            if self.follower is not None:
                self.follower.release(job.acquisition_id)  # its sfm stage opens the live row's database
            done = self.book.submit(lambda c: jobs.done_stages(c, job.id)).result()

            def on_start(stage: str) -> None:
                current[0] = stage
                self.book.submit(lambda c: jobs.stage_started(c, job.id, stage)).result()

            def on_done(run: StageRun) -> None:
                self.book.submit(
                    lambda c: jobs.stage_finished(c, job.id, run.stage, run.seconds, str(run.output))
                ).result()

            run_pipeline(
                ctx, done=done, on_start=on_start, on_done=on_done,
                on_progress=lambda stage, f, m: self._progress(job.id, stage, f, m),
            )
            current[0] = "publish-rows"
            publish.write_rows(self.book, plan, ctx)
            self.book.submit(lambda c: jobs.finish(c, job.id)).result()
            logger.info("job %d (acquisition %d) done", job.id, job.acquisition_id)
            return "done"
        except Exception as err:
            logger.error("job %d failed in %s: %s", job.id, current[0], err)
            detail = f"{type(err).__name__}: {err}\n{traceback.format_exc(limit=6)}"
            return self.book.submit(
                lambda c: jobs.fail(c, job.id, current[0], detail, self.config.settings.max_attempts, self.config.backoff_s)
            ).result()

    def _progress(self, job_id: int, stage: str, fraction: float, message: str) -> None:
        now = time.monotonic()
        if now - self._last_progress < 0.5 and fraction < 1.0:
            return  # at most two progress writes a second
        self._last_progress = now
        self.book.submit(lambda c: jobs.progress(c, job_id, stage, fraction, message))


def _alive(pid: int) -> bool:
    if pid == os.getpid():
        return False  # our own name on a running job can only be left from an earlier life of this pid
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True
