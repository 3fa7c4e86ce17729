"""The register stage: this acquisition's stocks onto its row's reference map.

A reference acquisition is its own map (each stock matched to itself). A target is registered stock by
stock onto the reference's ``stocks.ply`` (``processing.registration``); before its row has a reference it
is left unregistered, and says so. Output: ``register/result.json`` in the shape of ``vinemap register``
plus ``role`` and ``reference_stocks``.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np

from processing import registration as register
from processing.context import MissingInput, StageContext
from processing.ingest import Plan
from processing.plyio import read_ply

logger = logging.getLogger(__name__)
IDENTITY = np.eye(4).tolist()


def run(ctx: StageContext) -> Path:
    out = ctx.stage_dir("register") / "result.json"
    plan = Plan.load(ctx.acq_dir)
    if out.is_file() and json.loads(out.read_text()).get("reference_stocks") == plan.reference_stocks:
        return out  # done against the same reference (a row's first reference arriving later re-runs it)
    stocks_ply = ctx.stage_dir("stocks") / "stocks.ply"
    if not stocks_ply.is_file():
        raise MissingInput(f"no stocks for this acquisition: {stocks_ply}")
    target = read_ply(stocks_ply)
    if target.stock_id is None:
        raise MissingInput(f"{stocks_ply} has no stock_id property")
    ctx.report(0.05, f"{plan.role}: {len(np.unique(target.stock_id))} stocks")
    if plan.role == "reference":
        result = _self_map(target.points, target.stock_id)
    elif plan.reference_stocks and Path(plan.reference_stocks).is_file():
        ref = read_ply(plan.reference_stocks)
        result = register.register(ref.points, ref.stock_id, target.points, target.stock_id, method="global")
    else:
        logger.warning("row %s has no reference map yet: acquisition %s left unregistered", plan.row, plan.uuid)
        result = _self_map(target.points, target.stock_id, status="unregistered")
    _stage_centroids(result["target"], stocks_ply.with_name("stocks.json"))
    if plan.role == "reference":
        _stage_centroids(result["reference"], stocks_ply.with_name("stocks.json"))
    elif plan.reference_stocks:
        _stage_centroids(result["reference"], Path(plan.reference_stocks).with_name("stocks.json"))
    _residuals(result)
    _place_unmatched(result)
    result["role"] = plan.role
    result["reference_stocks"] = plan.reference_stocks
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_suffix(".part")
    tmp.write_text(json.dumps(result))
    tmp.replace(out)
    ctx.report(1.0, f"{sum(t['match'] is not None for t in result['target'])} stocks matched")
    return out


def _stage_centroids(entries: list[dict], stocks_json: Path) -> None:
    """The stocks stage's centroid of each stock (its side view, see ``processing.stages.stocks``) in place of the
    plain mean of its points that the registration works with: one position per stock everywhere."""
    if not stocks_json.is_file():
        return
    by_id = {int(s["id"]): s["centroid"] for s in json.loads(stocks_json.read_text())["stocks"]}
    for e in entries:
        if int(e["id"]) in by_id:
            e["centroid"] = by_id[int(e["id"])]


def _residuals(result: dict) -> None:
    """Per matched stock: distance from its registered centroid to its reference stock's centroid."""
    refs = {r["id"]: np.asarray(r["centroid"], dtype=float) for r in result["reference"]}
    for t in result["target"]:
        if t.get("match") is None or t.get("transform") is None or t["match"] not in refs:
            t["residual_m"] = None
            continue
        moved = (np.asarray(t["transform"], dtype=float) @ np.append(np.asarray(t["centroid"], dtype=float), 1.0))[:3]
        t["residual_m"] = float(np.linalg.norm(moved - refs[t["match"]]))


def _place_unmatched(result: dict) -> None:
    """New stocks (and fragments) have no transform of their own: the row's deformation field, interpolated
    from their matched neighbours, places them on the reference map (``field_transform``)."""
    if not any(t.get("transform") for t in result["target"]):
        return
    field = register.DeformationField.from_result(result)
    for t in result["target"]:
        if t.get("transform") is None:
            t["field_transform"] = field.transform_at(np.asarray(t["centroid"], dtype=float)).tolist()


def _self_map(points: np.ndarray, ids: np.ndarray | None, status: str = "reference") -> dict:
    if ids is None:
        raise MissingInput("stocks.ply has no stock_id property")
    stocks = []
    for sid in sorted(int(i) for i in np.unique(ids) if i >= 0):
        pts = points[ids == sid]
        stocks.append({"id": sid, "centroid": pts.mean(axis=0).tolist(), "points": len(pts)})
    matched = status == "reference"
    target = [
        {**s, "match": s["id"] if matched else None, "status": status, "transform": IDENTITY if matched else None,
         "fitness": 1.0 if matched else None, "inlier_rmse": 0.0 if matched else None,
         "inliers": s["points"] if matched else None}
        for s in stocks
    ]
    return {"reference": stocks if matched else [], "target": target, "unmatched_reference": [], "seconds": 0.0}
