"""The model's twist about the row, taken out by the camera's own angle values.

A row's images are a strip: SfM holds each image's attitude to its neighbours', and a slow turn of the whole
strip about its own length costs the bundle adjustment almost nothing, while nearly collinear positions
cannot see it. Measured on the 30 m bench row (seed 7, 62 images): the georeferenced model turned -0.3
degrees about the row at its start and +1.0 at its end, which lifts and drops stocks 1.5 m away by -4.7 to
+2.3 cm. The levelling (``georef.level``) corrects the mean roll only.

Each image's ``Camera:Pitch``/``Camera:Roll`` (the Sequoia's IMU) gives the true up in that camera's frame;
taken to the model by the image's pose, its angle about the row's direction from the model's z is the
twist there. Those angles, smoothed along the row over ``SMOOTH_M`` (the IMU's own noise, the tractor's
sway), turn each camera, and each sparse point, about the camera track by the twist at its place along
the row (the track smoothed the same way): the cameras stay where the positions put them, the stocks beside
them are turned back. Neighbouring images' relative attitudes change by the twist's rate, hundredths of a
degree per step.

Off by default (``processing.untwist``). Position median / p95 of the reference map, detected masks, off ->
on: seed 7's rows 30 m 2.46 / 5.05 -> 1.90 / 4.99 cm (this version), 60 m 2.79 / 5.69 -> 2.28 / 5.10, 100 m
2.70 / 5.12 -> 2.21 / 4.63 (both with the row mean applied too); but seed 0's 30 m row, truth masks, 1.44 /
2.09 -> 1.58 / 2.13 cm. There the cameras' attitudes came closer to the truth while the stocks moved off: what the
angle values and the model disagree on is not all a turn of the model.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

logger = logging.getLogger(__name__)

SMOOTH_M = 8.0  # Gaussian sigma along the row of the twist's smoothing (IMU noise against the drift's scale)
MIN_IMAGES = 6
# a shorter track's twist is below what its angle values resolve: the trend of N values 0.3 degrees apiece
# over L metres at 0.5 m steps is known to 0.3 sqrt(6 / L) degrees end to end (0.23 at 10 m, 0.13 at 30 m),
# the twist that SfM leaves was 0.1-0.2 degrees over the demo's 15 m passes and 1.3 over the bench's 30 m
MIN_SPAN_M = 20.0
MAX_TWIST_DEG = 10.0  # a twist beyond this is a wrong angle tag or a wrong model: not applied


@dataclass
class Twist:
    origin: np.ndarray  # where s = 0 (local frame)
    direction: np.ndarray  # horizontal unit vector along the row
    knots_s: np.ndarray  # metres along the row
    knots_rad: np.ndarray  # the turn about ``direction`` that takes the model's up to the true one there
    knots_pivot: np.ndarray  # (K, 3) the camera track there (smoothed): the turn's axis passes through it

    def angle(self, s: np.ndarray) -> np.ndarray:
        return np.interp(s, self.knots_s, self.knots_rad)

    def rotations(self, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(N, 3, 3) rotations and (N, 3) pivots of points ``X`` (N, 3): X' = R (X - p) + p."""
        s = (X - self.origin) @ self.direction
        from scipy.spatial.transform import Rotation

        R = Rotation.from_rotvec(np.outer(self.angle(s), self.direction)).as_matrix().reshape(-1, 3, 3)
        pivots = np.column_stack([np.interp(s, self.knots_s, self.knots_pivot[:, j]) for j in range(3)])
        return R, pivots

    def apply(self, X: np.ndarray) -> np.ndarray:
        X = np.asarray(X, float).reshape(-1, 3)
        R, p = self.rotations(X)
        return np.einsum("nij,nj->ni", R, X - p) + p

    def summary(self) -> dict[str, Any]:
        deg = np.degrees(self.knots_rad)
        return {
            "min_deg": round(float(deg.min()), 3),
            "max_deg": round(float(deg.max()), 3),
            "span_deg": round(float(deg.max() - deg.min()), 3),
            "smooth_m": SMOOTH_M,
            "images": len(deg),
        }


def imu_twist(rec: Any, images_dir: Path, names: set[str] | None = None) -> Twist | None:
    """The twist of a levelled, georeferenced model (z up) from its images' angle values (of ``names``
    only: one model of a split row, each levelled on its own); None without enough of them, on a track
    shorter than ``MIN_SPAN_M`` or where it exceeds ``MAX_TWIST_DEG``."""
    from processing.camera_angles import up_in_camera
    from processing.odometry import track_direction

    centres, ups = [], []
    for i in sorted(rec.reg_image_ids()):
        im = rec.image(i)
        if names is not None and im.name not in names:
            continue
        u_cam = up_in_camera(Path(images_dir) / im.name)
        if u_cam is None:
            continue
        centres.append(np.asarray(im.projection_center(), float))
        ups.append(np.asarray(im.cam_from_world().rotation.matrix(), float).T @ u_cam)
    if len(ups) < MIN_IMAGES:
        return None
    C, U = np.array(centres), np.array(ups)
    d = track_direction(C)
    origin = C.mean(axis=0)
    s = (C - origin) @ d
    if s.max() - s.min() < MIN_SPAN_M:
        return None
    a = U - np.outer(U @ d, d)  # the true up across the row, in the model
    z = np.array([0.0, 0.0, 1.0])
    theta = np.arctan2(np.cross(a, z) @ d, a @ z)  # the turn about d taking it to z
    order = np.argsort(s)
    s, theta, C = s[order], theta[order], C[order]
    fits = [_smooth(s, theta, x) for x in s]
    knots = _shrunk(theta, np.array([f[0] for f in fits]), np.array([f[1] for f in fits]))
    track = np.array([[_smooth(s, C[:, j], x)[0] for j in range(3)] for x in s])
    if np.degrees(np.abs(knots)).max() > MAX_TWIST_DEG:
        logger.warning(
            "twist: %.1f degrees about the row from the angle values; not applied",
            np.degrees(np.abs(knots)).max(),
        )
        return None
    return Twist(origin, d, s, knots, track)


def _smooth(s: np.ndarray, y: np.ndarray, at: float) -> tuple[float, float]:
    """Gaussian-weighted local line through (s, y) at ``at``, robust to a few wrong angle values; and the
    sum of its squared weights (its variance is that times the values' own)."""
    w = np.exp(-0.5 * ((s - at) / SMOOTH_M) ** 2)
    A = np.column_stack([np.ones_like(s), s - at])
    keep = np.ones(len(s), bool)
    coef, ell = np.zeros(2), np.zeros(len(s))
    for _ in range(3):
        sw = np.sqrt(w * keep)
        pinv = np.linalg.pinv(A * sw[:, None])
        ell = pinv[0] * sw  # the estimate is ell @ y
        coef = pinv @ (y * sw)
        r = y - A @ coef
        mad = 1.4826 * np.median(np.abs(r[keep])) + 1e-4
        keep = np.abs(r) < 3.0 * mad
    return float(coef[0]), float(ell @ ell)


def _shrunk(theta: np.ndarray, smooth: np.ndarray, ell2: np.ndarray) -> np.ndarray:
    """The smoothed twist's departures from its row mean, each shrunk by how much of it the angle values'
    noise could make (``d * S / (S + se^2)``, S the departures' variance beyond the noise). The mean itself
    is left to the levelling and the positions' fit: a principal point a pixel off turns every camera against
    its points about the image's x axis, which is the row's, and undoing that turn would move the stocks
    (the 30 m bench row of seed 0: stocks 0.45 cm low)."""
    noise = (1.4826 * np.median(np.abs(theta - smooth))) ** 2
    se2 = noise * ell2
    dev = smooth - float(np.mean(smooth))
    signal = max(0.0, float(np.mean(dev**2) - np.mean(se2)))
    return dev * signal / (signal + se2 + 1e-12)


def detwist(rec: Any, twist: Twist, names: set[str] | None = None) -> None:
    """Turn each camera (of ``names``) and each sparse point (seen by them) of ``rec`` in place by the
    twist at its place."""
    import pycolmap

    turned = set()
    for i in rec.reg_image_ids():
        im = rec.image(i)
        if names is not None and im.name not in names:
            continue
        turned.add(i)
        C = np.asarray(im.projection_center(), float)
        R, p = twist.rotations(C[None])
        Rw = np.asarray(im.cam_from_world().rotation.matrix(), float) @ R[0].T  # world' -> cam
        C2 = R[0] @ (C - p[0]) + p[0]
        pose = pycolmap.Rigid3d(pycolmap.Rotation3d(Rw), -Rw @ C2)
        rec.frame(im.frame_id).set_cam_from_world(im.camera_id, pose)
    ids = [k for k, pt in rec.points3D.items() if names is None or (pt.track.length() and pt.track.elements[0].image_id in turned)]
    if ids:
        X = np.array([rec.points3D[k].xyz for k in ids])
        X2 = twist.apply(X)
        for k, x in zip(ids, X2, strict=True):
            rec.points3D[k].xyz = x
