"""Stock crops of processed acquisitions: seconds to choose and cut every stock's best views, one JSON line.

Runs ``processing.stock_crops.write`` on a copy of each acquisition's crops-relevant output (the original
work folders are only read), twice: the second run shows the cached path. Point it at a work directory the
worker filled, e.g. a demo's:

    .venv/bin/python -m vinemap demo --out /tmp/demo && .venv/bin/python bench/stock_crops.py /tmp/demo/work
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def main() -> None:
    from processing import stock_crops
    from processing.ingest import Plan
    from processing.settings import ProcessingSettings

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("work", type=Path, nargs="?",
                        help="the worker's work directory (default: a seed-0 demo's, run first, as `make bench` does)")
    args = parser.parse_args()
    if args.work is None:
        from bench.support.demo_run import run_demo

        args.work = run_demo(Path(tempfile.mkdtemp(prefix="vinemap-crops-demo-")) / "demo") / "work"
    folders = sorted(p.parent for p in args.work.glob("*/publish") if (p.parent / "ingest" / "acquisition.json").is_file())
    if not folders:
        raise SystemExit(f"no published acquisition under {args.work}")
    result: dict[str, object] = {"bench": "stock_crops", "acquisitions": len(folders)}
    first, again, crops, views, stocks = 0.0, 0.0, 0, 0, 0
    with tempfile.TemporaryDirectory(prefix="vinemap-crops-") as tmp:
        for folder in folders:
            plan = Plan.load(folder / "ingest")
            ctx = plan.context(ProcessingSettings(work_dir=args.work))  # type: ignore[call-arg]
            out = Path(tmp) / folder.name
            out.mkdir()
            t0 = time.perf_counter()
            records = stock_crops.write(ctx, out)
            first += time.perf_counter() - t0
            t0 = time.perf_counter()
            stock_crops.write(ctx, out)
            again += time.perf_counter() - t0
            crops += len(records)
            stocks += len({r["target_index"] for r in records})
            views += len(json.loads((folder / "ingest" / "captures.json").read_text()))
            shutil.rmtree(out)
    result.update({"captures": views, "stocks_with_views": stocks, "crops": crops, "seconds": round(first, 3),
                   "seconds_cached": round(again, 4), "ms_per_capture": round(1000 * first / max(views, 1), 1)})  # fmt: skip
    print(json.dumps(result))


if __name__ == "__main__":
    main()
