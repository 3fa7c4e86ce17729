"""The paper's registration, kept as a baseline (``method="paper"``).

Stocks numbered along the row; target stocks grouped by 3; each target group tried against the current
reference group (the one whose barycentre is nearest, in georeferenced coordinates), the previous and the
next; barycentre pre-alignment then ICP; the candidate
with the most inlier correspondences wins. Each stock of the group then takes the nearest reference stock
of the winning group (the paper forces every stock onto one) and its own ICP transform from the group's.
It assumes the georeferencing is off by less than a group (about 3 m): the bench shows where it fails.
"""

from __future__ import annotations

import numpy as np

from processing.registration.assign import SINGLE, Element
from processing.registration.icp import IcpResult, icp, translation
from processing.registration.sides import Side

GROUP = 3
GROUP_DIST_M = (0.5, 0.1, 0.03)  # ICP correspondence distances for whole groups, coarse to fine
STOCK_DIST_M = 0.015


def paper_assign(tgt: Side, ref: Side) -> tuple[list[Element], list[IcpResult]]:
    """One element (and its ICP result) per target stock, in row order."""
    nt, nr = len(tgt.stocks), len(ref.stocks)
    if nt == 0 or nr == 0:
        return [], []
    t_groups = [list(range(g, min(g + GROUP, nt))) for g in range(0, nt, GROUP)]
    r_groups = [list(range(g, min(g + GROUP, nr))) for g in range(0, nr, GROUP)]
    r_centre = np.array([np.concatenate([ref.coarse[k] for k in m]).mean(axis=0) for m in r_groups])
    elements, fits = [], []
    for members in t_groups:
        src = np.concatenate([tgt.coarse[k] for k in members])
        # both row frames share the origin: the target side is still where its GNSS put it
        g = int(np.argmin(np.linalg.norm(r_centre - src.mean(axis=0), axis=1)))
        best: tuple[int, IcpResult] | None = None
        for h in (g - 1, g, g + 1):
            if not 0 <= h < len(r_groups):
                continue
            dst = np.concatenate([ref.coarse[k] for k in r_groups[h]])
            fit = icp(src, dst, translation(dst.mean(axis=0) - src.mean(axis=0)), GROUP_DIST_M[0], 30)
            for dist in GROUP_DIST_M[1:]:  # inliers counted at the tightest distance
                fit = icp(src, dst, fit.transform, dist, 30)
            if best is None or fit.inliers > best[1].inliers:
                best = (h, fit)
        assert best is not None  # g itself is always a candidate
        h, group_fit = best
        cands = r_groups[h]
        for k in members:
            moved = tgt.anchor[k] @ group_fit.transform[:3, :3].T + group_fit.transform[:3, 3]
            j = cands[int(np.argmin(np.linalg.norm(ref.anchor[cands] - moved, axis=1)))]
            fit = icp(tgt.fine[k], ref.fine[j], group_fit.transform, STOCK_DIST_M, 30)
            elements.append(Element(SINGLE, (k,), (j,), group_fit.transform[:3, 3], 0.0))
            fits.append(fit)
    return _one_per_reference(elements, fits)


def _one_per_reference(
    elements: list[Element], fits: list[IcpResult]
) -> tuple[list[Element], list[IcpResult]]:
    """Several target stocks forced onto one reference stock: the one with most inliers keeps it.

    (The paper does not say; reporting two stocks with one identity would be worse.)
    """
    keep: dict[int, int] = {}
    for n, (e, f) in enumerate(zip(elements, fits, strict=True)):
        j = e.references[0]
        if j not in keep or f.inliers > fits[keep[j]].inliers:
            keep[j] = n
    chosen = sorted(keep.values())
    return [elements[n] for n in chosen], [fits[n] for n in chosen]
