"""GET /metrics in the Prometheus text exposition format (version 0.0.4)."""

from __future__ import annotations

import shutil

from fastapi import APIRouter, Request
from fastapi.responses import PlainTextResponse

from logbook import api_queries as q
from server.auth import CanRead
from server.context import Ctx, Reader
from server.errors import ERROR_RESPONSES
from server.middleware import RequestMetrics

router = APIRouter(tags=["metrics"], responses=ERROR_RESPONSES)
CONTENT_TYPE = "text/plain; version=0.0.4; charset=utf-8"


@router.get(
    "/metrics",
    response_class=PlainTextResponse,
    response_model=None,
    responses={
        200: {
            "description": "Prometheus text format.",
            "content": {"text/plain": {"schema": {"type": "string"}}},
        }
    },
    summary="Prometheus metrics",
)
def metrics(_: CanRead, ctx: Ctx, conn: Reader, request: Request) -> PlainTextResponse:
    requests: RequestMetrics = request.app.state.metrics
    out = _Exposition()
    count, seconds, in_flight = requests.snapshot()
    out.family("vinemap_http_requests_total", "counter", "HTTP requests answered.")
    for (method, route, status), n in sorted(count.items()):
        out.sample("vinemap_http_requests_total", n, method=method, route=route, status=str(status))
    out.family("vinemap_http_request_seconds_total", "counter", "Time spent answering HTTP requests.")
    for (method, route, status), s in sorted(seconds.items()):
        out.sample("vinemap_http_request_seconds_total", s, method=method, route=route, status=str(status))
    out.family("vinemap_http_requests_in_flight", "gauge", "Requests being answered.")
    out.sample("vinemap_http_requests_in_flight", in_flight)
    out.family("vinemap_server_start_time_seconds", "gauge", "Unix time the server started.")
    out.sample("vinemap_server_start_time_seconds", requests.started_at)

    c = q.counts(conn)
    for name, help_, key, label in (
        ("vinemap_acquisitions", "Acquisitions by state.", "acquisitions", "state"),
        ("vinemap_jobs", "Processing jobs by state.", "jobs", "state"),
        ("vinemap_stocks", "Persistent stocks by status.", "stocks", "status"),
    ):
        out.family(name, "gauge", help_)
        for value, n in sorted(c[key].items()):
            out.sample(name, n, **{label: value})
    for name, help_, key in (
        ("vinemap_captures", "Captures recorded.", "captures"),
        ("vinemap_images", "Image files announced.", "images"),
        ("vinemap_images_downloaded", "Image files downloaded and checked.", "images_downloaded"),
        ("vinemap_downloaded_bytes", "Bytes of downloaded images.", "bytes_downloaded"),
        ("vinemap_gnss_fixes", "GNSS fixes logged.", "gnss_fixes"),
    ):
        out.family(name, "gauge", help_)
        out.sample(name, c[key])
    usage = shutil.disk_usage(ctx.data_dir)
    out.family("vinemap_disk_free_bytes", "gauge", "Free bytes where images land.")
    out.sample("vinemap_disk_free_bytes", usage.free)
    out.family("vinemap_disk_total_bytes", "gauge", "Size of that file system.")
    out.sample("vinemap_disk_total_bytes", usage.total)
    daemon_up = 1
    try:
        ctx.control(ctx.settings.status_timeout_s).status()
    except Exception:  # any failure to answer counts as down; /status says why
        daemon_up = 0
    out.family("vinemap_capture_daemon_up", "gauge", "1 when the capture daemon answers its socket.")
    out.sample("vinemap_capture_daemon_up", daemon_up)
    return PlainTextResponse(out.text(), media_type=CONTENT_TYPE)


class _Exposition:
    def __init__(self) -> None:
        self.lines: list[str] = []

    def family(self, name: str, kind: str, help_: str) -> None:
        self.lines += [f"# HELP {name} {help_}", f"# TYPE {name} {kind}"]

    def sample(self, name: str, value: float, **labels: str) -> None:
        text = ",".join(f'{k}="{_escape(v)}"' for k, v in labels.items())
        self.lines.append(f"{name}{{{text}}} {_number(value)}" if text else f"{name} {_number(value)}")

    def text(self) -> str:
        return "\n".join(self.lines) + "\n"


def _escape(value: str) -> str:
    return value.replace("\\", "\\\\").replace("\n", "\\n").replace('"', '\\"')


def _number(value: float) -> str:
    return repr(float(value)) if isinstance(value, float) else str(int(value))
