"""Dense stage: 3D points of the stock pixels, on the CPU (pycolmap's patch-match needs CUDA).

For each pair of neighbouring posed images (driving order) at ``settings.dense_image_size``:

1. a prior plane for the stocks: the vertical plane of the nearest row (from the sparse SfM points on
   stock pixels; else a fronto-parallel plane at their median depth); the second image is warped onto the
   first by that plane's homography, so the optical flow left to find is small (a 0.5 m step at 1.5 m
   from the row is a 190-px disparity at 800 px) and the row behind, 2.2 m further, is not matched;
2. DIS optical flow both ways (OpenCV, finest scale 0), the background greyed out (it lies at another
   depth and would drag thin trunks along), computed only in boxes around the first image's stock pixels
   (stocks cover ~4 % of a frame) and read at those pixels;
3. checks: forward-backward (< ``FB_PX``), same-stock (the flow lands on a stock pixel of the second
   image's mask), epipolar (< ``EPI_PX`` from the line of the known poses);
4. midpoint triangulation, kept if in front of both cameras, reprojecting within ``REPROJ_PX`` and with a
   triangulation angle of at least ``MIN_ANGLE_DEG``;
5. multi-view consistency: the point's depth must agree (within ``MV_REL`` of the depth) with the depth
   map another pair gives in one of the views k-1..k+2: a third view agrees (two-view points have 0.6 %
   outliers beyond 5 cm; confirmed ones 0.02 %).

With a rolling shutter (the RGB's ``Camera:LineReadoutTime``; ``settings.rolling_shutter`` true, the
default) each pixel's ray leaves from its row's camera (``processing.rolling_shutter``: velocities from the
neighbouring frames, a row-pose adjustment of the sparse model), the epipolar, reprojection and depth checks
use the row poses, with ``RS_SLACK`` times the thresholds.

Without masks (``ctx.all_pixels``) every pixel is used (any photo set). Points are in the local frame of
the georef stage; ``dense/points.ply`` holds them in the geo CRS (double), with the source view per point.
"""

from __future__ import annotations

import json
import logging
import time
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from processing.context import MissingInput, StageContext, StageError
from processing.geo import LocalFrame
from processing.odometry import warp_of
from processing.plyio import write_ply
from processing.rolling_shutter import RowMotion, row_motion
from processing.stages.georef import _opencv_dist, read_georef
from processing.stages.sfm import read_scaled
from processing.threads import limit_blas
from processing.twoview import View, _apply_h, _rows, epipolar_distance, fundamental, triangulate_midpoint

logger = logging.getLogger(__name__)

FB_PX = 1.0  # 0.75 / 1 / 1 px lose 7 % of the stock surface and no outliers (the third view removes them)
EPI_PX = 1.5
REPROJ_PX = 1.5
MV_REL = 0.01  # depth agreement with a third view, relative to the depth
MV_MIN_M = 0.005
MIN_ANGLE_DEG = 1.5
ISOLATED_SHARE = 0.25  # a pair whose neighbours have fewer points than this share of its own stands alone
MAX_DEPTH_M = 8.0
ROW_PLANE_VIEWS = 40  # views whose sparse stock points find the row's plane (evenly spread along the row)
# with a rolling shutter the row poses are fitted (processing.rolling_shutter), not known: the mount's
# vibration leaves 1-5 px the checks would read as mismatches, most in the top rows the sparse model hardly
# sees (6 m row, bench/rolling_shutter.py, stock centroids median / p95 and dense points: x2 4.1 / 26 cm,
# 82k; x3 4.0 / 10 cm, 98k; global shutter 4.1 / 8.8 cm, 103k; in dev runs: x1 12.6 / 36 cm, 56k; x4 3.9 /
# 5.7 cm, 104k, looser still keeps more of what the flow's own checks passed, outliers included)
RS_SLACK = 3.0


class DenseError(StageError):
    """Dense points could not be made."""


@dataclass
class Frame:
    view: View
    gray: np.ndarray
    color: np.ndarray
    mask: np.ndarray  # bool
    plane: tuple[np.ndarray, float]  # prior plane in this camera's frame: n . X_cam = d


@dataclass
class PairFlow:
    a: int  # index of the first view
    b: int
    H: np.ndarray  # 3x3: pixel of a -> pixel of b on the prior plane
    fwd: np.ndarray  # (h, w, 2) flow from a to b warped onto a
    bwd: np.ndarray  # (h, w, 2) flow from warped b back to a


@dataclass
class PairPoints:
    a: int
    b: int
    X: np.ndarray  # (N, 3)
    xa: np.ndarray  # (N, 2) pixels of a
    xb: np.ndarray
    za: np.ndarray  # depth in a
    zb: np.ndarray
    depth_a: np.ndarray  # (h, w) depth map of these points on a's grid (nan where none)
    depth_b: np.ndarray  # on b's grid
    rgb: np.ndarray  # (N, 3) uint8 colour in a


def _sample(field: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Bilinear samples of a (h, w, 2) field at float pixel positions (clamped at the border)."""
    import cv2

    n = len(xy)
    cols = 1024  # remap wants maps under 32767 rows and columns
    rows = max(1, -(-n // cols))
    flat = np.zeros((rows * cols, 2), np.float32)
    flat[:n] = xy
    m = flat.reshape(rows, cols, 2)
    out = cv2.remap(field, m[..., 0], m[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return out.reshape(-1, 2)[:n].astype(np.float64)


# -- inputs -----------------------------------------------------------------------------------------------
def resolve_masks(ctx: StageContext) -> Path | None:
    if ctx.all_pixels:
        return None
    for cand in (ctx.masks_dir, ctx.stage_dir("detect") / "masks"):
        if cand is not None and Path(cand).is_dir():
            return Path(cand)
    raise MissingInput("no stock masks: run the detect stage, pass masks, or reconstruct all pixels")


def mask_path(masks: Path, image_name: str) -> Path:
    """COLMAP's convention (``NAME.JPG.png``), or the image's stem with ``.png``."""
    p = masks / (image_name + ".png")
    return p if p.is_file() else masks / (Path(image_name).stem + ".png")


def make_views(rec: Any, names: list[str], long_side: int) -> list[View]:
    """The registered views in ``names`` order, intrinsics scaled to ``long_side``, with their sparse points."""
    by_name = {rec.image(i).name: rec.image(i) for i in rec.reg_image_ids()}
    pts = rec.points3D
    views = []
    for n in names:
        im = by_name.get(n)
        if im is None:
            continue
        cam = rec.camera(im.camera_id)
        s = min(1.0, long_side / max(cam.width, cam.height))
        K = np.asarray(cam.calibration_matrix(), float).copy()
        K[:2] *= s
        K[0, 2] -= 0.5
        K[1, 2] -= 0.5
        T = np.asarray(im.cam_from_world().matrix(), float)
        v = View(n, K, T[:, :3], T[:, 3], (round(cam.width * s), round(cam.height * s)), _opencv_dist(cam))
        ids = [p.point3D_id for p in im.points2D if p.has_point3D()]
        if ids:
            uv, z = v.project(np.array([pts[i].xyz for i in ids]))
            ok = z > 0
            v.sparse = np.column_stack([uv[ok], z[ok]])
        views.append(v)
    return views


def row_plane(views: list[View], masks: Path | None) -> tuple[np.ndarray, float] | None:
    """The vertical plane of the nearest row of stocks, ``(n, delta)`` with ``n . X = delta`` (local
    frame, ``n`` horizontal, pointing from the track towards the row); None if no row stands out.

    From the sparse points that fall on stock pixels: their lateral offsets from the camera track form one
    peak per row in view; the nearest peak is the row being mapped (the one behind it is seen from the
    next lane, closer)."""
    import cv2

    if masks is None or len(views) < 3:
        return None
    C = np.array([v.centre for v in views])
    xy = C[:, :2] - C[:, :2].mean(axis=0)
    u = np.linalg.svd(xy, full_matrices=False)[2][0]
    n = np.array([-u[1], u[0], 0.0])
    look = np.mean([v.R[2] for v in views], axis=0)
    if n @ look < 0:
        n = -n
    offsets = []
    step = max(1, len(views) // ROW_PLANE_VIEWS)  # a 16 MP mask costs 0.02 s to read: a sample of the views will do
    for v in views[::step]:
        if not len(v.sparse):
            continue
        m = cv2.imread(str(mask_path(masks, v.name)), cv2.IMREAD_GRAYSCALE)
        if m is None:
            continue
        m = cv2.resize(m, v.size, interpolation=cv2.INTER_NEAREST)
        ui = np.clip(np.round(v.sparse[:, :2]).astype(int), 0, [v.size[0] - 1, v.size[1] - 1])
        on = m[ui[:, 1], ui[:, 0]] > 127
        if on.any():
            X = v.backproject(v.sparse[on, :2], v.sparse[on, 2])
            offsets.append(_rows(X - C.mean(axis=0), n[None, :])[:, 0])
    if not offsets:
        return None
    lat = np.concatenate(offsets)
    lat = lat[(lat > 0.2) & (lat < MAX_DEPTH_M)]
    if len(lat) < 20:
        return None
    hist, edges = np.histogram(lat, bins=np.arange(0.2, MAX_DEPTH_M + 0.05, 0.05))
    hist = np.convolve(hist, np.ones(5) / 5, mode="same")
    strong = np.nonzero(hist >= 0.3 * hist.max())[0]
    k = strong[0]
    while k + 1 < len(hist) and hist[k + 1] >= hist[k]:
        k += 1
    peak = 0.5 * (edges[k] + edges[k + 1])
    near = lat[np.abs(lat - peak) < 0.3]
    d = float(np.median(near))
    logger.info("dense: nearest row %.2f m from the track (%d sparse stock points)", d, len(near))
    return n, float(n @ C.mean(axis=0) + d)


def prior_plane(view: View, mask: np.ndarray, plane: tuple[np.ndarray, float] | None) -> tuple[np.ndarray, float]:
    """The prior plane in the camera frame (``n . X_cam = d``): the row's plane where there is one, else
    fronto-parallel at the median depth of the view's sparse points inside its mask."""
    h, w = mask.shape
    sp = view.sparse
    if plane is not None:
        n, delta = plane
        n_cam = view.R @ n
        return n_cam, float(delta + n_cam @ view.t)
    if len(sp):
        ui = np.clip(np.round(sp[:, :2]).astype(int), 0, [w - 1, h - 1])
        z_in = sp[mask[ui[:, 1], ui[:, 0]], 2]
        depth = float(np.median(z_in)) if len(z_in) >= 5 else float(np.median(sp[:, 2]))
    else:
        depth = 2.0
    return np.array([0.0, 0.0, 1.0]), depth


_MAPS: dict[tuple[Any, ...], tuple[np.ndarray, np.ndarray]] = {}


def _undistort_maps(view: View) -> tuple[np.ndarray, np.ndarray]:
    """cv2.remap maps that undistort a view's image onto its pinhole K (computed once per camera)."""
    import cv2

    key = (view.size, tuple(np.round(view.K.ravel(), 6)), tuple(np.round(view.dist, 9)))
    if key not in _MAPS:
        if len(_MAPS) > 4:
            _MAPS.clear()
        _MAPS[key] = cv2.initUndistortRectifyMap(view.K, view.dist, None, view.K, view.size, cv2.CV_32FC1)
    return _MAPS[key]


def load_frame(view: View, images: Path, masks: Path | None, plane: tuple[np.ndarray, float] | None = None) -> Frame:
    import cv2

    img, _ = read_scaled(images / view.name, max(view.size), color=True, error=DenseError)  # a 16 MP JPEG decoded at 1/4
    if (img.shape[1], img.shape[0]) != view.size:
        img = cv2.resize(img, view.size, interpolation=cv2.INTER_AREA)
    maps = _undistort_maps(view) if np.any(view.dist) else None
    if maps is not None:
        img = cv2.remap(img, maps[0], maps[1], cv2.INTER_LINEAR)
    gray = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
    if masks is None:
        mask = np.ones(gray.shape, bool)
    else:
        m = cv2.imread(str(mask_path(masks, view.name)), cv2.IMREAD_GRAYSCALE)
        if m is None:
            logger.warning("dense: no mask for %s; the image gives no points", view.name)
            mask = np.zeros(gray.shape, bool)
        else:
            if (m.shape[1], m.shape[0]) != view.size:
                m = cv2.resize(m, view.size, interpolation=cv2.INTER_NEAREST)
            if maps is not None:
                m = cv2.remap(m, maps[0], maps[1], cv2.INTER_NEAREST)
            mask = m > 127
    return Frame(view, gray, img, mask, prior_plane(view, mask, plane))


# -- geometry (two-view: processing.twoview) ---------------------------------------------------------------
def plane_homography(fa: Frame, b: View) -> np.ndarray:
    """Pixel of a -> pixel of b for points on a's prior plane: ``K_b (R + t n^T / d) K_a^-1``."""
    n, d = fa.plane
    R = b.R @ fa.view.R.T
    t = b.t - R @ fa.view.t
    H = b.K @ (R + np.outer(t, n) / max(d, 0.05)) @ np.linalg.inv(fa.view.K)
    return H / H[2, 2]


def flow_boxes(mask: np.ndarray, margin: int = 24, min_side: int = 48) -> list[tuple[int, int, int, int]]:
    """Boxes (x0, y0, x1, y1) around the stock pixels, overlapping ones merged: the flow is computed in
    them only (stocks cover ~4 % of a frame here; the whole frame costs 2-3x as much)."""
    import cv2

    h, w = mask.shape
    if not mask.any():
        return []
    grown = cv2.dilate(mask.astype(np.uint8), np.ones((2 * margin + 1, 2 * margin + 1), np.uint8))
    n, _, stats, _ = cv2.connectedComponentsWithStats(grown, connectivity=8)
    boxes = [[int(x), int(y), int(x + bw), int(y + bh)] for x, y, bw, bh, _ in stats[1:n]]
    merged = True
    while merged:  # merge boxes that overlap
        merged = False
        out: list[list[int]] = []
        for bx in boxes:
            for o in out:
                if bx[0] < o[2] and o[0] < bx[2] and bx[1] < o[3] and o[1] < bx[3]:
                    o[:] = [min(o[0], bx[0]), min(o[1], bx[1]), max(o[2], bx[2]), max(o[3], bx[3])]
                    merged = True
                    break
            else:
                out.append(bx)
        boxes = out
    result = []
    for x0, y0, x1, y1 in boxes:
        if x1 - x0 < min_side:
            x0, x1 = max(0, (x0 + x1) // 2 - min_side // 2), min(w, (x0 + x1) // 2 + min_side // 2)
        if y1 - y0 < min_side:
            y0, y1 = max(0, (y0 + y1) // 2 - min_side // 2), min(h, (y0 + y1) // 2 + min_side // 2)
        result.append((x0, y0, x1, y1))
    return result


# -- flow -------------------------------------------------------------------------------------------------
def pair_flow(fa: Frame, fb: Frame, ia: int, ib: int, preset: int | None = None) -> PairFlow:
    """b warped onto a by the prior plane's homography, DIS flows both ways in the boxes around a's stock
    pixels."""
    import cv2

    h, w = fa.mask.shape
    H = plane_homography(fa, fb.view)
    flags = cv2.WARP_INVERSE_MAP  # dst(x) = src(H x)
    warped = cv2.warpPerspective(fb.gray, H, (w, h), flags=cv2.INTER_LINEAR | flags, borderMode=cv2.BORDER_REPLICATE)
    # background (ground, leaves) at another depth would drag the flow of thin trunks along: grey it out
    mb = cv2.warpPerspective(fb.mask.astype(np.uint8), H, (w, h), flags=cv2.INTER_NEAREST | flags) > 0
    a_img = np.where(fa.mask, fa.gray, 128).astype(np.uint8)
    b_img = np.where(mb, warped, 128).astype(np.uint8)
    fwd = np.zeros((h, w, 2), np.float32)
    bwd = np.zeros((h, w, 2), np.float32)
    dis = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_MEDIUM if preset is None else preset)  # type: ignore[attr-defined]
    dis.setFinestScale(0)  # the preset stops at half resolution: measured 10 -> 7 mm median error
    boxes = flow_boxes(fa.mask) if not fa.mask.all() else [(0, 0, w, h)]
    for x0, y0, x1, y1 in boxes:
        a, b = np.ascontiguousarray(a_img[y0:y1, x0:x1]), np.ascontiguousarray(b_img[y0:y1, x0:x1])
        fwd[y0:y1, x0:x1] = dis.calc(a, b, None)
        bwd[y0:y1, x0:x1] = dis.calc(b, a, None)
    return PairFlow(ia, ib, H, fwd, bwd)


def _raster(xy: np.ndarray, z: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    w, h = size
    out = np.full((h, w), np.nan, np.float32)
    xi = np.round(xy).astype(int)
    ok = (xi[:, 0] >= 0) & (xi[:, 0] < w) & (xi[:, 1] >= 0) & (xi[:, 1] < h)
    order = np.argsort(-z[ok])  # nearest written last: a z-buffer
    out[xi[ok][order, 1], xi[ok][order, 0]] = z[ok][order]
    return out


def pair_points(fa: Frame, fb: Frame, flow: PairFlow, stride: int = 1, motion: RowMotion | None = None) -> PairPoints:
    """The points of one pair that pass the two-view checks; with ``motion`` each pixel's ray leaves from
    where its row was read (``processing.rolling_shutter``), and depths are those of that row's camera."""
    ys, xs = np.nonzero(fa.mask[::stride, ::stride])
    xa = np.column_stack([xs * stride, ys * stride]).astype(np.float64)
    f = _sample(flow.fwd, xa)
    y = xa + f
    g = _sample(flow.bwd, y)
    ok = np.hypot(*(f + g).T) < FB_PX if len(xa) else np.zeros(0, bool)
    xb = _apply_h(flow.H, y)
    w, h = fb.view.size
    ok &= (xb[:, 0] >= 0) & (xb[:, 0] <= w - 1) & (xb[:, 1] >= 0) & (xb[:, 1] <= h - 1)
    xi = np.clip(np.round(xb).astype(int), 0, [w - 1, h - 1])
    ok &= fb.mask[xi[:, 1], xi[:, 0]]  # same stock: lands on a stock pixel of b
    epi = (epipolar_distance(fundamental(fa.view, fb.view), xa, xb) if motion is None
           else motion.epipolar(flow.a, fa.view, flow.b, fb.view, xa, xb))
    slack = 1.0 if motion is None else RS_SLACK
    ok &= epi < EPI_PX * slack
    xa, xb = xa[ok], xb[ok]
    if motion is None:
        X, ang = triangulate_midpoint(fa.view, fb.view, xa, xb)
        ua, za = fa.view.project(X)
        ub, zb = fb.view.project(X)
    else:
        X, ang = triangulate_midpoint(fa.view, fb.view, xa, xb, motion.shift(flow.a, fa.view, xa),
                                      motion.shift(flow.b, fb.view, xb), motion.turn(flow.a, fa.view, xa),
                                      motion.turn(flow.b, fb.view, xb))
        ua, za = motion.project_through(flow.a, fa.view, X, xa)
        ub, zb = motion.project_through(flow.b, fb.view, X, xb)
    good = (za > 0.05) & (zb > 0.05) & (za < MAX_DEPTH_M) & (ang >= MIN_ANGLE_DEG)
    good &= (np.hypot(*(ua - xa).T) < REPROJ_PX * slack) & (np.hypot(*(ub - xb).T) < REPROJ_PX * slack)
    X, xa, xb, za, zb = X[good], xa[good], xb[good], za[good], zb[good]
    xi = np.round(xa).astype(int)
    rgb = fa.color[xi[:, 1], xi[:, 0], ::-1].copy()
    return PairPoints(flow.a, flow.b, X, xa, xb, za, zb, _raster(xa, za, fa.view.size), _raster(xb, zb, fb.view.size), rgb)


def _agrees(depth_map: np.ndarray, xy: np.ndarray, z: np.ndarray, slack: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Whether the depth map agrees with depths ``z`` at ``xy``, and whether it has a depth there."""
    h, w = depth_map.shape
    xi = np.round(xy).astype(int)
    ok = (xi[:, 0] >= 0) & (xi[:, 0] < w) & (xi[:, 1] >= 0) & (xi[:, 1] < h)
    d = np.full(len(z), np.nan)
    d[ok] = depth_map[xi[ok, 1], xi[ok, 0]]
    with np.errstate(invalid="ignore"):
        return np.abs(d - z) < np.maximum(MV_REL * slack * z, MV_MIN_M), np.isfinite(d)


def consistent(pairs: dict[int, PairPoints], k: int, views: list[View], motion: RowMotion | None = None) -> np.ndarray:
    """Points of pair ``k`` (views k, k+1) whose depth another pair's depth map confirms, in views k-1..k+2:
    a third view agrees. ``pairs`` maps a pair's first view index to its points (neighbours of k).

    Where the chain of views breaks around the pair (a long step, a missed or unposed image: each
    neighbouring pair has under ``ISOLATED_SHARE`` of its points), no third view can confirm; there the
    points no other depth map contradicts are kept too."""
    pp = pairs[k]
    ok = np.zeros(len(pp.X), bool)
    seen = np.zeros(len(pp.X), bool)
    slack = 1.0 if motion is None else RS_SLACK
    checks = []
    if k - 1 in pairs:  # view k, seen by pair (k-1, k) as its second view
        checks.append((pairs[k - 1].depth_b, pp.xa, pp.za))
    if k + 1 in pairs:  # view k+1, first view of pair (k+1, k+2)
        checks.append((pairs[k + 1].depth_a, pp.xb, pp.zb))
    for view, maps in ((k - 1, [(k - 1, "depth_a"), (k - 2, "depth_b")]), (k + 2, [(k + 1, "depth_b"), (k + 2, "depth_a")])):
        got = [getattr(pairs[j], attr) for j, attr in maps if j in pairs]
        if not got or not 0 <= view < len(views):
            continue
        uv, z = views[view].project(pp.X) if motion is None else motion.project(view, views[view], pp.X)
        checks += [(m, uv, z) for m in got]
    for depth_map, xy, z in checks:
        agree, has = _agrees(depth_map, xy, z, slack)
        ok |= agree
        seen |= has
    if all(len(pairs[j].X) < ISOLATED_SHARE * len(pp.X) for j in (k - 1, k + 1) if j in pairs):
        ok |= ~seen
    return ok


# -- the stage --------------------------------------------------------------------------------------------
@dataclass
class DenseResult:
    points: np.ndarray  # (N, 3) local frame
    view: np.ndarray  # (N,) index of the source view
    color: np.ndarray  # (N, 3) uint8 RGB
    pairs: int
    seconds: dict[str, float]
    row_plane: tuple[np.ndarray, float] | None = None  # n . X = delta of the nearest row (local frame)


def densify(views: list[View], images: Path, masks: Path | None, *, threads: int = 2, stride: int = 1, progress: Any = None,
            motion: RowMotion | None = None, breaks: set[int] | None = None) -> DenseResult:
    """Points of every neighbouring pair of ``views`` (in driving order) passing all checks; ``motion``: the
    RGB's rolling shutter (None: a global shutter); ``breaks``: pairs (by first view) not to match, whose
    relative pose no feature measured (the two views are in different models of a split row)."""
    with limit_blas(1):
        return _densify(views, images, masks, threads=threads, stride=stride, progress=progress, motion=motion,
                        breaks=breaks or set())


def _no_points(a: Frame, b: Frame, ia: int, ib: int) -> PairPoints:
    def none(v: View) -> np.ndarray:
        return np.full((v.size[1], v.size[0]), np.nan, np.float32)

    z2, z1 = np.zeros((0, 2)), np.zeros(0)
    return PairPoints(ia, ib, np.zeros((0, 3)), z2, z2, z1, z1, none(a.view), none(b.view), np.zeros((0, 3), np.uint8))


def _densify(views: list[View], images: Path, masks: Path | None, *, threads: int, stride: int, progress: Any,
             motion: RowMotion | None, breaks: set[int]) -> DenseResult:
    import cv2

    cv2.setNumThreads(max(1, threads))
    n = len(views)
    if n < 2:
        raise DenseError(f"dense needs at least 2 posed images, got {n}")
    t0 = time.perf_counter()
    seconds = {"load": 0.0, "flow": 0.0, "points": 0.0}
    frames: dict[int, Frame] = {}
    plane = row_plane(views, masks)

    def frame(i: int) -> Frame:
        if i not in frames:
            ta = time.perf_counter()
            frames[i] = load_frame(views[i], images, masks, plane)
            seconds["load"] += time.perf_counter() - ta
        return frames[i]

    def work(k: int) -> PairPoints:
        if k in breaks:
            return _no_points(frames[k], frames[k + 1], k, k + 1)
        tf = time.perf_counter()
        fl = pair_flow(frames[k], frames[k + 1], k, k + 1)
        t1 = time.perf_counter()
        pp = pair_points(frames[k], frames[k + 1], fl, stride, motion)
        seconds["flow"] += t1 - tf
        seconds["points"] += time.perf_counter() - t1
        return pp

    def pairs() -> Iterator[PairPoints]:
        # `threads` pairs at a time (OpenCV and numpy release the GIL)
        with ThreadPoolExecutor(max_workers=max(1, threads)) as pool:
            futures = []
            for k in range(n - 1):
                frame(k)
                frame(k + 1)
                futures.append(pool.submit(work, k))
                while len(futures) > threads:
                    yield futures.pop(0).result()
                    for old in [i for i in frames if i < k - threads - 1]:
                        del frames[old]
            for fut in futures:
                yield fut.result()

    pts, vidx, cols = [], [], []

    def emit(window: dict[int, PairPoints], k: int) -> None:
        pp = window[k]
        ok = consistent(window, k, views, motion) if len(window) > 1 else np.ones(len(pp.X), bool)
        pts.append(pp.X[ok])
        vidx.append(np.full(int(ok.sum()), pp.a, np.int32))
        cols.append(pp.rgb[ok])
        if progress:
            progress(len(pts) / (n - 1), f"pair {len(pts)}/{n - 1}: {int(ok.sum())} points")

    # each pair is kept once the two after it are known: views k-1..k+2 may confirm its points
    window: dict[int, PairPoints] = {}
    for pp in pairs():
        window[pp.a] = pp
        if pp.a - 2 >= 0:
            emit(window, pp.a - 2)
            window.pop(pp.a - 4, None)
    for k in sorted(window):
        if k > max(window) - 2 or max(window) < 2:
            emit(window, k)
    seconds["total"] = time.perf_counter() - t0
    P = np.concatenate(pts) if pts else np.zeros((0, 3))
    V = np.concatenate(vidx) if vidx else np.zeros(0, np.int32)
    C = np.concatenate(cols).astype(np.uint8) if cols else np.zeros((0, 3), np.uint8)
    return DenseResult(P, V, C, n - 1, seconds, plane)


def run(ctx: StageContext) -> Path:
    """Dense stock points; returns ``work_dir/dense`` (skipped when points.ply and summary.json exist)."""
    out = ctx.stage_dir("dense")
    if (out / "summary.json").is_file() and (out / "points.ply").is_file():
        logger.info("dense: already done in %s", out)
        return out
    out.mkdir(parents=True, exist_ok=True)
    rec, cams = read_georef(ctx)
    names = [c["name"] for c in cams["cameras"] if c["registered"]]
    names = _driving_order(names, cams)
    masks = resolve_masks(ctx)
    long_side = int(getattr(ctx.settings, "dense_image_size", 800))
    views = make_views(rec, names, long_side)
    with limit_blas(1):  # many small least squares: BLAS threads only spin (measured 54 -> 7 CPU s, 62 images)
        motion = row_motion(ctx.acq_dir / "captures.json", ctx.images(), views, rec) if getattr(
            ctx.settings, "rolling_shutter", True) else None
    model_of = {c["name"]: c.get("model", 0) for c in cams["cameras"]}
    breaks = {k for k in range(len(names) - 1) if model_of[names[k]] != model_of[names[k + 1]]}
    res = densify(views, ctx.images(), masks, threads=int(getattr(ctx.settings, "threads", 2)), progress=ctx.report,
                  motion=motion, breaks=breaks)
    if (warp := warp_of(cams)) is not None:  # triangulated with the model's poses, then moved as the cameras were
        res.points = warp.apply(res.points)
    frame = LocalFrame.from_json(cams) if cams.get("georeferenced") else None
    world = frame.to_world(res.points) if frame else res.points
    write_ply(out / "points.ply", world, None, properties={
        "view": res.view.astype(np.int32),
        "red": res.color[:, 0], "green": res.color[:, 1], "blue": res.color[:, 2],
    })
    summary = {
        "points": int(len(res.points)),
        "pairs": res.pairs,
        "views": [v.name for v in views],
        "image_size": list(views[0].size) if views else None,
        "masks": str(masks) if masks else None,
        "crs": cams.get("crs"),
        "origin": cams.get("origin"),
        "seconds": res.seconds,
        "rolling_shutter": None if motion is None else {
            "readout_s": motion.readout_s, "speed_median": float(np.median(np.linalg.norm(motion.velocity, axis=1)))},
        "row_plane": None if res.row_plane is None else {"normal": res.row_plane[0].tolist(), "delta": res.row_plane[1]},
    }
    (out / "summary.json.part").write_text(json.dumps(summary, indent=1) + "\n")
    (out / "summary.json.part").replace(out / "summary.json")
    logger.info("dense: %d points from %d pairs in %.1f s", len(res.points), res.pairs, res.seconds["total"])
    return out


def _driving_order(names: list[str], cams: dict[str, Any]) -> list[str]:
    """Registered names sorted along the track (the order they were given, when it is monotonic)."""
    c = {e["name"]: np.array(e["center_local"]) for e in cams["cameras"] if e.get("registered")}
    if len(names) < 3:
        return names
    P = np.array([c[n] for n in names])
    Q = P - P.mean(axis=0)
    sv = np.linalg.svd(Q, compute_uv=False)
    if sv[0] ** 2 < 0.95 * (sv**2).sum():  # not a row (any photo set): keep the given order
        return names
    d = np.linalg.svd(Q, full_matrices=False)[2][0]
    s = _rows(P, d[None, :])[:, 0]
    if np.all(np.diff(s) > 0) or np.all(np.diff(s) < 0):
        return names
    order = np.argsort(s, kind="stable")
    return [names[i] for i in order]


def read_dense(ctx: StageContext) -> tuple[np.ndarray, dict[str, Any]]:
    """(points in the local frame, dense summary) of a finished dense stage."""
    from processing.plyio import read_ply

    d = ctx.stage_dir("dense")
    if not (d / "summary.json").is_file():
        raise MissingInput(f"dense stage not done: no {d / 'summary.json'}")
    summary = json.loads((d / "summary.json").read_text())
    pc = read_ply(d / "points.ply")
    pts = pc.points
    if summary.get("origin") is not None:
        pts = pts - np.asarray(summary["origin"], float)
    return pts, summary
