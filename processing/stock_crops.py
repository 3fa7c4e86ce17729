"""Stock crops: each stock's best views of an acquisition, cut from the original RGB, and its NDVI there.

Made once by publish (``publish/crops/views.json`` present = done; a re-run only re-records them). Each
stock's points (``stocks/stocks.ply``, sampled as the reflectance stage samples them) are projected into
every registered RGB view through the georef poses. A point is *seen* in a view when it lands in the
frame, on the detector's stock mask (not behind leaves) and no other stock's point lies in front of it
(a coarse z-buffer of all stocks); a view's score is the share of the stock's points it sees. The best
``VIEWS_PER_STOCK`` views are cut around the stock's projected points (padded), scaled to at most
``CROP_LONG_SIDE`` pixels, with the outline (convex hull of those points) in the crop's pixels. Where the
capture has NIR and RED bands, the NDVI crop is the same window carried into each band by the RGB-to-band
mapping of the reflectance stage, as reflectance (radiance over sunshine irradiance), colour-coded
(``NDVI_RANGE`` red to green, grey where undefined).
"""

from __future__ import annotations

import json
import logging
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from processing.context import StageContext
from processing.sequoia_meta import MetadataError, irradiance, radiance, read_band
from processing.stages.dense import mask_path, resolve_masks
from processing.stages.detect import read_mask
from processing.stages.reflectance import _calibrated_homographies, _scaling, posed_stocks

logger = logging.getLogger(__name__)
VIEWS_PER_STOCK = 2
MIN_SCORE = 0.05  # a view seeing fewer of the stock's points is not a view of it
MIN_POINTS = 10
OCCLUDED_M = 0.10  # behind another stock's point by more than this: hidden
ZBUF_CELL_PX = 8
PAD = 0.15  # of the box size, each side, plus PAD_PX
PAD_PX = 12
CROP_LONG_SIDE = 480
NDVI_RANGE = (0.0, 1.0)
CROPS = "crops"


@dataclass
class Candidate:
    target_index: int
    image: str
    score: float
    points: int
    uv: np.ndarray  # its in-frame projections, full RGB pixels
    centred: float  # distance of their centre from the image centre, in half-diagonals (tie-break)


def write(ctx: StageContext, out: Path) -> list[dict[str, Any]]:
    """The views of ``ctx``'s stocks (cut now, or as cut before), as recorded in ``out/crops/views.json``."""
    index = out / CROPS / "views.json"
    if index.is_file():
        return list(json.loads(index.read_text()))
    stocks, views, captures = posed_stocks(ctx, "stock crops")
    masks = resolve_masks(ctx)
    chosen = best_views(stocks, views, masks, ctx)
    (out / CROPS).mkdir(parents=True, exist_ok=True)
    records = _cut_all(ctx, chosen, captures, out)
    index.with_suffix(".part").write_text(json.dumps(records, indent=1))
    index.with_suffix(".part").replace(index)
    ctx.report(1.0, f"{len(records)} crops of {len({r['target_index'] for r in records})} stocks")
    return records


def best_views(stocks: dict[int, np.ndarray], views: list[Any], masks: Path | None,
               ctx: StageContext | None = None) -> dict[int, list[Candidate]]:  # fmt: skip
    """Per stock, its best views (most points seen, then nearest the image centre), best first."""
    found: dict[int, list[Candidate]] = defaultdict(list)
    for k, view in enumerate(views):
        if ctx is not None:
            ctx.report(0.5 * k / max(len(views), 1), f"choosing views: {k + 1}/{len(views)}")
        mask = read_mask(mask_path(masks, view.name)) if masks else None
        for cand in _seen_in(view, stocks, mask):
            found[cand.target_index].append(cand)
    return {
        sid: sorted(c, key=lambda c: (-c.score, c.centred))[:VIEWS_PER_STOCK] for sid, c in sorted(found.items())
    }


def _seen_in(view: Any, stocks: dict[int, np.ndarray], mask: np.ndarray | None) -> list[Candidate]:
    w, h = view.size
    ids = np.concatenate([np.full(len(p), sid) for sid, p in stocks.items()]) if stocks else np.empty(0, int)
    uv, z = view.project(np.concatenate(list(stocks.values()))) if stocks else (np.empty((0, 2)), np.empty(0))
    inside = (z > 0.05) & (uv[:, 0] >= 0) & (uv[:, 1] >= 0) & (uv[:, 0] < w) & (uv[:, 1] < h)
    seen = inside & ~_occluded(uv, z, ids, inside, (w, h))
    if mask is not None:
        mh, mw = mask.shape[:2]
        px = np.clip((uv[:, 0] * mw / w).astype(int), 0, mw - 1)
        py = np.clip((uv[:, 1] * mh / h).astype(int), 0, mh - 1)
        seen &= mask[py, px] > 0
    half_diagonal = float(np.hypot(w, h)) / 2
    out = []
    for sid, pts in stocks.items():
        own = ids == sid
        n_in = int(np.count_nonzero(inside & own))
        score = float(np.count_nonzero(seen & own)) / len(pts)
        if n_in < MIN_POINTS or score < MIN_SCORE:
            continue
        in_uv = uv[inside & own]
        centred = float(np.hypot(*(in_uv.mean(axis=0) - (w / 2, h / 2)))) / half_diagonal
        out.append(Candidate(sid, view.name, score, n_in, in_uv, centred))
    return out


def _occluded(uv: np.ndarray, z: np.ndarray, ids: np.ndarray, inside: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Points with another stock's point in front of them in the same z-buffer cell."""
    hidden = np.zeros(len(z), bool)
    if not inside.any():
        return hidden
    gw, gh = size[0] // ZBUF_CELL_PX + 1, size[1] // ZBUF_CELL_PX + 1
    cell = np.full(len(z), -1)
    cell[inside] = (uv[inside, 1] // ZBUF_CELL_PX).astype(int) * gw + (uv[inside, 0] // ZBUF_CELL_PX).astype(int)
    nearest = np.full(gw * gh, np.inf)
    owner = np.full(gw * gh, -1)
    order = np.flatnonzero(inside)[np.argsort(-z[inside])]  # far to near: the nearest writes last
    nearest[cell[order]] = z[order]
    owner[cell[order]] = ids[order]
    sel = np.flatnonzero(inside)
    hidden[sel] = (owner[cell[sel]] != ids[sel]) & (z[sel] > nearest[cell[sel]] + OCCLUDED_M)
    return hidden


def _cut_all(ctx: StageContext, chosen: dict[int, list[Candidate]], captures: dict[str, dict],
             out: Path) -> list[dict[str, Any]]:  # fmt: skip
    """Cut every chosen view, one image decoded at a time."""
    import cv2

    by_image: dict[str, list[tuple[int, Candidate]]] = defaultdict(list)
    for cands in chosen.values():
        for rank, c in enumerate(cands, start=1):
            by_image[c.image].append((rank, c))
    homographies = _calibrated_homographies(ctx)
    records = []
    for k, (name, cuts) in enumerate(sorted(by_image.items())):
        ctx.report(0.5 + 0.5 * k / max(len(by_image), 1), f"cutting crops: image {k + 1}/{len(by_image)}")
        rgb = cv2.imread(str(ctx.images() / name), cv2.IMREAD_COLOR)
        if rgb is None:
            logger.warning("crops: cannot decode %s; its views are left out", name)
            continue
        ndvi = _ndvi_image(ctx, captures.get(name, {}), rgb.shape[1::-1], homographies)
        for rank, c in cuts:
            records.append(_cut(rgb, ndvi, c, rank, out))
    return sorted(records, key=lambda r: (r["target_index"], r["rank"]))


def _cut(rgb: np.ndarray, ndvi: Any, c: Candidate, rank: int, out: Path) -> dict[str, Any]:
    import cv2

    h, w = rgb.shape[:2]
    lo, hi = c.uv.min(axis=0), c.uv.max(axis=0)
    pad = PAD * (hi - lo) + PAD_PX
    x0, y0 = (int(v) for v in np.floor(np.maximum(lo - pad, 0)))
    x1, y1 = int(np.ceil(min(hi[0] + pad[0], w))), int(np.ceil(min(hi[1] + pad[1], h)))
    scale = min(1.0, CROP_LONG_SIDE / max(x1 - x0, y1 - y0))
    size = (max(1, round((x1 - x0) * scale)), max(1, round((y1 - y0) * scale)))
    crop = cv2.resize(rgb[y0:y1, x0:x1], size, interpolation=cv2.INTER_AREA) if scale < 1 else rgb[y0:y1, x0:x1]
    stem = f"t{c.target_index}_r{rank}"
    cv2.imwrite(str(out / CROPS / f"{stem}.jpg"), crop, [cv2.IMWRITE_JPEG_QUALITY, 90])
    ndvi_name = None
    if ndvi is not None:
        ndvi_name = f"{CROPS}/{stem}_ndvi.png"
        cv2.imwrite(str(out / ndvi_name), ndvi((x0, y0), scale, size))
    hull = cv2.convexHull(c.uv.astype(np.float32)).reshape(-1, 2)
    outline = [[round(float((x - x0) * scale), 1), round(float((y - y0) * scale), 1)] for x, y in hull]
    return {"target_index": c.target_index, "rank": rank, "image": c.image, "score": round(c.score, 4),
            "points": c.points, "box": [x0, y0, x1, y1], "width": size[0], "height": size[1], "outline": outline,
            "rgb": f"{CROPS}/{stem}.jpg", "ndvi": ndvi_name}  # fmt: skip


def _ndvi_image(ctx: StageContext, capture: dict, rgb_size: tuple[int, int],
                homographies: dict[str, np.ndarray]) -> Any:  # fmt: skip
    """A function (box origin, scale, crop size) -> colour NDVI crop, or None without usable bands."""
    import cv2

    bands = {}
    for band in ("NIR", "RED"):
        name = (capture.get("bands") or {}).get(band)
        if not name or not (ctx.images() / name).is_file():
            return None
        try:
            pixels, meta = read_band(ctx.images() / name)
            values = (np.pi * radiance(pixels, meta) / irradiance(meta)).astype(np.float32)
        except MetadataError as err:
            logger.debug("crops: %s: %s", name, err)
            return None
        bands[band] = (values, homographies.get(band, _scaling(rgb_size, values.shape[::-1])))

    def render(origin: tuple[int, int], scale: float, size: tuple[int, int]) -> np.ndarray:
        # crop pixel -> full RGB pixel -> band pixel: sample each band on the crop's grid
        crop_to_rgb = np.array([[1 / scale, 0, origin[0]], [0, 1 / scale, origin[1]], [0, 0, 1]])
        nir, red = (cv2.warpPerspective(v, H @ crop_to_rgb, size, flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                                        borderMode=cv2.BORDER_CONSTANT, borderValue=np.nan)
                    for v, H in (bands["NIR"], bands["RED"]))  # fmt: skip
        with np.errstate(invalid="ignore", divide="ignore"):
            index = (nir - red) / (nir + red)
        return colour_ndvi(index)

    return render


def colour_ndvi(index: np.ndarray) -> np.ndarray:
    """BGR image: NDVI_RANGE from red through yellow to green; grey where undefined."""
    lo, hi = NDVI_RANGE
    t = np.clip((np.nan_to_num(index, nan=lo) - lo) / (hi - lo), 0, 1)
    red = np.where(t < 0.5, 215, 215 - (t - 0.5) * 2 * 189)
    green = np.where(t < 0.5, 48 + t * 2 * 170, 218 - (t - 0.5) * 2 * 68)
    bgr = np.stack([np.full_like(t, 39), green, red], axis=-1)
    bgr[~np.isfinite(index)] = 160
    return bgr.astype(np.uint8)
