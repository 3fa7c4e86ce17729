"""Bands in 3D: each band's pose on the rig relative to the RGB, and 3D points projected through it.

A pose is ``X_band = R X_rgb + t`` (``R`` includes the band's stored half turn, ``t`` the lever arm, metres),
with the band's own factory lens (``processing.sequoia_camera``) mapping band-frame rays to stored band
pixels. :func:`estimate_pose` fits it to band pixels of points whose 3D position in the RGB's frame is
known (the SfM's points or depth, matched as ``processing.band_align`` matches features), starting from
the factory rig (half turn, no lever arm) and reporting its residual in band pixels. :func:`project` is
what the reflectance stage reads each stock's points through.

File ``bands_rig.json``: ``{band: {"R": 3x3, "t": [x, y, z], "residual_px": median, "matches": n}}``.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from processing.sequoia_camera import SensorModel


@dataclass(frozen=True)
class BandPose:
    R: np.ndarray
    t: np.ndarray
    residual_px: float | None = None
    matches: int = 0

    def to_json(self) -> dict[str, Any]:
        return {"R": np.round(self.R, 12).tolist(), "t": np.round(self.t, 6).tolist(),
                "residual_px": None if self.residual_px is None else round(self.residual_px, 3), "matches": self.matches}

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> BandPose:
        return cls(np.asarray(d["R"], float), np.asarray(d["t"], float), d.get("residual_px"), int(d.get("matches", 0)))


def factory_pose(sensor: SensorModel) -> BandPose:
    """The factory rig without measurements: the stored half turn, no lever arm."""
    return BandPose(np.asarray(sensor.stored_rotation, float), np.zeros(3))


def project(sensor: SensorModel, pose: BandPose, pts_rgb: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Stored band pixels (N, 2) of points in the RGB camera frame, and which of them the band sees
    (in front of it, inside the image)."""
    cam = np.asarray(pts_rgb, float) @ pose.R.T + pose.t
    front = cam[:, 2] > 1e-3
    uv = np.full((len(cam), 2), -1.0)
    if front.any():
        uv[front] = sensor.project(cam[front])
    w, h = sensor.size
    ok = front & (uv[:, 0] >= 0) & (uv[:, 1] >= 0) & (uv[:, 0] <= w - 1) & (uv[:, 1] <= h - 1)
    return uv, ok


def estimate_pose(sensor: SensorModel, pts_rgb: np.ndarray, band_uv: np.ndarray, start: BandPose | None = None) -> BandPose:
    """The rig pose that best reprojects ``pts_rgb`` (N, 3, RGB frame) onto ``band_uv`` (N, 2), robustly
    (soft L1 at 1 px); its residual is the median reprojection error in band pixels."""
    from scipy.optimize import least_squares
    from scipy.spatial.transform import Rotation

    start = start or factory_pose(sensor)
    pts, uv = np.asarray(pts_rgb, float), np.asarray(band_uv, float)
    if len(pts) < 6:
        raise ValueError(f"{sensor.name}: {len(pts)} correspondences, at least 6 needed for a rig pose")

    def pose_of(x: np.ndarray) -> BandPose:
        return BandPose(Rotation.from_rotvec(x[:3]).as_matrix() @ start.R, start.t + x[3:])

    def residuals(x: np.ndarray) -> np.ndarray:
        p = pose_of(x)
        cam = pts @ p.R.T + p.t
        cam[:, 2] = np.maximum(cam[:, 2], 1e-3)
        return (sensor.project(cam) - uv).ravel()

    fit = least_squares(residuals, np.zeros(6), loss="soft_l1", f_scale=1.0, x_scale=[0.01, 0.01, 0.01, 0.01, 0.01, 0.01])
    err = np.linalg.norm(fit.fun.reshape(-1, 2), axis=1)
    best = pose_of(fit.x)
    return BandPose(best.R, best.t, float(np.median(err)), int(len(pts)))


def write_rig(path: Path, rig: dict[str, BandPose]) -> Path:
    tmp = Path(path).with_suffix(".part")
    tmp.write_text(json.dumps({b: p.to_json() for b, p in rig.items()}, indent=1))
    tmp.replace(path)
    return Path(path)


def read_rig(path: Path) -> dict[str, BandPose]:
    if not Path(path).is_file():
        return {}
    return {b: BandPose.from_json(d) for b, d in json.loads(Path(path).read_text()).items()}
