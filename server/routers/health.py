"""GET /api/v1/health: the one API route that answers without a token (for load balancers and systemd)."""

from __future__ import annotations

from importlib.metadata import PackageNotFoundError, version

from fastapi import APIRouter

from server.models import Health

router = APIRouter(tags=["health"])


def _version() -> str:
    try:
        return version("vinemap")
    except PackageNotFoundError:
        return "unknown"


@router.get("/health", response_model=Health, summary="Liveness (no token)")
def health() -> Health:
    return Health(status="ok", version=_version())
