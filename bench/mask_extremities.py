"""Where a detector's masks end at the top and bottom of the stocks; prints ONE JSON line.

The height of a stock's centroid follows how far down the trunk and up the arms its mask reaches, so two
detectors with the same mask IoU can place stocks centimetres apart in height
(``bench/detector_positions.py``). Per model, on every ``--step``-th image of a labelled set (a pass folder
of ``vinemap detect synth``, as ``vinemap detect eval`` reads it), over truth stocks of at least
``--min-px`` pixels:

- ``below_feet_px``: predicted stock pixels under the stock's lowest truth pixel, within its column span,
  down to a tenth of its height (soil at the foot), and that per mille of all predicted pixels;
- ``top_missed`` / ``bottom_missed``: share of the truth pixels of each stock's top / bottom fifth that the
  mask misses (arm tips, the foot).

    .venv/bin/python bench/mask_extremities.py [DATA] [--model A.onnx --model B.onnx ...] [--step 2]

Without DATA it renders a held-out target pass first (``vinemap detect synth --seeds 3000``, 640x480);
without ``--model`` it looks at the shipped default model.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def extremities(model: Path, samples: list, min_px: int) -> dict[str, float]:
    from processing.stages.detect import Detector, read_rgb

    det = Detector(model)
    below = predicted = 0
    missed = {"top": [0, 0], "bottom": [0, 0]}  # missed, truth pixels
    for s in samples:
        rgb, size = read_rgb(s.image, det.decode_size)
        truth, _ = s.truth()
        (d,) = det.detect([rgb], [size])
        pred, stock = d.mask > 0, truth > 0
        predicted += int(pred.sum())
        for k in np.unique(truth[stock]):
            ys, xs = np.nonzero(truth == k)
            if len(ys) < min_px:
                continue
            top, foot = int(ys.min()), int(ys.max())
            h = foot - top
            strip = np.s_[foot + 1 : foot + 1 + max(4, h // 10), xs.min() : xs.max() + 1]
            below += int((pred[strip] & ~stock[strip]).sum())
            for part, sel in (("top", ys < top + h / 5), ("bottom", ys > foot - h / 5)):
                missed[part][0] += int((~pred[ys[sel], xs[sel]]).sum())
                missed[part][1] += int(sel.sum())
    return {
        "below_feet_px": below,
        "below_feet_per_mille": round(1e3 * below / max(predicted, 1), 3),
        "top_missed": round(missed["top"][0] / max(missed["top"][1], 1), 4),
        "bottom_missed": round(missed["bottom"][0] / max(missed["bottom"][1], 1), 4),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("data", type=Path, nargs="?", help="labelled set (pass folder or folder of pass folders)")
    ap.add_argument("--model", action="append", type=Path, help="ONNX model (repeat to compare)")
    ap.add_argument("--step", type=int, default=2, help="every n-th image (default 2)")
    ap.add_argument("--min-px", type=int, default=1500, help="smallest truth stock looked at, pixels")
    args = ap.parse_args()
    from processing.labels import load_samples
    from processing.stages.detect import DEFAULT_MODEL

    models = args.model or [DEFAULT_MODEL]
    with tempfile.TemporaryDirectory(prefix="vinemap-extremities-") as tmp:
        if args.data is None:
            args.data = Path(tmp) / "held-out"
            cmd = [sys.executable, "-m", "vinemap", "detect", "synth", str(args.data), "--seeds", "3000",
                   "--kind", "target", "--spacing", "1.0"]  # fmt: skip
            subprocess.run(cmd, check=True, stdout=sys.stderr)
        samples = load_samples(args.data)[:: args.step]
        out = {"data": str(args.data), "images": len(samples),
               "models": {str(m): extremities(m, samples, args.min_px) for m in models}}  # fmt: skip
    print(json.dumps(out))


if __name__ == "__main__":
    main()
