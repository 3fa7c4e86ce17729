"""Training recipe of the stock-segmentation model (the ``[train]`` extra: ``pip install torch==2.13.0``).

A small U-Net learns a per-pixel stock probability at the working resolution from labelled images
(synthetic pass folders with ``masks/``, or COCO polygon annotations), with the augmentations the real
camera needs (light and colour jitter, gamma, motion blur along the row, defocus, sensor noise, JPEG
artefacts, flips, zoom and shift). The learning rate follows a cosine over the time budget, so a run
of N minutes ends with a converged model. The result is exported to ONNX with the vinemap contract in
its ``metadata_props`` (``processing.model_contract``) and checked against onnxruntime before it is
written. torch is imported only inside the functions that need it.
"""

from __future__ import annotations

import logging
import math
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from processing.model_contract import ModelContract
from processing.stages.detect import DetectError, cpu_count, read_rgb

logger = logging.getLogger(__name__)

MEAN = (0.5, 0.5, 0.5)
STD = (0.25, 0.25, 0.25)


class TrainError(DetectError):
    """Training could not run (no torch, no data, unreadable labels)."""


@dataclass
class TrainConfig:
    width: int = 320
    height: int = 240
    minutes: float = 15.0
    epochs: int | None = None
    batch: int = 8
    crop: tuple[int, int] | None = (256, 192)  # training crops of the working-size images (speed)
    lr: float = 3e-3
    weight_decay: float = 1e-4
    base: int = 16  # channels of the first level; levels: base, 2b, 4b, 6b
    threads: int | None = None
    seed: int = 0
    min_instance_px: int = 40  # at the working resolution
    sigma_px: float = 5.0  # centre heatmap Gaussian, working pixels
    val_every_s: float = 300.0
    init: str | None = None  # a .pt state dict of an earlier run (same or narrower base) to continue from
    device: str = "cpu"  # torch device of the network: "cuda" trains on a GPU (augmentation stays on the CPU)


# -- data ---------------------------------------------------------------------------------------------


@dataclass
class Dataset:
    images: np.ndarray  # uint8 [N, h, w, 3] RGB at the working size
    targets: np.ndarray  # float16 [N, h, w] stock share of each working pixel (soft labels)
    ids: np.ndarray  # uint16 [N, h, w] instance per working pixel (nearest), 0 none
    names: list[str]


def load_dataset(data: Sequence[str | Path], size: tuple[int, int], image_root: str | Path | None = None,
                 log: Callable[[str], None] | None = None) -> Dataset:  # fmt: skip
    """Every labelled image of ``data`` (pass folders, folders of pass folders, COCO JSON), at ``size``."""
    import cv2

    from processing.detect_eval import load_samples

    samples = []
    for item in data:
        try:
            samples += load_samples(item, image_root)
        except (DetectError, ValueError) as err:
            raise TrainError(str(err)) from err
    if not samples:
        raise TrainError("no labelled images in " + ", ".join(map(str, data)))
    n = len(samples)
    images = np.empty((n, size[1], size[0], 3), np.uint8)
    targets = np.empty((n, size[1], size[0]), np.float16)
    ids = np.empty((n, size[1], size[0]), np.uint16)
    for i, s in enumerate(samples):
        rgb, full = read_rgb(s.image, size)
        labels, ignore = s.truth()
        if labels.shape != (full[1], full[0]):
            raise TrainError(
                f"truth of {s.image} is {labels.shape[1]}x{labels.shape[0]}, the image {full[0]}x{full[1]}"
            )
        mask = (labels > 0) if ignore is None else (labels > 0) | ignore
        images[i] = (
            rgb
            if (rgb.shape[1], rgb.shape[0]) == size
            else cv2.resize(rgb, size, interpolation=cv2.INTER_AREA)
        )
        targets[i] = cv2.resize(mask.astype(np.float32), size, interpolation=cv2.INTER_AREA)
        _, dense = np.unique(labels, return_inverse=True)  # any id range -> 0..K (0 stays background)
        dense = dense.reshape(labels.shape).astype(np.uint16)
        ids[i] = cv2.resize(dense, size, interpolation=cv2.INTER_NEAREST)
        if log and (i + 1) % 200 == 0:
            log(f"loaded {i + 1}/{n} images")
    return Dataset(images, targets, ids, [str(s.image) for s in samples])


def make_targets(ids: np.ndarray, sigma: float, min_px: int) -> tuple[np.ndarray, np.ndarray]:
    """Centre heatmap (h, w) and offsets (2, h, w) in pixels from each stock pixel to the centre of mass
    of its stock's visible pixels; stocks under ``min_px`` get offsets but no centre."""
    h, w = ids.shape
    flat = ids.ravel().astype(np.int64)
    n = int(flat.max()) + 1
    ys, xs = np.divmod(np.arange(h * w), w)
    counts = np.bincount(flat, minlength=n).astype(np.float64)
    cx = np.bincount(flat, weights=xs, minlength=n) / np.maximum(counts, 1)
    cy = np.bincount(flat, weights=ys, minlength=n) / np.maximum(counts, 1)
    offset = np.zeros((2, h, w), np.float32)
    fg = flat > 0
    offset[0].ravel()[fg] = (cx[flat[fg]] - xs[fg]).astype(np.float32)
    offset[1].ravel()[fg] = (cy[flat[fg]] - ys[fg]).astype(np.float32)
    heat = np.zeros((h, w), np.float32)
    r = int(3 * sigma) + 1
    for k in range(1, n):
        if counts[k] < max(1, min_px):
            continue
        x0, y0 = int(round(cx[k])), int(round(cy[k]))
        xa, xb, ya, yb = max(0, x0 - r), min(w, x0 + r + 1), max(0, y0 - r), min(h, y0 + r + 1)
        if xa >= xb or ya >= yb:
            continue
        gx = np.exp(-((np.arange(xa, xb) - cx[k]) ** 2) / (2 * sigma**2))
        gy = np.exp(-((np.arange(ya, yb) - cy[k]) ** 2) / (2 * sigma**2))
        np.maximum(heat[ya:yb, xa:xb], np.outer(gy, gx), out=heat[ya:yb, xa:xb])
    return heat, offset


def offset_weights(ids: np.ndarray) -> np.ndarray:
    """Per-pixel weights of the offset loss: half spread over the stock pixels, half over the stocks,
    each stock's half shared by its pixels. A pixel mean alone lets the large stocks of the imaged row
    drown out the small ones behind it, whose votes then land on their big neighbour's centre."""
    flat = ids.ravel().astype(np.int64)
    counts = np.bincount(flat, minlength=int(flat.max()) + 1).astype(np.float64)
    counts[0] = 0
    n_px, n_stocks = counts.sum(), int((counts > 0).sum())
    if n_stocks == 0:
        return np.zeros(ids.shape, np.float32)
    per_stock = np.where(counts > 0, 1.0 / (n_stocks * np.maximum(counts, 1)), 0.0)
    w = (flat > 0) / n_px + per_stock[flat]
    return w.reshape(ids.shape).astype(np.float32)


# -- augmentation (numpy / OpenCV, at the working size) -----------------------------------------------


def augment(rng: np.random.Generator, img: Any, target: Any, ids: Any,
            crop: tuple[int, int] | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:  # fmt: skip
    """One random variant of (image, soft mask, ids): geometry on all three (ids by nearest), then an
    optional random crop, photometry on the image."""
    import cv2

    x: Any
    h, w = target.shape
    target = target.astype(np.float32)
    if rng.random() < 0.5:
        img, target, ids = img[:, ::-1], target[:, ::-1], ids[:, ::-1]
    if rng.random() < 0.7:  # zoom and shift (distance to the row and camera height vary)
        s = float(np.exp(rng.uniform(np.log(0.8), np.log(1.3))))
        angle = float(rng.normal(0, 3))
        m = cv2.getRotationMatrix2D((w / 2, h / 2), angle, s).astype(np.float64)
        m[:, 2] += rng.uniform(-0.1, 0.1, 2) * np.array([w, h], np.float64)

        def warp(a: Any, interp: int) -> Any:  # outside the picture is black background: a reflected
            # border would mirror a stock beside itself under one id, with one centre between the two
            a = np.ascontiguousarray(a)
            return cv2.warpAffine(a, m, (w, h), flags=interp, borderMode=cv2.BORDER_CONSTANT)

        img, target, ids = (
            warp(img, cv2.INTER_LINEAR),
            warp(target, cv2.INTER_LINEAR),
            warp(ids, cv2.INTER_NEAREST),
        )
    if crop is not None and (crop[0] < w or crop[1] < h):
        cw, ch = min(crop[0], w), min(crop[1], h)
        x0, y0 = int(rng.integers(0, w - cw + 1)), int(rng.integers(0, h - ch + 1))
        img, target, ids = (
            img[y0 : y0 + ch, x0 : x0 + cw],
            target[y0 : y0 + ch, x0 : x0 + cw],
            ids[y0 : y0 + ch, x0 : x0 + cw],
        )
    x = np.ascontiguousarray(img).astype(np.float32)
    if rng.random() < 0.8:  # colour: white balance, saturation, hue
        x *= rng.uniform(0.85, 1.15, 3).astype(np.float32)
        hsv = cv2.cvtColor(np.clip(x, 0, 255).astype(np.uint8), cv2.COLOR_RGB2HSV).astype(np.float32)
        hsv[..., 0] = (hsv[..., 0] + rng.uniform(-8, 8)) % 180
        hsv[..., 1] *= rng.uniform(0.6, 1.4)
        x = cv2.cvtColor(np.clip(hsv, 0, [179, 255, 255]).astype(np.uint8), cv2.COLOR_HSV2RGB).astype(
            np.float32
        )
    if rng.random() < 0.9:  # light: brightness, contrast, gamma
        mean = x.mean()
        x = (x - mean) * rng.uniform(0.7, 1.3) + mean * rng.uniform(0.55, 1.45)
        x = 255.0 * (np.clip(x, 0, 255) / 255.0) ** rng.uniform(0.7, 1.4)
    if rng.random() < 0.5:  # motion blur along the row (the tractor drives), a few degrees off
        n = int(rng.integers(3, 10))
        k: Any = np.zeros((n, n), np.float32)
        k[n // 2, :] = 1.0
        rot = cv2.getRotationMatrix2D(((n - 1) / 2, (n - 1) / 2), float(rng.normal(0, 8)), 1.0)
        k = cv2.warpAffine(k, rot, (n, n))
        x = cv2.filter2D(x, -1, k / max(k.sum(), 1e-6))
    elif rng.random() < 0.25:  # defocus
        x = cv2.GaussianBlur(x, (0, 0), float(rng.uniform(0.5, 1.3)))
    if rng.random() < 0.7:  # sensor noise
        x = x + rng.normal(0, rng.uniform(1, 9), x.shape).astype(np.float32)
    out: Any = np.clip(x, 0, 255).astype(np.uint8)
    if rng.random() < 0.3:  # JPEG artefacts
        ok, buf = cv2.imencode(".jpg", out, [cv2.IMWRITE_JPEG_QUALITY, int(rng.integers(35, 95))])
        if ok:
            out = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED)
    return out, np.ascontiguousarray(target), np.ascontiguousarray(ids)


def to_input(images: np.ndarray) -> np.ndarray:
    """uint8 [N, h, w, 3] RGB -> float32 NCHW normalised as the contract says."""
    x: Any = images.astype(np.float32) * np.float32(1 / 255)
    x = (x - np.asarray(MEAN, np.float32)) / np.asarray(STD, np.float32)
    return np.ascontiguousarray(x.transpose(0, 3, 1, 2))


# -- the network --------------------------------------------------------------------------------------

OFFSET_SCALE = 32.0  # the offset channels predict pixels / 32 (keeps the raw outputs near 1)


def _level_channels(base: int) -> tuple[int, int, int, int]:
    return base, base * 2, base * 4, base * 6


def _input_groups(base: int) -> dict[str, tuple[int, ...]]:
    """The channel groups concatenated into each decoder convolution (upsampled, skip)."""
    c1, c2, c3, c4 = _level_channels(base)
    return {"u3.0.weight": (c4, c3), "u2.0.weight": (c3, c2), "u1.0.weight": (c2, c1), "head.0.0.weight": (c1, 3)}


def widen_state(old: dict[str, Any], net: Any) -> dict[str, Any]:
    """``old`` (a state dict of a narrower ``build_net``) embedded in ``net``'s fresh state so that the
    wider net computes what the narrow one did (Net2WiderNet): old channels keep their weights, new
    channels start from ``net``'s initialisation, and the weights from new channels into old ones are
    zero. Training then grows the new channels from there."""
    new = net.state_dict()
    base_old, base_new = int(old["d1.0.weight"].shape[0]), int(new["d1.0.weight"].shape[0])
    if base_old > base_new:
        raise TrainError(f"cannot narrow a base-{base_old} network to base {base_new}")
    groups_old, groups_new = _input_groups(base_old), _input_groups(base_new)
    out = {}
    for key, t in new.items():
        if key not in old:
            raise TrainError(f"the earlier network has no {key}")
        o = old[key]
        t = t.clone()
        if t.ndim == 0 or o.shape == t.shape:
            out[key] = o.clone()
            continue
        if t.ndim != o.ndim or any(a > b for a, b in zip(o.shape, t.shape, strict=True)):
            raise TrainError(f"{key}: {tuple(o.shape)} does not fit in {tuple(t.shape)}")
        if t.ndim == 1:  # BatchNorm weight, bias and running statistics
            t[: o.shape[0]] = o
        else:  # convolution [out, in, kh, kw]: old inputs land in each concatenated group's first channels
            n_out = o.shape[0]
            t[:n_out] = 0
            src = dst = 0
            for g_old, g_new in zip(groups_old.get(key, (o.shape[1],)), groups_new.get(key, (t.shape[1],)),
                                    strict=True):  # fmt: skip
                t[:n_out, dst : dst + g_old] = o[:, src : src + g_old]
                src, dst = src + g_old, dst + g_new
        out[key] = t
    return out


def build_net(base: int = 16) -> Any:
    """A small U-Net: 4 levels (1/2 .. 1/16, the last dilated), bilinear upsampling, a light head at the
    working resolution that also sees the input image (sharp edges). Four output channels: stock logit,
    centre heatmap (linear), offset x and y (/ OFFSET_SCALE). ~0.4 M parameters at base 16."""
    import torch
    from torch import nn
    from torch.nn import functional as F  # noqa: N812

    def block(cin: int, cout: int, stride: int = 1, dilation: int = 1) -> nn.Sequential:
        return nn.Sequential(
            nn.Conv2d(cin, cout, 3, stride, padding=dilation, dilation=dilation, bias=False),
            nn.BatchNorm2d(cout),
            nn.ReLU(inplace=True),
        )

    c1, c2, c3, c4 = _level_channels(base)

    class UNet(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.d1 = block(3, c1, 2)  # 1/2
            self.d2 = nn.Sequential(block(c1, c2, 2), block(c2, c2))  # 1/4
            self.d3 = nn.Sequential(block(c2, c3, 2), block(c3, c3))  # 1/8
            self.d4 = nn.Sequential(
                block(c3, c4, 2), block(c4, c4, dilation=2), block(c4, c4, dilation=4)
            )  # 1/16
            self.u3 = block(c4 + c3, c3)
            self.u2 = block(c3 + c2, c2)
            self.u1 = block(c2 + c1, c1)
            self.head = nn.Sequential(block(c1 + 3, 12), nn.Conv2d(12, 4, 1))

        @staticmethod
        def up(x: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
            return F.interpolate(x, size=like.shape[-2:], mode="bilinear", align_corners=False)

        def forward(self, x: torch.Tensor) -> torch.Tensor:
            e1 = self.d1(x)
            e2 = self.d2(e1)
            e3 = self.d3(e2)
            e4 = self.d4(e3)
            y = self.u3(torch.cat([self.up(e4, e3), e3], 1))
            y = self.u2(torch.cat([self.up(y, e2), e2], 1))
            y = self.u1(torch.cat([self.up(y, e1), e1], 1))
            return self.head(torch.cat([self.up(y, x), x], 1))  # [N, 4, h, w]

    return UNet()


# -- training -----------------------------------------------------------------------------------------


def _import_torch() -> Any:
    try:
        import torch
    except ImportError as err:
        raise TrainError("training needs torch: pip install 'vinemap[train]' (torch==2.13.0)") from err
    return torch


def predict(net: Any, images: np.ndarray, batch: int = 16) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(prob [N, h, w], centre [N, h, w], offset [N, 2, h, w] pixels) of uint8 images, torch net in eval
    mode, each averaged with its mirror's as the exported contract's ``flip_average`` has the detector do."""
    torch = _import_torch()
    net.eval()
    dev = next(net.parameters()).device
    probs, centers, offsets = [], [], []
    with torch.no_grad():
        for i in range(0, len(images), batch):
            x = torch.from_numpy(to_input(images[i : i + batch])).to(dev)
            y, m = net(x), net(torch.flip(x, dims=[3])).flip(dims=[3])
            m[:, 2] = -m[:, 2]  # a mirrored offset's dx points the other way
            probs.append(0.5 * (torch.sigmoid(y[:, 0]) + torch.sigmoid(m[:, 0])).cpu().numpy())
            centers.append(0.5 * (y[:, 1].clamp(0, 1) + m[:, 1].clamp(0, 1)).cpu().numpy())
            offsets.append((0.5 * (y[:, 2:4] + m[:, 2:4]) * OFFSET_SCALE).cpu().numpy())
    return np.concatenate(probs), np.concatenate(centers), np.concatenate(offsets)


def _score(data: Dataset, maps: tuple[np.ndarray, np.ndarray, np.ndarray], contract: ModelContract,
           min_fraction: float = 0.001) -> dict[str, float]:  # fmt: skip
    """Working-resolution figures of ``contract``'s thresholds on labelled data (as ``vinemap detect
    eval`` counts them, but on the grid): mask IoU, precision, recall, F1."""
    from processing.detect_eval import match_image
    from processing.stages.detect import _drop_small, group_by_centers

    probs, centers, offsets = maps
    inter = union = tp = fp = n_truth = 0
    for i in range(len(probs)):
        fg = probs[i] >= contract.threshold
        t = data.targets[i] >= 0.5
        inter += int((fg & t).sum())
        union += int((fg | t).sum())
        grid, scores = group_by_centers(fg, probs[i], centers[i], offsets[i], contract)
        grid, scores = _drop_small(grid, scores, contract.min_instance_px)
        got, nt, _ = match_image(grid, scores, data.ids[i].astype(np.int32), None, min_fraction * fg.size)
        tp += sum(g.tp for g in got)
        fp += sum(not g.tp for g in got)
        n_truth += nt
    precision = tp / max(tp + fp, 1)
    recall = tp / max(n_truth, 1)
    return {
        "iou": inter / max(union, 1),
        "precision": precision,
        "recall": recall,
        "f1": 2 * precision * recall / max(precision + recall, 1e-9),
    }


def pick_thresholds(data: Dataset, maps: tuple[np.ndarray, np.ndarray, np.ndarray], base: ModelContract,
                    log: Callable[[str], None] | None = None) -> tuple[dict[str, float], dict[str, float]]:  # fmt: skip
    """Mask threshold, centre threshold and centre NMS distance that maximise F1 + IoU on ``data``."""
    best: tuple[float, dict[str, float], dict[str, float]] | None = None
    for thr in (0.4, 0.5, 0.6):
        for cthr in (0.1, 0.2, 0.3, 0.4):
            for nms in (7, 11, 15, 21):
                c = replace(base, threshold=thr, center_threshold=cthr, center_nms_px=nms)
                f = _score(data, maps, c)
                if log:
                    log(
                        f"mask {thr} centre {cthr} nms {nms}: "
                        + ", ".join(f"{k} {v:.4f}" for k, v in f.items())
                    )
                if best is None or f["f1"] + f["iou"] > best[0]:
                    best = (
                        f["f1"] + f["iou"],
                        {"threshold": thr, "center_threshold": cthr, "center_nms_px": nms},
                        f,
                    )
    assert best is not None
    return best[1], best[2]


def tune(model: str | Path, data: Sequence[str | Path], out: str | Path, *, image_root: str | Path | None = None,
         log: Callable[[str], None] = logger.info) -> dict[str, Any]:  # fmt: skip
    """Pick a grouping model's thresholds again on labelled ``data`` (no training, no torch): the same
    network with new contract values in its metadata, written to ``out``."""
    import onnx

    from processing.stages.detect import Detector

    det = Detector(model)
    c = det.contract
    if not c.grouping:
        raise TrainError(f"{model} has no centre/offset outputs to tune")
    dataset = load_dataset(data, (c.width, c.height), image_root, log)
    maps = det._maps(list(dataset.images))
    arrays = (np.stack([m.prob for m in maps]), np.stack([m.center for m in maps]),  # type: ignore[misc]
              np.stack([m.offset for m in maps]))  # type: ignore[misc]  # fmt: skip
    params, figures = pick_thresholds(dataset, arrays, c)
    tuned = replace(c, threshold=params["threshold"], center_threshold=params["center_threshold"],
                    center_nms_px=int(params["center_nms_px"]))  # fmt: skip
    proto = onnx.load(str(model))
    del proto.metadata_props[:]
    onnx.helper.set_model_props(proto, tuned.to_metadata())
    out = Path(out)
    tmp = out.with_name(out.name + ".part")
    onnx.save(proto, str(tmp))
    os.replace(tmp, out)
    log(
        f"thresholds {params} on {len(dataset.images)} images: "
        + ", ".join(f"{k} {v:.4f}" for k, v in figures.items())
    )
    return {"model": str(out), "params": params, "working_res_figures": figures}


def _contract(cfg: TrainConfig, threshold: float, center_threshold: float, description: str) -> ModelContract:
    return ModelContract(
        width=cfg.width, height=cfg.height, channels="RGB", mean=MEAN, std=STD, layout="NCHW",
        output="probability", resize="resize", threshold=threshold, min_instance_px=cfg.min_instance_px,
        max_batch=8, probability_output="prob", center_output="center", offset_output="offset",
        center_threshold=center_threshold, center_nms_px=7, max_instances=64, flip_average=True,
        name=f"vinemap-stock-unet{cfg.base}-{cfg.width}x{cfg.height}", description=description,
    )  # fmt: skip


def train(
    data: Sequence[str | Path],
    out: str | Path,
    cfg: TrainConfig | None = None,
    *,
    val: Sequence[str | Path] = (),
    image_root: str | Path | None = None,
    log: Callable[[str], None] = logger.info,
) -> dict[str, Any]:
    """Train on ``data``; pick the thresholds on ``val`` (else on the training images); export to ``out``."""
    torch = _import_torch()
    cfg = cfg or TrainConfig()
    dev = _device(torch, cfg.device)
    size = (cfg.width, cfg.height)
    torch.set_num_threads(cfg.threads or cpu_count())
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    t_load = time.monotonic()
    train_set = load_dataset(data, size, image_root, log)
    val_set = load_dataset(val, size, image_root, log) if val else None
    log(f"{len(train_set.images)} training images, {len(val_set.images) if val_set else 0} validation images "
        f"at {size[0]}x{size[1]}, loaded in {time.monotonic() - t_load:.0f} s")  # fmt: skip
    net = build_net(cfg.base)
    if cfg.init:
        try:
            state = torch.load(cfg.init, map_location="cpu", weights_only=True)
            if state["d1.0.weight"].shape[0] != cfg.base:
                state = widen_state(state, net)
                log(f"widened {cfg.init} to base {cfg.base}")
            net.load_state_dict(state)
        except (OSError, RuntimeError, KeyError) as err:
            raise TrainError(f"cannot continue from {cfg.init}: {err}") from err
        log(f"continuing from {cfg.init}")
    net = net.to(dev)
    n_params = sum(p.numel() for p in net.parameters())
    opt = torch.optim.AdamW(net.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    budget = cfg.minutes * 60.0
    t0 = time.monotonic()
    step = epoch = 0
    n = len(train_set.images)
    batch = min(cfg.batch, n)
    last_val = t0
    losses: list[list[float]] = []
    done = False
    while not done:
        order = rng.permutation(n)
        for start in range(0, n - batch + 1, batch):
            elapsed = time.monotonic() - t0
            if elapsed >= budget:
                done = True
                break
            frac = elapsed / budget
            warm = min(1.0, (step + 1) / 50)
            for g in opt.param_groups:
                g["lr"] = cfg.lr * warm * (0.02 + 0.98 * 0.5 * (1 + math.cos(math.pi * frac)))
            xs, ms, hs, os_ = [], [], [], []
            for i in order[start : start + batch]:
                img, m, ids = augment(
                    rng, train_set.images[i], train_set.targets[i], train_set.ids[i], cfg.crop
                )
                heat, off = make_targets(ids, cfg.sigma_px, cfg.min_instance_px // 4)
                xs.append(img)
                ms.append(m)
                hs.append(heat)
                os_.append(np.concatenate([off, offset_weights(ids)[None]]))
            x = torch.from_numpy(to_input(np.stack(xs))).to(dev)
            mask_t = torch.from_numpy(np.stack(ms))[:, None].to(dev)
            heat_t = torch.from_numpy(np.stack(hs))[:, None].to(dev)
            off_t = torch.from_numpy(np.stack(os_)).to(dev)
            net.train()
            parts = _loss(torch, net(x), mask_t, heat_t, off_t)
            loss = parts[0] + parts[1] + parts[2]
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            losses.append([float(p.detach()) for p in parts])
            step += 1
            if step % 50 == 0:
                m_seg, m_heat, m_off = np.mean(losses[-50:], axis=0)
                log(f"step {step} epoch {epoch} loss mask {m_seg:.3f} centre {m_heat:.3f} offset {m_off:.3f} "
                    f"lr {opt.param_groups[0]['lr']:.2e} {elapsed:.0f}/{budget:.0f} s")  # fmt: skip
            if val_set is not None and time.monotonic() - last_val >= cfg.val_every_s:
                f = _score(val_set, predict(net, val_set.images), _contract(cfg, 0.5, 0.2, ""))
                log(f"validation at step {step}: " + ", ".join(f"{k} {v:.4f}" for k, v in f.items()))
                last_val = time.monotonic()
        epoch += 1
        if cfg.epochs is not None and epoch >= cfg.epochs:
            done = True
    pick = val_set or train_set
    maps = predict(net, pick.images)
    params, figures = pick_thresholds(pick, maps, _contract(cfg, 0.5, 0.2, ""))
    log(f"thresholds {params} on {'validation' if val_set else 'training'} images: "
        + ", ".join(f"{k} {v:.4f}" for k, v in figures.items()))  # fmt: skip
    threshold, center_threshold = params["threshold"], params["center_threshold"]
    description = (
        f"U-Net (base {cfg.base}, {n_params} parameters) with centre/offset grouping, trained "
        f"{time.strftime('%Y-%m-%d')} on {n} images for {step} steps; synthetic-vineyard renders, not real vineyards"
    )
    contract = replace(
        _contract(cfg, threshold, center_threshold, description), center_nms_px=int(params["center_nms_px"])
    )
    out = Path(out)
    net = net.cpu()  # export and the onnxruntime check run on the CPU
    export_onnx(net, out, contract, sample=pick.images[: min(4, len(pick.images))])
    torch.save(net.state_dict(), out.with_suffix(".pt"))  # to continue training (--init)
    return {
        "model": str(out),
        "bytes": out.stat().st_size,
        "parameters": int(n_params),
        "steps": step,
        "epochs": epoch,
        "train_images": n,
        "val_images": len(val_set.images) if val_set else 0,
        "threshold": threshold,
        "center_threshold": center_threshold,
        "working_res_figures": figures,
        "seconds": round(time.monotonic() - t0, 1),
        "config": asdict(cfg),
    }


def _device(torch: Any, name: str) -> Any:
    try:
        dev = torch.device(name)
    except RuntimeError as err:
        raise TrainError(f"unknown torch device {name!r}: {err}") from err
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise TrainError(f"device {name!r}: this torch build sees no CUDA GPU (torch {torch.__version__})")
    return dev


HARD_PIXEL_SHARE = 0.05  # the mask loss adds the mean BCE of each image's hardest 5 % of pixels
CENTRE_PEAK_WEIGHT = 4.0  # heatmap errors near a centre count up to 1 + this (small stocks' peaks)
OFFSET_LOSS_WEIGHT = 0.04  # per pixel of L1: the votes decide more of the grouping than the peaks do


def _loss(torch: Any, y: Any, mask: Any, heat: Any, off: Any) -> tuple[Any, Any, Any]:
    """Mask: BCE + BCE of the hardest pixels + soft Dice (stocks are a small share of the picture; Dice
    keeps thin arms in play, the hard pixels are posts, trunk shadows and edges that a mean BCE forgives).
    Centre: MSE x 200 on the heatmap, weighted up near the centres (a missing peak merges its stock
    into a neighbour); offsets: L1 x OFFSET_LOSS_WEIGHT in pixels, weighted by ``off``'s third channel
    (``offset_weights``: pixels and stocks in equal parts)."""
    logits = y[:, :1]
    per_px = torch.nn.functional.binary_cross_entropy_with_logits(logits, mask, reduction="none").flatten(1)
    k = max(1, int(HARD_PIXEL_SHARE * per_px.shape[1]))
    bce = per_px.mean() + torch.topk(per_px, k, dim=1).values.mean()
    p = torch.sigmoid(logits)
    inter = (p * mask).sum(dim=(1, 2, 3))
    dice = 1 - (2 * inter + 1) / (p.sum(dim=(1, 2, 3)) + mask.sum(dim=(1, 2, 3)) + 1)
    heat_loss = 200.0 * torch.mean((y[:, 1:2] - heat) ** 2 * (1 + CENTRE_PEAK_WEIGHT * heat))
    weight = off[:, 2:3]
    l1 = (torch.abs(y[:, 2:4] * OFFSET_SCALE - off[:, :2]) * weight).sum() / weight.sum().clamp(min=1e-6)
    return bce + dice.mean(), heat_loss, OFFSET_LOSS_WEIGHT * l1


# -- export -------------------------------------------------------------------------------------------


def export_onnx(
    net: Any, path: str | Path, contract: ModelContract, sample: np.ndarray | None = None
) -> Path:
    """Export ``net`` (4 raw channels) as an ONNX probability model with centre/offset grouping and
    ``contract`` in its metadata; check that
    onnxruntime agrees with torch on ``sample`` before the file replaces ``path``."""
    import warnings

    import onnx
    import onnxruntime as ort

    torch = _import_torch()

    class Heads(torch.nn.Module):  # type: ignore[name-defined]
        def __init__(self, inner: Any) -> None:
            super().__init__()
            self.inner = inner

        def forward(self, x: Any) -> Any:
            y = self.inner(x)
            return torch.sigmoid(y[:, 0:1]), y[:, 1:2].clamp(0, 1), y[:, 2:4] * OFFSET_SCALE

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".part")
    wrapped = Heads(net).eval()
    dummy = torch.zeros(1, 3, contract.height, contract.width)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(
            wrapped, (dummy,), str(tmp), dynamo=False, opset_version=17, input_names=["image"],
            output_names=["prob", "center", "offset"], do_constant_folding=True,
            dynamic_axes={"image": {0: "n"}, "prob": {0: "n"}, "center": {0: "n"}, "offset": {0: "n"}},
        )  # fmt: skip
    model = onnx.load(str(tmp))
    del model.metadata_props[:]
    onnx.helper.set_model_props(model, contract.to_metadata())
    onnx.checker.check_model(model)
    onnx.save(model, str(tmp))
    if sample is not None and len(sample):
        x = to_input(sample)
        with torch.no_grad():
            want = [t.numpy() for t in wrapped(torch.from_numpy(x))]
        sess = ort.InferenceSession(str(tmp), providers=["CPUExecutionProvider"])
        got = sess.run(["prob", "center", "offset"], {"image": x})
        err = max(
            float(np.abs(g - w).max() / max(1.0, np.abs(w).max())) for g, w in zip(got, want, strict=True)
        )
        if err > 1e-3:
            tmp.unlink()
            raise TrainError(f"onnxruntime disagrees with torch after export (max error {err:.2e})")
    os.replace(tmp, path)
    return path
