"""A non-rigid map from the target pass onto the reference: per-stock transforms interpolated along the row.

Between two registered stocks a point is moved by both their transforms and the two images are blended
linearly by its place along the row; before the first and after the last stock the end transform holds.
At a stock's own position the field is exactly that stock's transform.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from processing.registration.result import RegistrationResult


class DeformationField:
    def __init__(self, positions: np.ndarray, transforms: np.ndarray) -> None:
        """``positions``: (n, 3) target-side anchor of each transform (absolute); ``transforms``: (n, 4, 4)."""
        pos = np.asarray(positions, dtype=np.float64).reshape(-1, 3)
        mats = np.asarray(transforms, dtype=np.float64).reshape(-1, 4, 4)
        if len(pos) == 0 or len(pos) != len(mats):
            raise ValueError("a deformation field needs at least one stock transform, one per position")
        self.origin = pos.mean(axis=0)
        xy = pos[:, :2] - self.origin[:2]
        if len(pos) >= 2 and np.ptp(xy, axis=0).max() > 0:
            axis = np.linalg.svd(xy, full_matrices=False)[2][0]
        else:
            axis = np.array([1.0, 0.0])
        self.axis = np.array([axis[0], axis[1], 0.0])
        s = self._along(pos)
        order = np.argsort(s, kind="stable")
        self.s = s[order]
        self.transforms = mats[order]

    @classmethod
    def from_result(cls, result: RegistrationResult) -> DeformationField:
        """The field of a ``register`` result: every target stock that got a transform."""
        got = [t for t in result.target if t.transform is not None]
        if not got:
            raise ValueError("the registration matched no stock: no field to interpolate")
        return cls(np.array([t.centroid for t in got]), np.array([t.transform for t in got]))

    def _along(self, p: np.ndarray) -> np.ndarray:
        return (p - self.origin) @ self.axis

    def _bracket(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        s = np.clip(self._along(p), self.s[0], self.s[-1])
        hi = (
            np.clip(np.searchsorted(self.s, s, side="right"), 1, len(self.s) - 1)
            if len(self.s) > 1
            else np.zeros(len(p), int)
        )
        lo = np.maximum(hi - 1, 0)
        span = self.s[hi] - self.s[lo]
        w = np.where(span > 0, (s - self.s[lo]) / np.where(span > 0, span, 1.0), 0.0)
        return lo, hi, w

    def __call__(self, points: np.ndarray) -> np.ndarray:
        """Map (N, 3) absolute target points onto the reference."""
        p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        lo, hi, w = self._bracket(p)
        a = np.einsum("nij,nj->ni", self.transforms[lo, :3, :3], p) + self.transforms[lo, :3, 3]
        b = np.einsum("nij,nj->ni", self.transforms[hi, :3, :3], p) + self.transforms[hi, :3, 3]
        return (1.0 - w)[:, None] * a + w[:, None] * b

    def transform_at(self, point: np.ndarray) -> np.ndarray:
        """A rigid 4x4 transform for the neighbourhood of ``point``: rotations slerped, exact at ``point``."""
        p = np.asarray(point, dtype=np.float64).reshape(1, 3)
        lo, hi, w = (v[0] for v in self._bracket(p))
        rots = Rotation.from_matrix(self.transforms[[lo, hi], :3, :3])
        r = Slerp([0.0, 1.0], rots)([w]).as_matrix()[0] if lo != hi else rots[0].as_matrix()
        m = np.eye(4)
        m[:3, :3] = r
        m[:3, 3] = self(p)[0] - r @ p[0]
        return m
