"""Labelled images for evaluating and training the stock-segmentation model, in the formats users' tools
export. ``load_samples(path)`` takes any of them and returns one ``Sample`` per image, whose ``truth()``
gives an int32 label image (0 = background, k = the k-th stock) and an optional ignore mask:

- a synthetic pass folder (``images/*_RGB.JPG``, ``masks/<name>.png`` 255 = stock, ``ids/<name>.png``
  16-bit stock ids), or a folder of them;
- a COCO instances JSON (polygons or RLE: CVAT, Label Studio, Roboflow; ``processing.coco``);
- PNG semantic masks (Roboflow's "Semantic Segmentation Masks" export): ``<stem>.jpg`` beside
  ``<stem>_mask.png``, pixel value = class index, 0 = background. Every non-zero class is stock; each
  connected blob of it is one stock (a semantic mask cannot tell two touching stocks apart);
- YOLO labels (``images/`` + ``labels/<stem>.txt``, or the ``.txt`` beside the image): a line
  ``class cx cy w h`` (normalised) is a box, a weak label turned into a mask by GrabCut seeded with the
  box (``box_mask``); a line ``class x1 y1 x2 y2 ...`` is a segmentation polygon, used as drawn.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from processing.stages.detect import IMAGE_SUFFIXES, DetectError, list_images, mask_name

logger = logging.getLogger(__name__)

MASK_SUFFIX = "_mask.png"


@dataclass(frozen=True)
class Sample:
    """One labelled image; ``truth()`` loads (labels int32 0 = none, ignore bool | None)."""

    name: str
    image: Path
    truth: Callable[[], tuple[np.ndarray, np.ndarray | None]]
    row_ids: frozenset[int] | None = None  # stocks of the imaged row (a pass folder's truth.json)


def _read_png(path: Path) -> np.ndarray:
    import cv2

    a = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if a is None:
        raise DetectError(f"cannot read {path}")
    return a[..., 0] if a.ndim == 3 else a


def pass_samples(folder: str | Path) -> list[Sample]:
    """The labelled images of a synthetic pass folder."""
    folder = Path(folder)
    images = list_images(folder / "images")
    row_ids = None
    if (folder / "truth.json").exists():
        import json

        try:
            row_ids = frozenset(
                int(i) for i in json.loads((folder / "truth.json").read_text())["stocks_in_row"]
            )
        except (ValueError, KeyError, TypeError) as err:
            raise DetectError(f"{folder / 'truth.json'} has no readable stocks_in_row: {err}") from err
    samples = []
    for img in images:
        mpath = folder / "masks" / mask_name(img)
        ipath = folder / "ids" / mask_name(img)
        if not mpath.exists():
            raise DetectError(f"{folder} has no truth mask for {img.name} (expected {mpath})")

        def truth(mpath: Path = mpath, ipath: Path = ipath) -> tuple[np.ndarray, np.ndarray | None]:
            mask = _read_png(mpath) > 0
            if ipath.exists():
                ids = _read_png(ipath).astype(np.int32)
                if ids.shape != mask.shape:
                    raise DetectError(f"{ipath} is {ids.shape}, its mask {mask.shape}")
                labels = np.where(mask, ids, 0)
                # stock pixels without an id: one extra instance per connected blob is not knowable;
                # count them as crowd (ignored) rather than invent instances
                ignore = mask & (ids == 0)
                return labels, ignore if ignore.any() else None
            import cv2

            _, labels = cv2.connectedComponents(mask.astype(np.uint8), connectivity=8, ltype=cv2.CV_32S)
            return labels, None

        samples.append(Sample(img.name, img, truth, row_ids))
    if not samples:
        raise DetectError(f"no images under {folder / 'images'}")
    return samples


def coco_samples(path: str | Path, image_root: str | Path | None = None,
                 categories: Sequence[str] | None = None) -> list[Sample]:  # fmt: skip
    from processing.coco import load_coco

    out = []
    for im in load_coco(path, image_root, categories):
        if not im.path.exists():
            raise DetectError(f"COCO image {im.file_name} not found at {im.path}")

        def truth(im: Any = im) -> tuple[np.ndarray, np.ndarray | None]:
            ignore = im.ignore()
            return im.labels(), ignore if ignore.any() else None

        out.append(Sample(im.file_name, im.path, truth))
    return out


def _images_in(folder: Path) -> list[Path]:
    return sorted(
        p for p in folder.iterdir()
        if p.suffix.lower() in IMAGE_SUFFIXES and not p.name.endswith(MASK_SUFFIX)
    )  # fmt: skip


def png_mask_samples(folder: str | Path) -> list[Sample]:
    """Images with a ``<stem>_mask.png`` semantic mask beside them (Roboflow); instances are the
    8-connected blobs of the non-zero classes. An image without its mask is an error."""
    folder = Path(folder)
    samples = []
    for img in _images_in(folder):
        mpath = img.with_name(img.stem + MASK_SUFFIX)
        if not mpath.exists():
            raise DetectError(f"{folder} has no mask for {img.name} (expected {mpath.name})")

        def truth(mpath: Path = mpath) -> tuple[np.ndarray, np.ndarray | None]:
            import cv2

            mask = (_read_png(mpath) > 0).astype(np.uint8)
            _, labels = cv2.connectedComponents(mask, connectivity=8, ltype=cv2.CV_32S)
            return labels, None

        samples.append(Sample(img.name, img, truth))
    if not samples:
        raise DetectError(f"no images with {MASK_SUFFIX} masks in {folder}")
    return samples


def box_mask(rgb: np.ndarray, box: tuple[int, int, int, int], iterations: int = 4) -> np.ndarray:
    """A stock's pixels inside ``box`` (x0, y0, x1, y1) by GrabCut: outside the box is background, the
    box's central third of its width probably stock, the rest probably background. Falls back to that
    central strip where GrabCut finds nothing (flat colour)."""
    import cv2

    h, w = rgb.shape[:2]
    x0, y0, x1, y1 = max(0, box[0]), max(0, box[1]), min(w, box[2]), min(h, box[3])
    out = np.zeros((h, w), bool)
    if x1 - x0 < 2 or y1 - y0 < 2:
        return out
    seed = np.full((h, w), cv2.GC_BGD, np.uint8)
    seed[y0:y1, x0:x1] = cv2.GC_PR_BGD
    bw = x1 - x0
    cx0, cx1 = x0 + bw // 3, max(x0 + bw // 3 + 1, x1 - bw // 3)
    seed[y0:y1, cx0:cx1] = cv2.GC_PR_FGD
    bgd, fgd = np.zeros((1, 65), np.float64), np.zeros((1, 65), np.float64)
    try:
        cv2.grabCut(
            np.ascontiguousarray(rgb[..., ::-1]),
            seed,
            (0, 0, 0, 0),
            bgd,
            fgd,
            iterations,
            cv2.GC_INIT_WITH_MASK,
        )
        out = (seed == cv2.GC_FGD) | (seed == cv2.GC_PR_FGD)
    except cv2.error:  # one colour only: no model to fit
        pass
    if not out.any():
        out[y0:y1, cx0:cx1] = True
    return out


def _yolo_labels(txt: Path, rgb: np.ndarray, classes: Sequence[int] | None) -> np.ndarray:
    h, w = rgb.shape[:2]
    labels = np.zeros((h, w), np.int32)
    for n, line in enumerate(txt.read_text().splitlines(), 1):
        parts = line.split()
        if not parts:
            continue
        try:
            cls, vals = int(parts[0]), [float(v) for v in parts[1:]]
        except ValueError as err:
            raise DetectError(f"{txt}:{n}: not a YOLO line: {line!r}") from err
        if classes is not None and cls not in classes:
            continue
        if len(vals) == 4:
            cx, cy, bw, bh = vals
            box = (round((cx - bw / 2) * w), round((cy - bh / 2) * h), round((cx + bw / 2) * w),
                   round((cy + bh / 2) * h))  # fmt: skip
            region = box_mask(rgb, box)
        elif len(vals) >= 6 and len(vals) % 2 == 0:
            from processing.coco import polygons_mask

            xy = np.asarray(vals).reshape(-1, 2) * (w, h)
            region = polygons_mask([xy.ravel().tolist()], h, w)
        else:
            raise DetectError(f"{txt}:{n}: expected 'class cx cy w h' or a polygon, got {len(vals)} numbers")
        labels[region & (labels == 0)] = labels.max() + 1
    return labels


def yolo_samples(folder: str | Path, classes: Sequence[int] | None = None) -> list[Sample]:
    """A YOLO folder: ``images/`` with ``labels/<stem>.txt`` (or the ``.txt`` beside each image). An
    image without a label file has no stock (YOLO's convention for negatives)."""
    from processing.stages.detect import read_rgb

    folder = Path(folder)
    img_dir = folder / "images" if (folder / "images").is_dir() else folder
    lab_dir = folder / "labels" if (folder / "labels").is_dir() else img_dir
    samples = []
    for img in _images_in(img_dir):
        txt = lab_dir / (img.stem + ".txt")

        def truth(img: Path = img, txt: Path = txt) -> tuple[np.ndarray, np.ndarray | None]:
            rgb, _ = read_rgb(img)
            if not txt.exists():
                return np.zeros(rgb.shape[:2], np.int32), None
            return _yolo_labels(txt, rgb, classes), None

        samples.append(Sample(img.name, img, truth))
    if not samples:
        raise DetectError(f"no images in {img_dir}")
    return samples


def _is_yolo(folder: Path) -> bool:
    if (folder / "labels").is_dir():
        return any((folder / "labels").glob("*.txt"))
    return any(folder.glob("*.txt")) and bool(_images_in(folder))


def load_samples(data: str | Path, image_root: str | Path | None = None) -> list[Sample]:
    """Any of the module's formats: a pass folder or a folder of them, a COCO JSON, a folder of
    ``*_mask.png`` semantic masks, a YOLO folder."""
    data = Path(data)
    if data.is_file() and data.suffix.lower() == ".json":
        return coco_samples(data, image_root)
    if (data / "images").is_dir() and (data / "masks").is_dir():
        return pass_samples(data)
    if data.is_dir():
        subs = sorted(p for p in data.iterdir() if (p / "images").is_dir() and (p / "masks").is_dir())
        if subs:
            return [s for sub in subs for s in pass_samples(sub)]
        if any(data.glob("*" + MASK_SUFFIX)):
            return png_mask_samples(data)
        if _is_yolo(data):
            return yolo_samples(data)
    raise DetectError(
        f"{data} is none of: a pass folder (images/, masks/, ids/) or a folder of them, a COCO JSON, "
        f"a folder of <image>{MASK_SUFFIX} semantic masks, a YOLO folder (images/ + labels/*.txt)"
    )
