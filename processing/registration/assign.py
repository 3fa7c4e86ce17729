"""Global order-preserving assignment of target stocks to reference stocks, solved exactly by dynamic programming.

Both passes are sequences along the row. An *element* of an assignment pairs one target stock with one
reference stock (``single``), one target cluster with two neighbouring reference stocks (``merged``: DBSCAN
joined them), or two neighbouring target clusters with one reference stock (``fragment``). An assignment
is a chain of elements increasing on both sides; its score is

    sum over elements of  weight * (similarity - threshold) - kind penalty
  - sum over consecutive elements of  gap * (stocks skipped on both sides) + consistency * max(|d' - d| - tolerance, 0)

where d is the element's displacement (reference foot - target foot, after the best shape shift): a smooth
drift keeps d nearly equal between neighbours, a wrong shift by one stock does not. Stocks before the
chain's first element and after its last are free (the passes start and end at different stocks); between
elements at most ``max_gap`` stocks may be skipped on each side. The DP visits every chain of that model,
so its optimum is exact; a longer hole splits the row, and the stocks before and after the best chain are
solved again the same way. Candidates are bounded by the GNSS uncertainty (``max_along_m``, ``max_across_m``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from processing.registration.sides import CELL_M, Side, shape_images

SINGLE, MERGED, FRAGMENT = 0, 1, 2
# (target stocks, reference stocks) covered by each element kind
SPAN = {SINGLE: (1, 1), MERGED: (1, 2), FRAGMENT: (2, 1)}


@dataclass(frozen=True)
class AssignParams:
    max_along_m: float = 16.0  # GNSS uncertainty bound, along the row
    max_across_m: float = 4.0  # and across it (and vertically)
    threshold: float = 0.80  # shape similarity at which a match neither gains nor costs
    weight: float = 10.0
    gap: float = 0.2  # per stock skipped inside the chain
    consistency: float = 5.0  # per metre of change in displacement between consecutive elements...
    tolerance_m: float = 0.15  # ...beyond this much (foot estimates are good to a few cm)
    kind_penalty: float = 1.0  # merged / fragment elements are rare: ask for more evidence
    max_gap: int = 6  # stocks skipped in a row on one side inside a chain; longer gaps split chains
    drift_per_m: float = 0.05  # how much the displacement may change per metre across a split
    shift_cells: tuple[int, int] = (4, 2)  # shape shift searched, cells along x and z
    min_fitness: float = 0.3  # ICP must then find this share of the target stock's points on the reference...
    min_coverage: float = 0.55  # ...and reach this share of the reference stock's points, or no match...
    partial_fitness: float = 0.7  # ...unless this share of its points lie on the reference stock: then it is
    partial_coverage: float = 0.4  # the same wood partly seen (leaves, a weak mask) and this coverage will do;
    seen_in_part_coverage: float = 0.8  # or the other way: it covers this much of a reference stock that
    seen_in_part_fitness: float = 0.2  # the reference saw only in part, so fewer of its points land on it
    placed_coverage: float = 0.6  # a stock left out, lying where its neighbours put the one free reference
    # stock between them, is that stock when it covers this much of it, however much more wood it holds


@dataclass(frozen=True)
class Element:
    kind: int
    targets: tuple[int, ...]  # indices into the target side, in row order
    references: tuple[int, ...]
    displacement: np.ndarray  # (3,) row frame, reference - target
    similarity: float

    @property
    def key(self) -> tuple[int, int, int]:
        return (self.kind, self.targets[-1], self.references[-1])


def shape_scores(a: np.ndarray, b: np.ndarray, shift_cells: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Best similarity over shape shifts for every pair of descriptors, and that shift in metres (x, z).

    The x-z images count 0.6 and the y-z images 0.4 (the arms and bends along the row tell most).
    """
    axz, ayz = shape_images(a)
    bxz, byz = shape_images(b)
    best = np.full((len(a), len(b)), -np.inf)
    shift = np.zeros((len(a), len(b), 2))
    for sz in range(-shift_cells[1], shift_cells[1] + 1):
        za, zb = _overlap(axz.shape[2], sz)
        yz = ayz[:, :, za].reshape(len(a), -1) @ byz[:, :, zb].reshape(len(b), -1).T
        for sx in range(-shift_cells[0], shift_cells[0] + 1):
            xa, xb = _overlap(axz.shape[1], sx)
            xz = axz[:, xa, za].reshape(len(a), -1) @ bxz[:, xb, zb].reshape(len(b), -1).T
            s = 0.6 * xz + 0.4 * yz
            better = s > best
            best = np.where(better, s, best)
            shift[better] = (sx * CELL_M, sz * CELL_M)
    return best, shift


def _overlap(n: int, s: int) -> tuple[slice, slice]:
    """Slices comparing a[x + s] with b[x]."""
    return slice(max(s, 0), n + min(s, 0)), slice(max(-s, 0), n - max(s, 0))


def candidate_tables(
    tgt: Side, ref: Side, p: AssignParams
) -> dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Per element kind, indexed by the element's last (target, reference) stock: score, displacement, similarity."""
    nt, nr = len(tgt.stocks), len(ref.stocks)
    sources = {
        SINGLE: (tgt.desc, tgt.anchor, ref.desc, ref.anchor),
        MERGED: (tgt.desc, tgt.anchor, ref.pair_desc, ref.pair_anchor),
        FRAGMENT: (tgt.pair_desc, tgt.pair_anchor, ref.desc, ref.anchor),
    }
    tables = {}
    for kind, (da, aa, db, ab) in sources.items():
        score = np.full((nt, nr), -np.inf)
        disp = np.zeros((nt, nr, 3))
        sim = np.zeros((nt, nr))
        if len(da) and len(db):
            s, shift = shape_scores(da, db, p.shift_cells)
            d = ab[None, :, :] - aa[:, None, :]
            d[..., 0] -= shift[..., 0]
            d[..., 2] -= shift[..., 1]
            ok = (np.abs(d[..., 0]) <= p.max_along_m) & (np.abs(d[..., 1]) <= p.max_across_m)
            ok &= np.abs(d[..., 2]) <= p.max_across_m
            m = p.weight * (s - p.threshold) - (p.kind_penalty if kind != SINGLE else 0.0)
            dt, dr = SPAN[kind][0] - 1, SPAN[kind][1] - 1  # a pair's table row k holds stocks k, k+1
            score[dt:, dr:] = np.where(ok, m, -np.inf)
            disp[dt:, dr:] = d
            sim[dt:, dr:] = s
        tables[kind] = (score, disp, sim)
    return tables


def assign(
    tgt: Side,
    ref: Side,
    p: AssignParams | None = None,
    *,
    banned: set[tuple[int, int, int]] = frozenset(),  # type: ignore[assignment]
    tables: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] | None = None,
) -> list[Element]:
    """The best chain of elements (see the module doc), in row order.

    Stocks left before and after the best chain are solved again the same way (a gap longer than
    ``max_gap`` splits a row into chains); a side chain is kept when its displacement at the junction
    agrees with the main chain's, allowing for drift over the gap.
    ``banned``: (kind, last target, last reference) of elements refused after ICP (see ``Element.key``).
    """
    p = p or AssignParams()
    nt, nr = len(tgt.stocks), len(ref.stocks)
    if nt == 0 or nr == 0:
        return []
    tables = tables or candidate_tables(tgt, ref, p)
    if banned:
        tables = {kind: (score.copy(), disp, sim) for kind, (score, disp, sim) in tables.items()}
        for kind, i, j in banned:
            tables[kind][0][i, j] = -np.inf
    return _solve(tables, p, (0, nt), (0, nr), tgt.anchor[:, 0])


def _solve(
    tables: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]],
    p: AssignParams,
    rows: tuple[int, int],
    cols: tuple[int, int],
    along: np.ndarray,
) -> list[Element]:
    chain = _chain(tables, p, rows, cols)
    if not chain:
        return []
    first, last = chain[0], chain[-1]
    before = _solve(tables, p, (rows[0], first.targets[0]), (cols[0], first.references[0]), along)
    after = _solve(tables, p, (last.targets[-1] + 1, rows[1]), (last.references[-1] + 1, cols[1]), along)

    def agrees(a: Element, b: Element) -> bool:
        gap_m = abs(along[b.targets[0]] - along[a.targets[-1]])
        return bool(np.linalg.norm(a.displacement - b.displacement) <= p.tolerance_m + p.drift_per_m * gap_m)

    before = before if before and agrees(before[-1], first) else []
    after = after if after and agrees(last, after[0]) else []
    return before + chain + after


def _chain(
    tables: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]],
    p: AssignParams,
    rows: tuple[int, int],
    cols: tuple[int, int],
) -> list[Element]:
    """Exact DP over the target stocks ``rows`` and reference stocks ``cols`` (half-open ranges)."""
    nt, nr = rows[1] - rows[0], cols[1] - cols[0]
    if nt <= 0 or nr <= 0:
        return []
    sub = {}
    for t, (score, disp, sim) in tables.items():
        sc = score[rows[0] : rows[1], cols[0] : cols[1]].copy()
        sc[: SPAN[t][0] - 1, :] = -np.inf  # an element may not start before the ranges
        sc[:, : SPAN[t][1] - 1] = -np.inf
        sub[t] = (sc, disp[rows[0] : rows[1], cols[0] : cols[1]], sim[rows[0] : rows[1], cols[0] : cols[1]])
    kinds = list(sub)
    k = p.max_gap + 1
    best = {t: np.full((nt, nr), -np.inf) for t in kinds}
    back = {t: np.full((nt, nr, 3), -1, dtype=np.int64) for t in kinds}  # (kind, row, column) of predecessor
    steps = np.arange(k)
    jj = np.arange(nr)
    for i in range(nt):
        for t in kinds:
            score, disp, _ = sub[t]
            if not np.isfinite(score[i]).any():
                continue
            i1 = i - (SPAN[t][0] - 1)  # element's first target stock
            j1 = jj - (SPAN[t][1] - 1)  # and first reference stock, per column
            top = np.zeros(nr)  # starting a chain here costs nothing
            arg = np.full((nr, 3), -1, dtype=np.int64)
            prow = i1 - 1 - steps
            prow = prow[prow >= 0]
            if len(prow):
                pc = j1[None, :] - 1 - steps[:, None]  # (k, nr) predecessor column per skip count b
                valid = pc >= 0
                pcc = np.maximum(pc, 0)
                for tp in kinds:
                    prev = best[tp][prow[:, None, None], pcc[None, :, :]]  # (a, b, nr)
                    prev = np.where(valid[None], prev, -np.inf)
                    dprev = sub[tp][1][prow[:, None, None], pcc[None, :, :]]  # (a, b, nr, 3)
                    jump = np.maximum(
                        np.linalg.norm(dprev - disp[i][None, None], axis=-1) - p.tolerance_m, 0.0
                    )
                    skipped = (i1 - 1 - prow)[:, None, None] + steps[None, :, None]
                    val = prev - p.gap * skipped - p.consistency * jump
                    flat = val.reshape(-1, nr)
                    am = np.argmax(flat, axis=0)
                    v = flat[am, jj]
                    better = v > top
                    top = np.where(better, v, top)
                    a_idx, b_idx = np.divmod(am, k)
                    arg[better] = np.column_stack([np.full(nr, tp), prow[a_idx], pcc[b_idx, jj]])[better]
            best[t][i] = score[i] + top
            back[t][i] = arg
    # the chain's last element: the best score anywhere
    ends = [(t, *(int(x) for x in np.unravel_index(np.argmax(best[t]), best[t].shape))) for t in kinds]
    t, i, j = max(ends, key=lambda e: best[e[0]][e[1], e[2]])
    if not best[t][i, j] > 0:
        return []
    chain = []
    while t >= 0:
        dt, dr = SPAN[t]
        _, disp, sim = sub[t]
        gi, gj = i + rows[0], j + cols[0]
        chain.append(
            Element(
                t,
                tuple(range(gi - dt + 1, gi + 1)),
                tuple(range(gj - dr + 1, gj + 1)),
                disp[i, j],
                float(sim[i, j]),
            )
        )
        t, i, j = (int(x) for x in back[t][i, j])
    return chain[::-1]
