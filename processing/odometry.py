"""The spacing of a row's images from the tractor's odometry, where metre-grade GNSS cannot give it.

Incremental SfM with sequential matching drifts in scale along a row: on a 30 m synthetic pass with metric
GNSS the cameras were up to 7.7 cm ahead of or behind their true along-row places after the georef fit,
while the distance integrated from the receiver's Doppler speed stayed within 2 cm of the truth over the
whole row. Metre-grade positions cannot correct it (their noise is larger); RTK positions already do (as
pose priors in the mapping: < 1 cm there), so this is used only for loose priors.

``along_track_warp`` compares, camera by camera, the along-row position in the georeferenced model with the
travelled distance, and returns a smooth 1D correction along the row axis (zero mean: the GNSS fit keeps the
row's place). The georef stage moves the reported camera centres by it and stores it in ``cameras.json``;
the dense stage moves its points by it after triangulating with the model's own poses (and the
reflectance stage moves them back to project them with those poses). Moving the model's
cameras instead changed neighbouring baselines by several per cent where the correction turns within a
metre, and the dense stage's third-view depth check (1 %) then dropped most of a stock (a demo target pass:
one stock 55 voxels instead of 399, 167k dense points instead of 216k).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, fields
from typing import Any

import numpy as np

logger = logging.getLogger(__name__)

SMOOTH_M = 1.0  # Gaussian smoothing of the correction along the row: SfM drift is slow, odometry steps jitter
MIN_CAMERAS = 6
MAX_SHIFT_REL = 0.01  # a correction beyond 1 % of the row's length (min 15 cm) is the odometry's fault, not SfM's


@dataclass(frozen=True)
class AlongTrackWarp:
    origin: np.ndarray  # (3,) local frame: the first camera
    direction: np.ndarray  # (3,) horizontal unit vector along the row, first camera to last
    knots_m: np.ndarray  # along-row positions of the cameras (model)
    shift_m: np.ndarray  # the correction added along ``direction`` at each knot

    def apply(self, x: np.ndarray) -> np.ndarray:
        x = np.asarray(x, float).reshape(-1, 3)
        s = (x - self.origin) @ self.direction
        return x + np.interp(s, self.knots_m, self.shift_m)[:, None] * self.direction

    def undo(self, x: np.ndarray) -> np.ndarray:
        """The inverse of ``apply``: points moved by it back into the model's frame (fixed point; the
        correction changes by far less than 1 m per metre)."""
        x = np.asarray(x, float).reshape(-1, 3)
        y = x
        for _ in range(10):
            y = x - np.interp((y - self.origin) @ self.direction, self.knots_m, self.shift_m)[:, None] * self.direction
        return y

    def summary(self) -> dict[str, float]:
        return {"max_shift_m": round(float(np.abs(self.shift_m).max()), 4), "smooth_m": SMOOTH_M}

    def to_json(self) -> dict[str, list[float]]:
        return {f.name: np.asarray(getattr(self, f.name), float).tolist() for f in fields(self)}

    @classmethod
    def from_json(cls, doc: dict[str, Any]) -> AlongTrackWarp:
        return cls(*(np.asarray(doc[f.name], float) for f in fields(cls)))


def warp_of(cameras: dict[str, Any]) -> AlongTrackWarp | None:
    """The warp the georef stage stored in ``cameras.json``, if it made one."""
    doc = cameras.get("odometry_warp")
    return AlongTrackWarp.from_json(doc) if doc else None


def track_direction(points: np.ndarray) -> np.ndarray:
    """The horizontal unit vector along a track of ``points`` (N, 3) in driving order, first to last."""
    xy = points[:, :2] - points[:, :2].mean(axis=0)
    u = np.linalg.svd(xy, full_matrices=False)[2][0]
    d = np.array([u[0], u[1], 0.0])
    return -d if (points[-1] - points[0]) @ d < 0 else d


def along_track_warp(centres: np.ndarray, travelled: np.ndarray, *, smooth_m: float = SMOOTH_M) -> AlongTrackWarp | None:
    """``centres`` (N, 3) georeferenced camera centres in capture order; ``travelled`` (N - 1,) metres per
    step from the odometry, NaN where unknown (that step keeps the model's own length). None when the
    cameras do not move forward along one axis (reversing, a turn) or are too few, or when the correction
    would exceed ``MAX_SHIFT_REL`` of the row (odometry from jittery positions, a slipping wheel)."""
    C = np.asarray(centres, float).reshape(-1, 3)
    steps = np.asarray(travelled, float).reshape(-1)
    if len(C) < MIN_CAMERAS or len(steps) != len(C) - 1:
        return None
    d = track_direction(C)
    s = (C - C[0]) @ d
    ds = np.diff(s)
    if np.any(ds <= 0):
        return None
    D = np.concatenate([[0.0], np.cumsum(np.where(np.isfinite(steps), steps, ds))])
    e = D - s
    w = np.exp(-0.5 * ((s[:, None] - s[None, :]) / smooth_m) ** 2)
    e = (w @ e) / w.sum(axis=1)
    e -= e.mean()
    limit = max(0.15, MAX_SHIFT_REL * float(s[-1]))
    if np.abs(e).max() > limit:
        logger.warning("odometry: a %.2f m correction along the row is not SfM drift; the spacing is left as is",
                       float(np.abs(e).max()))  # fmt: skip
        return None
    return AlongTrackWarp(C[0].copy(), d, s, e)
