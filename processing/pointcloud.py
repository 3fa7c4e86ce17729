"""From points to clusters, the one way: voxel grids and DBSCAN, used by the stocks stage and the registration.

``voxel_downsample`` is the mean point per occupied voxel (Open3D's DBSCAN memory grows with neighbours per
point, hence the downsampling before ``dbscan``); ``voxel_downsample_each`` does it for many small clouds
in one vectorised pass (the registration's per-stock clouds).
"""

from __future__ import annotations

import numpy as np

_MAX_KEY = 2**62  # cells numbered by one int64 while their index space fits


def cell_means(points: np.ndarray, keys: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Points grouped by their integer cell ``keys`` (N, k): (mean point per cell (M, 3), cell of each
    point (N,), points per cell (M,)). Cells come in lexicographic order of their keys."""
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    keys = np.asarray(keys, dtype=np.int64).reshape(len(points), -1)
    if len(points) == 0:
        return np.zeros((0, 3)), np.zeros(0, np.int64), np.zeros(0, np.int64)
    low = keys.min(axis=0)
    span = keys.max(axis=0) - low + 1
    if float(np.prod(span.astype(np.float64))) < _MAX_KEY:  # one int64 per cell: a fast 1-D unique
        flat = np.zeros(len(keys), np.int64)
        for k in range(keys.shape[1]):
            flat = flat * span[k] + (keys[:, k] - low[k])
        _, inverse, counts = np.unique(flat, return_inverse=True, return_counts=True)
    else:
        _, inverse, counts = np.unique(keys, axis=0, return_inverse=True, return_counts=True)
    inverse = inverse.ravel()
    sums = np.column_stack([np.bincount(inverse, weights=points[:, k], minlength=len(counts)) for k in range(3)])
    return sums / counts[:, None], inverse, counts


def voxel_downsample(
    points: np.ndarray, voxel: float, *, origin: np.ndarray | None = None, groups: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(voxel centroids (M, 3), voxel index of each point (N,), points per voxel (M,)).

    The grid starts at ``origin`` (default 0); with ``groups`` (N,) ints, points of different groups never
    share a voxel and the voxels come ordered by group."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    cells = np.floor((p if origin is None else p - origin) / voxel).astype(np.int64)
    keys = cells if groups is None else np.column_stack([np.asarray(groups, dtype=np.int64), cells])
    return cell_means(p, keys)


def voxel_downsample_each(clouds: list[np.ndarray], voxel: float) -> list[np.ndarray]:
    """The voxel centroids of each cloud, for many small clouds in one vectorised pass (one grid for all)."""
    if not clouds:
        return []
    sizes = np.array([len(c) for c in clouds])
    allp = np.concatenate(clouds).reshape(-1, 3)
    if len(allp) == 0:
        return [np.zeros((0, 3)) for _ in clouds]
    owner = np.repeat(np.arange(len(clouds)), sizes)
    means, inverse, _ = voxel_downsample(allp, voxel, origin=allp.min(axis=0), groups=owner)
    vox_owner = np.zeros(len(means), np.int64)
    vox_owner[inverse] = owner
    bounds = np.searchsorted(vox_owner, np.arange(len(clouds) + 1))
    return [means[bounds[k] : bounds[k + 1]] for k in range(len(clouds))]


def dbscan(points: np.ndarray, eps: float, min_points: int) -> np.ndarray:
    """Open3D's DBSCAN labels (-1 noise) of (N, 3) points."""
    import open3d as o3d

    if len(points) == 0:
        return np.zeros(0, np.int64)
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.ascontiguousarray(points, dtype=np.float64)))
    return np.asarray(pc.cluster_dbscan(eps=eps, min_points=min_points, print_progress=False), dtype=np.int64)
