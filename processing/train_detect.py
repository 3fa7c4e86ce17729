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
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from processing.detect import DetectError, cpu_count, list_images, mask_name, read_rgb
from processing.model_contract import ModelContract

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
    lr: float = 3e-3
    weight_decay: float = 1e-4
    base: int = 16  # channels of the first level; levels: base, 2b, 4b, 6b
    threads: int | None = None
    seed: int = 0
    threshold: float = 0.5
    min_instance_px: int = 40  # at the working resolution
    val_every_s: float = 120.0


# -- data ---------------------------------------------------------------------------------------------


@dataclass
class Dataset:
    images: np.ndarray  # uint8 [N, h, w, 3] RGB at the working size
    targets: np.ndarray  # float32 [N, h, w] stock share of each working pixel (soft labels)
    names: list[str]


def _resize(a: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    import cv2

    if (a.shape[1], a.shape[0]) == size:
        return a
    return cv2.resize(a, size, interpolation=cv2.INTER_AREA)


def load_dataset(data: Sequence[str | Path], size: tuple[int, int], image_root: str | Path | None = None,
                 log: Callable[[str], None] | None = None) -> Dataset:  # fmt: skip
    """Every labelled image of ``data`` (pass folders, folders of pass folders, COCO JSON), at ``size``."""
    import cv2

    pairs: list[tuple[Path, Callable[..., np.ndarray]]] = []
    for item in data:
        p = Path(item)
        if p.is_file() and p.suffix.lower() == ".json":
            from processing.coco import load_coco

            for im in load_coco(p, image_root):
                pairs.append((im.path, im.mask))
            continue
        folders = (
            [p]
            if (p / "images").is_dir()
            else sorted(q for q in p.iterdir() if (q / "images").is_dir())
            if p.is_dir()
            else []
        )
        if not folders:
            raise TrainError(
                f"{p} is neither a pass folder (images/ + masks/), a folder of them, nor a COCO JSON"
            )
        for folder in folders:
            for img in list_images(folder / "images"):
                mpath = folder / "masks" / mask_name(img)
                if not mpath.exists():
                    raise TrainError(f"no truth mask for {img} (expected {mpath})")

                def load(mpath: Path = mpath) -> np.ndarray:
                    m = cv2.imread(str(mpath), cv2.IMREAD_GRAYSCALE)
                    if m is None:
                        raise TrainError(f"cannot read mask {mpath}")
                    return m > 0

                pairs.append((img, load))
    if not pairs:
        raise TrainError("no labelled images in " + ", ".join(map(str, data)))
    images = np.empty((len(pairs), size[1], size[0], 3), np.uint8)
    targets = np.empty((len(pairs), size[1], size[0]), np.float32)
    for i, (img, load) in enumerate(pairs):
        rgb, full = read_rgb(img, size)
        mask = load()
        if mask.shape != (full[1], full[0]):
            raise TrainError(
                f"mask of {img} is {mask.shape[1]}x{mask.shape[0]}, the image {full[0]}x{full[1]}"
            )
        images[i] = _resize(rgb, size)
        targets[i] = _resize(mask.astype(np.float32), size)
        if log and (i + 1) % 200 == 0:
            log(f"loaded {i + 1}/{len(pairs)} images")
    return Dataset(images, targets, [str(p) for p, _ in pairs])


# -- augmentation (numpy / OpenCV, at the working size) -----------------------------------------------


def augment(rng: np.random.Generator, img: Any, target: Any) -> tuple[np.ndarray, np.ndarray]:
    """One random variant of (image, target): geometry on both, photometry on the image."""
    import cv2

    x: Any
    h, w = target.shape
    if rng.random() < 0.5:
        img, target = img[:, ::-1], target[:, ::-1]
    if rng.random() < 0.7:  # zoom and shift (distance to the row and camera height vary)
        s = float(np.exp(rng.uniform(np.log(0.8), np.log(1.3))))
        angle = float(rng.normal(0, 3))
        m = cv2.getRotationMatrix2D((w / 2, h / 2), angle, s).astype(np.float64)
        m[:, 2] += rng.uniform(-0.1, 0.1, 2) * np.array([w, h], np.float64)
        img = cv2.warpAffine(
            np.ascontiguousarray(img), m, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT
        )
        target = cv2.warpAffine(np.ascontiguousarray(target), m, (w, h), flags=cv2.INTER_LINEAR,
                                borderMode=cv2.BORDER_REFLECT)  # fmt: skip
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
    return out, np.ascontiguousarray(target)


def to_input(images: np.ndarray) -> np.ndarray:
    """uint8 [N, h, w, 3] RGB -> float32 NCHW normalised as the contract says."""
    x: Any = images.astype(np.float32) * np.float32(1 / 255)
    x = (x - np.asarray(MEAN, np.float32)) / np.asarray(STD, np.float32)
    return np.ascontiguousarray(x.transpose(0, 3, 1, 2))


# -- the network --------------------------------------------------------------------------------------


def build_net(base: int = 16) -> Any:
    """A small U-Net: 4 levels (1/2 .. 1/16), bilinear upsampling, a full-resolution head that also
    sees the input image (sharp edges). ~0.3 M parameters at base 16."""
    import torch
    from torch import nn
    from torch.nn import functional as F  # noqa: N812

    def block(cin: int, cout: int, stride: int = 1, dilation: int = 1) -> nn.Sequential:
        return nn.Sequential(
            nn.Conv2d(cin, cout, 3, stride, padding=dilation, dilation=dilation, bias=False),
            nn.BatchNorm2d(cout),
            nn.ReLU(inplace=True),
        )

    c1, c2, c3, c4 = base, base * 2, base * 4, base * 6

    class UNet(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.d1 = nn.Sequential(block(3, c1, 2), block(c1, c1))  # 1/2
            self.d2 = nn.Sequential(block(c1, c2, 2), block(c2, c2))  # 1/4
            self.d3 = nn.Sequential(block(c2, c3, 2), block(c3, c3))  # 1/8
            self.d4 = nn.Sequential(block(c3, c4, 2), block(c4, c4, dilation=2), block(c4, c4))  # 1/16
            self.u3 = block(c4 + c3, c3)
            self.u2 = block(c3 + c2, c2)
            self.u1 = block(c2 + c1, c1)
            self.head = nn.Sequential(block(c1 + 3, 8), nn.Conv2d(8, 1, 1))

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
            return self.head(torch.cat([self.up(y, x), x], 1))  # logits [N, 1, h, w]

    return UNet()


# -- training -----------------------------------------------------------------------------------------


def _import_torch() -> Any:
    try:
        import torch
    except ImportError as err:
        raise TrainError("training needs torch: pip install 'vinemap[train]' (torch==2.13.0)") from err
    return torch


def _iou_at(probs: np.ndarray, targets: np.ndarray, thr: float) -> float:
    p = probs >= thr
    t = targets >= 0.5
    union = (p | t).sum()
    return float((p & t).sum() / union) if union else float("nan")


def predict(net: Any, images: np.ndarray, batch: int = 16) -> np.ndarray:
    """Stock probability [N, h, w] of uint8 images with a torch net (eval mode)."""
    torch = _import_torch()
    net.eval()
    out = []
    with torch.no_grad():
        for i in range(0, len(images), batch):
            x = torch.from_numpy(to_input(images[i : i + batch]))
            out.append(torch.sigmoid(net(x))[:, 0].numpy())
    return np.concatenate(out) if out else np.zeros((0,) + images.shape[1:3], np.float32)


def train(
    data: Sequence[str | Path],
    out: str | Path,
    cfg: TrainConfig | None = None,
    *,
    val: Sequence[str | Path] = (),
    image_root: str | Path | None = None,
    log: Callable[[str], None] = logger.info,
) -> dict[str, Any]:
    """Train on ``data``, pick the threshold on ``val`` (else on the training images), export to ``out``."""
    torch = _import_torch()
    cfg = cfg or TrainConfig()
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
    n_params = sum(p.numel() for p in net.parameters())
    opt = torch.optim.AdamW(net.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    budget = cfg.minutes * 60.0
    t0 = time.monotonic()
    step = epoch = 0
    n = len(train_set.images)
    last_val = t0
    best: tuple[float, dict[str, Any] | None] = (-1.0, None)
    losses: list[float] = []
    done = False
    while not done:
        order = rng.permutation(n)
        for start in range(0, n - min(cfg.batch, n) + 1, cfg.batch):
            elapsed = time.monotonic() - t0
            if elapsed >= budget:
                done = True
                break
            frac = elapsed / budget
            warm = min(1.0, (step + 1) / 50)
            for g in opt.param_groups:
                g["lr"] = cfg.lr * warm * (0.02 + 0.98 * 0.5 * (1 + math.cos(math.pi * frac)))
            idx = order[start : start + cfg.batch]
            pairs = [augment(rng, train_set.images[i], train_set.targets[i]) for i in idx]
            x = torch.from_numpy(to_input(np.stack([p[0] for p in pairs])))
            y = torch.from_numpy(np.stack([p[1] for p in pairs]))[:, None]
            net.train()
            logits = net(x)
            loss = _loss(torch, logits, y)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            losses.append(float(loss))
            step += 1
            if step % 50 == 0:
                log(f"step {step} epoch {epoch} loss {np.mean(losses[-50:]):.4f} lr {opt.param_groups[0]['lr']:.2e} "
                    f"{elapsed:.0f}/{budget:.0f} s")  # fmt: skip
            if val_set is not None and time.monotonic() - last_val >= cfg.val_every_s:
                last_val = time.monotonic()
                iou = _iou_at(predict(net, val_set.images), val_set.targets, cfg.threshold)
                log(f"validation IoU {iou:.4f} at step {step}")
                if frac > 0.5 and iou > best[0]:  # keep the best of the second half
                    best = (iou, {k: v.detach().clone() for k, v in net.state_dict().items()})
        epoch += 1
        if cfg.epochs is not None and epoch >= cfg.epochs:
            done = True
    if val_set is not None:
        final = _iou_at(predict(net, val_set.images), val_set.targets, cfg.threshold)
        if best[1] is not None and best[0] > final:
            log(f"keeping the checkpoint with validation IoU {best[0]:.4f} (last {final:.4f})")
            net.load_state_dict(best[1])
    pick = val_set or train_set
    probs = predict(net, pick.images)
    thresholds = np.round(np.arange(0.3, 0.71, 0.05), 2)
    ious = [_iou_at(probs, pick.targets, float(t)) for t in thresholds]
    threshold = float(thresholds[int(np.nanargmax(ious))])
    log(f"threshold {threshold} (IoU {max(ious):.4f} on {'validation' if val_set else 'training'} images)")
    contract = ModelContract(
        width=cfg.width, height=cfg.height, channels="RGB", mean=MEAN, std=STD, layout="NCHW",
        output="probability", resize="resize", threshold=threshold, min_instance_px=cfg.min_instance_px,
        max_batch=8, name=f"vinemap-stock-unet{cfg.base}-{cfg.width}x{cfg.height}",
        description=f"U-Net (base {cfg.base}, {n_params} parameters) trained {time.strftime('%Y-%m-%d')} on "
        f"{n} images for {step} steps; synthetic-vineyard renders are not real vineyards",
    )  # fmt: skip
    out = Path(out)
    export_onnx(net, out, contract, sample=pick.images[: min(4, len(pick.images))])
    result = {
        "model": str(out),
        "bytes": out.stat().st_size,
        "parameters": int(n_params),
        "steps": step,
        "epochs": epoch,
        "train_images": n,
        "val_images": len(val_set.images) if val_set else 0,
        "threshold": threshold,
        "val_iou_working_res": float(max(ious)) if val_set else None,
        "seconds": round(time.monotonic() - t0, 1),
        "config": asdict(cfg),
    }
    return result


def _loss(torch: Any, logits: Any, target: Any) -> Any:
    """BCE + soft Dice (the stock is a small share of the picture; Dice keeps thin arms in play)."""
    bce = torch.nn.functional.binary_cross_entropy_with_logits(logits, target)
    p = torch.sigmoid(logits)
    inter = (p * target).sum(dim=(1, 2, 3))
    dice = 1 - (2 * inter + 1) / (p.sum(dim=(1, 2, 3)) + target.sum(dim=(1, 2, 3)) + 1)
    return bce + dice.mean()


# -- export -------------------------------------------------------------------------------------------


def export_onnx(
    net: Any, path: str | Path, contract: ModelContract, sample: np.ndarray | None = None
) -> Path:
    """Export ``net`` (logits) as an ONNX probability model with ``contract`` in its metadata; check that
    onnxruntime agrees with torch on ``sample`` before the file replaces ``path``."""
    import warnings

    import onnx
    import onnxruntime as ort

    torch = _import_torch()

    class WithSigmoid(torch.nn.Module):  # type: ignore[name-defined]
        def __init__(self, inner: Any) -> None:
            super().__init__()
            self.inner = inner

        def forward(self, x: Any) -> Any:
            return torch.sigmoid(self.inner(x))

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".part")
    wrapped = WithSigmoid(net).eval()
    dummy = torch.zeros(1, 3, contract.height, contract.width)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(
            wrapped, (dummy,), str(tmp), dynamo=False, opset_version=17, input_names=["image"],
            output_names=["prob"], dynamic_axes={"image": {0: "n"}, "prob": {0: "n"}}, do_constant_folding=True,
        )  # fmt: skip
    model = onnx.load(str(tmp))
    del model.metadata_props[:]
    onnx.helper.set_model_props(model, contract.to_metadata())
    onnx.checker.check_model(model)
    onnx.save(model, str(tmp))
    if sample is not None and len(sample):
        x = to_input(sample)
        with torch.no_grad():
            want = wrapped(torch.from_numpy(x)).numpy()
        sess = ort.InferenceSession(str(tmp), providers=["CPUExecutionProvider"])
        got = sess.run(None, {"image": x})[0]
        err = float(np.abs(got - want).max())
        if err > 1e-3:
            tmp.unlink()
            raise TrainError(f"onnxruntime disagrees with torch after export (max error {err:.2e})")
    os.replace(tmp, path)
    return path
