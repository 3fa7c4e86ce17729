"""A stock's trunk as a cylinder: its axis (the stock's position) and its diameter (its girth, for vigour).

The dense points of a trunk are a partial arc: the camera lane sees its front only (about half of it,
less where leaves or the neighbour hide it). A centroid of those points sits on the front surface, one
radius towards the lane from the axis; the axis is what the trunk's position is, on any date and from
either side. The fit is geometric (distance of each point to the cylinder's surface), robust (soft-L1
loss, then the points farther than 3 sigma off dropped and the fit done again), with a slightly tilted
axis (trunks lean): the centre line ``c + t * (z - z_mid)`` in the horizontal plane, radius ``r``. A fit
over less than ``MIN_ARC_DEG`` of the round, or with an RMS over ``MAX_RMS_M``, gives no trunk (no diameter).

The trunk is taken in a band of heights above its foot (``BAND_M``, shortened for young stocks), its
position is the axis at the middle of the band: ``TrunkFit.height_m`` above the foot says where, so the
truth can be measured at the same place (``processing.recon_eval.truth_trunk``).

A stock's position (``stock_position``: the map's, and the registration's) is that axis point. Where no
cylinder fits it is estimated at the same height from the trunk's silhouette (the middle of the band's
points along the row, their front pushed back by half their width: ``silhouette``), else it is the side
view's centroid (``centroid``); ``StockPosition.source`` says which.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

BAND_M = (0.08, 0.30)  # heights above the foot taken as trunk: above the soil and grass, below the head
BAND_SHARE = 0.7  # a short trunk: at most this share of the stock's height (the head and arms above)
MIN_POINTS = 30
MIN_ARC_DEG = 120.0  # a flatter arc gives no trustworthy radius (the front half seen is about 180)
MAX_RMS_M = 0.006  # points this far off the surface on average: not one clean trunk (leaves, a neighbour)
MAX_RMS_KNOWN_RADIUS_M = 0.009  # the same with the radius measured otherwise: noise can no longer bend it
RADIUS_RANGE_M = (0.003, 0.15)
NOISE_M = 0.003  # the loss's scale: points closer than this to the surface count fully
MAX_TILT = 0.5  # horizontal offset of the axis per metre of height (27 degrees)
TRIM_SIGMA = 3.0  # points farther off the first fit's surface than this many robust sigmas are dropped


@dataclass
class CylinderFit:
    centre: np.ndarray  # (2,) axis at z_mid, horizontal
    tilt: np.ndarray  # (2,) horizontal axis offset per metre of height
    z_mid: float
    radius: float
    rms_m: float  # of the kept points' distances to the surface
    inliers: int
    arc_deg: float  # angular extent of the kept points about the axis

    def axis_at(self, z: float) -> np.ndarray:
        c = self.centre + self.tilt * (z - self.z_mid)
        return np.array([c[0], c[1], z])


@dataclass
class TrunkFit:
    axis_point: list[float]  # the axis at ``height_m`` above the foot (same frame as the points)
    height_m: float
    band_m: list[float]  # the heights above the foot the fit took
    diameter_m: float
    rms_m: float
    points: int
    arc_deg: float
    tilt: list[float]  # horizontal offset of the axis per metre of height
    diameter_from: str = "points"  # "points" (the cylinder's radius) or "masks" (``processing.trunk_views``)

    def axis_at(self, height_m: float) -> np.ndarray:
        """The axis ``height_m`` above the foot."""
        dz = height_m - self.height_m
        p = np.asarray(self.axis_point, float)
        return np.array([p[0] + self.tilt[0] * dz, p[1] + self.tilt[1] * dz, p[2] + dz])


def _residuals(p: np.ndarray, P: np.ndarray, z_mid: float, radius: float | None = None) -> np.ndarray:
    c = p[:2] + np.outer(P[:, 2] - z_mid, p[2:4])
    return np.hypot(P[:, 0] - c[:, 0], P[:, 1] - c[:, 1]) - (p[4] if radius is None else radius)


def _kasa(xy: np.ndarray) -> tuple[np.ndarray, float] | None:
    """Algebraic circle (centre, radius) through points: the start of the geometric fit."""
    A = np.column_stack([2 * xy, np.ones(len(xy))])
    b = (xy**2).sum(axis=1)
    sol, *_ = np.linalg.lstsq(A, b, rcond=None)
    r2 = sol[2] + sol[0] ** 2 + sol[1] ** 2
    return (sol[:2], float(np.sqrt(r2))) if r2 > 0 and np.isfinite(r2) else None


def _unit2(v: np.ndarray) -> np.ndarray:
    h = np.asarray(v, float)[:2]
    return h / np.linalg.norm(h)


def _arc_deg(P: np.ndarray, fit: np.ndarray, z_mid: float) -> float:
    c = fit[:2] + np.outer(P[:, 2] - z_mid, fit[2:4])
    ang = np.sort(np.arctan2(P[:, 1] - c[:, 1], P[:, 0] - c[:, 0]))
    gaps = np.diff(np.r_[ang, ang[0] + 2 * np.pi])
    return float(np.degrees(2 * np.pi - gaps.max()))


def fit_cylinder(points: np.ndarray, towards: np.ndarray | None = None, *, noise_m: float = NOISE_M,
                 radius: float | None = None) -> CylinderFit | None:  # fmt: skip
    """A near-vertical cylinder through ``points`` (N, 3), z up; None when the points do not make one (too
    few, an arc too flat, a radius out of ``RADIUS_RANGE_M``). ``towards`` (horizontal, towards the camera)
    starts a second fit with the axis behind the points, and rules out an axis in front of them. A
    ``radius`` given (measured otherwise) is kept: only the axis is fitted."""
    if radius is not None:
        return _fit_axis(np.asarray(points, float).reshape(-1, 3), towards, radius, noise_m)
    from scipy.optimize import least_squares

    P = np.asarray(points, float).reshape(-1, 3)
    if len(P) < MIN_POINTS:
        return None
    z_mid = float(np.median(P[:, 2]))
    starts = []
    k = _kasa(P[:, :2])
    if k is not None and k[1] < RADIUS_RANGE_M[1]:
        starts.append(np.r_[k[0], 0.0, 0.0, k[1]])
    if towards is not None:
        v = _unit2(towards)
        r0 = max(0.5 * float(np.ptp(P[:, :2] @ np.array([-v[1], v[0]]))), 0.01)
        starts.append(np.r_[np.median(P[:, :2], axis=0) - v * r0, 0.0, 0.0, r0])
    if not starts:
        return None
    lo = [-np.inf, -np.inf, -MAX_TILT, -MAX_TILT, RADIUS_RANGE_M[0]]
    hi = [np.inf, np.inf, MAX_TILT, MAX_TILT, RADIUS_RANGE_M[1]]
    best = None
    for x0 in starts:
        x0[4] = np.clip(x0[4], RADIUS_RANGE_M[0] * 1.01, RADIUS_RANGE_M[1] * 0.99)
        sol = least_squares(_residuals, x0, bounds=(lo, hi), loss="soft_l1", f_scale=noise_m, args=(P, z_mid))
        if best is None or sol.cost < best.cost:
            best = sol
    assert best is not None
    r = _residuals(best.x, P, z_mid)
    sigma = max(1.4826 * float(np.median(np.abs(r - np.median(r)))), noise_m / 3)
    keep = np.abs(r) < TRIM_SIGMA * sigma
    if keep.sum() < MIN_POINTS:
        return None
    sol = least_squares(_residuals, best.x, bounds=(lo, hi), loss="huber", f_scale=sigma, args=(P[keep], z_mid))
    fit = sol.x
    arc = _arc_deg(P[keep], fit, z_mid)
    radius = float(fit[4])
    rk = _residuals(fit, P[keep], z_mid)
    rms = float(np.sqrt(np.mean(rk**2)))
    if arc < MIN_ARC_DEG or rms > MAX_RMS_M or not RADIUS_RANGE_M[0] * 1.01 < radius < RADIUS_RANGE_M[1] * 0.99:
        return None
    if towards is not None and (P[keep, :2].mean(axis=0) - fit[:2]) @ _unit2(towards) < -0.5 * radius:
        return None  # the axis in front of the surface the camera saw
    return CylinderFit(fit[:2].copy(), fit[2:4].copy(), z_mid, radius, rms, int(keep.sum()), arc)


def _fit_axis(P: np.ndarray, towards: np.ndarray | None, radius: float, noise_m: float) -> CylinderFit | None:
    """The axis of a cylinder of known ``radius`` through ``P``: robust as ``fit_cylinder``, the start one
    radius behind the points' middle (away from ``towards``) or at their circle's centre."""
    from scipy.optimize import least_squares

    if len(P) < MIN_POINTS:
        return None
    z_mid = float(np.median(P[:, 2]))
    mid = np.median(P[:, :2], axis=0)
    if towards is not None:
        start = mid - _unit2(towards) * radius
    else:
        k = _kasa(P[:, :2])
        start = k[0] if k is not None else mid
    lo, hi = [-np.inf, -np.inf, -MAX_TILT, -MAX_TILT], [np.inf, np.inf, MAX_TILT, MAX_TILT]
    sol = least_squares(_residuals, np.r_[start, 0.0, 0.0], bounds=(lo, hi), loss="soft_l1", f_scale=noise_m, args=(P, z_mid, radius))
    r = _residuals(sol.x, P, z_mid, radius)
    sigma = max(1.4826 * float(np.median(np.abs(r - np.median(r)))), noise_m / 3)
    keep = np.abs(r) < TRIM_SIGMA * sigma
    if keep.sum() < MIN_POINTS:
        return None
    sol = least_squares(_residuals, sol.x, bounds=(lo, hi), loss="huber", f_scale=sigma, args=(P[keep], z_mid, radius))
    rk = _residuals(sol.x, P[keep], z_mid, radius)
    rms = float(np.sqrt(np.mean(rk**2)))
    if rms > MAX_RMS_KNOWN_RADIUS_M:
        return None
    if towards is not None and (P[keep, :2].mean(axis=0) - sol.x[:2]) @ _unit2(towards) < -0.5 * radius:
        return None
    return CylinderFit(sol.x[:2].copy(), sol.x[2:4].copy(), z_mid, radius, rms, int(keep.sum()), _arc_deg(P[keep], np.r_[sol.x, radius], z_mid))


def trunk_band(height_m: float) -> tuple[float, float]:
    """Heights above the foot taken as the trunk of a stock ``height_m`` tall."""
    return BAND_M[0], max(BAND_M[0] + 0.05, min(BAND_M[1], BAND_SHARE * height_m))


def fit_trunk(points: np.ndarray, foot_z: float, height_m: float, towards: np.ndarray | None = None, *,
              radius: float | None = None) -> TrunkFit | None:  # fmt: skip
    """The trunk of one stock from its dense points (z up, ``foot_z`` its foot): None where no cylinder fits.
    With ``radius`` (from the masks, ``processing.trunk_views``) only the axis is fitted."""
    P = np.asarray(points, float).reshape(-1, 3)
    lo, hi = trunk_band(height_m)
    band = P[(P[:, 2] >= foot_z + lo) & (P[:, 2] <= foot_z + hi)]
    fit = fit_cylinder(band, towards, radius=radius)
    if fit is None:
        return None
    h = 0.5 * (lo + hi)
    return TrunkFit(fit.axis_at(foot_z + h).tolist(), round(h, 4), [round(lo, 4), round(hi, 4)], 2 * fit.radius, fit.rms_m,
                    fit.inliers, round(fit.arc_deg, 1), [float(v) for v in fit.tilt], "points" if radius is None else "masks")  # fmt: skip


def band_spread(points: np.ndarray, foot_z: float, height_m: float, towards: np.ndarray | None) -> float | None:
    """How wide the trunk's points spread across the line of sight (5th to 95th percentile), in its band."""
    if towards is None:
        return None
    P = np.asarray(points, float).reshape(-1, 3)
    lo, hi = trunk_band(height_m)
    band = P[(P[:, 2] >= foot_z + lo) & (P[:, 2] <= foot_z + hi)]
    if len(band) < MIN_SILHOUETTE_POINTS:
        return None
    v = _unit2(towards)
    s = band[:, :2] @ np.array([-v[1], v[0]])
    return float(np.ptp(np.percentile(s, [5, 95])))


@dataclass
class StockPosition:
    xyz: list[float]  # same frame as the points
    source: str  # "axis" (the cylinder fit), "silhouette" (no cylinder: the band's width) or "centroid"
    height_m: float | None  # above the foot; None for a centroid


SILHOUETTE_SLICE_M = 0.05  # the silhouette is read within this of the position's height (a leaning trunk)
MIN_SILHOUETTE_POINTS = 20


def stock_position(points: np.ndarray, foot_z: float, height_m: float, towards: np.ndarray | None,
                   fit: TrunkFit | None, centroid: np.ndarray, radius: float | None = None) -> StockPosition:
    """Where a stock stands: its trunk's axis at ``fit.height_m`` above the foot; without a fit, the axis
    as the silhouette shows it at the band's middle height (needs ``towards``, the lane; ``radius``, measured
    on the masks, pushes its front back, else half the points' width); else ``centroid``."""
    if fit is not None:
        return StockPosition([float(v) for v in fit.axis_point], "axis", fit.height_m)
    lo, hi = trunk_band(height_m)
    h = round(0.5 * (lo + hi), 4)
    P = np.asarray(points, float).reshape(-1, 3)
    band = P[(P[:, 2] >= foot_z + lo) & (P[:, 2] <= foot_z + hi)]
    near = band[np.abs(band[:, 2] - foot_z - h) <= SILHOUETTE_SLICE_M]
    xy = silhouette_axis(near if len(near) >= MIN_SILHOUETTE_POINTS else band, towards, radius)
    if xy is None:
        return StockPosition([float(v) for v in centroid], "centroid", None)
    return StockPosition([float(xy[0]), float(xy[1]), foot_z + h], "silhouette", h)


def silhouette_axis(points: np.ndarray, towards: np.ndarray | None, radius: float | None = None) -> np.ndarray | None:
    """The axis (x, y) of a trunk seen from ``towards`` as the points' outline shows it: the middle of their
    spread across the line of sight, their front there pushed back by ``radius`` or half that spread (a round
    trunk); None without ``towards`` or with too few points."""
    if towards is None or len(points) < MIN_SILHOUETTE_POINTS:
        return None
    v = _unit2(towards)
    w = np.array([-v[1], v[0]])
    s, d = points[:, :2] @ w, points[:, :2] @ v
    s_lo, s_hi = np.percentile(s, [5, 95])
    r = float(np.clip(0.5 * (s_hi - s_lo) if radius is None else radius, *RADIUS_RANGE_M))
    mid = 0.5 * (s_lo + s_hi)
    front = d[np.abs(s - mid) <= 0.5 * r]
    if len(front) < 3:
        return None
    return (mid * w + (float(np.percentile(front, 90)) - r) * v).astype(float)
