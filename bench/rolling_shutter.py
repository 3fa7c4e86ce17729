"""What the RGB's rolling shutter costs and what its correction buys, on a short synthetic row; prints one
JSON line.

A reference pass of row 2 is rendered twice into ``--cache`` (once): with the real camera's rolling shutter
(47.5 ms) and with a global shutter. On each, sfm and georef run once (the pass's truth masks), then dense
and stocks with the correction on and off (``ProcessingSettings.rolling_shutter``). Stocks are matched to
the truth's (``processing.recon_eval``, 0.25 m) and their centroids compared with the truth surface the
images see (each image row through its own pose where the pass has a rolling shutter).

With ``--demo DIR`` (a finished or still-recording ``vinemap demo --out DIR``) the demo's reference
acquisition as the daemon recorded it (the camera's clock slowed by the scenario's time scale, its
``LineReadoutTime`` with it) is processed instead: detect, sfm, georef once, dense and stocks with the
correction on and off, scored against the scenario's truth as the demo scores (``vinemap.demo``).

    .venv/bin/python bench/rolling_shutter.py [--length 6] [--seed 0] [--size 800x600] [--cache DIR]
    .venv/bin/python bench/rolling_shutter.py --demo DEMO_OUT [--cache DIR]
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

READOUT_S = 0.0475


def truth_of(acq: Path, readout: float) -> tuple[Any, list[int]]:
    """The pass's truth centroids (surfaces seen in >= 2 images, each row through its own pose)."""
    from processing import recon_eval as E
    from sim.acquire import plan_pass, row_pose_arrays

    truth = json.loads((acq / "truth.json").read_text())
    camera = json.loads((acq / "camera.json").read_text())
    row = E.truth_stocks(E.load_world(acq / truth["world"]), truth["row"])
    counts: dict[int, int] = {}
    for px in truth["pixels"].values():
        for sid, n in px.items():
            counts[int(sid)] = counts.get(int(sid), 0) + (n >= 300)
    ids = [s.id for s in row if counts.get(s.id, 0) >= 2]
    cams = [dict(c) for c in truth["cameras"]]
    if readout > 0:
        plan = plan_pass(acq / "world.json", truth["row"], truth["kind"], truth["seed"], width=camera["width"],
                         height=camera["height"])
        for c in cams:
            c["row_poses"] = row_pose_arrays(plan.drive, float(c["t_s"]), readout, int(camera["height"]))
    seen = E.seen_surfaces([s for s in row if s.id in ids], {"cameras": cams}, camera, acq / "ids")
    centres = np.array([c["center"] for c in cams])
    return E.truth_centroids(row, E.lane_direction(row, centres), seen=seen), ids


def demo_reference(demo: Path, root: Path) -> dict[str, Any]:
    """The demo's reference acquisition re-processed under ``root``, the correction on and off."""
    import sqlite3

    from processing import ingest
    from processing import recon_eval as E
    from processing.context import StageContext
    from processing.pipeline import run_pipeline
    from processing.settings import ProcessingSettings
    from sim.scenario import Scenario
    from vinemap import demo as D

    acq = root / "ingest"
    if not (acq / "captures.json").is_file():  # the worker's ingest, read-only on the demo's logbook
        conn = sqlite3.connect(f"file:{demo / 'logbook.sqlite'}?mode=ro", uri=True)
        conn.row_factory = sqlite3.Row
        ref_id = conn.execute("SELECT id FROM acquisitions WHERE role='reference' ORDER BY id").fetchone()[0]
        caps = ingest._captures(conn, ref_id, demo / "data")
        conn.close()
        ingest._link_images(acq / "images", caps)
        (acq / "captures.json").write_text(json.dumps([c["record"] for c in caps], indent=1))
        ingest._write_geo(acq / "geo.txt", caps)
        shutil.copyfile(demo / "sim" / "camera.json", acq / "camera.json")
    sc = Scenario.load(demo / "sim" / "scenario-reference.json")
    stocks = E.truth_stocks(E.load_world(sc.world_path), D.ROW)
    records = D._truth_records(sc)
    facing = E.lane_direction(stocks, np.array([r["center"] for r in records.values()]))
    tc = E.truth_centroids(stocks, facing, seen=D._seen(sc, stocks, records))
    ids = [s.id for s in stocks if sum(int(r.get("pixels", {}).get(str(s.id), 0)) >= 300 for r in records.values()) >= 2]
    settings = ProcessingSettings(camera=demo / "sim" / "camera.json")  # type: ignore[call-arg]
    base = root / "base"
    if not (base / "georef" / "cameras.json").is_file():
        run_pipeline(StageContext(acq_dir=acq, work_dir=base, settings=settings), stages=("detect", "sfm", "georef"))
    out: dict[str, Any] = {"demo": str(demo)}
    for correct in (True, False):
        work = root / f"work-{'on' if correct else 'off'}"
        shutil.rmtree(work, ignore_errors=True)
        work.mkdir(parents=True)
        for kept in ("detect", "sfm", "georef"):
            (work / kept).symlink_to(base / kept)
        st = settings.model_copy(update={"rolling_shutter": correct})
        run_pipeline(StageContext(acq_dir=acq, work_dir=work, settings=st), stages=("dense", "stocks"))
        out[f"correction_{'on' if correct else 'off'}"] = _score(work, tc, ids)
    return out


def _score(work: Path, tc: Any, ids: list[int]) -> dict[str, Any]:
    from processing import recon_eval as E

    st = json.loads((work / "stocks" / "stocks.json").read_text())
    score = E.score_stocks(st["stocks"], tc, ids).summary()
    return {"dense_points": st["dense_points"], **{k: score[k] for k in (
        "truth_stocks", "recall", "precision", "centroid_err_median_m", "centroid_err_p95_m", "centroid_err_max_m")}}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--length", type=float, default=6.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--size", default="800x600")
    ap.add_argument("--cache", type=Path, default=Path(tempfile.gettempdir()) / "vinemap-bench-rolling-shutter")
    ap.add_argument("--demo", type=Path, default=None, help="a `vinemap demo --out` folder: its reference pass")
    args = ap.parse_args()
    if args.demo is not None:
        print(json.dumps(demo_reference(args.demo.resolve(), args.cache / f"demo-{args.demo.resolve().name}")))
        return
    from processing.context import StageContext
    from processing.pipeline import run_pipeline
    from processing.settings import ProcessingSettings
    from sim.acquire import PassOptions, render_pass
    from sim.world import WorldParams, generate_world

    w, h = (int(v) for v in args.size.split("x"))
    root = args.cache / f"seed{args.seed}-{args.length:g}m-{w}x{h}"
    world = root / "world" / "world.json"
    if not world.is_file():
        generate_world(WorldParams(seed=args.seed, rows=3, length_m=args.length)).save(world)
    out: dict[str, Any] = {"length_m": args.length, "seed": args.seed, "size": [w, h]}
    for shutter, readout in (("rolling", READOUT_S), ("global", 0.0)):
        acq = root / shutter
        if not (acq / "truth.json").is_file():
            print(f"# rendering the {shutter}-shutter pass into {acq} (once)", file=sys.stderr)
            render_pass(world, "2", "reference", args.seed, acq, width=w, height=h,
                        options=PassOptions(rolling_shutter_s=readout, overwrite=True))
        tc, ids = truth_of(acq, readout)
        base = root / f"work-{shutter}"
        if not (base / "georef" / "cameras.json").is_file():
            shutil.rmtree(base, ignore_errors=True)
            run_pipeline(StageContext(acq_dir=acq, work_dir=base, masks_dir=acq / "masks"), stages=("sfm", "georef"))
        for correct in (True, False):
            work = root / f"work-{shutter}-{'on' if correct else 'off'}"
            shutil.rmtree(work, ignore_errors=True)
            work.mkdir(parents=True)
            for kept in ("sfm", "georef"):
                (work / kept).symlink_to(base / kept)
            settings = ProcessingSettings(rolling_shutter=correct)  # type: ignore[call-arg]
            run_pipeline(StageContext(acq_dir=acq, work_dir=work, settings=settings, masks_dir=acq / "masks"),
                         stages=("dense", "stocks"))
            out[f"{shutter}/correction_{'on' if correct else 'off'}"] = _score(work, tc, ids)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
