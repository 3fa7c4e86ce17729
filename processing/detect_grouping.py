"""Instances from a segmentation model's maps (``processing.stages.detect``): connected components, centre
peaks and the grouping of stock pixels to the peak their offsets vote for (Panoptic-DeepLab style)."""

from __future__ import annotations

import numpy as np

from processing.model_contract import ModelContract


def components(fg: np.ndarray, prob: np.ndarray) -> tuple[np.ndarray, list[float]]:
    """8-connected components of ``fg``; score = mean probability."""
    import cv2

    n, labels = cv2.connectedComponents(fg.astype(np.uint8), connectivity=8, ltype=cv2.CV_32S)
    sums = np.bincount(labels.ravel(), weights=prob.ravel(), minlength=n)
    counts = np.bincount(labels.ravel(), minlength=n)
    return labels, [float(sums[k] / max(counts[k], 1)) for k in range(1, n)]


def center_peaks(center: np.ndarray, threshold: float, nms_px: int, max_k: int) -> np.ndarray:
    """(K, 2) x, y of the heatmap's local maxima >= threshold, strongest first, >= nms_px apart."""
    import cv2

    k = nms_px | 1
    local = center >= cv2.dilate(center, np.ones((k, k), np.uint8))
    ys, xs = np.nonzero(local & (center >= threshold))
    order = np.argsort(-center[ys, xs], kind="stable")
    kept: list[tuple[int, int]] = []
    for i in order:
        x, y = int(xs[i]), int(ys[i])
        if all((x - a) ** 2 + (y - b) ** 2 >= nms_px**2 for a, b in kept):  # plateaus give twins
            kept.append((x, y))
            if len(kept) >= max_k:
                break
    return np.asarray(kept, np.float32).reshape(-1, 2)


def group_by_centers(
    fg: np.ndarray, prob: np.ndarray, center: np.ndarray, offset: np.ndarray, c: ModelContract
) -> tuple[np.ndarray, list[float]]:
    """Each stock pixel joins the centre peak nearest to (pixel + its offset); score = peak x mean prob."""
    peaks = center_peaks(center, c.center_threshold, c.center_nms_px, c.max_instances)
    if not len(peaks):
        return components(fg, prob)
    ys, xs = np.nonzero(fg)
    tx = xs + offset[0, ys, xs]
    ty = ys + offset[1, ys, xs]
    owner = np.zeros(len(ys), np.int64)
    best = np.full(len(ys), np.inf)
    for k, (px, py) in enumerate(
        peaks
    ):  # one peak at a time: no pixels x peaks array (the first of ties wins)
        d2 = (tx - px) ** 2 + (ty - py) ** 2
        closer = d2 < best
        owner[closer], best[closer] = k, d2[closer]
    labels = np.zeros(fg.shape, np.int32)
    labels[ys, xs] = owner + 1
    n = len(peaks) + 1
    sums = np.bincount(labels.ravel(), weights=prob.ravel(), minlength=n)
    counts = np.bincount(labels.ravel(), minlength=n)
    heat = center[peaks[:, 1].astype(int), peaks[:, 0].astype(int)]
    return labels, [float(heat[k - 1] * sums[k] / max(counts[k], 1)) for k in range(1, n)]


def drop_small(labels: np.ndarray, scores: list[float], min_px: int) -> tuple[np.ndarray, list[float]]:
    """Remove empty and small instances, renumber 1..n in order of descending score."""
    n = len(scores) + 1
    counts = np.bincount(labels.ravel(), minlength=n)
    keep = [k for k in range(1, n) if counts[k] > 0 and counts[k] >= min_px]
    keep.sort(key=lambda k: -scores[k - 1])
    relabel = np.zeros(n, np.int32)
    relabel[keep] = np.arange(1, len(keep) + 1)
    return relabel[labels], [scores[k - 1] for k in keep]


def tile_starts(total: int, tile: int, overlap: int) -> list[int]:
    if total <= tile:
        return [0]
    step = max(1, tile - overlap)
    starts = list(range(0, total - tile, step))
    return starts + [total - tile]
