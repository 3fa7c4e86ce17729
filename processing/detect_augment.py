"""Augmentation of the stock-segmentation training images (numpy / OpenCV, at the working size): the
conditions a real camera meets (light from deep shade to hard sun, colour casts, blur, noise, JPEG,
leaves in front of the trunk) and the scales it sees them at (a mosaic of close-up crops makes
far trunks of near ones)."""

from __future__ import annotations

from typing import Any

import numpy as np


def augment(rng: np.random.Generator, img: Any, target: Any, ids: Any,
            crop: tuple[int, int] | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:  # fmt: skip
    """One random variant of (image, soft mask, ids): geometry on all three (ids by nearest), then an
    optional random crop, photometry on the image."""
    import cv2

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
    if rng.random() < OCCLUDE_P:  # leaves and shoots in front of the trunk hide it: truth is what shows
        img, target, ids = occlude(rng, np.ascontiguousarray(img), target, ids)
    out = photometric(rng, np.ascontiguousarray(img))
    return out, np.ascontiguousarray(target), np.ascontiguousarray(ids)


def photometric(rng: np.random.Generator, img: Any) -> np.ndarray:
    """Colour cast, light (deep shade to hard sun, uneven: a shadow field over the picture), blur,
    sensor noise and JPEG artefacts on a uint8 RGB image."""
    import cv2

    x: Any
    x = np.ascontiguousarray(img).astype(np.float32)
    if rng.random() < 0.8:  # colour: white balance, saturation, hue
        x *= rng.uniform(0.85, 1.15, 3).astype(np.float32)
        hsv = cv2.cvtColor(np.clip(x, 0, 255).astype(np.uint8), cv2.COLOR_RGB2HSV).astype(np.float32)
        hsv[..., 0] = (hsv[..., 0] + rng.uniform(-8, 8)) % 180
        hsv[..., 1] *= rng.uniform(0.6, 1.4)
        x = cv2.cvtColor(np.clip(hsv, 0, [179, 255, 255]).astype(np.uint8), cv2.COLOR_HSV2RGB).astype(
            np.float32
        )
    if rng.random() < 0.9:  # light: brightness (deep shade to hard sun), contrast, gamma
        mean = x.mean()
        x = (x - mean) * rng.uniform(0.6, 1.4) + mean * float(np.exp(rng.uniform(np.log(0.35), np.log(1.7))))
        x = 255.0 * (np.clip(x, 0, 255) / 255.0) ** rng.uniform(0.7, 1.4)
    if rng.random() < SHADE_P:  # dappled shade of the canopy / cast shadows: a smooth gain field
        x = x * shade_field(rng, x.shape[:2])[..., None]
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
    return out


OCCLUDE_P = 0.3  # share of training images with leaves drawn in front
SHADE_P = 0.35  # share with a dappled-shade gain field


def shade_field(rng: np.random.Generator, shape: tuple[int, int]) -> np.ndarray:
    """A smooth random gain (0.35 .. 1.25) at ``shape``: blobs of shade and sun, a few per picture."""
    import cv2

    h, w = shape
    coarse = rng.uniform(0.0, 1.0, (int(rng.integers(2, 6)), int(rng.integers(2, 8)))).astype(np.float32)
    field: Any = cv2.resize(coarse, (w, h), interpolation=cv2.INTER_CUBIC)
    lo, hi = float(rng.uniform(0.35, 0.8)), float(rng.uniform(1.0, 1.25))
    return np.clip(lo + (hi - lo) * field, 0.3, 1.3).astype(np.float32)


def occlude(rng: np.random.Generator, img: np.ndarray, target: np.ndarray,
            ids: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:  # fmt: skip
    """Draw 2-12 leaf-like ellipses (greens, with a darker vein-side half) over the picture, mostly in
    its upper part where the canopy hangs; the hidden pixels stop being stock in the truth."""
    import cv2

    h, w = target.shape
    cover = np.zeros((h, w), np.uint8)
    out = img.copy()
    for _ in range(int(rng.integers(2, 13))):
        cx, cy = int(rng.integers(0, w)), int(abs(rng.normal(0, 0.45)) * h)
        ax = int(rng.uniform(0.02, 0.09) * w)
        ay = int(ax * rng.uniform(0.5, 1.0))
        colour = np.array([rng.uniform(30, 110), rng.uniform(70, 170), rng.uniform(20, 80)])
        angle = float(rng.uniform(0, 180))
        leaf = np.zeros((h, w), np.uint8)
        cv2.ellipse(leaf, (cx, min(cy, h - 1)), (max(ax, 2), max(ay, 2)), angle, 0, 360, 1, -1)
        half = np.zeros((h, w), np.uint8)
        cv2.ellipse(half, (cx, min(cy, h - 1)), (max(ax, 2), max(ay, 2)), angle, 0, 180, 1, -1)
        sel = leaf > 0
        out[sel] = np.clip(colour * np.where(half[sel] > 0, 0.75, 1.0)[:, None], 0, 255).astype(np.uint8)
        cover |= leaf
    hidden = cover > 0
    target = np.where(hidden, 0.0, target).astype(np.float32)
    ids = np.where(hidden, 0, ids).astype(ids.dtype)
    return out, target, ids


def mosaic(rng: np.random.Generator, images: np.ndarray, targets: np.ndarray, ids: np.ndarray,
           picks: np.ndarray, grid: tuple[int, int]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:  # fmt: skip
    """``grid`` (columns, rows) of the working-size images ``picks`` side by side, scaled down into one
    working-size image: close-up crops (a trunk filling the picture) become a row of trunks a half to a
    quarter as wide, as the stage sees them on whole frames. Stock ids stay distinct per tile."""
    import cv2

    cols, rows = grid
    h, w = targets.shape[1:]
    tw, th = w // cols, h // rows
    img = np.zeros((th * rows, tw * cols, 3), np.uint8)
    tgt = np.zeros((th * rows, tw * cols), np.float32)
    out_ids = np.zeros((th * rows, tw * cols), np.uint16)
    next_id = 0
    for k, i in enumerate(picks[: cols * rows]):
        y, x = (k // cols) * th, (k % cols) * tw
        img[y : y + th, x : x + tw] = cv2.resize(images[i], (tw, th), interpolation=cv2.INTER_AREA)
        tgt[y : y + th, x : x + tw] = cv2.resize(
            targets[i].astype(np.float32), (tw, th), interpolation=cv2.INTER_AREA
        )
        tile = cv2.resize(ids[i], (tw, th), interpolation=cv2.INTER_NEAREST).astype(np.int64)
        out_ids[y : y + th, x : x + tw] = np.where(tile > 0, tile + next_id, 0)
        next_id += int(ids[i].max())
    if img.shape[:2] != (h, w):
        img = cv2.resize(img, (w, h), interpolation=cv2.INTER_LINEAR)
        tgt = cv2.resize(tgt, (w, h), interpolation=cv2.INTER_LINEAR)
        out_ids = cv2.resize(out_ids, (w, h), interpolation=cv2.INTER_NEAREST)
    return img, tgt, out_ids
