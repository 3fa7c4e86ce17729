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
    fov_deg: float = Field(
        63.9,
        gt=0,
        lt=180,
        description="Along-track field of view for the default spacing: the Sequoia RGB's horizontal 63.9 deg "
        "(long image axis along the row; 50.7 if mounted in portrait, ~61.9 for the band cameras).",
    )
    fallback_interval_s: float = Field(1.0, gt=0, description="Time trigger interval while the fix is lost.")
    min_interval_s: float = Field(0.5, gt=0, description="Shortest interval between triggers the camera sustains.")
    standstill_mps: float = Field(0.15, ge=0, description="Below this speed no trigger fires.")
    fix_timeout_s: float = Field(
        0.5, gt=0, description="A fix older than this counts as lost: the time fallback takes over."
    )
    max_extrapolation_s: float = Field(
        0.5, gt=0, description="Longest dead reckoning of the track past the last fix between fixes."
    )
    download: str = Field("during", pattern="^(during|after)$", description="Download beside capturing or after Stop.")
    download_chunk_bytes: int = Field(
        256 * 1024,
        ge=4096,
        description="GetPartialObject chunk: a trigger waits at most one chunk for the USB (~10 ms at 25 MB/s).",
    )
    download_retries: int = Field(3, ge=0, description="Failed attempts of one file before it is given up for this run.")
    min_free_mb: float = Field(
        200.0, ge=0, description="Recording stops (state error, 'disk full') below this free space in data_dir."
    )
    geotag: bool = Field(True, description="Push each trigger's GNSS fix to the camera (SetGeotag) where supported.")
    clock_sync: bool = Field(True, description="Set the camera clock from GNSS time at Start and after a reconnect.")
    camera_reconnect_min_s: float = Field(0.2, gt=0, description="First back-off after the camera is lost.")
    camera_reconnect_max_s: float = Field(2.0, gt=0, description="Longest back-off between camera reopen attempts.")
    ready_timeout_s: float = Field(
        20.0, ge=0, description="READY=1 waits this long for the devices; then READY with the missing one named."
    )
    start_timeout_s: float = Field(5.0, gt=0, description="Start waits this long for the camera before refusing.")
    capture_timeout_s: float | None = Field(
        None, gt=0, description="Longest wait for one capture's files; camera.timeout_s when unset."
    )
    button_device: str | None = Field(None, description="evdev input device for a physical Start/Stop key.")
    button_key: str = Field("KEY_ENTER", description="evdev key code name of the Start/Stop key.")
