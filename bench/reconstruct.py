"""Reconstruction of a synthetic row captured every 0.5 m: per-stage seconds, work after Stop, memory, accuracy.

Prints one JSON line. The passes (reference: RTK GNSS; target: metric GNSS, a later date, mutated world) are
rendered once into ``--cache`` by ``sim.acquire.render_pass`` (rendering is not timed); only the kinds
asked for are rendered. ``--rgb-size 4608x3456`` gives the RGB at the real Sequoia's size: the render
(1280x960: ray casting 16 MP for every capture of a long row is the limit) upsampled once by
``sim.upscale``, so decoding and resizing 16 MP JPEGs is part of the measured cost. ``--captures N`` keeps
the first N captures of the pass: a shorter row of the same world and drive, without rendering again (so
one 100 m render gives 15, 30, 60 and 100 m).

Timing follows what the worker does on the tractor (``processing.live``): while the row is driven, each
image is handed to ``processing.reconstruct.LiveRow`` at its capture time (the captures' own clock, from
captures.json), which extracts its features and matches it with the previous ones at once, and (``--masks
detect``) detects its stocks; at Stop (the last capture) the rest runs: mapping (sfm), georef, dense,
stocks. Reported per pass:

- ``drive_s``: first to last capture; ``live_work_s``: busy time of the storing/matching thread while
  driving (extraction runs beside it in a worker process); ``live_detect_s``: busy time of the detecting
  thread; ``live_cpu_s``: CPU of all of it; ``live_lag_s``: how long after Stop that work was still busy
  (0 = it kept up); ``after_stop_s``: Stop to stocks.json; ``stages_s`` / ``stages_cpu_s``: each stage's
  wall and CPU seconds after Stop (detect: what live detection left);
- ``rtf_after_stop`` = after_stop_s / drive_s (the issue's "work after Stop as a fraction of the drive
  time"); on a machine shared with other jobs (``loadavg``) the wall time is inflated, so also
  ``after_stop_cpu_s`` (CPU seconds of the stages after Stop plus the live lag's) and ``rtf_after_stop_cpu``
  = that / drive_s: on 2 idle cores the work after Stop takes between half of it (all on both cores) and
  all of it (one thread);
- ``rtf_total_cpu`` = all CPU seconds / (2 cores x drive_s): the share of the machine the row takes;
- ``peak_rss_mib``: peak resident memory of this process and its worker processes together, sampled from
  /proc every 0.1 s (psutil) while the pass is processed;
- accuracy against the truth (``processing.recon_eval``): registered share and camera position errors; stocks
  matched one-to-one (Hungarian, 0.25 m gate), recall, precision, centroid errors against the truth surface
  seen in >= 2 images, and (target) errors after the best rigid fit to the truth; ``scale_error`` (the
  reconstruction's scale against the truth, from the cameras) and ``similarity_err_median_m`` (stock
  errors once scale too is fitted) tell how much of a rigid error is scale; ``trunks``: the trunk cylinders'
  diameter errors and their axes against the truth axis at the same height (``recon_eval.trunk_errors``);
  ``positions``: each stock's position (its trunk axis) against its truth (``recon_eval.position_errors``).

``--batch`` times every stage after Stop instead (no work while driving, detection included): rtf = all
work / drive time.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import shutil
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def _cpu() -> float:
    """CPU seconds of this process and its finished children (the feature-extraction workers)."""
    import resource

    me, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return me.ru_utime + me.ru_stime + kids.ru_utime + kids.ru_stime


class PeakMemory:
    """Peak resident memory of this process and its children together (the extraction workers), sampled
    every 0.1 s from /proc by psutil: the machine's memory the row's processing takes."""

    def __init__(self) -> None:
        import psutil

        self._me = psutil.Process()
        self.peak = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _sample(self) -> int:
        import psutil

        total = 0
        for p in [self._me, *self._me.children(recursive=True)]:
            with contextlib.suppress(psutil.Error):
                total += p.memory_info().rss
        return total

    def _run(self) -> None:
        while not self._stop.wait(0.1):
            self.peak = max(self.peak, self._sample())

    def stop(self) -> float:
        """The peak in MiB."""
        self._stop.set()
        self._thread.join()
        return round(max(self.peak, self._sample()) / 2**20, 1)


def run_pass(acq: Path, work: Path, *, live: bool, masks: Path | None, overrides: dict[str, str] | None = None) -> dict[str, Any]:
    """Drive the row in real time (``live``: features, and masks when ``masks`` is None, made as each image
    arrives), then run what is left after Stop; or, not ``live``, every stage after Stop."""
    from processing.context import StageContext
    from processing.geo import parse_time, read_captures
    from processing.reconstruct import CHAIN, LiveRow, run_chain
    from processing.settings import ProcessingSettings

    settings = ProcessingSettings(**(overrides or {}))  # type: ignore[arg-type]
    caps = read_captures(acq / "captures.json")
    times = [parse_time(c["time"]).timestamp() for c in caps]
    drive_s = times[-1] - times[0]
    images = [acq / "images" / c["rgb"] for c in caps]
    cpu0 = _cpu()
    t0 = time.perf_counter()
    live_work = 0.0
    live_done = t0
    live_cpu = 0.0
    live_detect = 0.0
    if live:
        stop = threading.Event()
        with LiveRow(work, camera=acq / "camera.json", settings=settings, detect=masks is None) as row:
            for img, t in zip(images, times, strict=True):
                wait = (t - times[0]) - (time.perf_counter() - t0)
                if wait > 0:
                    stop.wait(wait)  # the image is not captured yet
                row.add(img)
            row.finish()  # Stop: the last image is captured; wait until its features are matched
            live_work = row.seconds
            live_detect = row.detect.seconds if row.detect is not None else 0.0
        live_done = time.perf_counter()
        live_cpu = _cpu() - cpu0  # the worker process is reaped by now: its CPU time counts
    ctx = StageContext(acq_dir=acq, work_dir=work, settings=settings, masks_dir=masks)
    result = run_chain(ctx, (("detect",) if masks is None else ()) + CHAIN)  # detect: nothing left when live
    t_end = time.perf_counter()
    stage_s = {k: round(v, 2) for k, v in result.seconds.items()}
    lag_s = max(0.0, live_done - (t0 + drive_s)) if live else 0.0
    after_cpu = sum(result.cpu_seconds.values()) + (live_cpu * lag_s / max(live_done - t0, 1e-9) if live else 0.0)
    after = t_end - (t0 + drive_s) if live else t_end - t0
    out = {
        "images": len(images),
        "drive_s": round(drive_s, 2),
        "live": live,
        "live_work_s": round(live_work, 2),
        "live_detect_s": round(live_detect, 2),
        "live_lag_s": round(lag_s, 2) if live else None,
        "after_stop_s": round(after, 2),
        "stages_s": stage_s,
        "live_cpu_s": round(live_cpu, 1),
        "stages_cpu_s": {k: round(v, 1) for k, v in result.cpu_seconds.items()},
        "rtf_after_stop": round(after / drive_s, 3),
        "after_stop_cpu_s": round(after_cpu, 1),
        "rtf_after_stop_cpu": round(after_cpu / drive_s, 3),
        "rtf_total_cpu": round((_cpu() - cpu0) / (2 * drive_s), 3),
        "cpu_s": round(_cpu() - cpu0, 1),
        "loadavg": [round(v, 2) for v in os.getloadavg()],
    }
    return out


def accuracy(acq: Path, work: Path, kind: str) -> dict[str, Any]:
    from bench.support.passes import row_pose_cameras
    from processing import recon_eval as E

    truth = json.loads((acq / "truth.json").read_text())
    cams = json.loads((work / "georef" / "cameras.json").read_text())
    out: dict[str, Any] = E.camera_errors(cams, truth)
    out["scale_error"] = round(E.scale_error(cams, truth), 5)
    # truth stocks of this pass (at least 300 pixels in at least 2 images), seen row by row under a rolling shutter
    tc, ids, row = E.pass_truth(acq, row_pose_cameras(acq))
    st = json.loads((work / "stocks" / "stocks.json").read_text())
    score = E.score_stocks(st["stocks"], tc, ids)
    out.update({k: v for k, v in score.summary().items()})
    out["fragments"] = len(st["fragments"])
    out["stage_detail_s"] = {  # inside the stages: mapping, and the dense stage's loading / flow / triangulation
        stage: {k: round(v, 2) for k, v in json.loads((work / stage / "summary.json").read_text())["seconds"].items()}
        for stage in ("sfm", "dense")
    }
    out["dense_points"] = st["dense_points"]
    out.update(E.rigid_residuals(st["stocks"], tc, score))
    out["trunks"] = E.trunk_errors(st["stocks"], row, score.matched)
    out["positions"] = E.position_errors(st["stocks"], row, tc, score.matched)
    if kind == "target":  # metres off by the GNSS bias: match after the cameras' best rigid fit to the truth
        R, t = E.rigid_from_cameras(cams, truth)
        aligned = E.moved(st["stocks"], R, t)
        s2 = E.score_stocks(aligned, tc, ids)
        out["after_camera_fit"] = {k: v for k, v in s2.summary().items() if k not in ("unmatched_truth", "unmatched_pred")}
        out["after_camera_fit"].update({"unmatched_truth": s2.unmatched_truth, "unmatched_pred": s2.unmatched_pred})
        out.update(E.rigid_residuals(aligned, tc, s2))
        out["trunks"] = E.trunk_errors(aligned, row, s2.matched)
        out["positions"] = E.position_errors(aligned, row, tc, s2.matched)
    return out


def _size(text: str) -> tuple[int, int]:
    w, h = text.lower().split("x")
    return int(w), int(h)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--cache", type=Path, default=Path(os.environ.get("VINEMAP_BENCH_CACHE", Path(tempfile.gettempdir()) / "vinemap-bench-reconstruct")))
    ap.add_argument("--kind", choices=["reference", "target", "both"], default="both")
    ap.add_argument("--batch", action="store_true", help="No work while driving: every stage after Stop.")
    ap.add_argument("--masks", choices=["truth", "detect"], default="truth", help="Stock masks: the pass's truth, or the detect stage (live: while driving).")
    ap.add_argument("--length", type=float, default=29.5, help="Row length, metres (29.5 m + 0.5 m margins = 30 m driven).")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--rgb-size", type=_size, default=None, metavar="WxH",
                    help="RGB at this size (e.g. 4608x3456, the real camera's), upsampled from the render (sim.upscale).")
    ap.add_argument("--captures", type=int, default=None, help="Only the first N captures of the pass (a shorter row).")
    ap.add_argument("--setting", action="append", default=[], metavar="KEY=VALUE",
                    help="A processing setting (processing.settings.ProcessingSettings), e.g. dense_image_size=640; repeatable.")
    ap.add_argument("--keep", type=Path, default=None, help="Keep the work folders under this folder.")
    args = ap.parse_args()
    from bench.support.passes import at_size, ensure_passes, first_captures

    kinds = ["reference", "target"] if args.kind == "both" else [args.kind]
    passes = ensure_passes(args.cache, args.length, args.seed, kinds)
    report: dict[str, Any] = {"bench": "reconstruct", "masks": args.masks, "seed": args.seed, "length_m": args.length,
                              "captures": args.captures, "settings": args.setting}
    for kind in kinds:
        acq = first_captures(at_size(passes[kind], args.rgb_size), args.captures)
        work = Path(tempfile.mkdtemp(prefix=f"recon-{kind}-")) if args.keep is None else args.keep / kind
        if work.exists() and args.keep is not None:
            shutil.rmtree(work)
        masks = acq / "masks" if args.masks == "truth" else None
        memory = PeakMemory()
        timing = run_pass(acq, work, live=not args.batch, masks=masks, overrides=dict(kv.split("=", 1) for kv in args.setting))
        timing["peak_rss_mib"] = memory.stop()
        cam = json.loads((acq / "camera.json").read_text())
        report[kind] = {"pass": str(acq), "rgb_size": [cam["width"], cam["height"]], **timing, **accuracy(acq, work, kind)}
        if args.keep is None:
            shutil.rmtree(work, ignore_errors=True)
    print(json.dumps(report))


if __name__ == "__main__":
    main()
