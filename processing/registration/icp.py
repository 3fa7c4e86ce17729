"""Point-to-point ICP (Open3D) on row-frame clouds, and the rigid transform of each matched element.

Rank ICP results by inlier count: a failed Open3D ICP reports fitness 0 and RMSE 0, so a small RMSE alone
means nothing. A lone trunk is a cylinder that ICP can slide along itself, so each stock is first aligned
together with its neighbours (a window along the row), then alone with a tight distance.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from processing.registration.assign import Element
from processing.registration.sides import Side

WINDOW_M = 1.2  # neighbours within this distance along the row join the first alignment
MAX_SOURCE = 500  # points of a target stock in its final ICP
COVER_M = 0.03  # reference points this close to the moved target count as covered


@dataclass(frozen=True)
class IcpResult:
    transform: np.ndarray  # 4x4, source row frame -> target row frame
    fitness: float  # inliers / source points
    inlier_rmse: float  # metres, over the inliers
    inliers: int
    coverage: float = 1.0  # share of the reference stock's points that the moved target stock reaches


def icp(
    source: np.ndarray, target: np.ndarray, init: np.ndarray, max_dist: float, iterations: int = 30
) -> IcpResult:
    """Open3D point-to-point ICP of ``source`` onto ``target`` (both (N, 3), local coordinates)."""
    import open3d as o3d

    if len(source) == 0 or len(target) == 0:
        return IcpResult(init, 0.0, 0.0, 0)
    reg = o3d.pipelines.registration
    src = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(source))
    dst = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(target))
    res = reg.registration_icp(
        src,
        dst,
        max_dist,
        init,
        reg.TransformationEstimationPointToPoint(),
        reg.ICPConvergenceCriteria(relative_fitness=1e-6, relative_rmse=1e-6, max_iteration=iterations),
    )
    return IcpResult(
        np.asarray(res.transformation).copy(),
        float(res.fitness),
        float(res.inlier_rmse),
        len(res.correspondence_set),
    )


def translation(d: np.ndarray) -> np.ndarray:
    m = np.eye(4)
    m[:3, 3] = d
    return m


def window(side: Side, members: tuple[int, ...], fine: bool) -> np.ndarray:
    """Points of the element's stocks and of their neighbours within ``WINDOW_M`` along the row."""
    x = side.anchor[:, 0]
    lo, hi = x[members[0]] - WINDOW_M, x[members[-1]] + WINDOW_M
    ks = [k for k in range(len(side.stocks)) if lo <= x[k] <= hi]
    clouds = side.fine if fine else side.coarse
    return np.concatenate([clouds[k] for k in ks])


def refine(tgt: Side, ref: Side, e: Element, *, final_dist: float = 0.015) -> IcpResult:
    """Rigid transform (target row frame -> reference row frame) of one element, and its ICP quality.

    Window with neighbours at 8 cm (fixes height and slide), then the stock alone at 4 cm, then at
    ``final_dist``; the result's fitness, RMSE and inliers are the last stage's.
    """
    src_win = window(tgt, e.targets, fine=False)
    dst_win = window(ref, e.references, fine=False)
    coarse = icp(src_win, dst_win, translation(e.displacement), 0.08, 15)
    src = np.concatenate([tgt.fine[k] for k in e.targets])
    src = src[:: max(1, len(src) // MAX_SOURCE)]  # the reference side keeps its density
    dst = np.concatenate([ref.fine[k] for k in e.references])
    mid = icp(src, dst, coarse.transform, 0.04, 15)
    fit = icp(src, dst, mid.transform, final_dist, 20)
    return replace(
        fit, coverage=coverage(src, np.concatenate([ref.coarse[k] for k in e.references]), fit.transform)
    )


def coverage(src: np.ndarray, ref: np.ndarray, transform: np.ndarray, dist: float = COVER_M) -> float:
    """Share of ``ref`` points within ``dist`` of the moved ``src``: low when a small young stock sits on an old one."""
    from scipy.spatial import cKDTree

    if len(src) == 0 or len(ref) == 0:
        return 0.0
    moved = src @ transform[:3, :3].T + transform[:3, 3]
    d, _ = cKDTree(moved).query(ref, distance_upper_bound=dist)
    return float(np.mean(np.isfinite(d)))
