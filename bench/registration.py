"""Registration bench: paper vs global on generated rows; prints ONE JSON line.

Rows from sim/stockrows.py (several seeds, 24-60 stocks, 10 % dead and 10 % new stocks, one merged pair,
passes starting and ending at different stocks, smooth drift, a few degrees of yaw and roll, up to 3 m
across) at along-row offsets 0, 2, 5, 10 and 15 m. Per method and offset: correct-identity rate over
target clusters (new ones must stay unmatched, the merged one must be reported merged with both ids),
residual median and p95 (transformed target trunk foot vs the true reference foot, over stocks given a
transform), per-stock inlier RMSE median, seconds per row. Then one row of 200k points per pass, read
from PLY files and registered in a fresh process: seconds and peak memory (ru_maxrss).

    .venv/bin/python bench/registration.py [--seeds 4] [--quick]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from processing.plyio import write_ply  # noqa: E402
from processing.registration import RegistrationResult, register  # noqa: E402
from sim.stockrows import Drift, PairTruth, make_pair  # noqa: E402

OFFSETS = (0.0, 2.0, 5.0, 10.0, 15.0)
STOCKS = (24, 36, 48, 60)


def drift_for(seed: int, along: float) -> Drift:
    rng = np.random.default_rng([seed, int(along * 10)])
    return Drift(
        along_m=along,
        across_m=float(rng.uniform(-3, 3)),
        up_m=float(rng.uniform(-1, 1)),
        yaw_deg=float(rng.uniform(-3, 3)),
        roll_deg=float(rng.uniform(-3, 3)),
        pitch_deg=float(rng.uniform(-1, 1)),
        bend_m=float(rng.uniform(0.1, 0.3)),
        bend_deg=float(rng.uniform(0.3, 1.0)),
        phase=float(rng.uniform(0, 6.28)),
    )


def score(result: RegistrationResult, truth: PairTruth) -> dict[str, Any]:
    correct, residuals, rmse = 0, [], []
    for t in result.target:
        want = truth.reference_ids[t.id]
        got = [] if t.match is None else [t.match, *(t.merged_with or [])]
        ok = sorted(got) == sorted(want) and (len(want) != 2 or t.status == "merged")
        correct += ok
        if t.transform is not None and want:
            m = np.array(t.transform)
            base = m[:3, :3] @ truth.target_base[t.id] + m[:3, 3]
            residuals.append(float(np.linalg.norm(base - truth.reference_base[want[0]])))
            rmse.append(t.inlier_rmse)
    return {"correct": correct, "n": len(result.target), "residuals": residuals, "rmse": rmse}


def summarise(runs: list[dict[str, Any]]) -> dict[str, Any]:
    res = np.concatenate([r["residuals"] for r in runs]) if runs else np.zeros(0)
    rmse = np.concatenate([r["rmse"] for r in runs]) if runs else np.zeros(0)
    return {
        "identity_rate": round(sum(r["correct"] for r in runs) / max(1, sum(r["n"] for r in runs)), 4),
        "residual_median_m": round(float(np.median(res)), 4) if len(res) else None,
        "residual_p95_m": round(float(np.percentile(res, 95)), 4) if len(res) else None,
        "inlier_rmse_median_m": round(float(np.median(rmse)), 5) if len(rmse) else None,
        "seconds_median": round(float(np.median([r["seconds"] for r in runs])), 3),
        "cpu_s_median": round(float(np.median([r["cpu_s"] for r in runs])), 3),
    }


LARGE = """
import json, resource, sys, time
t0 = time.perf_counter()
import open3d, threadpoolctl  # a worker imports these once, not per row: timed apart
from processing.plyio import read_ply
from processing.registration import register
t1 = time.perf_counter()
ref, tgt = read_ply(sys.argv[1]), read_ply(sys.argv[2])
t2 = time.perf_counter()
base_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # imports and the two clouds
runs, cpu = [], []
for _ in range(3):  # the first run also pays first-call costs (lazy imports, allocator)
    t, c = time.perf_counter(), time.process_time()
    result = register(ref.points, ref.stock_id, tgt.points, tgt.stock_id, method="global")
    runs.append(round(time.perf_counter() - t, 3))
    cpu.append(round(time.process_time() - c, 3))
print(json.dumps({"points": [len(ref.points), len(tgt.points)], "stocks": [len(result.reference), len(result.target)],
                  "register_first_s": runs[0], "register_median_s": sorted(runs)[1],
                  "cpu_first_s": cpu[0], "cpu_median_s": sorted(cpu)[1], "import_s": round(t1 - t0, 3),
                  "read_ply_s": round(t2 - t1, 3),
                  "peak_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1),
                  "rss_before_register_mb": round(base_mb, 1)}))
"""


def large_row(seed: int) -> dict[str, Any]:
    """60 stocks, ~200k points per pass, through PLY files, in a fresh process (honest peak memory)."""
    ref, tgt, _ = make_pair(seed, 64, drift=drift_for(seed, 10.0), points_per_stock=3700)
    with tempfile.TemporaryDirectory() as tmp:
        write_ply(Path(tmp) / "ref.ply", ref.points, ref.stock_id)
        write_ply(Path(tmp) / "tgt.ply", tgt.points, tgt.stock_id)
        out = subprocess.run(
            [sys.executable, "-c", LARGE, str(Path(tmp) / "ref.ply"), str(Path(tmp) / "tgt.ply")],
            cwd=ROOT, capture_output=True, text=True, check=True,
        )  # fmt: skip
    runs = [json.loads(line) for line in out.stdout.splitlines() if line.startswith("{")]
    return runs[-1]


def run_rows(seeds: range, nominal: bool) -> dict[str, dict[float, list[dict[str, Any]]]]:
    """Per method and offset, the scores of every row. ``nominal``: the paper's own conditions (same
    stocks in both passes, same first and last stock, no merged pair), to show the baseline works there."""
    easy = {
        "dead_frac": 0.0,
        "new_frac": 0.0,
        "merged_pair": False,
        "start_shift": (0, 0),
        "end_shift": (0, 0),
    }
    per: dict[str, dict[float, list[dict[str, Any]]]] = {"paper": {}, "global": {}}
    for seed in seeds:
        for off in OFFSETS:
            ref, tgt, truth = make_pair(
                seed, STOCKS[seed % len(STOCKS)], drift=drift_for(seed, off), sample_seed=1000 * seed + int(off * 10),
                **(easy if nominal else {}),  # type: ignore[arg-type]
            )  # fmt: skip
            for method in ("paper", "global"):
                cpu = time.process_time()
                result = register(ref.points, ref.stock_id, tgt.points, tgt.stock_id, method=method)  # type: ignore[arg-type]
                s = score(result, truth)
                s["seconds"], s["cpu_s"] = result.seconds, time.process_time() - cpu
                s["label"] = f"seed {seed} offset {off:g} m"
                per[method].setdefault(off, []).append(s)
    return per


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, default=4)
    ap.add_argument("--quick", action="store_true", help="two seeds, no 200k-point row")
    args = ap.parse_args()
    seeds = range(2 if args.quick else args.seeds)
    per = run_rows(seeds, nominal=False)
    nominal = run_rows(range(2), nominal=True)
    out: dict[str, Any] = {
        "bench": "registration",
        "seeds": len(seeds),
        "stocks": [STOCKS[s % len(STOCKS)] for s in seeds],
        "loadavg_1m": round(os.getloadavg()[0], 2),  # wall times on a shared machine: see cpu_s too
    }
    for method in ("paper", "global"):
        out[method] = {
            "all": summarise([r for runs in per[method].values() for r in runs]),
            "by_offset_m": {f"{off:g}": summarise(runs) for off, runs in per[method].items()},
            "wrong": [f"{r['label']}: {r['n'] - r['correct']} of {r['n']}" for rs in per[method].values() for r in rs if r["correct"] < r["n"]],
            "nominal_identity_by_offset_m": {f"{off:g}": summarise(rs)["identity_rate"] for off, rs in nominal[method].items()},
        }  # fmt: skip
    if not args.quick:
        out["global_200k"] = large_row(7)
        out["loadavg_1m_end"] = round(os.getloadavg()[0], 2)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
