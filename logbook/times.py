"""The one way the logbook writes a time: ISO 8601 UTC with milliseconds and ``Z``, comparable as text."""

from __future__ import annotations

import datetime as dt


def utc_iso(when: dt.datetime | None = None) -> str:
    """``when`` (now if ``None``; a naive time is taken as local) as ``2026-05-04T10:00:00.123Z``."""
    when = dt.datetime.now(dt.UTC) if when is None else when.astimezone(dt.UTC)
    return when.isoformat(timespec="milliseconds").replace("+00:00", "Z")
