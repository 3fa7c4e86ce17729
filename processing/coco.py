"""COCO instance annotations (the export of CVAT, Label Studio, Roboflow, labelme2coco...) as stock masks.

``load_coco(path)`` reads a COCO ``instances`` JSON and returns one ``CocoImage`` per image, whose
``labels()`` paints every kept annotation (polygons, uncompressed or compressed RLE) into an int32 label
image (0 = background, k = the k-th annotation of that image). ``iscrowd`` annotations are stock pixels
but not countable instances: they go into ``ignore()``, which evaluation leaves out of the matching.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

logger = logging.getLogger(__name__)


class CocoError(ValueError):
    """A COCO file that cannot be read as instance annotations."""


@dataclass(frozen=True)
class CocoAnnotation:
    id: int
    category: str
    segmentation: Any  # list of polygons [[x1, y1, x2, y2, ...], ...] or an RLE dict
    iscrowd: bool = False


@dataclass
class CocoImage:
    id: int
    file_name: str
    path: Path  # file_name resolved against the image root
    width: int
    height: int
    annotations: list[CocoAnnotation] = field(default_factory=list)

    def labels(self) -> np.ndarray:
        """int32 label image, one label per non-crowd annotation (later ones paint over earlier)."""
        labels = np.zeros((self.height, self.width), np.int32)
        k = 0
        for ann in self.annotations:
            if ann.iscrowd:
                continue
            k += 1
            labels[segmentation_mask(ann.segmentation, self.height, self.width)] = k
        return labels

    def ignore(self) -> np.ndarray:
        """Boolean mask of crowd regions."""
        out = np.zeros((self.height, self.width), bool)
        for ann in self.annotations:
            if ann.iscrowd:
                out |= segmentation_mask(ann.segmentation, self.height, self.width)
        return out

    def mask(self) -> np.ndarray:
        """Boolean stock mask: every kept annotation, crowd ones included."""
        return (self.labels() > 0) | self.ignore()


def load_coco(
    path: str | Path, image_root: str | Path | None = None, categories: Sequence[str] | None = None
) -> list[CocoImage]:
    """Read a COCO JSON. ``image_root`` defaults to the JSON's folder (and its ``images/`` subfolder
    when the file names are not found there). ``categories`` keeps only those category names (case
    insensitive); by default every category counts as stock."""
    path = Path(path)
    try:
        doc = json.loads(path.read_text())
    except FileNotFoundError as err:
        raise CocoError(f"COCO file not found: {path}") from err
    except json.JSONDecodeError as err:
        raise CocoError(f"{path} is not JSON: {err}") from err
    if (
        not isinstance(doc, dict)
        or not isinstance(doc.get("images"), list)
        or not isinstance(doc.get("annotations"), list)
    ):
        raise CocoError(f"{path} is not a COCO instances file (needs 'images' and 'annotations' lists)")
    cats = {int(c["id"]): str(c.get("name", c["id"])) for c in doc.get("categories", []) if "id" in c}
    wanted = {c.lower() for c in categories} if categories else None
    root = Path(image_root) if image_root is not None else path.parent
    images: dict[int, CocoImage] = {}
    for im in doc["images"]:
        try:
            file_name = str(im["file_name"])
            width, height = int(im["width"]), int(im["height"])
            image_id = int(im["id"])
        except (KeyError, TypeError, ValueError) as err:
            raise CocoError(f"{path}: image entry {im!r} lacks id/file_name/width/height") from err
        images[image_id] = CocoImage(
            image_id, file_name, _resolve(root, file_name, image_root is None), width, height
        )
    for ann in doc["annotations"]:
        try:
            image = images[int(ann["image_id"])]
        except KeyError as err:
            raise CocoError(
                f"{path}: annotation {ann.get('id')} refers to unknown image {ann.get('image_id')}"
            ) from err
        name = cats.get(int(ann.get("category_id", -1)), str(ann.get("category_id")))
        if wanted is not None and name.lower() not in wanted:
            continue
        seg = ann.get("segmentation")
        if not seg:
            logger.warning("%s: annotation %s has no segmentation; skipped", path, ann.get("id"))
            continue
        image.annotations.append(
            CocoAnnotation(int(ann.get("id", 0)), name, seg, bool(ann.get("iscrowd", 0)))
        )
    return [images[k] for k in sorted(images)]


def _resolve(root: Path, file_name: str, guess: bool) -> Path:
    p = root / file_name
    if guess and not p.exists() and (root / "images" / file_name).exists():
        return root / "images" / file_name
    return p


def segmentation_mask(seg: Any, height: int, width: int) -> np.ndarray:
    """Boolean mask of one COCO segmentation (polygon list, or RLE with list or string counts)."""
    if isinstance(seg, dict):
        return rle_decode(seg, height, width)
    if isinstance(seg, list):
        return polygons_mask(seg, height, width)
    raise CocoError(f"unknown segmentation form {type(seg).__name__}")


def polygons_mask(polygons: list[Any], height: int, width: int) -> np.ndarray:
    """Fill COCO polygons (flat [x, y, ...] lists) into a boolean mask.

    COCO coordinates put pixel (i, j) on the square [i, i+1) x [j, j+1); a pixel is inside when its
    centre is (even-odd rule, half-open), so the square 0,0 10,0 10,10 0,10 covers exactly 100 pixels.
    Several polygons of one annotation are united.
    """
    if polygons and isinstance(polygons[0], (int, float)):
        polygons = [polygons]  # a single flat polygon, as some tools write
    out = np.zeros((height, width), bool)
    for poly in polygons:
        xy = np.asarray(poly, np.float64).reshape(-1, 2)
        if len(xy) < 3:
            raise CocoError(f"polygon with {len(xy)} points")
        out |= _scanline_fill(xy, height, width)
    return out


def _scanline_fill(xy: np.ndarray, height: int, width: int) -> np.ndarray:
    x0, y0 = xy[:, 0], xy[:, 1]
    x1, y1 = np.roll(x0, -1), np.roll(y0, -1)
    rows_list, xs_list = [], []
    for ax, ay, bx, by in zip(x0, y0, x1, y1, strict=True):
        if ay == by:
            continue  # horizontal edges cross no pixel-centre row
        lo, hi = min(ay, by), max(ay, by)
        r = np.arange(max(0, int(np.ceil(lo - 0.5))), min(height, int(np.ceil(hi - 0.5))))
        if not len(r):
            continue
        yc = r + 0.5
        rows_list.append(r)
        xs_list.append(ax + (yc - ay) * (bx - ax) / (by - ay))
    canvas = np.zeros((height, width + 1), np.int32)
    if rows_list:
        rows = np.concatenate(rows_list)
        xs = np.concatenate(xs_list)
        order = np.lexsort((xs, rows))
        rows, xs = rows[order], xs[order]
        # crossings pair up within each row: [x_a, x_b) spans, pixel c inside when c + 0.5 in the span
        starts = np.clip(np.ceil(xs[0::2] - 0.5), 0, width).astype(np.int64)
        ends = np.clip(np.ceil(xs[1::2] - 0.5), 0, width).astype(np.int64)
        np.add.at(canvas, (rows[0::2], starts), 1)
        np.add.at(canvas, (rows[1::2], ends), -1)
    return np.cumsum(canvas, axis=1)[:, :width] > 0


def rle_decode(rle: dict[str, Any], height: int, width: int) -> np.ndarray:
    """Decode a COCO RLE (column-major runs starting with background)."""
    size = rle.get("size", [height, width])
    h, w = int(size[0]), int(size[1])
    counts = rle.get("counts")
    if isinstance(counts, str | bytes):
        counts = _rle_string_counts(counts.encode() if isinstance(counts, str) else counts)
    if not isinstance(counts, list):
        raise CocoError("RLE without counts")
    flat = np.zeros(h * w, bool)
    pos = 0
    value = False
    for run in counts:
        run = int(run)
        if run < 0 or pos + run > h * w:
            raise CocoError("RLE runs overflow the image")
        if value:
            flat[pos : pos + run] = True
        pos += run
        value = not value
    mask = flat.reshape(w, h).T
    if (h, w) != (height, width):
        raise CocoError(f"RLE size {w}x{h} differs from the image's {width}x{height}")
    return mask


def _rle_string_counts(s: bytes) -> list[int]:
    """pycocotools' compressed counts: 5-bit groups (+48) with a continuation bit, deltas from the
    run two back after the third run."""
    counts: list[int] = []
    p = 0
    while p < len(s):
        x = 0
        k = 0
        more = True
        while more:
            c = s[p] - 48
            x |= (c & 0x1F) << (5 * k)
            more = bool(c & 0x20)
            p += 1
            k += 1
            if not more and (c & 0x10):
                x |= -1 << (5 * k)
        if len(counts) > 2:
            x += counts[-2]
        counts.append(x)
    return counts


def rle_encode(mask: np.ndarray) -> dict[str, Any]:
    """Uncompressed COCO RLE of a boolean mask (what tests and exporters write)."""
    flat = np.asarray(mask, bool).T.ravel()
    change = np.flatnonzero(np.diff(flat.astype(np.int8))) + 1
    bounds = np.concatenate([[0], change, [flat.size]])
    runs = np.diff(bounds).tolist()
    if flat.size and flat[0]:
        runs = [0] + runs
    return {"size": [int(mask.shape[0]), int(mask.shape[1])], "counts": runs}
