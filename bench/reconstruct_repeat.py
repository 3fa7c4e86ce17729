"""Run-to-run repeatability of ``vinemap reconstruct`` on 11 real photographs (openMVG's Sceaux castle).

Prints one JSON line. The input is made once per invocation:

- *truth*: the cameras of an SfM run without priors (the calibrated K of ``K.txt``), levelled by the camera
  mount (handheld, upright: the images' y axis points down), scaled to a median step of ``--step`` metres
  and placed in UTM 31N near Sceaux. The photographer walked an arc in front of the building: a curved
  track, which is what lets the priors set the tilt.
- *priors*: truth plus Gaussian noise (``--sigma`` metres horizontally, 1.5 times that vertically, seed
  ``--seed``), written as an ODM geo.txt with those accuracies.

Then ``vinemap reconstruct`` (the CLI, one process each) runs ``--runs`` times on the same inputs, each into
its own folder. Reported: ``spread_mm`` (largest distance of any camera centre of any run from the same
camera in run 0), ``to_truth_m`` (median camera distance to truth, per run), the fit's scale and tilt per
run, and seconds. Heavy (about a minute a run on 2 cores): run it under ``nice``. The runs see this
process's environment: ``VINEMAP_PROCESSING__SFM_IMAGE_SIZE=2000 VINEMAP_PROCESSING__SFM_MAX_FEATURES=16384``
takes the final bundle adjustments past COLMAP's 50,000 residuals, where they would go multi-threaded.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from processing import geo  # noqa: E402
from processing.calibration import Calibration, write_calibration  # noqa: E402
from processing.context import StageContext  # noqa: E402
from processing.settings import ProcessingSettings  # noqa: E402
from processing.stages import georef, sfm  # noqa: E402

CASTLE = ROOT.parent / "shared" / "fixtures" / "sceaux_castle" / "images"
ORIGIN = np.array([449_880.0, 5_402_120.0, 60.0])  # UTM 31N, about the castle's park


def make_inputs(tmp: Path, step: float, sigma: float, seed: int) -> tuple[Path, Path, Path, dict[str, np.ndarray]]:
    images = tmp / "images"
    images.mkdir()
    for p in sorted(CASTLE.glob("*.JPG")):
        (images / p.name).symlink_to(p)
    K = np.loadtxt(CASTLE / "K.txt")
    cam = write_calibration(tmp / "camera.json", Calibration("PINHOLE", 2832, 2128, (K[0, 0], K[1, 1], K[0, 2] + 0.5, K[1, 2] + 0.5)))
    ctx = StageContext(acq_dir=tmp, work_dir=tmp / "reference", images_dir=images, camera_path=cam,
                       settings=ProcessingSettings())  # type: ignore[call-arg]
    rec = sfm.read_model(sfm.run(ctx))
    centres = georef.camera_centres(rec)
    names = sorted(centres)
    C = np.array([centres[n] for n in names]) @ georef.rotation_to_z(georef.mount_up(rec)).T
    C *= step / np.median(np.linalg.norm(np.diff(C, axis=0), axis=1))
    truth = {n: ORIGIN + c - C.mean(axis=0) for n, c in zip(names, C, strict=True)}
    rng = np.random.default_rng(seed)
    entries = []
    for n in names:
        x, y, z = truth[n] + rng.normal(0.0, 1.0, 3) * [sigma, sigma, 1.5 * sigma]
        entries.append(geo.GeoEntry(n, float(x), float(y), float(z), h_acc=sigma, v_acc=1.5 * sigma))
    g = geo.write_geo(tmp / "geo.txt", geo.GeoFile(geo.parse_crs("EPSG:32631"), entries))
    return images, g, cam, truth


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=10)
    ap.add_argument("--step", type=float, default=1.5, help="median camera step of the truth, metres")
    ap.add_argument("--sigma", type=float, default=0.3, help="prior noise, metres (horizontal)")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--keep", type=Path, help="keep the runs' folders here")
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="vinemap-repeat-")) if args.keep is None else args.keep
    tmp.mkdir(parents=True, exist_ok=True)
    images, g, cam, truth = make_inputs(tmp, args.step, args.sigma, args.seed)
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    runs, seconds = [], []
    for k in range(args.runs):
        t0 = time.perf_counter()
        cmd = [sys.executable, "-m", "vinemap", "reconstruct", str(images), "--geo", str(g), "--camera", str(cam),
               "--out", str(tmp / f"run{k}"), "-q"]
        subprocess.run(cmd, check=True, env=env, stdout=subprocess.DEVNULL)
        seconds.append(round(time.perf_counter() - t0, 1))
        runs.append(json.loads((tmp / f"run{k}" / "cameras.json").read_text()))
        print(f"run {k}: {seconds[-1]} s", file=sys.stderr)
    centres = [{c["name"]: np.array(c["center"]) for c in r["cameras"] if "center" in c} for r in runs]
    spread = max(np.linalg.norm(c[n] - centres[0][n]) for c in centres for n in centres[0])
    missing = sum(set(c) != set(centres[0]) for c in centres)
    to_truth = [float(np.median([np.linalg.norm(c[n] - truth[n]) for n in c])) for c in centres]
    print(json.dumps({
        "bench": "reconstruct_repeat",
        "runs": args.runs,
        "images": len(truth),
        "registered": [len(c) for c in centres],
        "runs_with_other_images": missing,
        "spread_mm": round(1000 * float(spread), 4),
        "to_truth_m": [round(t, 3) for t in to_truth],
        "scale": [round(r["fit"]["scale"], 5) for r in runs],
        "tilt_from_level_deg": [round(r["fit"]["tilt_from_level_deg"], 3) for r in runs],
        "tilt_set_by": [r["fit"].get("tilt_set_by") for r in runs],
        "prior_sigma_m": args.sigma,
        "seconds": seconds,
        "folder": str(tmp) if args.keep else None,
    }))
    if args.keep is None:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
