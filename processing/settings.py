from __future__ import annotations

from pathlib import Path

from pydantic import BaseModel, Field


class ProcessingSettings(BaseModel):
    """The post-run worker and its stages."""

    work_dir: Path = Field(Path("/var/lib/vinemap/work"), description="Stage outputs, per acquisition.")
    model: Path | None = Field(None, description="ONNX stock segmentation model; the shipped default if unset.")
    camera: Path | None = Field(
        None, description="Calibration JSON of the RGB camera (vinemap calibrate); intrinsics held fixed in SfM."
    )
    dbscan_eps_m: float = Field(0.30, gt=0, description="DBSCAN radius for stock clustering (paper: 0.30 m).")
    voxel_m: float = Field(0.02, gt=0, description="Voxel size before clustering.")
    sfm_refine_factory_camera: bool = Field(
        False, description="Without a calibration file SfM starts from the RGB's factory model (its XMP): "
        "false holds it fixed, true lets bundle adjustment refine it."
    )
    sfm_image_size: int = Field(800, ge=200, description="SfM working resolution (long side, pixels) for SIFT features.")
    sfm_max_features: int = Field(4096, ge=256, description="Most SIFT features kept per image for SfM.")
    sfm_overlap: int = Field(2, ge=1, description="Each image is matched with this many next images (driving order).")
    dense_image_size: int = Field(800, ge=160, description="Dense stage resolution (long side, pixels) for optical flow.")
    band_rig_captures: int = Field(4, ge=1, description="Captures of each row the bands' rig poses are fitted on "
                                   "(reflectance stage, about 15 CPU s each): more is steadier and dearer.")
    rolling_shutter: bool = Field(
        True, description="Correct the RGB's rolling shutter (its XMP Camera:LineReadoutTime) in the dense "
        "triangulation: each image row seen from where the camera was when that row was read; false: global shutter."
    )
    level: str = Field("auto", pattern="^(auto|imu|ground|mount)$",
                       description="Levelling before the GNSS fit: auto (camera angles, else ground plane), imu, ground, mount.")
    untwist: bool = Field(False, description="Take the model's slow turn about the row out by the camera's angle values "
                          "(processing.twist) on tracks of 20 m and more: better on the long bench rows of seed 7, worse on "
                          "seed 0's 30 m row, so off until that is understood; false: the levelling's one roll for the row.")
    threads: int = Field(2, ge=1, description="CPU threads the SfM and dense stages use.")
    max_attempts: int = Field(3, ge=1, description="Attempts of a failing job before it is marked failed.")
    poll_s: float = Field(2.0, gt=0, description="How often an idle worker looks for queued jobs.")
    live: bool = Field(
        True, description="Extract and match the features of the row being recorded as its images are downloaded "
        "(processing.live), so that after Stop only mapping and the later stages are left."
    )
    live_detect: bool = Field(
        True, description="With live: also detect the stocks of each image as it arrives (the detect stage's masks), "
        "instead of after Stop."
    )
