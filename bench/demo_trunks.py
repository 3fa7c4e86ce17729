"""The trunk fits of a finished ``vinemap demo`` folder, judged again with this tree's stocks stage.

Copies the demo's folder (without images) to ``--scratch``, runs the stocks stage again on each pass's dense
points (so a demo run on another tree, or before a change of ``processing.trunk``, is judged with this one),
then ``vinemap.demo.evaluate``: the registration and the published positions are the demo's own, so the
residuals are those the demo printed, and ``trunks`` is this tree's (diameter errors over both passes, the
trunk axes as positions). Prints one JSON line (``residuals_m`` and ``offsets_m`` left out).
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def main() -> None:
    from bench.support.demo_run import run_demo
    from processing.context import StageContext
    from processing.settings import ProcessingSettings
    from processing.stages import stocks
    from sim.scenario import Scenario
    from vinemap import demo

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("demo_out", type=Path, nargs="?", help="The folder a `vinemap demo --out` run left "
                    "(default: a seed-0 demo run first, as `make bench` does).")
    ap.add_argument("--scratch", type=Path, default=None, help="Where to copy it (default: a temporary folder).")
    args = ap.parse_args()
    src = (args.demo_out or run_demo(Path(tempfile.mkdtemp(prefix="demo-trunks-src-")) / "demo")).resolve()
    dst = args.scratch or Path(tempfile.mkdtemp(prefix="demo-trunks-")) / "demo"
    if dst.exists():
        shutil.rmtree(dst)
    shutil.copytree(src, dst, ignore=shutil.ignore_patterns("images", "data"))
    settings = ProcessingSettings()  # type: ignore[call-arg]
    for work in sorted((dst / "work").iterdir()):
        shutil.rmtree(work / "stocks", ignore_errors=True)
        stocks.run(StageContext(acq_dir=src / "data" / work.name, work_dir=work, settings=settings))
    scenarios = {k: Scenario.load(dst / "sim" / f"scenario-{k}.json") for k in ("reference", "target")}
    summary = demo.evaluate(dst, scenarios)
    if args.scratch is None:
        shutil.rmtree(dst.parent, ignore_errors=True)
    print(json.dumps({"bench": "demo_trunks", **{k: v for k, v in summary.items() if k not in ("residuals_m", "offsets_m")}}))


if __name__ == "__main__":
    main()
