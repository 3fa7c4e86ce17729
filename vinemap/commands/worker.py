from __future__ import annotations

import signal
from pathlib import Path

import click

from vinemap import config as cfg


def _worker_config():  # noqa: ANN202
    from processing.worker import WorkerConfig

    c = cfg.load()
    return WorkerConfig(logbook=c.logbook.path, data_dir=c.capture.data_dir, settings=c.processing)


@click.group()
def worker() -> None:
    """The post-run processing worker."""


@worker.command("run")
@click.option("--once", is_flag=True, help="Process what is queued now, then exit.")
def run(once: bool) -> None:
    """Process every closed acquisition as it arrives (detect, sfm, georef, dense, stocks, register,
    reflectance, publish); resumes interrupted jobs; runs until SIGTERM."""
    from processing.worker import Worker

    w = Worker(_worker_config())
    signal.signal(signal.SIGTERM, lambda *_: w.stopping.set())
    try:
        if once:
            w.recover()
            while w.run_once():
                pass
        else:
            w.run_forever()
    except KeyboardInterrupt:
        pass
    finally:
        w.close()


@click.command()
@click.argument("target", required=False)
@click.option("--all-pending", is_flag=True, help="Every queued or newly closed acquisition in the logbook.")
@click.option("--cluster", metavar="ADDRESS", help="Dask scheduler address (tcp://host:8786): one task per acquisition.")
@click.option("--out", type=click.Path(path_type=Path), help="Work folder for an acquisition folder (default ACQ_DIR/work).")
@click.option("--masks", type=click.Path(exists=True, file_okay=False, path_type=Path), help="Use these stock masks, skip detection.")
def process(target: str | None, all_pending: bool, cluster: str | None, out: Path | None, masks: Path | None) -> None:
    """Process acquisitions: TARGET is an acquisition folder (made by the daemon or `vinemap sim pass`),
    or a logbook acquisition id; --all-pending processes the queue, in-process or on a Dask cluster."""
    if all_pending == (target is not None):
        raise click.UsageError("give either TARGET or --all-pending")
    if all_pending:
        from processing.dask_cluster import process_pending

        states = process_pending(_worker_config(), cluster=cluster,
                                 on_job=lambda j, s: click.echo(f"job {j}: {s}", err=True))
        click.echo(f"{sum(s == 'done' for s in states.values())} of {len(states)} job(s) done")
        if any(s == "failed" for s in states.values()):
            raise SystemExit(1)
        return
    assert target is not None
    if target.isdigit():
        _process_id(int(target))
        return
    from processing.reconstruct import process_folder

    folder = Path(target)
    if not folder.is_dir():
        raise click.BadParameter(f"{target} is neither an acquisition folder nor an acquisition id")
    result = process_folder(folder, out or folder / "work", settings=cfg.load().processing, masks_dir=masks)
    click.echo(str(result))


def _process_id(acquisition_id: int) -> None:
    from logbook import jobs
    from processing.worker import Worker

    w = Worker(_worker_config())
    try:
        job_id = w.book.submit(lambda c: jobs.queue(c, acquisition_id)).result()
        job = w.book.submit(lambda c: jobs.claim_id(c, job_id, w.config.name)).result()
        if job is None:
            raise click.ClickException(f"job {job_id} of acquisition {acquisition_id} is not queued (already done or running)")
        state = w.process(job)
        click.echo(f"job {job_id}: {state}")
    finally:
        w.close()
