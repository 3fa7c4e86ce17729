"""The order of the stages, in one place, and the loop that runs them resumably.

``STAGES`` is the one list of stages: the worker runs all of them, ``vinemap reconstruct`` the stretch
``stages_between("sfm", "stocks")`` (``processing.reconstruct``). Stage ``X`` is the module
``processing.stages.X``. ``run_pipeline`` knows nothing of the logbook: the worker (in-process) and a Dask
task (on another machine) both call it and report through callbacks, so both paths produce the same files
and rows.
"""

from __future__ import annotations

import importlib
import logging
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path

from processing.context import StageContext

logger = logging.getLogger(__name__)

# stage name -> share of a typical job's time, for one progress figure over the whole job
STAGES: dict[str, float] = {
    "detect": 0.10,
    "sfm": 0.35,
    "georef": 0.02,
    "dense": 0.30,
    "stocks": 0.05,
    "register": 0.08,
    "reflectance": 0.10,
}
# stages run again even when done: their input includes the row's reference map, which may have been
# published since (the stage skips by itself when its output was made against the same reference)
ALWAYS_RUN = {"register"}


@dataclass
class StageRun:
    stage: str
    output: Path
    seconds: float
    skipped: bool
    cpu_seconds: float = 0.0  # process CPU time (all threads)


StageCallback = Callable[[str], None]
DoneCallback = Callable[[StageRun], None]
JobProgress = Callable[[str, float, str], None]  # stage, fraction of the job, message


def stage_module(stage: str):  # noqa: ANN201 - a module
    if stage not in STAGES:
        raise ValueError(f"unknown stage {stage!r} (one of {', '.join(STAGES)})")
    return importlib.import_module(f"processing.stages.{stage}")


def stages_between(first: str, last: str) -> tuple[str, ...]:
    """The stages from ``first`` to ``last`` (both included), in pipeline order."""
    names = list(STAGES)
    return tuple(names[names.index(first) : names.index(last) + 1])


def run_pipeline(
    ctx: StageContext,
    *,
    stages: Iterable[str] = STAGES,
    done: dict[str, str] | None = None,
    on_start: StageCallback | None = None,
    on_done: DoneCallback | None = None,
    on_progress: JobProgress | None = None,
) -> list[StageRun]:
    """Run ``stages`` in order; a stage listed in ``done`` whose output still exists is not run again."""
    names = list(stages)
    weights = [STAGES.get(s, 0.05) for s in names]
    total = sum(weights) or 1.0
    runs = []
    before = 0.0
    for name, weight in zip(names, weights, strict=True):
        base = before / total
        share = weight / total

        def stage_progress(fraction: float, message: str, _name: str = name, _b: float = base, _s: float = share) -> None:
            if on_progress:
                on_progress(_name, _b + _s * fraction, message)

        previous = (done or {}).get(name)
        if previous and Path(previous).exists() and name not in ALWAYS_RUN:
            runs.append(StageRun(name, Path(previous), 0.0, skipped=True))
            logger.info("stage %s already done: %s", name, previous)
        else:
            if on_start:
                on_start(name)
            stage_progress(0.0, "starting")
            ctx.progress = stage_progress
            t0, c0 = time.monotonic(), time.process_time()
            output = stage_module(name).run(ctx)
            run = StageRun(name, Path(output), time.monotonic() - t0, False, time.process_time() - c0)
            runs.append(run)
            logger.info("stage %s done in %.1f s (%.1f CPU s): %s", name, run.seconds, run.cpu_seconds, output)
            if on_done:
                on_done(run)
        before += weight
    return runs
