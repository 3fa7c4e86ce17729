"""Processing jobs: state, progress and per-stage timings."""

from __future__ import annotations

from typing import Annotated, Literal

from fastapi import APIRouter, Query

from logbook import api_queries as q
from server.auth import CanRead
from server.context import Reader
from server.errors import ERROR_RESPONSES
from server.models import Job, JobPage, JobStage
from server.routers.common import AcquisitionFilterId, Limit, Offset, id_path, not_found

router = APIRouter(prefix="/jobs", tags=["jobs"], responses=ERROR_RESPONSES)


@router.get("", response_model=JobPage, summary="List jobs, newest first")
def list_jobs(
    _: CanRead,
    conn: Reader,
    acquisition_id: AcquisitionFilterId = None,
    state: Annotated[
        Literal["queued", "running", "done", "failed"] | None, Query(description="Only jobs in this state.")
    ] = None,
    limit: Limit = 100,
    offset: Offset = 0,
) -> JobPage:
    items, total = q.list_jobs(conn, acquisition_id=acquisition_id, state=state, limit=limit, offset=offset)
    stages = q.job_stages(conn, [r["id"] for r in items])
    jobs = [Job(**r, stages=[JobStage(**s) for s in stages.get(r["id"], [])]) for r in items]
    return JobPage(items=jobs, total=total, limit=limit, offset=offset)


@router.get("/{job_id}", response_model=Job, summary="One job and its stages")
def get_job(_: CanRead, conn: Reader, job_id: Annotated[int, id_path("Job")]) -> Job:
    rec = q.get_job(conn, job_id)
    if rec is None:
        raise not_found("job", job_id)
    return Job(**rec, stages=[JobStage(**s) for s in q.job_stages(conn, [job_id])[job_id]])
