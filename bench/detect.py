"""Stock detection throughput: images/s of the shipped model on this machine, one JSON line.

Three figures: the network alone at its working resolution (batched, onnxruntime intra-op threads =
cores), and the whole stage (decode the JPEG, infer, full-size mask PNG + instances JSON) on frames of
the synthetic passes (1280x960) and of the real Sequoia RGB camera (4608x3456). Frames are a labelled
synthetic pass when ``--pass DIR`` is given, else JPEGs with stock-like texture written to a temporary
folder. Target: >= 4 images/s on 2 cores (a 60-capture row in < 15 s).

    .venv/bin/python bench/detect.py [--model M] [--pass DIR] [--n 24] [--threads N]
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from processing.stages.detect import Detector, cpu_count, detect_images, image_size, list_images  # noqa: E402


def _frames(folder: Path, n: int, size: tuple[int, int], seed: int = 0) -> list[Path]:
    """JPEGs with soil/sky bands and dark vertical trunks (content matters little to the timing)."""
    rng = np.random.default_rng(seed)
    folder.mkdir(parents=True, exist_ok=True)
    w, h = size
    small = (640, 480)
    paths = []
    for i in range(n):
        img = np.empty((small[1], small[0], 3), np.uint8)
        img[: small[1] // 3] = (200, 215, 235)
        img[small[1] // 3 :] = (120, 140, 90)
        img = np.clip(img + rng.normal(0, 18, img.shape), 0, 255).astype(np.uint8)
        for _ in range(2):
            x = int(rng.integers(40, small[0] - 80))
            cv2.rectangle(img, (x, 120), (x + int(rng.integers(20, 50)), small[1]), (60, 50, 45), -1)
            cv2.line(img, (x, 140), (x + int(rng.integers(-200, 200)), 150), (70, 55, 50), 10)
        big = cv2.resize(img, (w, h), interpolation=cv2.INTER_CUBIC)
        p = folder / f"IMG_260504_101112_{i:04d}_RGB.JPG"
        cv2.imwrite(str(p), big, [cv2.IMWRITE_JPEG_QUALITY, 90])
        paths.append(p)
    return paths


def _stage_rate(paths: list[Path], detector: Detector, out: Path) -> float:
    detect_images(paths[:2], detector, out / "warm", skip_existing=False)  # warm-up
    t0 = time.perf_counter()
    detect_images(paths, detector, out / "masks", skip_existing=False)
    return len(paths) / (time.perf_counter() - t0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--model", type=Path, default=None)
    ap.add_argument("--pass", dest="pass_dir", type=Path, default=None, help="a synthetic pass folder")
    ap.add_argument("--n", type=int, default=24, help="frames per figure")
    ap.add_argument("--threads", type=int, default=None)
    args = ap.parse_args()
    threads = args.threads or cpu_count()
    detector = Detector(args.model, threads=threads)
    c = detector.contract
    result: dict[str, object] = {
        "bench": "detect",
        "model": detector.path.name,
        "model_bytes": detector.path.stat().st_size,
        "working_res": f"{c.width}x{c.height}",
        "threads": threads,
        "batch": detector.batch,
    }
    # the network alone, batched
    x = np.stack([detector._prepare(np.zeros((c.height, c.width, 3), np.uint8))] * detector.batch)
    detector._run(list(x))
    reps = max(2, args.n // detector.batch)
    t0 = time.perf_counter()
    for _ in range(reps):
        detector._run(list(x))
    result["network_images_per_s"] = round(reps * detector.batch / (time.perf_counter() - t0), 2)
    with tempfile.TemporaryDirectory(prefix="vinemap-bench-detect-") as tmp:
        root = Path(tmp)
        if args.pass_dir:
            paths = list_images(args.pass_dir / "images")[: args.n]
            w, h = image_size(paths[0])
            result[f"stage_images_per_s_{w}x{h}"] = round(_stage_rate(paths, detector, root / "p"), 2)
        for size in ((1280, 960), (4608, 3456)):
            n = args.n if size[0] <= 1280 else max(8, args.n // 2)
            paths = _frames(root / f"in{size[0]}", n, size)
            result[f"stage_images_per_s_{size[0]}x{size[1]}"] = round(
                _stage_rate(paths, detector, root / f"o{size[0]}"), 2
            )
    print(json.dumps(result))


if __name__ == "__main__":
    main()
