"""Stock crops on a processed block (tests/processed_block.py): each crop holds its stock's points, shows the
stock the renderer drew there, is cut from the original image, and is made once.

The checks stand apart from the crop code: points are projected by pycolmap through the georef model's own
camera (distortion included), and the stock a crop shows is read from the renderer's per-pixel truth
(``ids/``), never from the registration being shown.
"""

from __future__ import annotations

import json
import sqlite3
from collections import defaultdict
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from logbook import Logbook
from processing import publish, stock_crops
from processing.ingest import Plan
from processing.plyio import read_ply
from tests.processed_block import Block

pytest_plugins = ("tests.processed_block",)


def views_of(block: Block) -> list[dict[str, Any]]:
    conn = sqlite3.connect(block.logbook_path)
    conn.row_factory = sqlite3.Row
    try:
        return [dict(r) for r in conn.execute(
            "SELECT v.*, o.stock_id, a.uuid, a.row FROM stock_views v JOIN stock_observations o ON "
            "o.acquisition_id = v.acquisition_id AND o.target_index = v.target_index "
            "JOIN acquisitions a ON a.id = v.acquisition_id ORDER BY v.id")]  # fmt: skip
    finally:
        conn.close()


def projected(block: Block, view: dict[str, Any]) -> np.ndarray:
    """The stock's points (all of them) in the view's image, full-size pixels (OpenCV convention)."""
    import pycolmap

    work = block.work_dir / view["uuid"]
    cams = json.loads((work / "georef" / "cameras.json").read_text())
    cloud = read_ply(work / "stocks" / "stocks.ply")
    pts = cloud.points[cloud.stock_id == view["target_index"]] - np.asarray(cams["origin"])
    rec = pycolmap.Reconstruction(str(work / "georef" / "model"))
    image = next(rec.image(i) for i in rec.reg_image_ids() if rec.image(i).name == view["image_name"])
    cam = rec.camera(image.camera_id)
    xc = pts @ image.cam_from_world().matrix()[:, :3].T + image.cam_from_world().matrix()[:, 3]
    xc = xc[xc[:, 2] > 0.05]
    full = cv2.imread(str(block.passes[view["acquisition_id"]] / "images" / view["image_name"])).shape
    uv = (np.asarray(cam.img_from_cam(xc)) * (full[1] / cam.width)) - 0.5
    inside = (uv[:, 0] >= 0) & (uv[:, 1] >= 0) & (uv[:, 0] < full[1]) & (uv[:, 1] < full[0])
    return uv[inside]


def truth_stock(block: Block, view: dict[str, Any]) -> tuple[int, float]:
    """The world stock the renderer drew most inside the crop's outline, and its share of the stock pixels."""
    ids = cv2.imread(str(block.passes[view["acquisition_id"]] / "ids" / f"{view['image_name']}.png"), cv2.IMREAD_UNCHANGED)
    x0, y0, x1, y1 = json.loads(view["box"])
    scale = view["width"] / (x1 - x0)
    polygon = np.asarray(json.loads(view["outline"])) / scale + (x0, y0)
    inside = np.zeros(ids.shape, np.uint8)
    cv2.fillPoly(inside, [np.rint(polygon).astype(np.int32)], 1)
    values, counts = np.unique(ids[(inside > 0) & (ids > 0)], return_counts=True)
    return int(values[np.argmax(counts)]), float(counts.max() / counts.sum())


def test_each_crop_holds_its_stocks_points_and_shows_that_stock(block: Block) -> None:
    views = views_of(block)
    in_row = {a: set(json.loads((p / "truth.json").read_text())["stocks_in_row"]) for a, p in block.passes.items()}
    shown: dict[int, dict[int, set[int]]] = defaultdict(lambda: defaultdict(set))  # stock -> acquisition -> truth
    for v in views:
        uv = projected(block, v)
        x0, y0, x1, y1 = json.loads(v["box"])
        held = (uv[:, 0] >= x0) & (uv[:, 0] <= x1) & (uv[:, 1] >= y0) & (uv[:, 1] <= y1)
        assert len(uv) >= 10 and held.mean() >= 0.95, (v["id"], len(uv), held.mean())
        truth, share = truth_stock(block, v)
        assert truth in in_row[v["acquisition_id"]] and share >= 0.6, (v["id"], truth, share)
        shown[v["stock_id"]][v["acquisition_id"]].add(truth)
        # cut from the original image: the crop is that window of it (scaled, JPEG)
        work = block.work_dir / v["uuid"] / "publish"
        crop = cv2.imread(str(block.work_dir / v["rgb_path"]))
        original = cv2.imread(str(block.passes[v["acquisition_id"]] / "images" / v["image_name"]))[y0:y1, x0:x1]
        window = cv2.resize(original, (v["width"], v["height"]), interpolation=cv2.INTER_AREA)
        assert crop.shape == window.shape and np.abs(crop.astype(int) - window).mean() < 6
        assert v["ndvi_path"] and cv2.imread(str(block.work_dir / v["ndvi_path"])).shape == crop.shape
        assert (work / "crops" / "views.json").is_file()
    by_stock = {s: dates for s, dates in shown.items() if len(dates) >= 2}
    assert by_stock, "no stock has crops on both dates"
    for stock, dates in by_stock.items():  # two dates, one stock: the renderer drew the same one
        assert len(set.union(*dates.values())) == 1, (stock, dict(dates))
    # every stock seen by an acquisition has its best views, at most VIEWS_PER_STOCK, ranked
    per = defaultdict(list)
    for v in views:
        per[(v["acquisition_id"], v["target_index"])].append(v["rank"])
    assert all(sorted(r) == list(range(1, len(r) + 1)) and len(r) <= stock_crops.VIEWS_PER_STOCK for r in per.values())


def test_crops_are_made_once(block: Block) -> None:
    before = views_of(block)
    conn = sqlite3.connect(block.logbook_path)
    uuid = conn.execute("SELECT uuid FROM acquisitions WHERE id=1").fetchone()[0]
    conn.close()
    plan = Plan.load(block.work_dir / uuid / "ingest")
    crops = block.work_dir / uuid / "publish" / "crops"
    stamps = {p.name: p.stat().st_mtime_ns for p in crops.iterdir()}
    with Logbook(block.logbook_path) as book:
        publish.write_rows(book, plan, plan.context(publish_settings(block)))
    assert {p.name: p.stat().st_mtime_ns for p in crops.iterdir()} == stamps  # nothing cut again
    after = views_of(block)
    strip = lambda vs: sorted((v["acquisition_id"], v["target_index"], v["rank"], v["rgb_path"], v["box"]) for v in vs)  # noqa: E731
    assert strip(after) == strip(before)


def publish_settings(block: Block) -> Any:
    from processing.settings import ProcessingSettings

    return ProcessingSettings(work_dir=block.work_dir)


def test_no_views_where_no_stock_is_in_frame(tmp_path: Path) -> None:
    class Behind:  # a camera looking away from every point
        name, size = "x.jpg", (100, 80)

        def project(self, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            return np.zeros((len(X), 2)) + 50, -np.ones(len(X))

    stocks = {1: np.zeros((50, 3)), 2: np.ones((50, 3))}
    assert stock_crops.best_views(stocks, [Behind()], None) == {}
