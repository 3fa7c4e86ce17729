"""Bands in 3D: each band's pose on the rig relative to the RGB, and 3D points projected through it.

A pose is ``X_band = R X_rgb + t`` (``R`` includes the band's stored half turn, ``t`` the lever arm, metres),
with the band's own factory lens (``processing.sequoia_camera``) mapping band-frame rays to stored band
pixels. :func:`estimate_pose` fits it to band pixels of points whose 3D position in the RGB's frame is
known (the SfM's points or depth, matched as ``processing.band_align`` matches features), starting from
the factory rig (half turn, no lever arm) and reporting its residual in band pixels. :func:`project` is
what the reflectance stage reads each stock's points through.

Per acquisition, :func:`estimate_row_rig` fits each band's pose to the row itself: in a few of its
captures, the band's features matched to the RGB's (``band_align.refine``) whose RGB feature is one of the
SfM's observed points (within :data:`LIFT_PX`), pooled over the captures.

File ``bands_rig.json``: ``{band: {"R": 3x3, "t": [x, y, z], "residual_px": median, "matches": n}}``.
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from processing.sequoia_camera import Perspective, SensorModel

logger = logging.getLogger(__name__)
LIFT_PX = 1.5  # a matched RGB feature takes the 3D point of an SfM observation this close to it
MIN_ROW_MATCHES = 30
MAX_ROW_RESIDUAL_PX = 3.0  # a pose reprojecting worse than this is not used (the band falls back)


@dataclass
class RowCapture:
    """One capture of the row for the rig fit: the RGB's lens (the SfM's camera at the file's size) and
    image (H, W, 3 RGB), the SfM points it observes (N, 3, its camera frame), each band's lens and pixels."""

    rgb: SensorModel
    image: np.ndarray
    points: np.ndarray
    bands: dict[str, tuple[SensorModel, np.ndarray]]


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


def sfm_sensor(K: np.ndarray, dist: np.ndarray, size: tuple[int, int]) -> SensorModel:
    """The RGB as the SfM sees it (OpenCV K and distortion k1 k2 p1 p2 [k3]) as a sensor model."""
    d = [float(v) for v in dist] + [0.0] * 5
    lens = Perspective(float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]), (d[0], d[1], d[4]), (d[2], d[3]))
    return SensorModel("RGB", (int(size[0]), int(size[1])), lens, 0.0, np.eye(3))


def lift(rgb: SensorModel, rgb_px: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(indices into ``rgb_px``, their 3D points): matched RGB pixels that fall on an observed SfM point."""
    from scipy.spatial import cKDTree

    front = points[points[:, 2] > 0.05]
    if not len(front) or not len(rgb_px):
        return np.empty(0, int), np.empty((0, 3))
    dist, j = cKDTree(rgb.project(front)).query(rgb_px, distance_upper_bound=LIFT_PX)
    ok = np.flatnonzero(np.isfinite(dist))
    return ok, front[j[ok]]


def estimate_row_rig(captures: list[RowCapture], progress: Any = None) -> dict[str, BandPose]:
    """Each band's rig pose fitted to all the captures' lifted matches; bands with too few matches or a
    residual over :data:`MAX_ROW_RESIDUAL_PX` are left out (and logged)."""
    from processing.band_align import RGB_CHANNEL, refine

    pts: dict[str, list[np.ndarray]] = {}
    uvs: dict[str, list[np.ndarray]] = {}
    sensors: dict[str, SensorModel] = {}
    for k, cap in enumerate(captures):
        for band, (sensor, pixels) in cap.bands.items():
            fit = refine(cap.rgb, cap.image[:, :, RGB_CHANNEL[band]].astype(np.float32), sensor, pixels)
            if fit.pairs is not None:
                idx, xyz = lift(cap.rgb, fit.pairs[0], cap.points)
                pts.setdefault(band, []).append(xyz)
                uvs.setdefault(band, []).append(fit.pairs[1][idx])
            sensors[band] = sensor
        if progress is not None:
            progress((k + 1) / len(captures))
    rig = {}
    for band, sensor in sensors.items():
        n = sum(len(x) for x in pts.get(band, []))
        if n < MIN_ROW_MATCHES:
            logger.warning("bands rig: %s has %d matches on SfM points (< %d): not fitted", band, n, MIN_ROW_MATCHES)
            continue
        pose = estimate_pose(sensor, np.concatenate(pts[band]), np.concatenate(uvs[band]))
        if pose.residual_px is None or pose.residual_px > MAX_ROW_RESIDUAL_PX:
            logger.warning("bands rig: %s residual %.2f px on %d matches (> %.1f): not used", band,
                           pose.residual_px or float("nan"), n, MAX_ROW_RESIDUAL_PX)
            continue
        logger.info("bands rig: %s residual %.2f px on %d matches", band, pose.residual_px, n)
        rig[band] = pose
    return rig
