"""Stock-by-stock registration of a target pass onto the row's reference pass.

Public API::

    register(reference_points, reference_ids, target_points, target_ids, method="global") -> RegistrationResult
    register_stocks(reference: list[Stock], target: list[Stock], method="global") -> RegistrationResult
    DeformationField.from_result(result)(points) -> points on the reference

The result (``registration.result``) is what ``result.json`` holds (``RegistrationResult.to_json``)::

    {"reference": [{"id", "centroid", "points"}],
     "target": [{"id", "centroid", "points", "match", "status", "transform", "fitness", "inlier_rmse",
                 "inliers"} (+ "merged_with": [ids] when status is "merged")],
     "unmatched_reference": [ids], "seconds": s, "method": "global" | "paper"}

``centroid`` is where the stock stands: the position given with it (``register``'s ``*_positions``: the
stocks stage's trunk axis), else the mean of its points. ``status`` is ``matched``, ``new`` (no reference stock: planted, or outside the reference pass),
``merged`` (one target cluster holds two reference stocks: ``match`` and ``merged_with``) or ``fragment``
(several target clusters are pieces of one reference stock: the largest is ``matched``, the others
``fragment``). ``transform`` is a row-major 4x4 matrix
mapping the target stock's absolute coordinates onto the reference, null when unmatched. Stocks are listed
in row order. Methods: ``global`` (ours: exact order-preserving assignment over the whole row, see
``registration.assign``, each assigned element then aligned and confirmed by ICP, see ``registration.icp``) and
``paper`` (the baseline: groups of 3 against the previous, current and next reference groups, see
``registration.paper``). ``AssignParams.max_along_m`` / ``max_across_m`` bound the search by the GNSS error
(default 16 m / 4 m); a row that is off by more gets few (possibly wrong) matches and a logged warning.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Mapping, Sequence
from typing import Literal

import numpy as np

from processing.errors import RegistrationError
from processing.registration.assign import (
    FRAGMENT,
    MERGED,
    SINGLE,
    AssignParams,
    Element,
    assign,
    candidate_tables,
)
from processing.registration.field import DeformationField
from processing.registration.icp import IcpResult, refine
from processing.registration.result import MatchStatus, ReferenceStock, RegistrationResult, TargetStock
from processing.registration.sides import (
    RowFrame,
    Side,
    Stock,
    build_side,
    row_frame,
    stocks_from_points,
)

__all__ = [
    "AssignParams",
    "DeformationField",
    "RegistrationError",
    "RegistrationResult",
    "Stock",
    "register",
    "register_stocks",
    "stocks_from_points",
]

logger = logging.getLogger(__name__)

Method = Literal["global", "paper"]


def register(
    reference_points: np.ndarray,
    reference_ids: np.ndarray | None,
    target_points: np.ndarray,
    target_ids: np.ndarray | None,
    method: Method = "global",
    *,
    eps_m: float = 0.30,
    voxel_m: float = 0.02,
    params: AssignParams | None = None,
    reference_positions: Mapping[int, Sequence[float]] | None = None,
    target_positions: Mapping[int, Sequence[float]] | None = None,
) -> RegistrationResult:
    """Register target points onto reference points; ids are per-point stock ids (None: DBSCAN clusters).
    ``*_positions``: stock id -> where it stands (the stocks stage's ``position``), each stock's ``centroid``
    in the result (the mean of its points where not given)."""
    t0 = time.perf_counter()
    ref = stocks_from_points(reference_points, reference_ids, eps_m=eps_m, voxel_m=voxel_m, positions=reference_positions)
    tgt = stocks_from_points(target_points, target_ids, eps_m=eps_m, voxel_m=voxel_m, positions=target_positions)
    return register_stocks(ref, tgt, method, params=params, started=t0)


def register_stocks(
    reference: list[Stock],
    target: list[Stock],
    method: Method = "global",
    *,
    params: AssignParams | None = None,
    started: float | None = None,
) -> RegistrationResult:
    """Register target stocks onto reference stocks (see the module doc for the result)."""
    from threadpoolctl import threadpool_limits

    t0 = time.perf_counter() if started is None else started
    if method not in ("global", "paper"):
        raise ValueError(f"unknown method {method!r} (global or paper)")
    for name, stocks in (("reference", reference), ("target", target)):
        ids = [s.id for s in stocks]
        if len(set(ids)) != len(ids):
            raise RegistrationError(f"{name} stock ids are not unique")
        if any(len(s.points) == 0 for s in stocks):
            raise RegistrationError(f"{name} has a stock without points")
    # small BLAS products: threads only fight each other (and other processes) here
    with threadpool_limits(limits=1, user_api="blas"):
        ref, tgt = _sides(reference, target)
        if method == "global":
            elements, fits = _global(tgt, ref, params or AssignParams())
        else:
            from processing.registration.paper import paper_assign

            elements, fits = paper_assign(tgt, ref)
    result = _result(ref, tgt, elements, fits, method)
    result.seconds = round(time.perf_counter() - t0, 4)
    matched = result.matched()
    few = matched < 0.5 * min(len(ref.stocks), len(tgt.stocks))
    if method == "global" and min(len(ref.stocks), len(tgt.stocks)) >= 8 and few:
        logger.warning(
            "only %d of %d target stocks matched: is the georeferencing off by more than the search bound "
            "(max_along_m / max_across_m)? The few matches may then be wrong.", matched, len(tgt.stocks),
        )  # fmt: skip
    logger.info(
        "registered %d target stocks onto %d (%s): %d matched, %d unmatched reference, %.2f s",
        len(tgt.stocks), len(ref.stocks), method, matched, len(result.unmatched_reference), result.seconds,
    )  # fmt: skip
    return result


def _global(tgt: Side, ref: Side, params: AssignParams) -> tuple[list[Element], list[IcpResult]]:
    """Assign, align each element by ICP, refuse those ICP does not confirm, and assign again without them.

    A young stock planted where an old one died can look enough like it to be assigned; ICP then covers
    only part of the old stock. Refused elements are banned and the (exact) assignment solved again.
    """
    tables = candidate_tables(tgt, ref, params)
    banned: set[tuple[int, int, int]] = set()
    fitted: dict[tuple[int, int, int], IcpResult] = {}
    for _ in range(3):
        elements = assign(tgt, ref, params, banned=banned, tables=tables)
        for e in elements:
            if e.key not in fitted:
                fitted[e.key] = refine(tgt, ref, e)
        refused = {e.key for e in elements if not _confirmed(fitted[e.key], params)}
        if not refused:
            break
        logger.debug("ICP refused %d assigned elements; assigning again", len(refused))
        banned |= refused
    kept = [e for e in elements if _confirmed(fitted[e.key], params)]
    kept = _fill_gaps(tgt, ref, kept, fitted, params)
    return kept, [fitted[e.key] for e in kept]


def _fill_gaps(
    tgt: Side,
    ref: Side,
    chain: list[Element],
    fitted: dict[tuple[int, int, int], IcpResult],
    params: AssignParams,
) -> list[Element]:
    """Offer each target stock left out to the one free reference stock where its neighbours' displacement
    puts it, and keep the pair if ICP confirms it: a sparse or half-hidden stock scores low on shape but
    aligns well. Order along the row is kept (the candidate lies between the same neighbours)."""
    if not chain:
        return chain
    out = list(chain)
    for i in range(len(tgt.stocks)):
        if any(i in e.targets for e in out):
            continue
        before = [e for e in out if e.targets[-1] < i]
        after = [e for e in out if e.targets[0] > i]
        near = min(before[-1:] + after[:1], key=lambda e: abs(tgt.anchor[e.targets[0], 0] - tgt.anchor[i, 0]))
        lo = before[-1].references[-1] + 1 if before else 0
        hi = after[0].references[0] if after else len(ref.stocks)
        if hi <= lo:
            continue
        want = tgt.anchor[i] + near.displacement
        dist = np.linalg.norm(ref.anchor[lo:hi] - want, axis=1)
        gap_m = abs(tgt.anchor[near.targets[0], 0] - tgt.anchor[i, 0])
        close = np.flatnonzero(dist <= params.tolerance_m + params.drift_per_m * gap_m)
        if len(close) != 1:
            continue  # none, or ambiguous: leave it unmatched
        j = lo + int(close[0])
        e = Element(SINGLE, (i,), (j,), ref.anchor[j] - tgt.anchor[i], 0.0)
        fit = fitted.get(e.key) or refine(tgt, ref, e)
        fitted[e.key] = fit
        # placed by its neighbours, it needs only to cover the stock: a young stock replanted where an old
        # one died covers its lower trunk only, while a stock the reference saw in part (or this pass split
        # from its neighbour with more of their wood) holds points the reference stock lacks
        if _confirmed(fit, params) or fit.coverage >= params.placed_coverage:
            out = before + [e] + after
    return out


def _confirmed(fit: IcpResult, params: AssignParams) -> bool:
    if fit.fitness >= params.partial_fitness and fit.coverage >= params.partial_coverage:
        return True  # the target saw this stock in part
    if fit.coverage >= params.seen_in_part_coverage and fit.fitness >= params.seen_in_part_fitness:
        return True  # the reference did
    return fit.fitness >= params.min_fitness and fit.coverage >= params.min_coverage


def _sides(reference: list[Stock], target: list[Stock]) -> tuple[Side, Side]:
    """Both passes in row frames: x along each one's own row axis, from one local origin.

    The target is turned about its own middle, so that a displacement between the frames is the GNSS
    error there (what ``AssignParams`` bounds), not that error plus the yaw times the distance to the origin.
    """
    rc = np.array([s.centroid for s in reference]).reshape(-1, 3)
    tc = np.array([s.centroid for s in target]).reshape(-1, 3)
    origin = rc.mean(axis=0) if len(rc) else (tc.mean(axis=0) if len(tc) else np.zeros(3))
    fr = row_frame(origin, rc if len(rc) >= 2 else tc)
    ft = row_frame(origin, tc, like=fr.rotation[0, :2])
    if len(tc):  # p_row = R_t (p - c) + R_r (c - origin) = R_t (p - o')
        c = tc.mean(axis=0)
        ft = RowFrame(c - ft.rotation.T @ fr.rotation @ (c - origin), ft.rotation)
    return build_side(reference, fr), build_side(target, ft)


def _result(ref: Side, tgt: Side, elements: list[Element], fits: list[IcpResult], method: str) -> RegistrationResult:
    to_abs = np.linalg.inv(ref.frame.matrix())
    from_abs = tgt.frame.matrix()
    status = {FRAGMENT: MatchStatus.FRAGMENT, MERGED: MatchStatus.MERGED}
    entries: dict[int, TargetStock] = {}
    for e, fit in zip(elements, fits, strict=True):
        transform = (to_abs @ fit.transform @ from_abs).tolist()
        merged_with = [ref.stocks[r].id for r in e.references[1:]] if e.kind == MERGED else None
        # a stock in pieces: the largest carries its identity (matched), the others are its fragments
        whole = max(e.targets, key=lambda k: len(tgt.stocks[k].points))
        for k in e.targets:
            s = tgt.stocks[k]
            kind = MatchStatus.MATCHED if e.kind == FRAGMENT and k == whole else status.get(e.kind, MatchStatus.MATCHED)
            entries[k] = TargetStock(
                s.id, _centroid(s), len(s.points), ref.stocks[e.references[0]].id,
                kind, transform, round(fit.fitness, 4), round(fit.inlier_rmse, 5), fit.inliers, merged_with,
            )  # fmt: skip
    used = {r for e in elements for r in e.references}
    return RegistrationResult(
        reference=[ReferenceStock(s.id, _centroid(s), len(s.points)) for s in ref.stocks],
        target=[entries.get(k) or TargetStock(s.id, _centroid(s), len(s.points), None, MatchStatus.NEW, None, 0.0, None, 0)
                for k, s in enumerate(tgt.stocks)],  # fmt: skip
        unmatched_reference=[s.id for k, s in enumerate(ref.stocks) if k not in used],
        method=method,
    )


def _centroid(s: Stock) -> list[float]:
    return [float(v) for v in s.placed_at]
