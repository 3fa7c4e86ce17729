"""Frames most worth labelling, pre-labelled as COCO for CVAT or Label Studio (``vinemap detect label``).

An hour of a user's labelling counts the most on the frames the model is least sure of, taken along
the whole row rather than from one bad stretch. ``pick_frames`` scores every frame by the model's
uncertainty (the mean binary entropy of its stock probability, at the working size) and, with frames in
capture order (file name: the Sequoia names carry the date and a counter), cuts the sequence into
``n`` equal stretches and takes the least certain frame of each. ``write_prelabels`` copies the chosen
frames into ``out/images/`` and writes ``out/annotations.json``: the model's instances as COCO polygons
(category ``stock``, a ``score`` per annotation), which the user corrects instead of drawing from
nothing, then feeds back with ``vinemap detect train --init <model> --data out/annotations.json``.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from processing.stages.detect import DetectError, Detection, Detector, read_rgb

logger = logging.getLogger(__name__)

Progress = Callable[[float, str], None]


@dataclass(frozen=True)
class FrameScore:
    path: Path
    uncertainty: float  # mean binary entropy of the stock probability, bits per pixel
    stocks: int  # instances the model reports


def uncertainty(prob: np.ndarray) -> float:
    """Mean binary entropy (bits) of a probability map: 0 where the model is sure, 1 at p = 0.5."""
    p = np.clip(prob.astype(np.float64), 1e-6, 1 - 1e-6)
    return float(np.mean(-(p * np.log2(p) + (1 - p) * np.log2(1 - p))))


def score_frames(
    detector: Detector, paths: Sequence[Path], progress: Progress | None = None
) -> list[FrameScore]:
    """Each frame's uncertainty and instance count (decoded at the model's working size)."""
    out = []
    for i, path in enumerate(paths):
        rgb, _ = read_rgb(path, detector.decode_size)
        (maps,) = detector._maps([rgb])
        (det,) = detector.detect([rgb], labels=False)
        out.append(FrameScore(path, uncertainty(maps.prob), len(det.instances)))
        if progress:
            progress((i + 1) / len(paths), path.name)
    return out


def pick_frames(scores: Sequence[FrameScore], n: int) -> list[FrameScore]:
    """The least certain frame of each of ``n`` equal stretches of ``scores`` (in capture order)."""
    if n <= 0:
        raise ValueError("the number of frames to pick must be positive")
    if n >= len(scores):
        return list(scores)
    bounds = np.linspace(0, len(scores), n + 1).round().astype(int)
    return [
        max(scores[a:b], key=lambda s: s.uncertainty) for a, b in zip(bounds[:-1], bounds[1:], strict=True)
    ]


def instance_polygons(labels: np.ndarray, k: int, tolerance_px: float = 1.5) -> list[list[float]]:
    """COCO polygons (x1, y1, x2, y2, ...) of instance ``k`` of a label image, one per outer contour."""
    import cv2

    mask = (labels == k).astype(np.uint8)
    contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    polys = []
    for c in contours:
        c = cv2.approxPolyDP(c, tolerance_px, True)
        if len(c) >= 3:
            polys.append([float(v) + 0.5 for v in c.reshape(-1)])  # pixel centres
    return polys


def _coco_entries(
    image_id: int, file_name: str, det: Detection, next_ann: int
) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    assert det.labels is not None
    h, w = det.labels.shape
    anns: list[dict[str, Any]] = []
    for k, inst in enumerate(det.instances, 1):
        polys = instance_polygons(det.labels, k)
        if not polys:
            continue
        x, y, bw, bh = inst.bbox
        anns.append({"id": next_ann + len(anns), "image_id": image_id, "category_id": 1, "segmentation": polys,
                     "area": int(inst.area), "bbox": [x, y, bw, bh], "iscrowd": 0, "score": round(inst.score, 4)})  # fmt: skip
    return {"id": image_id, "file_name": file_name, "width": w, "height": h}, anns


def write_prelabels(detector: Detector, frames: Sequence[FrameScore], out: Path,
                    progress: Progress | None = None) -> Path:  # fmt: skip
    """Copy ``frames`` into ``out/images/`` and write the model's instances as ``out/annotations.json``."""
    images_dir = out / "images"
    images_dir.mkdir(parents=True, exist_ok=True)
    doc: dict[str, Any] = {
        "info": {"description": f"vinemap pre-labels by {detector.path.name}: correct them, then train"},
        "images": [], "annotations": [], "categories": [{"id": 1, "name": "stock", "supercategory": "vine"}],
    }  # fmt: skip
    names: set[str] = set()
    for i, frame in enumerate(frames):
        name = frame.path.name
        if name in names:
            raise DetectError(f"two frames named {name}: label them from one folder at a time")
        names.add(name)
        shutil.copy2(frame.path, images_dir / name)
        rgb, size = read_rgb(frame.path, detector.decode_size)
        (det,) = detector.detect([rgb], [size])
        image, anns = _coco_entries(i + 1, name, det, len(doc["annotations"]) + 1)
        doc["images"].append(image)
        doc["annotations"] += anns
        if progress:
            progress((i + 1) / len(frames), name)
    path = out / "annotations.json"
    tmp = path.with_name(path.name + ".part")
    tmp.write_text(json.dumps(doc))
    os.replace(tmp, path)
    return path
