"""Stock positions per detector: finished demo runs re-processed from detection on; prints ONE JSON line.

For each ``vinemap demo --out DIR`` folder and each ``--model``, the worker's own stages detect, dense,
stocks and register run again (``processing.pipeline``) on the pass's images, camera poses and
georeference (symlinked into a scratch folder), the target registered onto the reference's new map, and
the target's stocks are judged against the truth as the demo judges them (``vinemap.demo.judge``). The
same captures for every model, so the comparison is not the run-to-run spread of live demos. Per model: identities,
residual median / mean / p90 over the stocks every model placed correctly (pooled over the demos), and
per demo; the horizontal median (a map point is x, y) and the mean height error (map - truth: the
centroid's height follows how far down the trunk and up the arms a mask reaches); per model after the
first, how many of those stocks it placed closer than the first model, in 3D and horizontally.

2D figures (``vinemap detect eval``) and 3D positions do not move together, so a detector is shipped only
when its positions here are no worse than the shipped one's.

    .venv/bin/python bench/detector_positions.py [DEMO ...] [--model A.onnx --model B.onnx ...]

Without DEMO folders it records one (``vinemap demo --seed 0``, some 7 minutes on 2 cores); without
``--model`` it judges the shipped default model alone.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("demos", nargs="*", type=Path, help="folders of finished `vinemap demo --out` runs")
    ap.add_argument("--model", action="append", type=Path, help="ONNX model (repeat to compare)")
    args = ap.parse_args()
    from bench.support.demo_run import reprocess, run_demo
    from processing.stages.detect import DEFAULT_MODEL

    args.model = args.model or [DEFAULT_MODEL]
    runs: dict[str, list[dict[str, Any]]] = {str(m): [] for m in args.model}
    with tempfile.TemporaryDirectory(prefix="vinemap-positions-") as tmp:
        if not args.demos:
            args.demos = [run_demo(Path(tmp) / "demo")]
        for i, demo in enumerate(args.demos):
            for j, model in enumerate(args.model):
                runs[str(model)].append(reprocess(demo.resolve(), Path(tmp) / f"{i}-{j}", update={"model": model.resolve()}))
                print(f"{demo.name} {model.name}: {runs[str(model)][-1]['residual_median_m']} m", file=sys.stderr)
    # stocks every model placed correctly, per demo, so that the pooled figures compare like with like
    common = [set.intersection(*(set(runs[str(m)][i]["residuals_m"]) for m in args.model))
              for i in range(len(args.demos))]  # fmt: skip
    offsets = {m: np.array([runs[m][i]["offsets_m"][t] for i in range(len(args.demos)) for t in sorted(common[i])],
                           float).reshape(-1, 3)
               for m in runs}  # fmt: skip
    pooled = {m: np.linalg.norm(o, axis=1) for m, o in offsets.items()}
    flat = {m: np.linalg.norm(o[:, :2], axis=1) for m, o in offsets.items()}
    first = str(args.model[0])
    out: dict[str, Any] = {"demos": [str(d) for d in args.demos], "models": {}}
    for m, res in pooled.items():
        row: dict[str, Any] = {
            "identities_correct": sum(round(r["identity_correct_rate"] * r["identities_judged"]) for r in runs[m]),
            "identities_judged": sum(r["identities_judged"] for r in runs[m]),
            "stocks_compared": len(res),
            "residual_median_m": round(float(np.median(res)), 4) if len(res) else None,
            "residual_mean_m": round(float(np.mean(res)), 4) if len(res) else None,
            "residual_p90_m": round(float(np.percentile(res, 90)), 4) if len(res) else None,
            "residual_horizontal_median_m": round(float(np.median(flat[m])), 4) if len(res) else None,
            "height_error_mean_m": round(float(np.mean(offsets[m][:, 2])), 4) if len(res) else None,
            "per_demo_residual_median_m": [r["residual_median_m"] for r in runs[m]],
        }
        if m != first:
            row["closer_than_first"] = int(np.sum(res < pooled[first]))
            row["closer_than_first_horizontally"] = int(np.sum(flat[m] < flat[first]))
        out["models"][m] = row
    print(json.dumps(out))


if __name__ == "__main__":
    main()
