from __future__ import annotations

from pathlib import Path

from pydantic import BaseModel, Field


class LogbookSettings(BaseModel):
    """Where the logbook lives and how its writer batches."""

    path: Path = Field(Path("/var/lib/vinemap/logbook.sqlite"), description="SQLite logbook file (WAL mode).")
    max_batch: int = Field(2000, ge=1, description="Most queued writes committed in one transaction.")
