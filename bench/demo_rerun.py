"""Finished demo runs processed again from one stage on, with changed settings; prints ONE JSON line.

Each ``vinemap demo --out DIR`` folder's two passes are processed again from ``--from`` (default sfm) to
the register stage (``bench.support.demo_run.reprocess``) once per variant (``--variant NAME:KEY=VALUE,...``;
a variant without settings is the demo's own), and judged as the demo judges: identities, residual median /
p95, trunk diameters. The same captures for every variant, e.g. the rolling-shutter correction on and off:

    .venv/bin/python bench/demo_rerun.py DEMO... --variant on --variant off:rolling_shutter=false
    .venv/bin/python bench/demo_rerun.py DEMO --from stocks    # the trunks and positions of this tree

Without DEMO folders it records one first (``vinemap demo --seed 0``, as ``make bench`` does).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

KEYS = ("stocks_truth", "stocks_found", "identity_correct_rate", "identities_judged", "residual_median_m",
        "residual_p95_m", "residual_horizontal_median_m")  # fmt: skip


def variant(text: str) -> tuple[str, dict[str, str]]:
    name, _, kvs = text.partition(":")
    return name, dict(kv.split("=", 1) for kv in kvs.split(",") if kv)


def main() -> None:
    from bench.support.demo_run import reprocess, run_demo

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("demos", nargs="*", type=Path, help="folders of finished `vinemap demo --out` runs")
    ap.add_argument("--from", dest="first", default="sfm", help="first stage processed again (default: sfm)")
    ap.add_argument("--keep", type=Path, default=None, help="keep the processed folders under this one")
    ap.add_argument("--variant", action="append", type=variant, default=[],
                    help="NAME or NAME:KEY=VALUE,... of processing settings (repeatable; default: the demo's own)")
    args = ap.parse_args()
    recorded = None if args.demos else tempfile.TemporaryDirectory(prefix="vinemap-rerun-demo-")
    if recorded is not None:
        args.demos = [run_demo(Path(recorded.name) / "demo")]
    variants = args.variant or [("demo", {})]
    out: dict[str, Any] = {"bench": "demo_rerun", "from": args.first, "variants": {}}
    for name, update in variants:
        rows = []
        for i, demo in enumerate(args.demos):
            with tempfile.TemporaryDirectory(prefix="vinemap-rerun-") as tmp:
                scratch = args.keep / f"{name}-{i}-{demo.name}" if args.keep else Path(tmp)
                j = reprocess(demo.resolve(), scratch, first=args.first, update=update)
            rows.append({"demo": str(demo), **{k: j.get(k) for k in KEYS}, "trunks": j.get("trunks")})
            print(name, json.dumps(rows[-1]), file=sys.stderr, flush=True)
        out["variants"][name] = {"settings": update, "runs": rows}
    if recorded is not None:
        recorded.cleanup()
    print(json.dumps(out))


if __name__ == "__main__":
    main()
