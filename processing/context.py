"""What every processing stage receives (its errors are in ``processing.errors``).

A stage is a module with ``run(ctx: StageContext) -> Path``: it reads its inputs from ``ctx.acq_dir`` and
from earlier stages' outputs under ``ctx.work_dir``, writes its own output under
``ctx.work_dir/<stage>/`` and returns it; when that output is already complete it returns at once
(resumable). The optional input overrides serve ``vinemap reconstruct`` on any folder of images; the
worker leaves them unset and the stages find everything in the acquisition folder.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from processing.errors import MissingInput, StageError
from processing.settings import ProcessingSettings

__all__ = ["MissingInput", "ProgressFn", "StageContext", "StageError"]

ProgressFn = Callable[[float, str], None]


def _no_progress(fraction: float, message: str) -> None:
    return None


@dataclass
class StageContext:
    acq_dir: Path  # input: images/, gnss.nmea or geo.txt, captures.json, camera.json
    work_dir: Path  # stage outputs, one folder per stage
    settings: ProcessingSettings = field(default_factory=ProcessingSettings)  # type: ignore[arg-type]
    progress: ProgressFn = _no_progress  # (fraction 0..1 of this stage, message)
    # Overrides for folders that are not acquisitions (vinemap reconstruct); None = the acquisition's own.
    images_dir: Path | None = None  # default acq_dir/images
    geo_path: Path | None = None  # ODM geo.txt; default acq_dir/geo.txt, else written from gnss.nmea
    gcp_path: Path | None = None  # ODM gcp_list.txt; default acq_dir/gcp_list.txt when present
    masks_dir: Path | None = None  # stock masks <image name>.png; default work_dir/detect/masks
    camera_path: Path | None = None  # calibration JSON; default acq_dir/camera.json when present
    all_pixels: bool = False  # dense step on every pixel (no masks): any photo set

    def stage_dir(self, stage: str) -> Path:
        return self.work_dir / stage

    def images(self) -> Path:
        return self.images_dir if self.images_dir is not None else self.acq_dir / "images"

    def report(self, fraction: float, message: str) -> None:
        """Progress of the running stage, never raising (a broken observer must not stop the work)."""
        try:
            self.progress(min(max(fraction, 0.0), 1.0), message)
        except Exception:  # noqa: BLE001 - an observer's failure is not the stage's
            import logging

            logging.getLogger(__name__).exception("progress callback failed")
