"""The RGB's rolling shutter in the dense triangulation: each image row seen from where the camera was.

The Sequoia's RGB reads its rows top to bottom over ``Camera:LineReadoutTime`` (47.5 ms on the real
camera): row ``v`` of an image ``H`` rows high is exposed at ``t + (v / (H - 1) - 0.5) * readout``, ``t``
the capture's time, taken at the middle row (no document says which row the Sequoia's timestamp names; SfM
fits one pose per image to features spread over all its rows, i.e. about the middle row's, and a constant
offset of the timestamp would only move the GNSS fit along the row). At 1.5 m/s the camera moves 7 cm
during one readout, so a point seen in row ``v`` is seen from ``C + velocity * dt(v)``: triangulated from
the image's one pose it is off by that shift (trunks lean along the row by up to ~3.5 cm at the frame's top
and bottom), triangulated from the row's own centre it is not.

The velocity of each view: its neighbours' model centres over the capture times (forward and backward
differences weighted by the inverse of their time gaps, so a stop between two frames counts little).
Rotation during the readout (the mount's 5-15 Hz vibration, a few tenths of a degree) cannot be seen from
frames 0.3 s apart and is left alone.
"""

from __future__ import annotations

import datetime as dt
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from processing.twoview import View, _rows, _world_rays

logger = logging.getLogger(__name__)

MIN_POINTS = 40  # observations a view needs for its rates to be fitted
KNOTS = 7  # row times of a readout at which a view's turn is fitted (a 15 Hz vibration: 8 per period)
POSE_SIGMA = (np.radians(1.0), 0.05)  # how far the adjustment may turn a row or move a view from the SfM's (rad, m)
OUTLIER_PX = 2.0  # observations off by more (or 3x the median) are left out of the next round

__all__ = ["RowMotion", "raw_rows", "readout_of", "row_motion", "view_velocities"]


@dataclass
class RowMotion:
    """Per view (in the dense stage's order) its camera's velocity (local frame, metres per second of the
    capture clock), how it turned during the readout (``turns``: rotation vectors in the camera frame at
    ``KNOTS`` row times spread evenly over the readout, linear between them: the mount's vibration, 5-15 Hz,
    is no constant rate over 47.5 ms) and the readout time of its images (seconds of the same clock). Row
    time ``dt``: the camera centre is ``C + velocity dt`` and ``X_cam = (I + [turn(dt)]x) R (X - C -
    velocity dt)``."""

    readout_s: float
    velocity: np.ndarray  # (n_views, 3)
    turns: np.ndarray | None = None  # (n_views, KNOTS, 3); None: no rotation during the readout

    def weights(self, dt_: np.ndarray) -> np.ndarray:
        """(N, KNOTS) linear interpolation weights of row times over the knots."""
        return _hat(dt_, self.readout_s)

    def row_time(self, view: View, xy: np.ndarray) -> np.ndarray:
        """(N,) seconds from the middle row to the rows of (undistorted, dense-resolution) pixels ``xy``."""
        return (raw_rows(view, xy) / max(view.size[1] - 1, 1) - 0.5) * self.readout_s

    def shift(self, i: int, view: View, xy: np.ndarray) -> np.ndarray:
        """(N, 3): where view ``i``'s camera centre was, relative to its pose, when the rows of its
        pixels ``xy`` were read."""
        return self.row_time(view, xy)[:, None] * self.velocity[i][None, :]

    def turn(self, i: int, view: View, xy: np.ndarray) -> np.ndarray | None:
        """(N, 3) rotation vectors (camera frame) of view ``i`` at the rows of ``xy``; None without turns."""
        if self.turns is None:
            return None
        return self.weights(self.row_time(view, xy)) @ self.turns[i]

    def project_through(self, i: int, view: View, X: np.ndarray, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pixels and depths of ``X`` seen by the camera of view ``i`` at the rows of pixels ``xy``."""
        xc = _rows(X - self.shift(i, view, xy), view.R) + view.t
        w = self.turn(i, view, xy)
        if w is not None:
            xc = xc + np.cross(w, xc)
        uv = _rows(xc, view.K)
        return uv[:, :2] / uv[:, 2:3], xc[:, 2]

    def epipolar(self, ia: int, a: View, ib: int, b: View, xa: np.ndarray, xb: np.ndarray) -> np.ndarray:
        """Distance (pixels of b) of ``xb`` from the epipolar line of ``xa``, each pair of pixels with
        the row poses that read them (a global-shutter F misses a vibrating camera's rows by pixels)."""
        wb = self.turn(ib, b, xb)
        da = _rows(_world_rays(a, xa, self.turn(ia, a, xa)), b.R)
        base = _rows((a.centre + self.shift(ia, a, xa)) - (b.centre + self.shift(ib, b, xb)), b.R)
        if wb is not None:
            da, base = da + np.cross(wb, da), base + np.cross(wb, base)
        line = _rows(np.cross(base, da), np.linalg.inv(b.K).T)
        hb = np.column_stack([xb, np.ones(len(xb))])
        return np.abs((line * hb).sum(1)) / np.maximum(np.hypot(line[:, 0], line[:, 1]), 1e-12)

    def project(self, i: int, view: View, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pixels and depths of ``X`` in view ``i`` seen by the rows that see them (fixed-point steps:
        the camera moves along the rows, so a row barely changes)."""
        uv, _ = view.project(X)
        for _ in range(2):
            uv, z = self.project_through(i, view, X, uv)
        return uv, z


def _hat(dt_: np.ndarray, readout: float) -> np.ndarray:
    pos = np.clip((np.asarray(dt_, float) / max(readout, 1e-9) + 0.5) * (KNOTS - 1), 0, KNOTS - 1)
    return np.maximum(0.0, 1.0 - np.abs(pos[:, None] - np.arange(KNOTS)[None, :]))


def raw_rows(view: View, xy: np.ndarray) -> np.ndarray:
    """The sensor rows (image as read, at the dense resolution) of undistorted pixels ``xy``."""
    if not len(xy) or not np.any(view.dist):
        return np.asarray(xy, float)[:, 1] if len(xy) else np.zeros(0)
    import cv2

    K = view.K
    n = np.column_stack([(xy[:, 0] - K[0, 2]) / K[0, 0], (xy[:, 1] - K[1, 2]) / K[1, 1], np.ones(len(xy))])
    px, _ = cv2.projectPoints(n.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), K, np.asarray(view.dist, float))
    return px.reshape(-1, 2)[:, 1].astype(np.float64)


def view_velocities(centres: np.ndarray, times: list[dt.datetime | None]) -> np.ndarray:
    """(n, 3) velocity of each camera from its neighbours' centres and capture times; zero where a view
    has no time or no neighbour with one."""
    n = len(centres)
    out = np.zeros((n, 3))
    secs = [None if t is None else t.timestamp() for t in times]
    for k in range(n):
        num, den = np.zeros(3), 0.0
        for j in (k - 1, k + 1):
            if not 0 <= j < n or secs[k] is None or secs[j] is None:
                continue
            gap = secs[j] - secs[k]  # type: ignore[operator]
            if abs(gap) < 1e-3:
                continue
            w = 1.0 / abs(gap)
            num += w * (centres[j] - centres[k]) / gap
            den += w
        if den > 0:
            out[k] = num / den
    return out


def readout_of(image: Path) -> float | None:
    """``Camera:LineReadoutTime`` of an RGB image in seconds; None where the tag is missing or 0."""
    from processing.sequoia_meta import read_xmp_tags

    try:
        text = read_xmp_tags(image).get("LineReadoutTime", "")
        us = float(text.split(",")[0]) if text else 0.0
    except (OSError, ValueError) as err:
        logger.warning("rolling shutter: cannot read LineReadoutTime of %s (%s)", image.name, err)
        return None
    return us * 1e-6 if us > 0 else None


def observations(rec: Any, view: View) -> tuple[np.ndarray, np.ndarray]:
    """The SfM's observations in ``view``'s image: (undistorted pixels at the dense resolution (N, 2),
    their 3D point ids (N,))."""
    import cv2

    im = next((rec.image(i) for i in rec.reg_image_ids() if rec.image(i).name == view.name), None)
    obs = [] if im is None else [(p.xy, p.point3D_id) for p in im.points2D if p.has_point3D()]
    if im is None or not obs:
        return np.zeros((0, 2)), np.zeros(0, np.int64)
    s = view.size[0] / rec.camera(im.camera_id).width
    xy = np.array([o[0] for o in obs], float) * s - 0.5  # COLMAP's pixel convention -> OpenCV's, dense size
    if np.any(view.dist):
        xy = cv2.undistortPoints(xy.reshape(-1, 1, 2), view.K, np.asarray(view.dist, float), P=view.K).reshape(-1, 2)
    return xy, np.array([o[1] for o in obs], np.int64)


@dataclass
class _Obs:
    view: np.ndarray  # (M,) view index
    point: np.ndarray  # (M,) index into the points
    xy: np.ndarray  # (M, 2) undistorted dense pixels
    dt: np.ndarray  # (M,) row time
    ok: np.ndarray  # (M,) bool: not an outlier


def _gather(rec: Any, views: list[View], motion: RowMotion) -> tuple[_Obs, np.ndarray]:
    per = [observations(rec, v) for v in views]
    ids = np.concatenate([p[1] for p in per]) if per else np.zeros(0, np.int64)
    uniq, point = np.unique(ids, return_inverse=True)
    xy = np.concatenate([p[0] for p in per]) if per else np.zeros((0, 2))
    vi = np.concatenate([np.full(len(p[1]), i) for i, p in enumerate(per)]) if per else np.zeros(0, int)
    dt_ = np.concatenate([motion.row_time(v, p[0]) if len(p[0]) else np.zeros(0) for v, p in zip(views, per, strict=True)])
    X = np.array([rec.points3D[int(k)].xyz for k in uniq], float).reshape(-1, 3)
    return _Obs(vi, point, xy, dt_, np.ones(len(vi), bool)), X


def _project_rows(R: np.ndarray, C: np.ndarray, K: np.ndarray, v: np.ndarray, turn: np.ndarray | None, X: np.ndarray,
                  dt_: np.ndarray) -> np.ndarray:
    xc = _rows(X - C - dt_[:, None] * v, R)
    if turn is not None:
        xc = xc + np.cross(turn, xc)
    uv = _rows(xc, K)
    return uv[:, :2] / uv[:, 2:3]


def _fit_view(view: View, v: np.ndarray, readout: float, xy: np.ndarray, X: np.ndarray, dt_: np.ndarray) -> np.ndarray:
    """(turn knots (KNOTS * 3), d_centre (3)) of one view against fixed points: how it turned during the
    readout (the middle knot nudges the SfM's rotation) and its centre nudged, held near the SfM's pose by
    ``POSE_SIGMA``; the velocity is the neighbours'."""
    from scipy.optimize import least_squares

    C0 = view.centre
    W = _hat(dt_, readout)

    def residuals(p: np.ndarray) -> np.ndarray:
        turn = W @ p[: 3 * KNOTS].reshape(KNOTS, 3)
        res = (_project_rows(view.R, C0 + p[-3:], view.K, v, turn, X, dt_) - xy).ravel()
        return np.concatenate([res, p[: 3 * KNOTS] / POSE_SIGMA[0], p[-3:] / POSE_SIGMA[1]])

    prior = np.diag(np.r_[np.full(3 * KNOTS, 1.0 / POSE_SIGMA[0]), np.full(3, 1.0 / POSE_SIGMA[1])])

    def jacobian(p: np.ndarray) -> np.ndarray:
        return np.vstack([_jacobian_rows(view.R, C0 + p[-3:], view.K, v, W, p[: 3 * KNOTS].reshape(KNOTS, 3), X, dt_), prior])

    return least_squares(residuals, np.zeros(3 * KNOTS + 3), jac=jacobian, loss="soft_l1", f_scale=1.0, max_nfev=20).x


def _skew(a: np.ndarray) -> np.ndarray:
    """(N, 3, 3) cross-product matrices of (N, 3) vectors."""
    S = np.zeros((len(a), 3, 3))
    S[:, 0, 1], S[:, 0, 2], S[:, 1, 2] = -a[:, 2], a[:, 1], -a[:, 0]
    S[:, 1, 0], S[:, 2, 0], S[:, 2, 1] = a[:, 2], -a[:, 1], a[:, 0]
    return S


def _jacobian_rows(R: np.ndarray, C: np.ndarray, K: np.ndarray, v: np.ndarray, W: np.ndarray, knots: np.ndarray,
                   X: np.ndarray, dt_: np.ndarray) -> np.ndarray:
    """(2M, 3 KNOTS + 3) derivatives of ``_project_rows``' pixels (u, v interleaved, as ``residuals``
    ravels them) by the turn knots and the centre (the 62-image bench row's refinement: 3.8 CPU s by finite
    differences, 1.3 with these, the same poses)."""
    turn = W @ knots
    xc = _rows(X - C - dt_[:, None] * v, R)
    xt = xc + np.cross(turn, xc)
    uv = _rows(xt, K)
    pix = uv[:, :2] / uv[:, 2:3]
    D = (K[None, :2, :] - pix[:, :, None] * K[None, 2:3, :]) / uv[:, 2, None, None]  # (M, 2, 3): d pixel / d xt
    d_turn = D @ -_skew(xc)  # d xt / d turn = -[xc]x
    d_knots = (d_turn[:, :, None, :] * W[:, None, :, None]).reshape(len(X), 2, 3 * KNOTS)
    d_centre = D @ -((np.eye(3)[None] + _skew(turn)) @ R)
    return np.concatenate([d_knots, d_centre], axis=2).reshape(2 * len(X), 3 * KNOTS + 3)


def _triangulate(views: list[View], motion: RowMotion, obs: _Obs, n_points: int) -> tuple[np.ndarray, np.ndarray]:
    """Each point from all its kept observations' row rays (least squares over rays); (X, enough)."""
    sel = np.flatnonzero(obs.ok)
    o = np.empty((len(sel), 3))
    d = np.empty((len(sel), 3))
    for i, v in enumerate(views):
        m = obs.view[sel] == i
        if not m.any():
            continue
        w = None if motion.turns is None else motion.weights(obs.dt[sel][m]) @ motion.turns[i]
        d[m] = _world_rays(v, obs.xy[sel][m], w)
        o[m] = v.centre + obs.dt[sel][m][:, None] * motion.velocity[i]
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    P = np.eye(3)[None] - d[:, :, None] * d[:, None, :]  # (M, 3, 3) projector off each ray
    A = np.zeros((n_points, 3, 3))
    b = np.zeros((n_points, 3))
    np.add.at(A, obs.point[sel], P)
    np.add.at(b, obs.point[sel], np.einsum("mij,mj->mi", P, o))
    count = np.bincount(obs.point[sel], minlength=n_points)
    enough = (count >= 2) & (np.abs(np.linalg.det(A)) > 1e-9)
    X = np.zeros((n_points, 3))
    X[enough] = np.linalg.solve(A[enough], b[enough][:, :, None])[:, :, 0]
    return X, enough


def refine(rec: Any, views: list[View], motion: RowMotion, rounds: int = 3) -> tuple[RowMotion, float, float]:
    """A rolling-shutter bundle adjustment of the SfM's sparse model by alternation: each view's pose
    nudged and its rotation rate fitted against the points, then the points re-triangulated from the row
    rays; the velocities stay the neighbours' (the images alone see a static camera in a sheared world as
    well as a moving one in the true world). ``views`` are updated in place; returns the motion with its
    rotation rates and the observations' median residual (px) before and after."""
    obs, X = _gather(rec, views, motion)
    if len(obs.view) < MIN_POINTS:
        return motion, float("nan"), float("nan")
    turns = np.zeros((len(views), KNOTS, 3))
    out = RowMotion(motion.readout_s, motion.velocity, turns)
    before = after = float("nan")
    # the SfM's points first: from the row rays of the known velocities (a rotation rate fitted against the
    # points as they are would mimic that motion: they lean the way a static camera sees them)
    X, enough = _triangulate(views, out, obs, len(X))
    for r in range(rounds + 1):
        res = np.full(len(obs.view), np.inf)
        for i, v in enumerate(views):
            m = np.flatnonzero((obs.view == i) & enough[obs.point])
            if len(m):
                res[m] = np.hypot(*(_project_rows(v.R, v.centre, v.K, motion.velocity[i], out.weights(obs.dt[m]) @ turns[i],
                                                  X[obs.point[m]], obs.dt[m]) - obs.xy[m]).T)
        if r == 0:
            before = float(np.median(res[np.isfinite(res)]))
        after = float(np.median(res[np.isfinite(res)]))
        if r == rounds:
            break
        obs.ok = res < max(OUTLIER_PX, 3 * after)
        for i, v in enumerate(views):
            m = np.flatnonzero((obs.view == i) & obs.ok)
            if len(m) < MIN_POINTS or np.ptp(obs.dt[m]) < 0.3 * motion.readout_s:
                continue
            p = _fit_view(v, motion.velocity[i], motion.readout_s, obs.xy[m], X[obs.point[m]], obs.dt[m])
            v.t = -v.R @ (v.centre + p[-3:])
            turns[i] = p[: 3 * KNOTS].reshape(KNOTS, 3)
        X, enough = _triangulate(views, out, obs, len(X))
    return out, before, after


def row_motion(captures: Path, images: Path, views: list[View], rec: Any = None) -> RowMotion | None:
    """The rolling shutter of ``views`` (driving order): readout from the first image's XMP, velocities
    from the views' centres and the capture times in ``captures`` (captures.json), then, with the SfM
    model ``rec``, each view's angular velocity and velocity fitted to its observations (``fit_rates``);
    None, with the reason logged, where the readout or the times are missing (a global shutter, or any
    photo set)."""
    from processing.geo import GeoError, parse_time, read_captures

    if not views:
        return None
    readout = readout_of(images / views[0].name)
    if readout is None:
        logger.info("rolling shutter: %s has no LineReadoutTime: global shutter", views[0].name)
        return None
    try:
        caps = read_captures(captures) if captures.is_file() else []
    except GeoError as err:
        logger.warning("rolling shutter not corrected: %s", err)
        return None
    when = {c["rgb"]: parse_time(c["time"]) for c in caps}
    times = [when.get(v.name) for v in views]
    if sum(t is not None for t in times) < 2:
        logger.warning("rolling shutter not corrected: no capture times for the images (%s)", captures)
        return None
    motion = RowMotion(readout, view_velocities(np.array([v.centre for v in views]), times))
    speed = np.linalg.norm(motion.velocity, axis=1)
    logger.info("rolling shutter: readout %.1f ms, camera speed median %.2f m/s (model units per clock s): rows "
                "up to %.1f cm off the image's pose", readout * 1e3, float(np.median(speed)),
                50 * readout * float(np.max(speed, initial=0.0)))
    if rec is None:
        return motion
    motion, before, after = refine(rec, views, motion)
    turn = np.degrees(np.linalg.norm(np.ptp(motion.turns, axis=1), axis=1)) if motion.turns is not None else np.zeros(1)
    logger.info("rolling shutter: bundle adjustment of the row poses: rotation during the readout median %.3f deg "
                "(max %.3f), observations' median residual %.2f -> %.2f px", float(np.median(turn)),
                float(np.max(turn, initial=0.0)), before, after)
    return motion
