"""Georef stage: the SfM model moved into the row's local metric frame, levelled first.

A tractor row's GNSS positions are nearly collinear, so a free similarity fit to them leaves the roll about
the row axis undetermined (tilt errors up to 175 degrees measured). So:

1. *Level*: the model's up direction, by the first of these that the input allows (``settings.level``
   picks one): the camera's own angle values (``Camera:Pitch``/``Camera:Roll`` XMP tags, the Sequoia's
   IMU) averaged over the images; the ground plane of the sparse points (RANSAC, normal within 30 degrees
   of the cameras' mean up); the camera mount alone (a sideways camera on a tractor has y ~ down). The
   ground plane tilts with the terrain across the row (measured 0.6 degrees here, 1.5 cm at the stocks);
   the IMU does not.
2. *Fit*: scale, yaw and translation (4 DoF) to the GNSS positions, robust (soft-L1 on residuals in units
   of each fix's sigma). Two small tilts about the horizontal axes are fitted too, held to the levelled
   attitude by a prior of ``level_sigma_deg``, except in the directions where the positions pin the tilt
   better than that prior: there the positions alone set it. So the along-row tilt is set by the GNSS
   heights where they are good (RTK); on a track that is no line (a curve, a headland, several rows) the
   roll too, and a levelling degrees off is corrected; on a straight row the roll, which no collinear
   track can see, stays levelled. ``fit.tilt_set_by`` in cameras.json says which (``levelling``,
   ``both``, ``positions``).
3. *Ground control points* (ODM gcp_list.txt), where given, are triangulated in the model from their
   image observations and enter the same fit with their own sigma; three or more that span an area fix
   the full attitude on their own.
4. *Odometry* (``processing.odometry``): where the positions are metre-grade, the images' spacing along the
   row is then corrected to the travelled distance, which SfM's scale drift does not follow: the reported
   camera centres here, the dense points in the dense stage (the model keeps its own consistent poses).
   Where they are RTK-tight (``PRIOR_WARP_MAX_SIGMA_M``), the positions themselves set that spacing
   (:func:`prior_warp`; ``fit.prior_warp``): the bundle adjustment left a model drifting +-4 cm along them.
5. *Twist* (``processing.twist``, setting ``untwist``, off by default): where the images have angle values,
   the model's slow turn about the row, which the levelling's one roll leaves, is taken out image by image
   (``fit.twist``, one per model of a split row; none on a track under 20 m, whose twist they do not resolve).

A row the mapper split into several models (``sfm/models/<k>``) is joined first (:func:`level_models`):
each model levelled on its own and placed by the GNSS step to its nearest image already placed; each
image's ``model`` is then in cameras.json.

Output ``work_dir/georef/``: ``model/`` (the COLMAP model in the local frame), ``cameras.json`` (per image:
name, registered, centre in the geo CRS and local frame, prior and residual, model of a split row; the
transform; the frame).
"""

from __future__ import annotations

import json
import logging
import math
import shutil
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from processing.camera_angles import up_in_camera
from processing.context import MissingInput, StageContext, StageError
from processing.geo import GcpFile, LocalFrame, read_gcp, read_geo, transform, working_crs
from processing.odometry import AlongTrackWarp, along_track_warp, track_direction
from processing.stages.sfm import Prior, join_models, priors_from_geo, read_frame, read_models, resolve_geo
from processing.twist import detwist, imu_twist

logger = logging.getLogger(__name__)


HUBER_K = 3.0  # position residuals beyond this many sigmas are down-weighted
STANDSTILL_MPS = 0.05  # a speed below this is the noise of a standing receiver: counted as 0
TRAVEL_REL_SIGMA = 0.003  # relative accuracy assumed for the distance integrated from GNSS speed
ODOMETRY_MIN_SIGMA_M = 0.10  # camera priors looser than this cannot hold the images' spacing: odometry does
PRIOR_WARP_MAX_SIGMA_M = 0.03  # priors this tight (RTK) set the images' spacing along the row themselves


class GeorefError(StageError):
    """The model cannot be put in the world frame."""


@dataclass
class Similarity:
    """``local = scale * R @ model + t``."""

    scale: float
    R: np.ndarray
    t: np.ndarray

    def apply(self, x: np.ndarray) -> np.ndarray:
        return self.scale * np.asarray(x, float).reshape(-1, 3) @ self.R.T + self.t

    def to_json(self) -> dict[str, Any]:
        return {"scale": self.scale, "rotation": self.R.tolist(), "translation": self.t.tolist()}

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> Similarity:
        return cls(float(d["scale"]), np.array(d["rotation"], float), np.array(d["translation"], float))

    @classmethod
    def identity(cls) -> Similarity:
        return cls(1.0, np.eye(3), np.zeros(3))


# -- levelling --------------------------------------------------------------------------------------------
def camera_centres(rec: Any) -> dict[str, np.ndarray]:
    return {rec.image(i).name: np.asarray(rec.image(i).projection_center(), float) for i in rec.reg_image_ids()}


def mount_up(rec: Any) -> np.ndarray:
    """Mean of the cameras' -y axes in the model frame (OpenCV camera: y points down in the image)."""
    ys = [np.asarray(rec.image(i).cam_from_world().rotation.matrix(), float)[1] for i in rec.reg_image_ids()]
    u = -np.mean(ys, axis=0)
    return u / np.linalg.norm(u)


def imu_up(rec: Any, images_dir: Path) -> tuple[np.ndarray, int] | None:
    """Up of the model from the cameras' angle values: per image, the up in the camera frame
    (``camera_angles.up_in_camera``), taken to the model frame by its pose, averaged."""
    ups = []
    for i in rec.reg_image_ids():
        im = rec.image(i)
        u_cam = up_in_camera(Path(images_dir) / im.name)
        if u_cam is None:
            continue
        R = np.asarray(im.cam_from_world().rotation.matrix(), float)
        ups.append(R.T @ u_cam)
    if len(ups) < 3:
        return None
    u = np.mean(ups, axis=0)
    return u / np.linalg.norm(u), len(ups)


def level(rec: Any, images_dir: Path, method: str = "auto") -> tuple[np.ndarray, dict[str, Any]]:
    """The model's up and how it was found (``method``: auto | imu | ground | mount)."""
    if method not in ("auto", "imu", "ground", "mount"):
        raise GeorefError(f"unknown levelling method {method!r}")
    g_up, info = ground_up(rec) if method in ("auto", "ground", "imu") else (mount_up(rec), {"method": "mount"})
    if method in ("auto", "imu"):
        found = imu_up(rec, images_dir)
        if found is not None:
            up, n = found
            apart = math.degrees(math.acos(min(1.0, float(up @ g_up))))
            info = {**info, "ground_method": info["method"], "method": "imu", "imu_images": n, "imu_vs_ground_deg": apart}
            if apart > 8.0:
                logger.warning("georef: camera angles and ground plane disagree by %.1f deg", apart)
            return up, info
        if method == "imu":
            raise GeorefError("no camera angle values (XMP Camera:Pitch/Roll) in the images")
    return g_up, info


def level_models(parts: list[Any], images_dir: Path, method: str = "auto", priors: dict[str, Prior] | None = None) -> tuple[Any, dict[str, Any]]:
    """The sub-models of a split row joined into one (the first is the largest); returns it, and per model
    the roll and shift applied.

    Each further model is turned about the row's direction to the attitude of the first, a levelling
    (:func:`level`) of each setting it (the positions of a strip leave that roll free), then moved so that
    its image nearest in driving order to one already joined sits where the positions put it relative to
    that one: a receiver's error drifts slowly, so the step between two fixes a few seconds apart is good
    to centimetres where each fix is a metre off."""
    import pycolmap

    priors = priors or {}
    up0 = level(parts[0], images_dir, method)[0]
    every = np.array([c for part in parts for c in camera_centres(part).values()])
    axis = np.linalg.svd(every - every.mean(axis=0))[2][0]  # the row's direction (a short model has none)
    joined = {parts[0].image(i).name: (i, parts[0]) for i in parts[0].reg_image_ids()}
    info: dict[str, Any] = {"images": [p.num_reg_images() for p in parts], "roll_deg": [0.0], "shift_m": [[0.0, 0.0, 0.0]]}
    for part in parts[1:]:
        mean = np.array(list(camera_centres(part).values())).mean(axis=0)
        up = level(part, images_dir, method)[0]
        a, b = up - (up @ axis) * axis, up0 - (up0 @ axis) * axis  # both across the track
        theta = math.atan2(float(np.cross(a, b) @ axis), float(a @ b))
        R = _rotvec(axis * theta)
        part.transform(pycolmap.Sim3d(1.0, pycolmap.Rotation3d(R), mean - R @ mean))  # about its centre
        shift = np.zeros(3)
        mine = [(i, part.image(i).name) for i in part.reg_image_ids() if part.image(i).name in priors]
        theirs = [(i, n) for n, (i, _) in joined.items() if n in priors]
        if mine and theirs:
            (i, ni), (j, nj) = min(((m, t) for m in mine for t in theirs), key=lambda mt: abs(mt[0][0] - mt[1][0]))
            other = joined[nj][1].image(j).projection_center()
            step = np.array(priors[ni].position) - np.array(priors[nj].position)
            shift = other + step - part.image(i).projection_center()
            part.transform(pycolmap.Sim3d(1.0, pycolmap.Rotation3d(np.eye(3)), shift))
        for i in part.reg_image_ids():
            joined.setdefault(part.image(i).name, (i, part))
        info["roll_deg"].append(round(math.degrees(theta), 3))
        info["shift_m"].append([round(float(v), 4) for v in shift])
    logger.info("georef: %d models joined: %s", len(parts), info)
    return join_models(parts), info


def ground_up(rec: Any, *, max_angle_deg: float = 30.0, seed: int = 0) -> tuple[np.ndarray, dict[str, Any]]:
    """Up of the model from the ground plane of its sparse points; falls back to :func:`mount_up`.

    The ground is searched among points below the cameras (along the mount's up), as the plane with most
    inliers whose normal is within ``max_angle_deg`` of that up."""
    u0 = mount_up(rec)
    pts = np.array([p.xyz for p in rec.points3D.values()], float).reshape(-1, 3)
    centres = np.array(list(camera_centres(rec).values()))
    info: dict[str, Any] = {"method": "mount", "mount_up": u0.tolist()}
    if len(pts) < 50 or len(centres) < 2:
        return u0, info
    scale = _model_scale(centres)
    h = (pts - centres.mean(axis=0)) @ u0
    below = pts[h < np.percentile(h, 50)]
    if len(below) < 30:
        return u0, info
    rng = np.random.default_rng(seed)
    thr = 0.03 * scale  # about 3 cm for a metric model of 0.5 m camera spacing
    cos_max = math.cos(math.radians(max_angle_deg))
    best_n, best_inl = None, np.zeros(len(below), bool)
    for _ in range(300):
        a, b, c = below[rng.choice(len(below), 3, replace=False)]
        n = np.cross(b - a, c - a)
        nn = np.linalg.norm(n)
        if nn < 1e-12:
            continue
        n /= nn
        if abs(n @ u0) < cos_max:
            continue
        inl = np.abs((below - a) @ n) < thr
        if inl.sum() > best_inl.sum():
            best_n, best_inl = n, inl
    if best_n is None or best_inl.sum() < max(30, 0.2 * len(below)):
        return u0, info
    q = below[best_inl]
    for _ in range(3):  # refit on inliers (least squares), then re-select
        c = q.mean(axis=0)
        _, _, vt = np.linalg.svd(q - c, full_matrices=False)
        n = vt[2]
        inl = np.abs((below - c) @ n) < thr
        q = below[inl]
    n = n if n @ u0 > 0 else -n
    info.update({"method": "ground", "ground_points": int(len(q)), "ground_tilt_from_mount_deg": math.degrees(math.acos(min(1.0, float(n @ u0))))})
    return n, info


def _model_scale(centres: np.ndarray) -> float:
    """Metres per model unit, roughly: models in the prior frame are metric; else assume 0.5 m spacing."""
    if len(centres) < 2:
        return 1.0
    steps = np.linalg.norm(np.diff(centres, axis=0), axis=1)
    return float(np.median(steps) / 0.5) if np.median(steps) > 0 else 1.0


def rotation_to_z(up: np.ndarray) -> np.ndarray:
    """The smallest rotation taking ``up`` to +z."""
    u = up / np.linalg.norm(up)
    z = np.array([0.0, 0.0, 1.0])
    v = np.cross(u, z)
    s, c = np.linalg.norm(v), float(u @ z)
    if s < 1e-12:
        return np.eye(3) if c > 0 else np.diag([1.0, -1.0, -1.0])
    k = v / s
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    ang = math.atan2(s, c)
    return np.eye(3) + math.sin(ang) * K + (1 - math.cos(ang)) * K @ K


def _rotvec(w: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    return Rotation.from_rotvec(w).as_matrix()


# -- fitting ----------------------------------------------------------------------------------------------
@dataclass
class Observation:
    model: np.ndarray  # (3,)
    world: np.ndarray  # (3,) local frame
    sigma_h: float
    sigma_v: float
    kind: str  # camera | gcp
    name: str


@dataclass
class Travel:
    """The distance the camera travelled along its path (integrated GNSS speed) over the steps
    ``centres[k] -> centres[k + 1]`` for k in ``steps`` (model coordinates, capture order; all steps when
    None): steps across a GNSS dropout are left out rather than bridged."""

    centres: np.ndarray
    distance_m: float
    sigma_m: float
    steps: np.ndarray | None = None
    per_step_m: np.ndarray | None = None  # (N - 1,) distance of each step, NaN where unknown


def fit_levelled(obs: list[Observation], up_model: np.ndarray, *, level_sigma_deg: float = 2.0, travel: Travel | None = None) -> tuple[Similarity, dict[str, Any]]:
    """Robust similarity with a levelled attitude: see the module doc. ``travel`` adds the scale that the
    travelled distance gives (the horizontal length of the camera path must match it).

    The two tilts are held to the levelling by a prior of ``level_sigma_deg``, except in the directions
    where the positions themselves pin the tilt better than that (a curved track, a headland, several
    rows, GCPs that span an area; the along-row tilt of RTK heights): there the positions set it, so a
    levelling that is degrees off does not bend the fit. A straight row cannot see its roll: the
    levelling keeps it."""
    from scipy.optimize import least_squares

    if len(obs) < 2:
        raise GeorefError(f"a fit needs at least 2 positioned points, got {len(obs)}")
    Rl = rotation_to_z(up_model)
    M = np.array([o.model for o in obs]) @ Rl.T  # levelled model coordinates
    W = np.array([o.world for o in obs])
    sig = np.array([[o.sigma_h, o.sigma_h, o.sigma_v] for o in obs])
    s0, theta0 = _initial_4dof(M, W, sig)
    lvl = math.radians(level_sigma_deg)

    def unpack(p: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
        return math.exp(p[0]), _rotvec(np.array([p[2], p[3], 0.0])) @ _rz(p[1]), p[4:7]

    steps = None if travel is None else np.diff(travel.centres @ Rl.T, axis=0)[travel.steps if travel.steps is not None else slice(None)]

    def path_length(s: float, R: np.ndarray) -> float:
        assert steps is not None
        return float(s * np.linalg.norm((steps @ R.T)[:, :2], axis=1).sum())

    weights = np.ones(len(M))  # per observation: Huber weights of the position residuals, refreshed below
    level_rows = np.eye(2) / lvl  # the levelling prior on the tilts, one row per direction it holds

    def residuals(p: np.ndarray) -> np.ndarray:
        s, R, t = unpack(p)
        r = ((s * M @ R.T + t) - W) / sig * np.sqrt(weights)[:, None]
        extra = list(level_rows @ p[2:4])
        if travel is not None:
            extra.append((path_length(s, R) - travel.distance_m) / travel.sigma_m)
        return np.concatenate([r.ravel(), extra])

    def solve(p0: np.ndarray) -> Any:
        # robust only where the data may be wrong: iteratively reweighted (Huber at HUBER_K sigmas) on the
        # positions, the levelling prior and the travelled distance kept quadratic (a robust loss on them
        # let a bent model tilt 31 degrees away from a good levelling)
        nonlocal weights
        for _ in range(4):
            sol = least_squares(residuals, p0, method="trf", x_scale="jac", max_nfev=200)
            p0 = sol.x
            s_, R_, t_ = unpack(sol.x)
            norm = np.linalg.norm(((s_ * M @ R_.T + t_) - W) / sig, axis=1)
            weights = np.where(norm <= HUBER_K, 1.0, HUBER_K / np.maximum(norm, 1e-12))
        return sol

    if travel is not None and steps is not None:  # start from the travelled scale: positions may be metres off
        length0 = np.linalg.norm(steps[:, :2], axis=1).sum()
        s0 = travel.distance_m / length0 if length0 > 0 else s0
    sol = solve(np.array([math.log(s0), theta0, 0.0, 0.0, *(W - s0 * M @ _rz(theta0).T).mean(axis=0)]))
    tilt_sigma, tilt_dirs = _tilt_sigmas(sol.jac[: 3 * len(M)])
    held = tilt_sigma >= lvl  # directions the positions pin no better than the levelling
    if not held.all():
        level_rows = tilt_dirs[:, held].T / lvl
        sol = solve(sol.x)
    s, R, t = unpack(sol.x)
    sim = Similarity(s, R @ Rl, t)
    res = sim.apply(np.array([o.model for o in obs])) - W
    info = {
        "scale": s,
        "yaw_deg": math.degrees(sol.x[1]),
        "tilt_from_level_deg": math.degrees(math.hypot(sol.x[2], sol.x[3])),
        "tilt_set_by": "levelling" if held.all() else "positions" if not held.any() else "both",
        "tilt_sigma_from_positions_deg": [round(math.degrees(x), 4) for x in tilt_sigma],
        "residual_h_median_m": float(np.median(np.linalg.norm(res[:, :2], axis=1))),
        "residual_v_median_m": float(np.median(np.abs(res[:, 2]))),
        "observations": {k: sum(1 for o in obs if o.kind == k) for k in ("camera", "gcp")},
    }
    if travel is not None:
        info["travelled_m"] = travel.distance_m
        info["path_m"] = path_length(s, R)
    return sim, info


def _initial_4dof(M: np.ndarray, W: np.ndarray, sig: np.ndarray) -> tuple[float, float]:
    """Scale and yaw of the levelled model onto the positions: weighted 2D Procrustes with scale."""
    w = 1.0 / sig[:, 0] ** 2
    mc = (w[:, None] * M[:, :2]).sum(0) / w.sum()
    wc = (w[:, None] * W[:, :2]).sum(0) / w.sum()
    a, b = M[:, :2] - mc, W[:, :2] - wc
    cross = (w * (a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0])).sum()
    dot = (w * (a * b).sum(1)).sum()
    spread = (w * (a**2).sum(1)).sum()
    s0 = math.hypot(cross, dot) / spread if spread > 0 else 1.0
    return (s0 if math.isfinite(s0) and s0 > 0 else 1.0), math.atan2(cross, dot)


def _tilt_sigmas(jac: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """How well the positions alone pin the two tilts: from the whitened Jacobian of the position
    residuals (parameters: log scale, yaw, 2 tilts, 3 shifts), the tilts' information with the other
    parameters free (Schur complement); returns its principal directions' sigmas (radians, ascending
    information order) and the directions (columns, in tilt space)."""
    H = jac.T @ jac
    t, o = [2, 3], [0, 1, 4, 5, 6]
    info = H[np.ix_(t, t)] - H[np.ix_(t, o)] @ np.linalg.pinv(H[np.ix_(o, o)]) @ H[np.ix_(o, t)]
    lam, vec = np.linalg.eigh(info)
    return 1.0 / np.sqrt(np.maximum(lam, 1e-300)), vec


def _rz(theta: float) -> np.ndarray:
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


# -- ground control points --------------------------------------------------------------------------------
def triangulate_gcps(rec: Any, gcp: GcpFile, frame: LocalFrame, sigma_m: float = 0.02) -> list[Observation]:
    """Each ground point seen in >= 2 registered images, triangulated in the model (DLT, undistorted)."""
    import cv2

    by_name = {rec.image(i).name: rec.image(i) for i in rec.reg_image_ids()}
    out = []
    for key, observations in gcp.points().items():
        rows = []
        for o in observations:
            im = by_name.get(o.image)
            if im is None:
                continue
            cam = rec.camera(im.camera_id)
            K = np.asarray(cam.calibration_matrix(), float)
            dist = _opencv_dist(cam)
            uv = np.array([[[o.px - 0.5, o.py - 0.5]]], float)  # to OpenCV's pixel centres
            xn = cv2.undistortPoints(uv, _opencv_K(K), dist).reshape(2)
            P = np.asarray(im.cam_from_world().matrix(), float)
            rows.append(xn[0] * P[2] - P[0])
            rows.append(xn[1] * P[2] - P[1])
        if len(rows) < 4:
            logger.info("GCP %s: seen in fewer than 2 registered images", key)
            continue
        _, _, vt = np.linalg.svd(np.array(rows))
        X = vt[-1][:3] / vt[-1][3]
        o0 = observations[0]
        world = transform(np.array([[o0.x, o0.y, o0.z]]), gcp.crs, frame.crs)
        out.append(Observation(X, frame.to_local(world)[0], sigma_m, sigma_m, "gcp", key))
    return out


def _opencv_K(K: np.ndarray) -> np.ndarray:
    K = K.copy()
    K[0, 2] -= 0.5
    K[1, 2] -= 0.5
    return K


def _opencv_dist(cam: Any) -> np.ndarray:
    name = cam.model.name
    p = list(cam.params)
    if name in ("OPENCV", "FULL_OPENCV"):
        return np.array(p[4:], float)
    if name == "SIMPLE_RADIAL":
        return np.array([p[3], 0, 0, 0], float)
    if name == "RADIAL":
        return np.array([p[3], p[4], 0, 0], float)
    return np.zeros(4)


def prior_warp(names: list[str], centres: dict[str, np.ndarray], priors: dict[str, Prior], sim: Similarity) -> AlongTrackWarp | None:
    """The images' spacing along the row set to their positions' where these are RTK-tight: the bundle
    adjustment weighs one position against hundreds of reprojections, and a model's along-row drift of
    +-4 cm over a few metres (measured on a demo's reference pass, whose positions were 1 cm from the truth)
    stays after the similarity fit. ``names`` in driving order; None where too few or not forward."""
    order = [n for n in names if n in centres and n in priors]
    if len(order) < 3:
        return None
    P = np.array([priors[n].position for n in order], float)
    return along_track_warp(sim.apply(np.array([centres[n] for n in order])), np.diff(P @ track_direction(P)))


def travel_of(ctx: StageContext, rec: Any, summary: dict[str, Any]) -> Travel | None:
    """The registered cameras' path and the distance it covered: from the captures' ``distance_m`` (the
    daemon's odometry from GNSS speed) where captures.json has it, else from the speeds in gnss.nmea
    (acquisition folders only); None where neither is there."""
    from processing.geo import parse_time, read_captures, read_nmea, travelled

    caps_path, nmea = ctx.acq_dir / "captures.json", ctx.acq_dir / "gnss.nmea"
    if ctx.images_dir is not None or not caps_path.is_file():
        return None
    try:
        caps = read_captures(caps_path)
    except StageError as err:
        logger.warning("georef: no travelled distance: %s", err)
        return None
    centres = camera_centres(rec)
    order = [c for c in caps if c["rgb"] in centres]
    if len(order) < 3:
        return None
    dist: float | None = None
    kept: np.ndarray | None = None
    per_step_m: np.ndarray | None = None
    if all(isinstance(c.get("distance_m"), int | float) for c in (order[0], order[-1])):
        dist = float(order[-1]["distance_m"]) - float(order[0]["distance_m"])  # the daemon's own odometry
        odo = np.array([c["distance_m"] if isinstance(c.get("distance_m"), int | float) else np.nan for c in order], float)
        per_step_m = np.diff(odo)
    elif nmea.is_file():
        try:
            log = read_nmea(nmea, date=parse_time(caps[0]["time"]).date())
        except StageError as err:
            logger.warning("georef: no travelled distance: %s", err)
            return None
        fixes = [f if f.speed_mps is None or f.speed_mps >= STANDSTILL_MPS else replace(f, speed_mps=0.0) for f in log.fixes]
        # step by step, leaving out the steps with a dropout: bridging one that fell on a stop (speed 0 ->
        # accelerating) counted 0.44 m too many on a 30 m row
        per_step = [travelled(fixes, parse_time(a["time"]), parse_time(b["time"]), max_gap_s=0.5) for a, b in zip(order[:-1], order[1:], strict=True)]
        kept = np.array([k for k, d in enumerate(per_step) if d is not None], int)
        per_step_m = np.array([np.nan if d is None else d for d in per_step], float)
        if len(kept) >= max(2, len(per_step) // 2):
            dist = float(sum(per_step[k] for k in kept))  # type: ignore[misc]
    if dist is None or dist < 1.0:
        return None
    sigma = max(TRAVEL_REL_SIGMA * dist, 0.02)
    return Travel(np.array([centres[c["rgb"]] for c in order]), dist, sigma, kept, per_step_m)


# -- the stage --------------------------------------------------------------------------------------------
def run(ctx: StageContext) -> Path:
    """Level and georeference the SfM model; returns ``work_dir/georef``."""
    import pycolmap

    out = ctx.stage_dir("georef")
    if (out / "cameras.json").is_file() and (out / "model").is_dir():
        logger.info("georef: already done in %s", out)
        return out
    t0 = time.perf_counter()
    sfm_dir = ctx.stage_dir("sfm")
    summary = json.loads((sfm_dir / "summary.json").read_text()) if (sfm_dir / "summary.json").is_file() else {}
    frame = read_frame(sfm_dir)
    geo_path = resolve_geo(ctx)
    priors: dict[str, Prior] = {}
    if geo_path is not None:
        frame_geo, priors = priors_from_geo(read_geo(geo_path))
        if frame is None:
            frame = frame_geo
        elif frame.to_json() != frame_geo.to_json():
            raise GeorefError(f"{geo_path} changed since the sfm stage ran (local frame differs)")
    parts = read_models(sfm_dir)
    method = getattr(ctx.settings, "level", "auto")
    rec, joined = level_models(parts, ctx.images(), method, priors) if len(parts) > 1 else (parts[0], None)
    centres = camera_centres(rec)
    up, level_info = level(rec, ctx.images(), method)
    if joined is not None:
        level_info["models"] = joined
    ctx.report(0.3, "levelled")
    obs = [Observation(c, np.array(priors[n].position), priors[n].sigma_h, priors[n].sigma_v, "camera", n) for n, c in centres.items() if n in priors]
    gcp_path = ctx.gcp_path or (ctx.acq_dir / "gcp_list.txt" if (ctx.acq_dir / "gcp_list.txt").is_file() else None)
    if gcp_path is not None:
        gcp = read_gcp(gcp_path)
        if frame is None:  # ground control only: its points set the frame
            pts = np.array([[o.x, o.y, o.z] for o in gcp.observations])
            crs = working_crs(gcp.crs, pts)
            frame = LocalFrame.around(crs, transform(pts, gcp.crs, crs))
        obs += triangulate_gcps(rec, gcp, frame)
    fit_info: dict[str, Any]
    warp: AlongTrackWarp | None = None
    if frame is not None and len(obs) >= 2:
        sigma = 0.5 if level_info["method"] == "imu" else 2.0  # degrees: how far the fit may tilt the levelling
        travel = travel_of(ctx, rec, summary)
        sim, fit_info = fit_levelled(obs, up, level_sigma_deg=sigma, travel=travel)
        georeferenced = True
        sigma_h = float(np.median([o.sigma_h for o in obs if o.kind == "camera"] or [np.inf]))
        if travel is not None and travel.per_step_m is not None and sigma_h > ODOMETRY_MIN_SIGMA_M:
            warp = along_track_warp(sim.apply(travel.centres), travel.per_step_m)
            if warp is not None:
                fit_info["odometry_warp"] = warp.summary()
        elif sigma_h <= PRIOR_WARP_MAX_SIGMA_M:
            warp = prior_warp(summary.get("registered_names", []), centres, priors, sim)
            if warp is not None:
                fit_info["prior_warp"] = warp.summary()
    else:  # no positions: levelled only, model units
        logger.warning("georef: fewer than 2 positioned images; the model is levelled but not georeferenced")
        sim = Similarity(1.0, rotation_to_z(up), np.zeros(3))
        fit_info = {"observations": {"camera": len(obs)}}
        georeferenced = False
    rec.transform(pycolmap.Sim3d(sim.scale, pycolmap.Rotation3d(sim.R), sim.t))
    model_of: dict[str, int] = {}
    for k, part in enumerate(parts):  # which model of a split row each image is in (an image two posed: the first)
        for i in part.reg_image_ids():
            model_of.setdefault(part.image(i).name, k)
    if georeferenced and level_info["method"] == "imu" and getattr(ctx.settings, "untwist", False):
        for k in range(len(parts)):  # each model levelled on its own: a twist each
            members = {n for n, m in model_of.items() if m == k and n in centres}
            twist = imu_twist(rec, ctx.images(), members)
            if twist is not None:
                detwist(rec, twist, members if len(parts) > 1 else None)
                fit_info.setdefault("twist", []).append(twist.summary())
    tmp = out / "model.part"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    rec.write_binary(str(tmp))
    shutil.rmtree(out / "model", ignore_errors=True)
    tmp.rename(out / "model")
    names = summary.get("registered_names", []) + summary.get("unregistered_names", [])
    names += [n for n in centres if n not in names]
    local = camera_centres(rec)  # levelled, fitted and untwisted: the model as written
    cams = [_camera_entry(n, local, warp, frame if georeferenced else None, priors) for n in names]
    if len(parts) > 1:  # the dense stage pairs images within one model
        for c in cams:
            if c["name"] in model_of:
                c["model"] = model_of[c["name"]]
    doc = {
        "georeferenced": georeferenced,
        "crs": frame.to_json()["crs"] if frame else None,
        "origin": list(frame.origin) if frame else None,
        "transform_model_to_local": sim.to_json(),
        "levelling": level_info,
        "fit": fit_info,
        "odometry_warp": warp.to_json() if warp is not None else None,  # the dense stage moves its points by it
        "registered": len(centres),
        "images": len(names),
        "seconds": time.perf_counter() - t0,
        "cameras": cams,
    }
    (out / "cameras.json.part").write_text(json.dumps(doc, indent=1) + "\n")
    (out / "cameras.json.part").replace(out / "cameras.json")
    logger.info("georef: %s, fit %s", level_info.get("method"), {k: v for k, v in fit_info.items() if k != "observations"})
    ctx.report(1.0, "georeferenced" if georeferenced else "levelled (no positions)")
    return out


def _camera_entry(name: str, centres: dict[str, np.ndarray], warp: AlongTrackWarp | None,
                  frame: LocalFrame | None, priors: dict[str, Prior]) -> dict[str, Any]:
    """One image of cameras.json: its centre in the local frame (``centres``: the written model's; the
    warp's spacing applied), and in the geo CRS when georeferenced."""
    entry: dict[str, Any] = {"name": name, "registered": name in centres}
    if name in centres:
        local = centres[name].reshape(1, 3)
        local = (warp.apply(local) if warp is not None else local)[0]
        entry["center_local"] = local.tolist()
        if frame is not None:
            entry["center"] = frame.to_world(local)[0].tolist()
        if name in priors:
            entry["prior_local"] = list(priors[name].position)
            entry["residual_m"] = float(np.linalg.norm(local - np.array(priors[name].position)))
    return entry


def read_georef(ctx_or_dir: StageContext | Path) -> tuple[Any, dict[str, Any]]:
    """(the levelled local-frame model, cameras.json) of a finished georef stage."""
    import pycolmap

    d = ctx_or_dir.stage_dir("georef") if isinstance(ctx_or_dir, StageContext) else Path(ctx_or_dir)
    if not (d / "cameras.json").is_file():
        raise MissingInput(f"georef stage not done: no {d / 'cameras.json'}")
    return pycolmap.Reconstruction(str(d / "model")), json.loads((d / "cameras.json").read_text())
