"""Evaluation of a stock-segmentation model on labelled images.

Labelled sets: a synthetic pass folder (``images/*_RGB.JPG``, ``masks/<name>.png`` 255 = stock,
``ids/<name>.png`` 16-bit stock ids, 0 = none) or a COCO instances JSON (see ``processing.coco``).

Figures (all at the images' full resolution):
  ``mask_iou``   pixel IoU pooled over the set: sum |pred & truth| / sum |pred | truth|.
  stock level    a truth stock is one id (pass folder) or one annotation (COCO); it *counts* when at least
                 ``min_truth_fraction`` of the image's pixels show it (default 0.001: 1229 px at 1280x960),
                 smaller ones (slivers at the frame edge, stocks hidden behind others) are *ignored*.
                 Predicted instances smaller than the same area are dropped. Predictions are taken by
                 descending score; each is a true positive when its mask IoU with a still unmatched
                 counted truth stock is >= ``iou`` (0.5), the best such stock taken; else it is ignored
                 when it has IoU >= ``iou`` with an ignored stock or lies for >= half its pixels on ignored
                 stocks or crowd regions; else a false positive. One prediction per truth stock.
  ``precision``  TP / (TP + FP);  ``recall``  TP / counted truth stocks.
  ``ap50``       COCO-style average precision at IoU 0.5 (101-point interpolation) over the whole set,
                 predictions ranked by their score.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from processing.labels import Sample
from processing.stages.detect import DetectError, Detector, read_rgb

logger = logging.getLogger(__name__)

Progress = Callable[[float, str], None]


@dataclass(frozen=True)
class EvalReport:
    images: int
    truth_stocks: int
    ignored_truth: int
    predictions: int
    tp: int
    fp: int
    fn: int
    mask_iou: float
    mean_image_iou: float
    precision: float
    recall: float
    ap50: float
    min_truth_fraction: float
    iou: float
    scope: str
    seconds: float

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass
class _Scored:
    score: float
    tp: bool


def match_image(
    pred: np.ndarray, scores: Sequence[float], truth: np.ndarray, ignore: np.ndarray | None,
    min_area: float, iou_thr: float = 0.5,
) -> tuple[list[_Scored], int, int]:  # fmt: skip
    """Match one image's predicted labels (1..n, ``scores[k-1]``) to truth labels; return the scored
    non-ignored predictions, the number of counted truth stocks and of ignored ones."""
    t_ids, t_inv = np.unique(truth, return_inverse=True)
    t_inv = t_inv.reshape(truth.shape)
    n_pred = len(scores)
    nt = len(t_ids)
    table = np.bincount((pred.astype(np.int64) * nt + t_inv).ravel(), minlength=(n_pred + 1) * nt)
    table = table.reshape(n_pred + 1, nt)
    pred_area = table.sum(axis=1)
    truth_area = table.sum(axis=0)
    real = t_ids != 0
    counted = real & (truth_area >= min_area)
    ignored_t = real & ~counted
    on_ignore = np.zeros(n_pred + 1, np.int64)
    if ignore is not None:
        on_ignore = np.bincount(pred[ignore].ravel(), minlength=n_pred + 1)
    inter = table
    union = pred_area[:, None] + truth_area[None, :] - inter
    iou = np.where(union > 0, inter / np.maximum(union, 1), 0.0)
    taken = np.zeros(nt, bool)
    out: list[_Scored] = []
    for k in sorted(range(1, n_pred + 1), key=lambda k: -scores[k - 1]):
        if pred_area[k] < min_area:
            continue
        cand = np.where(counted & ~taken, iou[k], -1.0)
        j = int(np.argmax(cand))
        if cand[j] >= iou_thr:
            taken[j] = True
            out.append(_Scored(scores[k - 1], True))
            continue
        on_ignored = inter[k, ignored_t].sum() + on_ignore[k]
        if (ignored_t & (iou[k] >= iou_thr)).any() or on_ignored * 2 >= pred_area[k]:
            continue
        out.append(_Scored(scores[k - 1], False))
    return out, int(counted.sum()), int(ignored_t.sum())


def average_precision(scored: Sequence[_Scored], n_truth: int) -> float:
    """COCO 101-point interpolated AP."""
    if n_truth == 0:
        return float("nan")
    if not scored:
        return 0.0
    order = sorted(scored, key=lambda s: -s.score)
    tp = np.cumsum([s.tp for s in order])
    fp = np.cumsum([not s.tp for s in order])
    recall = tp / n_truth
    precision = tp / np.maximum(tp + fp, 1)
    precision = np.maximum.accumulate(precision[::-1])[::-1]  # make monotone
    grid = np.linspace(0, 1, 101)
    idx = np.searchsorted(recall, grid, side="left")
    return float(np.mean([precision[i] if i < len(precision) else 0.0 for i in idx]))


def evaluate(
    detector: Detector,
    samples: Iterable[Sample],
    *,
    min_truth_fraction: float = 0.001,
    iou: float = 0.5,
    scope: str = "all",
    progress: Progress | None = None,
) -> EvalReport:
    """``scope="row"`` counts only the stocks of the imaged row (pass folders with truth.json); the
    stocks of other rows seen behind it become ignore regions: out of the pixel IoU, and predictions
    lying on them are neither true nor false positives."""
    if scope not in ("all", "row"):
        raise ValueError(f"scope must be 'all' or 'row', got {scope!r}")
    t0 = time.monotonic()
    samples = list(samples)
    min_size = detector.decode_size
    inter = union = 0
    per_image: list[float] = []
    scored: list[_Scored] = []
    n_truth = n_ignored = n_pred = 0
    for i, s in enumerate(samples):
        rgb, size = read_rgb(s.image, min_size)
        truth, ignore = s.truth()
        if scope == "row":
            if s.row_ids is None:
                raise DetectError(
                    f"{s.name}: scope 'row' needs a pass folder with truth.json (stocks_in_row)"
                )
            other = (truth > 0) & ~np.isin(truth, np.fromiter(s.row_ids, np.int64))
            truth = np.where(other, 0, truth)
            ignore = other if ignore is None else ignore | other
        if truth.shape != (size[1], size[0]):
            raise DetectError(
                f"truth of {s.name} is {truth.shape[1]}x{truth.shape[0]}, the image {size[0]}x{size[1]}"
            )
        (det,) = detector.detect([rgb], [size])
        p = det.mask > 0
        t = truth > 0
        if ignore is not None:
            t = t | ignore
            if scope == "row":  # other rows' pixels count neither way
                p, t = p & ~ignore, t & ~ignore
        ii, uu = int((p & t).sum()), int((p | t).sum())
        inter += ii
        union += uu
        if uu:
            per_image.append(ii / uu)
        min_area = min_truth_fraction * size[0] * size[1]
        assert det.labels is not None
        got, nt, ni = match_image(det.labels, [x.score for x in det.instances], truth, ignore, min_area, iou)
        scored += got
        n_truth += nt
        n_ignored += ni
        n_pred += len(det.instances)
        if progress:
            progress((i + 1) / len(samples), s.name)
    tp = sum(s.tp for s in scored)
    fp = len(scored) - tp
    return EvalReport(
        images=len(samples),
        truth_stocks=n_truth,
        ignored_truth=n_ignored,
        predictions=n_pred,
        tp=tp,
        fp=fp,
        fn=n_truth - tp,
        mask_iou=inter / union if union else float("nan"),
        mean_image_iou=float(np.mean(per_image)) if per_image else float("nan"),
        precision=tp / (tp + fp) if tp + fp else float("nan"),
        recall=tp / n_truth if n_truth else float("nan"),
        ap50=average_precision(scored, n_truth),
        min_truth_fraction=min_truth_fraction,
        iou=iou,
        scope=scope,
        seconds=time.monotonic() - t0,
    )
