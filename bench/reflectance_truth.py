"""Per-stock NDVI through the whole pipeline against the truth, on the synthetic vineyard with the real
Sequoia's optics; prints one JSON line.

A reference pass (``sim.acquire.render_pass``: each band through its own fisheye, from its own lens
position, stored turned half a turn) is rendered once into ``--cache``; the stages sfm .. stocks run on
it with the pass's truth masks, then the reflectance stage twice: ``before`` with no rig pose (the plain
scaling between the image sizes) and ``after`` with the bands' rig poses the stage estimates from the row
(``bands_rig.json``). Reconstructed stocks are matched to the truth's (``processing.recon_eval``, 0.25 m);
the error is |NDVI - truth| per matched stock, truth = ``truth.json`` ``reflectance`` (the stock's pixels in
bands seen from the RGB's own view). Also the estimated rig poses against the true ones.

    .venv/bin/python bench/reflectance_truth.py [--length 6] [--seed 0] [--cache DIR]
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--length", type=float, default=6.0, help="row length, metres")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--cache", type=Path, default=Path(tempfile.gettempdir()) / "vinemap-bench-reflectance")
    args = ap.parse_args()
    from processing.context import StageContext
    from processing.reconstruct import run_chain
    from processing.stages import reflectance
    from sim.acquire import render_pass
    from sim.world import WorldParams, generate_world

    t0 = time.monotonic()
    acq = args.cache / f"pass-{args.seed}-{args.length:g}"
    if not (acq / "truth.json").is_file():
        world = generate_world(WorldParams(seed=args.seed, rows=3, length_m=args.length))
        render_pass(world, "2", "reference", args.seed, acq, options=None)
    work = Path(tempfile.mkdtemp(prefix="refl-truth-"))
    try:
        ctx = StageContext(acq_dir=acq, work_dir=work, masks_dir=acq / "masks")
        run_chain(ctx)
        matched = _matched(acq, work)
        out: dict[str, Any] = {"bench": "reflectance_truth", "length_m": args.length, "seed": args.seed}
        row_rig = reflectance._row_rig
        for label, rig in (("before_scaling", lambda *a: {}), ("after_3d", row_rig)):
            shutil.rmtree(work / "reflectance", ignore_errors=True)
            reflectance._row_rig = rig  # type: ignore[assignment]
            try:
                reflectance.run(ctx)
            finally:
                reflectance._row_rig = row_rig  # type: ignore[assignment]
            out[label] = _errors(acq, work, matched)
        out["rig"] = _rig_errors(acq, work)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    out["seconds"] = round(time.monotonic() - t0, 1)
    print(json.dumps(out))


def _matched(acq: Path, work: Path) -> dict[int, int]:
    """Reconstructed stock id -> truth stock id (Hungarian, 0.25 m, as bench/reconstruct.py)."""
    from processing import recon_eval as E

    tc, ids, _ = E.pass_truth(acq)
    pred = json.loads((work / "stocks" / "stocks.json").read_text())["stocks"]
    score = E.score_stocks(pred, tc, ids)
    return {int(pred[i].get("id", i + 1)): t for i, t in score.matched.items()}


def _errors(acq: Path, work: Path, matched: dict[int, int]) -> dict[str, Any]:
    truth = json.loads((acq / "truth.json").read_text())["reflectance"]
    got = json.loads((work / "reflectance" / "stocks.json").read_text())
    err = [abs(got[str(p)]["ndvi"] - truth[str(t)]["ndvi"]) for p, t in matched.items()
           if got.get(str(p), {}).get("ndvi") is not None and truth.get(str(t), {}).get("ndvi") is not None]
    return {"ndvi_median_abs_error": round(float(np.median(err)), 4) if err else None,
            "ndvi_p90_abs_error": round(float(np.percentile(err, 90)), 4) if err else None, "stocks": len(err)}


def _rig_errors(acq: Path, work: Path) -> dict[str, Any]:
    from processing.band_rig import read_rig

    true = json.loads((acq / "truth.json").read_text())["band_rig"]
    out = {}
    for band, p in read_rig(work / "reflectance" / "bands_rig.json").items():
        R, t = np.asarray(true[band]["R"]), np.asarray(true[band]["t"])
        ang = np.degrees(np.arccos(np.clip((np.trace(p.R @ R.T) - 1) / 2, -1, 1)))
        lever = np.linalg.norm(-p.R.T @ p.t + R.T @ t)
        out[band] = {"residual_px": p.residual_px, "matches": p.matches, "rotation_error_deg": round(float(ang), 4),
                     "lever_error_mm": round(1000 * float(lever), 2)}
    return out


if __name__ == "__main__":
    main()
