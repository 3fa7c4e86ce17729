"""The per-acquisition report: an HTML page with PNG plots (track, stocks before and after registration,
per-stock NDVI along the row), readable offline."""

from __future__ import annotations

import html
from pathlib import Path
from typing import Any

import numpy as np

from processing.context import StageContext
from processing.geo import read_geo
from processing.ingest import Plan
from processing.registration.result import RegistrationResult


def write(out: Path, plan: Plan, ctx: StageContext, observations: list[dict[str, Any]]) -> Path:
    import matplotlib

    matplotlib.use("Agg")

    track = read_geo(ctx.acq_dir / "geo.txt").xyz()
    origin = np.round(track[:, :2].mean(axis=0))
    result_path = ctx.stage_dir("register") / "result.json"
    result = RegistrationResult.load(result_path) if result_path.is_file() else RegistrationResult([], [], [])
    _plot_track(out / "track.png", plan, track, origin)
    _plot_stocks(out / "stocks.png", result, observations, origin)
    _plot_ndvi(out / "ndvi.png", observations)
    path = out / "report.html"
    path.write_text(_page(plan, observations))
    return path


def _plot_track(path: Path, plan: Plan, track: np.ndarray, origin: np.ndarray) -> None:
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(9, 3.2))
    ax.plot(track[:, 0] - origin[0], track[:, 1] - origin[1], ".-", ms=3, lw=0.8, label="camera track (GNSS)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("east (m)")
    ax.set_ylabel("north (m)")
    ax.set_title(f"Track of acquisition {plan.acquisition_id} (row {plan.row}), origin {origin[0]:.0f} E {origin[1]:.0f} N")
    ax.legend(loc="best", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _plot_stocks(path: Path, result: RegistrationResult, observations: list[dict[str, Any]], origin: np.ndarray) -> None:
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(9, 3.6))
    ref = np.array([r.centroid for r in result.reference]).reshape(-1, 3)
    tgt = np.array([t.centroid for t in result.target]).reshape(-1, 3)
    if len(ref):
        ax.plot(ref[:, 0] - origin[0], ref[:, 1] - origin[1], "o", mfc="none", color="tab:green", label="reference stocks")
    if len(tgt):
        ax.plot(tgt[:, 0] - origin[0], tgt[:, 1] - origin[1], "x", color="tab:red", label="target, before")
    after = [o for o in observations if o["x"] is not None]
    if after:
        a = np.array([[o["x"], o["y"]] for o in after])
        ax.plot(a[:, 0] - origin[0], a[:, 1] - origin[1], "+", color="tab:blue", label="target, after registration")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("east (m)")
    ax.set_ylabel("north (m)")
    ax.set_title("Stocks from above, before and after registration")
    ax.legend(loc="best", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _plot_ndvi(path: Path, observations: list[dict[str, Any]]) -> None:
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(9, 3))
    with_ndvi = [o for o in observations if o["ndvi"] is not None and o["stock_id"] is not None]
    if with_ndvi:
        ax.bar(range(len(with_ndvi)), [o["ndvi"] for o in with_ndvi], color="tab:green")
        ax.set_xticks(range(len(with_ndvi)), [str(o["stock_id"]) for o in with_ndvi])
        ax.set_ylim(min(0.0, min(o["ndvi"] for o in with_ndvi)), 1.0)
    ax.set_xlabel("stock id (along the row)")
    ax.set_ylabel("NDVI")
    ax.set_title("Per-stock NDVI")
    ax.tick_params(axis="x", labelsize=6, rotation=90)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _page(plan: Plan, observations: list[dict[str, Any]]) -> str:
    counts: dict[str, int] = {}
    for o in observations:
        counts[o["status"]] = counts.get(o["status"], 0) + 1
    residuals = [o["residual_m"] for o in observations if o["residual_m"] is not None]
    rows = "".join(
        f"<tr><td>{o['stock_id'] if o['stock_id'] is not None else '-'}</td><td>{html.escape(o['status'])}</td>"
        f"<td>{_fmt(o['residual_m'], 3)}</td><td>{_fmt(o['inlier_rmse'], 4)}</td><td>{o['inliers'] or ''}</td>"
        f"<td>{_fmt(o['ndvi'], 3)}</td><td>{_fmt(o['ndre'], 3)}</td></tr>"
        for o in observations
    )
    summary = ", ".join(f"{v} {html.escape(k)}" for k, v in sorted(counts.items()))
    median = f"{np.median(residuals) * 100:.1f} cm" if residuals else "n/a"
    page = f"""<!doctype html><html><head><meta charset="utf-8"><title>vinemap acquisition {plan.acquisition_id}</title>
<style>body{{font-family:sans-serif;margin:2em;max-width:1000px}}table{{border-collapse:collapse}}
td,th{{border:1px solid #ccc;padding:2px 6px;font-size:13px}}img{{max-width:100%}}</style></head><body>
<h1>Acquisition {plan.acquisition_id}: row {html.escape(str(plan.row))} ({html.escape(plan.role)})</h1>
<p>GNSS grade: {html.escape(plan.gnss_grade)}. Stocks: {summary}. Median registration residual: {median}.
{'<b>Row assignment needs confirmation by the office.</b>' if plan.row_needs_confirmation else ''}</p>
<h2>Track</h2><img src="track.png" alt="track">
<h2>Stocks before and after registration</h2><img src="stocks.png" alt="stocks">
<h2>NDVI along the row</h2><img src="ndvi.png" alt="ndvi">
<h2>Stocks</h2><table><tr><th>stock</th><th>status</th><th>residual (m)</th><th>inlier RMSE (m)</th>
<th>inliers</th><th>NDVI</th><th>NDRE</th></tr>{rows}</table></body></html>"""
    return page


def _fmt(v: float | None, digits: int) -> str:
    return "" if v is None else f"{v:.{digits}f}"
