"""Detection stage: vine-stock masks for every RGB image, with onnxruntime on the CPU.

Output, per image ``NAME`` (e.g. ``IMG_260504_101112_0001_RGB.JPG``):
  ``<work_dir>/detect/masks/NAME.png``  8-bit grey, the RGB image's full size, 255 = stock, 0 = not: the
                                        form pycolmap's ``ImageReaderOptions.mask_path`` reads (black pixels
                                        drop keypoints) and the dense stage uses to keep stock pixels.
  ``<work_dir>/detect/instances.json``  per image: size and the stock instances (label, score, area in
                                        pixels, bbox [x, y, w, h], centroid [x, y]), plus the model used.

The model is any ONNX file that declares the contract of ``processing.model_contract``; the shipped
default is ``processing/models/stock_seg.onnx``. A probability model's instances are the 8-connected
components of its thresholded mask (score = mean probability); an instance model's are its own masks.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from processing.detect_grouping import components, drop_small, group_by_centers, tile_starts
from processing.model_contract import DetectError, ModelContractError, load_contract
from processing.models import DEFAULT_MODEL

logger = logging.getLogger(__name__)

__all__ = [
    "DEFAULT_MODEL",
    "DetectError",
    "Detection",
    "DetectSummary",
    "Detector",
    "Instance",
    "ModelContractError",
    "detect_images",
    "mask_name",
    "read_mask",
    "read_rgb",
    "run",
    "write_mask",
]

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".tif", ".tiff")
Progress = Callable[[float, str], None]


def _no_progress(fraction: float, message: str) -> None:
    pass


class _Settings(Protocol):
    model: Path | None


class _Context(Protocol):
    """What this stage reads of ``processing.context.StageContext``."""

    acq_dir: Path
    work_dir: Path
    settings: _Settings
    progress: Progress


@dataclass(frozen=True)
class Instance:
    """One detected stock in one image (pixel coordinates of the full image)."""

    label: int
    score: float
    area: int
    bbox: tuple[int, int, int, int]  # x, y, width, height
    centroid: tuple[float, float]  # x, y


@dataclass
class Detection:
    """The result for one image: binary mask (uint8 0/255, full size), instance labels (int32 full size,
    0 = none; None when not asked for) and the instances (label k = ``instances[k-1]``)."""

    mask: np.ndarray
    labels: np.ndarray | None
    instances: list[Instance]


@dataclass
class _Maps:
    prob: np.ndarray  # (h, w) stock probability
    center: np.ndarray | None = None  # (h, w) centre heatmap
    offset: np.ndarray | None = None  # (2, h, w) dx, dy to the centre, grid pixels


@dataclass(frozen=True)
class DetectSummary:
    out_dir: Path
    instances_path: Path
    images: int
    skipped: int
    instances: int
    seconds: float


# -- images and masks on disk -------------------------------------------------------------------------


def mask_name(image: str | Path) -> str:
    """The mask file name of an image: the image's full name plus ``.png`` (COLMAP's convention)."""
    return Path(image).name + ".png"


def image_size(path: Path) -> tuple[int, int]:
    """(width, height) of an image file from its header, without decoding it."""
    from PIL import Image

    try:
        with Image.open(path) as im:
            return int(im.width), int(im.height)
    except FileNotFoundError:
        raise
    except Exception as err:
        raise DetectError(f"cannot read image {path}: {err}") from err


def read_rgb(path: str | Path, min_size: tuple[int, int] | None = None) -> tuple[np.ndarray, tuple[int, int]]:
    """Decode an image as RGB uint8; return it and the file's full (width, height).

    With ``min_size`` a JPEG is decoded at 1/2, 1/4 or 1/8 scale (libjpeg's DCT scaling, an area
    average, much faster than a full decode) as long as that stays at least ``min_size``. EXIF
    orientation is ignored: masks follow the stored pixel grid, as COLMAP reads it.
    """
    import cv2

    path = Path(path)
    full = image_size(path)
    flags = cv2.IMREAD_COLOR | cv2.IMREAD_IGNORE_ORIENTATION
    if min_size and path.suffix.lower() in (".jpg", ".jpeg"):
        for factor, reduced in ((8, cv2.IMREAD_REDUCED_COLOR_8), (4, cv2.IMREAD_REDUCED_COLOR_4),
                                (2, cv2.IMREAD_REDUCED_COLOR_2)):  # fmt: skip
            if full[0] // factor >= min_size[0] and full[1] // factor >= min_size[1]:
                flags = reduced | cv2.IMREAD_IGNORE_ORIENTATION
                break
    bgr = cv2.imread(str(path), flags)
    if bgr is None:
        raise DetectError(f"cannot decode image {path}")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), full


def write_mask(path: Path, mask: np.ndarray) -> None:
    """Write a 0/255 mask as an 8-bit grey PNG, atomically (a crash leaves no half file). Run-length
    deflate without row filters: a 4608x3456 mask in ~25 ms instead of ~115 ms (default filters)."""
    import cv2

    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".part.png")
    params = [cv2.IMWRITE_PNG_COMPRESSION, 1, cv2.IMWRITE_PNG_STRATEGY, cv2.IMWRITE_PNG_STRATEGY_RLE,
              cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_NONE]  # fmt: skip
    if not cv2.imwrite(str(tmp), np.ascontiguousarray(mask, dtype=np.uint8), params):
        raise DetectError(f"cannot write mask {path}")
    os.replace(tmp, path)


def read_mask(path: str | Path) -> np.ndarray:
    """A mask PNG as a boolean array (True = stock)."""
    import cv2

    m = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if m is None:
        raise DetectError(f"cannot read mask {path}")
    if m.ndim == 3:
        m = m[..., 0]
    return m > 0


# -- the detector -------------------------------------------------------------------------------------


def cpu_count() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


class Detector:
    """An ONNX stock-segmentation model behind its contract.

    ``detect(images)`` takes RGB uint8 arrays (any size; a reduced decode of a large image is fine when
    ``full_sizes`` says the size the masks must have) and returns one ``Detection`` each.
    """

    def __init__(
        self, model: str | Path | None = None, *, threads: int | None = None, batch: int | None = None
    ):
        import onnxruntime as ort

        self.path = Path(model) if model is not None else DEFAULT_MODEL
        self.contract, self.io = load_contract(self.path)
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = threads or cpu_count()
        opts.inter_op_num_threads = 1
        opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        try:
            self.session = ort.InferenceSession(str(self.path), opts, providers=["CPUExecutionProvider"])
        except Exception as err:
            raise ModelContractError(f"onnxruntime cannot load {self.path}: {err}") from err
        shape = next(i.shape for i in self.session.get_inputs() if i.name == self.io.input)
        self.fixed_batch = shape[0] if isinstance(shape[0], int) else None
        self.batch = self.fixed_batch or min(batch or self.contract.max_batch, self.contract.max_batch)
        logger.info(
            "detector %s (%s, %s %dx%d, %s), batch %d, %d threads",
            self.path.name, self.contract.name or "unnamed", self.contract.output, self.contract.width,
            self.contract.height, self.contract.resize, self.batch, opts.intra_op_num_threads,
        )  # fmt: skip

    @property
    def input_size(self) -> tuple[int, int]:
        return self.contract.width, self.contract.height

    @property
    def decode_size(self) -> tuple[int, int] | None:
        """The smallest size ``read_rgb`` may decode images at for this model: its input size when it
        resizes, None (full size) when it tiles."""
        return None if self.contract.resize == "tile" else self.input_size

    def describe(self) -> dict[str, Any]:
        return {
            "path": str(self.path),
            "name": self.contract.name,
            "sha256": hashlib.sha256(self.path.read_bytes()).hexdigest(),
            "contract": self.contract.to_metadata(),
        }

    # one image -> network input
    def _prepare(self, rgb: np.ndarray) -> np.ndarray:
        import cv2

        c = self.contract
        if rgb.shape[1] != c.width or rgb.shape[0] != c.height:
            shrink = rgb.shape[1] > c.width
            rgb = cv2.resize(
                rgb, (c.width, c.height), interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR
            )
        return self._normalise(rgb)

    def _normalise(self, rgb: np.ndarray) -> np.ndarray:
        c = self.contract
        x = rgb[..., ::-1] if c.channels == "BGR" else rgb
        x = (x.astype(np.float32) * np.float32(1 / 255) - np.asarray(c.mean, np.float32)) / np.asarray(
            c.std, np.float32
        )
        return np.ascontiguousarray(x.transpose(2, 0, 1) if c.layout == "NCHW" else x)

    def _run(self, batch: list[np.ndarray]) -> list[np.ndarray]:
        n = len(batch)
        if self.fixed_batch and n < self.fixed_batch:
            batch = batch + [np.zeros_like(batch[0])] * (self.fixed_batch - n)
        try:
            outs = self.session.run(list(self.io.outputs), {self.io.input: np.stack(batch)})
        except Exception as err:
            raise DetectError(f"inference failed with {self.path.name}: {err}") from err
        return outs

    def probabilities(self, images: Sequence[np.ndarray]) -> list[np.ndarray]:
        """Per-pixel stock probability (float32) of each image: at the working size for the resize
        policy, at the image's own size for tiling. Probability models only."""
        return [m.prob for m in self._maps(images)]

    def _maps(self, images: Sequence[np.ndarray]) -> list[_Maps]:
        if self.contract.output != "probability":
            raise DetectError(f"{self.path.name} is an instance model; it has no per-pixel probability")
        if self.contract.resize == "tile":
            return [_Maps(self._tiled(img)) for img in images]
        out = self._network_maps(images)
        if self.contract.flip_average:
            mirrored = self._network_maps([np.ascontiguousarray(img[:, ::-1]) for img in images])
            out = [_average(m, f) for m, f in zip(out, mirrored, strict=True)]
        return out

    def _network_maps(self, images: Sequence[np.ndarray]) -> list[_Maps]:
        out: list[_Maps] = []
        for start in range(0, len(images), self.batch):
            chunk = [self._prepare(img) for img in images[start : start + self.batch]]
            outs = self._run(chunk)
            for i in range(len(chunk)):
                prob = self._stock_channel(outs[0][i])
                if self.contract.grouping:
                    out.append(
                        _Maps(prob, np.asarray(outs[1][i][0], np.float32), np.asarray(outs[2][i], np.float32))
                    )
                else:
                    out.append(_Maps(prob))
        return out

    def _stock_channel(self, p: np.ndarray) -> np.ndarray:
        p = p[self.contract.stock_channel] if p.ndim == 3 else p
        return np.asarray(p, dtype=np.float32)

    def _tiled(self, rgb: np.ndarray) -> np.ndarray:
        c = self.contract
        h, w = rgb.shape[:2]
        ph, pw = max(h, c.height), max(w, c.width)
        if (ph, pw) != (h, w):  # smaller than one tile: pad
            rgb = np.pad(rgb, ((0, ph - h), (0, pw - w), (0, 0)), mode="reflect")
        ys = tile_starts(ph, c.height, c.tile_overlap)
        xs = tile_starts(pw, c.width, c.tile_overlap)
        prob = np.zeros((ph, pw), np.float32)
        tiles = [(y, x) for y in ys for x in xs]
        for start in range(0, len(tiles), self.batch):
            chunk = tiles[start : start + self.batch]
            (out, *_) = self._run([self._normalise(rgb[y : y + c.height, x : x + c.width]) for y, x in chunk])
            for (y, x), p in zip(chunk, out, strict=False):
                view = prob[y : y + c.height, x : x + c.width]
                np.maximum(view, self._stock_channel(p), out=view)
        return prob[:h, :w]

    def detect(
        self,
        images: Sequence[np.ndarray],
        full_sizes: Sequence[tuple[int, int]] | None = None,
        *,
        labels: bool = True,
    ) -> list[Detection]:
        """Masks and instances at ``full_sizes`` (width, height; default: each image's own size).
        ``labels=False`` skips the full-size instance label image (the stage does not need it)."""
        sizes = list(full_sizes) if full_sizes is not None else [(im.shape[1], im.shape[0]) for im in images]
        if len(sizes) != len(images):
            raise ValueError("full_sizes must have one entry per image")
        if self.contract.output == "probability":
            maps = self._maps(images)
            return [self._from_probability(m, size, labels) for m, size in zip(maps, sizes, strict=True)]
        out = []
        for img, size in zip(images, sizes, strict=True):
            masks, scores = self._run([self._prepare(img)])
            out.append(self._from_instances(masks, scores, size))
        return out

    def _from_probability(self, maps: _Maps, size: tuple[int, int], want_labels: bool) -> Detection:
        """Instances on the probability grid (cheap), the mask at full size from the upsampled
        probability (sub-pixel edges), full-size labels only when asked."""
        import cv2

        c = self.contract
        width, height = size
        prob = maps.prob
        gh, gw = prob.shape
        fg = prob >= c.threshold
        if maps.center is not None and maps.offset is not None:
            grid, scores = group_by_centers(fg, prob, maps.center, maps.offset, c)
        else:
            grid, scores = components(fg, prob)
        grid, scores = drop_small(grid, scores, c.min_instance_px)
        sx, sy = width / gw, height / gh
        instances = _grid_instances(grid, scores, sx, sy)
        if grid.max() == 0:
            mask = np.zeros((height, width), np.uint8)
            return Detection(mask, np.zeros((height, width), np.int32) if want_labels else None, instances)
        # the kept instances, one grid pixel wider, bound the upsampled mask (dropped specks vanish)
        keep = cv2.dilate((grid > 0).astype(np.uint8), np.ones((3, 3), np.uint8))
        p8: Any = np.round(np.where(keep > 0, prob, 0.0) * 255).astype(np.uint8)
        if (gh, gw) != (height, width):
            p8 = cv2.resize(p8, (width, height), interpolation=cv2.INTER_LINEAR)
        thr = max(1, int(np.ceil(c.threshold * 255 - 1e-6)))
        mask = cv2.threshold(p8, thr - 1, 255, cv2.THRESH_BINARY)[1]
        full_labels = None
        if want_labels:
            filled: Any = grid.astype(np.uint16)
            filled = np.where(filled > 0, filled, cv2.dilate(filled, np.ones((3, 3), np.uint8)))
            if (gh, gw) != (height, width):
                filled = cv2.resize(filled, (width, height), interpolation=cv2.INTER_NEAREST)
            full_labels = np.where(mask > 0, filled, 0).astype(np.int32)
        return Detection(mask, full_labels, instances)

    def _from_instances(self, masks: np.ndarray, scores: np.ndarray, size: tuple[int, int]) -> Detection:
        import cv2

        c = self.contract
        width, height = size
        masks = np.asarray(masks, np.float32)
        scores = np.asarray(scores, np.float32).reshape(-1)
        if masks.ndim == 4:
            masks = masks[:, 0] if masks.shape[1] == 1 else masks[0]
        if masks.ndim != 3 or masks.shape[0] != scores.shape[0]:
            raise DetectError(f"instance outputs disagree: masks {masks.shape}, scores {scores.shape}")
        labels = np.zeros((height, width), np.int32)
        instances: list[Instance] = []
        min_area = c.min_instance_px * (width * height) / (c.width * c.height)
        # paint low scores first so the best instance owns overlapping pixels
        order = [int(i) for i in np.argsort(scores, kind="stable") if scores[i] >= c.score_threshold]
        painted: list[tuple[int, np.ndarray]] = []
        for i in order:
            m = masks[i]
            if m.shape != (height, width):
                m = cv2.resize(m, (width, height), interpolation=cv2.INTER_LINEAR)
            binary = m >= c.mask_threshold
            if binary.sum() < max(1, min_area):
                continue
            painted.append((i, binary))
            labels[binary] = len(painted)
        for label, (i, _) in enumerate(painted, start=1):
            own = labels == label
            area = int(own.sum())
            if area == 0:
                continue
            ys, xs = np.nonzero(own)
            bbox = (int(xs.min()), int(ys.min()), int(xs.max() - xs.min() + 1), int(ys.max() - ys.min() + 1))
            instances.append(
                Instance(label, float(scores[i]), area, bbox, (float(xs.mean()), float(ys.mean())))
            )
        # renumber by descending score, 1..n
        instances.sort(key=lambda inst: -inst.score)
        relabel = np.zeros(len(painted) + 1, np.int32)
        final = []
        for new, inst in enumerate(instances, start=1):
            relabel[inst.label] = new
            final.append(Instance(new, inst.score, inst.area, inst.bbox, inst.centroid))
        labels = relabel[labels]
        return Detection((labels > 0).astype(np.uint8) * 255, labels, final)


def _average(maps: _Maps, mirrored: _Maps) -> _Maps:
    """The maps of an image averaged with those of its mirror (flipped back; offsets' dx negated)."""
    prob = 0.5 * (maps.prob + mirrored.prob[:, ::-1])
    if maps.center is None or maps.offset is None or mirrored.center is None or mirrored.offset is None:
        return _Maps(prob)
    offset = mirrored.offset[:, :, ::-1] * np.array([-1.0, 1.0], np.float32)[:, None, None]
    return _Maps(prob, 0.5 * (maps.center + mirrored.center[:, ::-1]), 0.5 * (maps.offset + offset))


def _grid_instances(grid: np.ndarray, scores: list[float], sx: float, sy: float) -> list[Instance]:
    """Instance records in full-image pixels from the grid labels (area, bbox and centroid scaled)."""
    out = []
    for k, score in enumerate(scores, start=1):
        ys, xs = np.nonzero(grid == k)
        x0, y0 = int(np.floor(xs.min() * sx)), int(np.floor(ys.min() * sy))
        x1, y1 = int(np.ceil((xs.max() + 1) * sx)), int(np.ceil((ys.max() + 1) * sy))
        cx, cy = (xs.mean() + 0.5) * sx - 0.5, (ys.mean() + 0.5) * sy - 0.5
        area = int(round(len(xs) * sx * sy))
        out.append(
            Instance(k, round(score, 4), area, (x0, y0, x1 - x0, y1 - y0), (round(cx, 2), round(cy, 2)))
        )
    return out


# -- folders of images ---------------------------------------------------------------------------------


def list_images(folder: Path, pattern: str | None = None) -> list[Path]:
    """Images of a folder, sorted: ``*_RGB.JPG`` when the folder is a Sequoia acquisition (its
    band TIFFs are not segmented), else every image file."""
    if not folder.is_dir():
        raise DetectError(f"not a folder of images: {folder}")
    files = sorted(p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES)
    if pattern:
        return [p for p in files if p.match(pattern)]
    rgb = [p for p in files if p.stem.upper().endswith("_RGB")]
    return rgb or files


def _load_instances(path: Path) -> dict[str, Any]:
    if not path.exists():
        return {}
    try:
        doc = json.loads(path.read_text())
        return dict(doc.get("images", {}))
    except (json.JSONDecodeError, AttributeError) as err:
        logger.warning("ignoring unreadable %s (%s); its images are detected again", path, err)
        return {}


def _write_json(path: Path, doc: dict[str, Any]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".part")
    tmp.write_text(json.dumps(doc, indent=1))
    os.replace(tmp, path)


def _image_record(path: Path, size: tuple[int, int], det: Detection) -> dict[str, Any]:
    return {
        "width": size[0],
        "height": size[1],
        "mask": mask_name(path),
        "instances": [asdict(i) for i in det.instances],
    }


def _decoded(paths: Sequence[Path], min_size: tuple[int, int] | None, pool: ThreadPoolExecutor,
             ahead: int) -> Iterator[tuple[Path, np.ndarray, tuple[int, int]]]:  # fmt: skip
    """Decode images on the pool, a few ahead of the consumer (cv2 releases the GIL)."""
    pending: list[tuple[Path, Future[tuple[np.ndarray, tuple[int, int]]]]] = []
    it = iter(paths)
    for p in it:
        pending.append((p, pool.submit(read_rgb, p, min_size)))
        if len(pending) >= ahead:
            break
    while pending:
        p, fut = pending.pop(0)
        nxt = next(it, None)
        if nxt is not None:
            pending.append((nxt, pool.submit(read_rgb, nxt, min_size)))
        rgb, size = fut.result()
        yield p, rgb, size


def detect_images(
    paths: Iterable[str | Path],
    model: str | Path | Detector | None,
    out_dir: str | Path,
    progress: Progress | None = None,
    *,
    instances_path: str | Path | None = None,
    skip_existing: bool = True,
    threads: int | None = None,
) -> DetectSummary:
    """Detect stocks in ``paths``; write ``out_dir/<image name>.png`` masks and an instances JSON
    (default ``out_dir/instances.json``). Images whose mask and record exist are skipped (resumable)."""
    t0 = time.monotonic()
    progress = progress or _no_progress
    images = [Path(p) for p in paths]
    names = [p.name for p in images]
    if len(set(names)) != len(names):
        raise DetectError("two input images share a file name; their masks would collide")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    inst_path = Path(instances_path) if instances_path is not None else out_dir / "instances.json"
    records = _load_instances(inst_path) if skip_existing else {}
    todo = [
        p for p in images if not (skip_existing and p.name in records and (out_dir / mask_name(p)).exists())
    ]
    skipped = len(images) - len(todo)
    if not todo and inst_path.exists():
        progress(1.0, f"{len(images)} masks already there")
        return DetectSummary(
            out_dir, inst_path, len(images), skipped, _count(records, names), time.monotonic() - t0
        )
    detector = model if isinstance(model, Detector) else Detector(model, threads=threads)
    min_size = detector.decode_size
    done = skipped
    doc = {"model": detector.describe(), "images": records}
    progress(done / max(1, len(images)), f"detecting stocks in {len(todo)} images")
    with ThreadPoolExecutor(max_workers=2, thread_name_prefix="detect-io") as pool:
        writes: list[Future[None]] = []
        batch: list[tuple[Path, np.ndarray, tuple[int, int]]] = []

        def flush() -> None:
            nonlocal done
            dets = detector.detect([b[1] for b in batch], [b[2] for b in batch], labels=False)
            for (p, _, size), det in zip(batch, dets, strict=True):
                writes.append(pool.submit(write_mask, out_dir / mask_name(p), det.mask))
                records[p.name] = _image_record(p, size, det)
            done += len(batch)
            batch.clear()
            progress(done / len(images), f"{done}/{len(images)} images")

        for item in _decoded(todo, min_size, pool, ahead=detector.batch + 2):
            batch.append(item)
            if len(batch) >= detector.batch:
                flush()
        if batch:
            flush()
        for w in writes:
            w.result()
    doc["images"] = {n: records[n] for n in sorted(records)}
    _write_json(inst_path, doc)
    return DetectSummary(
        out_dir, inst_path, len(images), skipped, _count(records, names), time.monotonic() - t0
    )


def _count(records: dict[str, Any], names: Sequence[str]) -> int:
    return sum(len(records[n]["instances"]) for n in names if n in records)


def run(ctx: _Context) -> Path:
    """The detect stage: masks of the acquisition's RGB images (``ctx.acq_dir/images/*_RGB.JPG``) under
    ``ctx.work_dir/detect/masks`` (or ``ctx.masks_dir``), instances in ``ctx.work_dir/detect/instances.json``."""
    images_dir = ctx.images() if hasattr(ctx, "images") else Path(ctx.acq_dir) / "images"
    images = list_images(Path(images_dir))
    if not images:
        raise DetectError(f"no images to detect stocks in under {images_dir}")
    out = Path(ctx.work_dir) / "detect"
    masks = getattr(ctx, "masks_dir", None) or out / "masks"
    model = getattr(ctx.settings, "model", None)
    summary = detect_images(
        images, model, masks, getattr(ctx, "report", ctx.progress), instances_path=out / "instances.json"
    )
    logger.info(
        "detect: %d images (%d already done), %d stock instances, %.1f s",
        summary.images, summary.skipped, summary.instances, summary.seconds,
    )  # fmt: skip
    return summary.out_dir
