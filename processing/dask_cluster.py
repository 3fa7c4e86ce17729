"""Process every pending acquisition, in this process or as tasks on a Dask distributed cluster.

On a cluster each acquisition's stages run as one task on a Dask worker (which must see the same data and
work directories, e.g. over NFS); the task returns its stage timings and the submitting process, the one
writer of the logbook, records them and publishes the rows, exactly as the in-process worker does. Row
references go first: a target can only take identities from a reference map that is published.
"""

from __future__ import annotations

import functools
import logging
from collections.abc import Callable
from pathlib import Path
from typing import Any

from logbook import Logbook, jobs
from processing import ingest, publish
from processing.pipeline import StageRun, run_pipeline
from processing.settings import ProcessingSettings
from processing.worker import Worker, WorkerConfig

logger = logging.getLogger(__name__)


def run_remote(acq_dir: str, settings_doc: dict[str, Any]) -> list[dict[str, Any]]:
    """The Dask task: run the stages of a prepared acquisition folder; no logbook access."""
    settings = ProcessingSettings.model_validate(settings_doc)
    plan = ingest.Plan.load(Path(acq_dir))
    runs = run_pipeline(plan.context(settings))
    return [{"stage": r.stage, "output": str(r.output), "seconds": r.seconds, "skipped": r.skipped} for r in runs]


def process_pending(
    config: WorkerConfig, *, cluster: str | None = None, on_job: Callable[[int, str], None] | None = None
) -> dict[int, str]:
    """Process all queued jobs; return job id -> final state."""
    book = Logbook(config.logbook)
    try:
        book.submit(jobs.queue_closed).result()
        if cluster is None:
            return _in_process(config, book, on_job)
        return _on_cluster(config, book, cluster, on_job)
    finally:
        book.close()


def _in_process(config: WorkerConfig, book: Logbook, on_job: Callable[[int, str], None] | None) -> dict[int, str]:
    worker = Worker(config, book)
    states: dict[int, str] = {}
    while (job := book.submit(lambda c: jobs.claim(c, config.name)).result()) is not None:
        states[job.id] = worker.process(job)
        if on_job:
            on_job(job.id, states[job.id])
    return states


def _on_cluster(
    config: WorkerConfig, book: Logbook, address: str, on_job: Callable[[int, str], None] | None
) -> dict[int, str]:
    from distributed import Client, as_completed

    states: dict[int, str] = {}
    settings_doc = config.settings.model_dump(mode="json")
    with Client(address) as client:
        for wave in ("reference", "target"):
            futures = {}
            for job, plan in _claim_wave(config, book, wave):
                fut = client.submit(run_remote, str(plan.acq_dir), settings_doc, key=f"vinemap-job-{job.id}-{job.attempts}")
                futures[fut] = (job, plan)
            for fut in as_completed(list(futures)):
                job, plan = futures[fut]
                states[job.id] = _record(config, book, job, plan, fut)
                if on_job:
                    on_job(job.id, states[job.id])
    return states


def _claim_wave(config: WorkerConfig, book: Logbook, wave: str) -> list[tuple[jobs.Job, ingest.Plan]]:
    """Claim the queued jobs whose acquisition is processed as ``wave`` (reference or target)."""
    reader = book.reader()
    taken = []
    try:
        queued = reader.conn.execute("SELECT id FROM jobs WHERE state='queued' ORDER BY id").fetchall()
        for (job_id,) in queued:
            acq_id = reader.conn.execute("SELECT acquisition_id FROM jobs WHERE id=?", (job_id,)).fetchone()[0]
            plan = ingest.prepare(reader.conn, acq_id, config.data_dir, config.settings)
            if plan.role != wave:
                continue
            job = book.submit(functools.partial(jobs.claim_id, job_id=job_id, worker=config.name)).result()
            if job is not None:
                taken.append((job, plan))
    finally:
        reader.conn.close()
    return taken


def _record(config: WorkerConfig, book: Logbook, job: jobs.Job, plan: ingest.Plan, fut: Any) -> str:
    try:
        runs = [StageRun(r["stage"], Path(r["output"]), r["seconds"], r["skipped"]) for r in fut.result()]
        for run in runs:
            if run.skipped:
                continue
            book.submit(functools.partial(jobs.stage_started, job_id=job.id, stage=run.stage)).result()
            book.submit(functools.partial(jobs.stage_finished, job_id=job.id, stage=run.stage, seconds=run.seconds,
                                          output=str(run.output))).result()
        publish.write_rows(book, plan, plan.context(config.settings))
        book.submit(lambda c: jobs.finish(c, job.id)).result()
        return "done"
    except Exception as err:
        logger.error("job %d failed on the cluster: %s", job.id, err)
        detail = f"{type(err).__name__}: {err}"
        return book.submit(
            lambda c: jobs.fail(c, job.id, None, detail, config.settings.max_attempts, config.backoff_s)
        ).result()
