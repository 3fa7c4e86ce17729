from __future__ import annotations

from pathlib import Path

from pydantic import BaseModel, Field


class CaptureSettings(BaseModel):
    """The capture daemon: triggering, downloads, control socket."""

    data_dir: Path = Field(Path("/var/lib/vinemap/data"), description="Where acquisitions' files land.")
    socket: Path = Field(Path("/run/vinemap/capture.sock"), description="Unix control socket (JSON lines).")
    trigger_distance_m: float | None = Field(
        None, gt=0, description="Metres between captures; default from overlap and distance to the row."
    )
    overlap: float = Field(0.8, gt=0, lt=1, description="Wanted forward overlap between consecutive RGB frames.")
    distance_to_row_m: float = Field(1.5, gt=0, description="Camera to vine row distance.")
    fallback_interval_s: float = Field(1.0, gt=0, description="Time trigger interval while the fix is lost.")
    min_interval_s: float = Field(0.5, gt=0, description="Shortest interval between triggers the camera sustains.")
    standstill_mps: float = Field(0.15, ge=0, description="Below this speed no trigger fires.")
    download: str = Field("during", pattern="^(during|after)$", description="Download beside capturing or after Stop.")
    button_device: str | None = Field(None, description="evdev input device for a physical Start/Stop key.")
    button_key: str = Field("KEY_ENTER", description="evdev key code name of the Start/Stop key.")
