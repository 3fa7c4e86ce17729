"""Stocks stage: the dense stock points split into ordered stocks, each with its descriptors.

1. Voxel-downsample (``settings.voxel_m``, 2 cm): Open3D's DBSCAN memory grows with neighbours per point.
2. DBSCAN (Open3D ``cluster_dbscan``, ``settings.dbscan_eps_m`` = 0.30 m as the paper). Both steps are
   ``processing.pointcloud``'s, the one way from points to clusters (the registration's too).
3. A cluster holding several trunks (neighbours joined by their cordon arms, or a pair grown close
   together) is split: the lower part of the cluster is clustered again at trunk scale; two or more
   trunks standing apart split it at the midpoints between them along the row. Trunk pieces closer than
   ``MIN_TRUNK_SPLIT_M`` are one trunk, so each stock has one; a stock much wider along the row than the
   others (two trunks too close to tell apart) is flagged ``wide``. Stocks split from a cluster whose trunks stand
   closer than ``PAIR_M`` are flagged ``pair``, and a pair's centroid is that of the share grown from its
   trunk through neighbouring voxels (``grow_from_trunks``): a pair's arms cross the midpoint. A trunk
   standing inside another cluster's stretch of the row, on its ground (its top hidden by leaves, its
   arms joined to the neighbour's cluster), shares that cluster too (``guest_trunks``).
4. A cluster that does not reach down to the ground line of the row (a piece of arm cut off by leaves)
   is a ``fragment``: listed apart, attached to the nearest stock's record, never counted as a stock.
5. Stocks are ordered along the row axis (the camera track's direction) and numbered from 1.

Descriptors per stock: centroid (of its side view: ``side_centroid``), base point (foot of the trunk),
height above the base, principal axis, dense point count, extent along the row, flags, and the trunk's
cylinder fitted to its dense points (``processing.trunk``), its radius measured on the stock masks where
they show the trunk's outline (``processing.trunk_views``; ``trunk.diameter_from``): ``diameter_m`` and
``trunk`` (its axis point at a fixed height above the foot, the band of heights fitted, RMS, arc), or none
where no cylinder fits; and
its ``position``: where the stock stands, on the map and for the registration (``processing.trunk.
stock_position``): the trunk's axis at that height, from any side and on any date, where the centroid of
the seen front leans 1-2 cm towards the lane; ``position_from`` says how it was found (``axis``,
``silhouette`` where no cylinder fits, ``centroid`` where there are no trunk points either).

Output ``work_dir/stocks/``: ``stocks.ply`` (voxel points in the geo CRS, double, ``stock_id`` per point)
and ``stocks.json`` (written last).
"""

from __future__ import annotations

import json
import logging
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from processing.context import MissingInput, StageContext, StageError
from processing.plyio import write_ply
from processing.pointcloud import cell_means, dbscan, voxel_downsample

logger = logging.getLogger(__name__)

MIN_CLUSTER_VOXELS = 15  # smaller clusters are noise
TRUNK_EPS_M = 0.05  # DBSCAN radius for trunks within a cluster's lower part
TRUNK_ZONE_M = 0.30  # height of the lower part searched for trunks
MIN_TRUNK_VOXELS = 6
MIN_TRUNK_SPLIT_M = 0.10  # trunks closer than this (centre to centre) cannot be told apart
PAIR_M = 0.35  # trunks closer than this are a pair (two stocks grown close together)
GROW_LINK_M = 0.08  # voxels this close are joined when growing a pair's trunks (4 voxels: bridges small gaps)
FRAGMENT_LIFT_M = 0.20  # a cluster whose lowest point is this far above the ground line is a fragment
ROW_BAND_M = 0.6  # clusters farther than this from the row's plane belong to another row (seen behind it)


class StocksError(StageError):
    """The stocks cannot be made from the dense points."""


@dataclass
class StockRecord:
    id: int
    centroid: list[float]  # local frame
    base: list[float]
    height_m: float
    axis: list[float]  # unit, pointing up
    points: int  # dense points
    voxels: int
    along_m: float  # centroid position along the row axis
    extent_along_m: float
    flags: list[str] = field(default_factory=list)
    fragments: list[int] = field(default_factory=list)
    diameter_m: float | None = None  # of the trunk's cylinder (``processing.trunk``); None where none fits
    trunk: dict[str, Any] | None = None  # that fit: axis_point (the axis at height_m above the foot), rms_m...
    position: list[float] | None = None  # where it stands (``processing.trunk.stock_position``): map, registration
    position_from: str | None = None  # axis | silhouette | centroid
    position_height_m: float | None = None  # above the foot, where ``position`` is taken (None: a centroid)


# -- geometry helpers -------------------------------------------------------------------------------------
def row_axis(points: np.ndarray, track: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    """(origin (3,), horizontal unit direction (3,)) of the row: the camera track's, else the points'."""
    src = track if track is not None and len(track) >= 2 else points
    xy = src[:, :2] - src[:, :2].mean(axis=0)
    _, _, vt = np.linalg.svd(xy, full_matrices=False)
    d = np.array([vt[0, 0], vt[0, 1], 0.0])
    if track is not None and len(track) >= 2 and (track[-1, :2] - track[0, :2]) @ d[:2] < 0:
        d = -d  # along the driving direction
    origin = src[0] if track is not None and len(track) >= 2 else src.mean(axis=0)
    return np.asarray(origin, float), d / np.linalg.norm(d)


def side_centroid(points: np.ndarray, along: np.ndarray, cell: float = 0.02) -> np.ndarray:
    """The centroid of a stock as seen from the lane: its points binned in ``cell`` squares along the row
    and up, each square counting once (at the mean of its points). The depth a curved trunk gets from the
    dense step does not weigh in: a plain voxel centroid sat 2-3 cm high, the trunks having fewer voxels
    in depth than the truth surface while arms have one either way."""
    P = np.asarray(points, float).reshape(-1, 3)
    keys = np.floor(np.column_stack([P @ np.asarray(along, float), P[:, 2]]) / cell).astype(np.int64)
    return cell_means(P, keys)[0].mean(axis=0)


def principal_axis(points: np.ndarray) -> np.ndarray:
    if len(points) < 3:
        return np.array([0.0, 0.0, 1.0])
    _, _, vt = np.linalg.svd(points - points.mean(axis=0), full_matrices=False)
    a = vt[0]
    return a if a[2] >= 0 else -a


# -- clustering -------------------------------------------------------------------------------------------
def find_trunks(vox: np.ndarray, s: np.ndarray) -> list[tuple[float, np.ndarray]]:
    """Trunks in the lower part of one cluster: [(along-row position, member indices)] sorted along."""
    zmin = np.percentile(vox[:, 2], 1)
    lower = np.nonzero(vox[:, 2] < zmin + TRUNK_ZONE_M)[0]
    if len(lower) < MIN_TRUNK_VOXELS:
        return [(float(np.median(s)), np.arange(len(vox)))]
    lab = dbscan(vox[lower], TRUNK_EPS_M, 4)
    trunks = []
    for k in range(lab.max() + 1 if len(lab) else 0):
        idx = lower[lab == k]
        if len(idx) >= MIN_TRUNK_VOXELS:
            trunks.append((float(np.median(s[idx])), idx))
    if not trunks:
        return [(float(np.median(s)), np.arange(len(vox)))]
    trunks.sort(key=lambda t: t[0])
    # trunk pieces closer than MIN_TRUNK_SPLIT_M are one trunk
    merged: list[tuple[float, np.ndarray]] = [trunks[0]]
    for pos, idx in trunks[1:]:
        if pos - merged[-1][0] < MIN_TRUNK_SPLIT_M:
            allidx = np.concatenate([merged[-1][1], idx])
            merged[-1] = (float(np.median(s[allidx])), allidx)
        else:
            merged.append((pos, idx))
    return merged


@dataclass
class Cluster:
    members: np.ndarray  # voxel indices
    flags: list[str]
    wood: np.ndarray | None = None  # a pair's stock: voxel indices grown from its trunk, for its centroid


def grow_from_trunks(vox: np.ndarray, trunks: list[np.ndarray]) -> np.ndarray | None:
    """Each voxel to the trunk it is nearest to *through the wood* (shortest path over neighbouring voxels,
    all trunks grown at once), so an arm leaning over the neighbour's side stays with its own trunk; None
    when no voxels are neighbours. Pieces cut off by leaves go with the nearest grown voxel."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import dijkstra
    from scipy.spatial import cKDTree

    pairs = cKDTree(vox).query_pairs(GROW_LINK_M, output_type="ndarray")
    if not len(pairs):
        return None
    n = len(vox)
    w = np.linalg.norm(vox[pairs[:, 0]] - vox[pairs[:, 1]], axis=1)
    graph = coo_matrix((np.r_[w, w], (np.r_[pairs[:, 0], pairs[:, 1]], np.r_[pairs[:, 1], pairs[:, 0]])), shape=(n, n)).tocsr()
    seeds = np.concatenate(trunks)
    owner = np.concatenate([np.full(len(t), j) for j, t in enumerate(trunks)])
    dist, _, source = dijkstra(graph, directed=False, indices=seeds, min_only=True, return_predecessors=True)
    lookup = np.full(n, -1)
    lookup[seeds] = owner
    part = np.where(np.isfinite(dist), lookup[np.maximum(source, 0)], -1)
    cut_off = part < 0
    if cut_off.any():
        grown = np.nonzero(~cut_off)[0]
        part[cut_off] = part[grown[cKDTree(vox[grown]).query(vox[cut_off])[1]]]
    return part


def split_clusters(vox: np.ndarray, labels: np.ndarray, s: np.ndarray, across: np.ndarray) -> list[Cluster]:
    """DBSCAN clusters, those holding several trunks split at the midpoints between them. A trunk standing
    under another cluster's wood (its own top lost in the leaves, so its arms joined the neighbour's
    cluster: ``guest_trunks``) shares that cluster too, and gets its part of it."""
    groups = [idx for k in range(labels.max() + 1 if len(labels) else 0)
              if len(idx := np.nonzero(labels == k)[0]) >= MIN_CLUSTER_VOXELS]  # fmt: skip
    trunks = [[(pos, idx[m]) for pos, m in find_trunks(vox[idx], s[idx])] for idx in groups]
    standing = [(pos, t, (h, j), np.percentile(vox[t, 2], 1), float(np.median(across[t])))
                for h, listed in enumerate(trunks) for j, (pos, t) in enumerate(listed)]  # fmt: skip
    shares: dict[tuple[int, int], list[np.ndarray]] = {}
    flags: dict[tuple[int, int], list[str]] = {}
    woods: dict[tuple[int, int], np.ndarray] = {}
    for g, idx in enumerate(groups):
        own = [(pos, t, (g, j)) for j, (pos, t) in enumerate(trunks[g])]
        guests = guest_trunks(g, idx, standing, vox, s, across)
        every = sorted(own + guests, key=lambda t: t[0])
        if len(every) == 1:
            shares.setdefault((g, 0), []).append(idx)
            flags.setdefault((g, 0), [])
            continue
        pos = np.array([t[0] for t in every])
        # the stock's points are cut at the midpoints: the same cut on both dates, which the registration
        # compares (shares grown through the wood split leafy trunks differently on two dates, and a pair's
        # identities swapped). Stocks 1 m apart rarely reach past the midpoint, but a pair's arms cross
        # it: a pair's centroid is that of its share grown through the wood (7-8 cm off at the cut -> 5)
        part = np.searchsorted(0.5 * (pos[1:] + pos[:-1]), s[idx])
        close = np.diff(pos).min() < PAIR_M and not guests
        grown = grow_from_trunks(vox[idx], [np.searchsorted(idx, t[1]) for t in every]) if close else None
        for j, (_, _, key) in enumerate(every):
            members = idx[part == j]
            if len(members) == 0:
                continue
            shares.setdefault(key, []).append(members)
            near = [abs(pos[j] - pos[m]) for m in (j - 1, j + 1) if 0 <= m < len(pos)]
            flags[key] = sorted(set(flags.get(key, [])) | {"split"} | ({"pair"} if near and min(near) < PAIR_M else set()))
            if grown is not None and "pair" in flags[key] and (grown == j).any():
                woods[key] = idx[grown == j]
    return [Cluster(np.concatenate(parts), flags[key], woods.get(key)) for key, parts in shares.items()]


def guest_trunks(g: int, idx: np.ndarray, standing: list[tuple[float, np.ndarray, tuple[int, int], float, float]],
                 vox: np.ndarray, s: np.ndarray, across: np.ndarray) -> list[tuple[float, np.ndarray, tuple[int, int]]]:
    """Trunks of other clusters (``standing``: position along, voxels, key, foot height, place across)
    within cluster ``g``'s stretch of the row (voxels ``idx``), on its ground and in its row (across the row
    within ``TRUNK_ZONE_M``): the pieces of arm above them are theirs."""
    lo, hi = np.percentile(s[idx], [1, 99])
    foot = np.percentile(vox[idx, 2], 1)
    line = float(np.median(across[idx]))
    return [(pos, t, key) for pos, t, key, z, a in standing
            if key[0] != g and lo < pos < hi and abs(z - foot) < FRAGMENT_LIFT_M and abs(a - line) < TRUNK_ZONE_M]


def ground_line(bases_s: np.ndarray, bases_z: np.ndarray) -> tuple[float, float]:
    """Robust line z = a + b*s through the stocks' lowest points (least squares, then trimmed)."""
    if len(bases_s) == 0:
        return 0.0, 0.0
    if len(bases_s) < 3:
        return float(np.min(bases_z)), 0.0
    A = np.column_stack([np.ones_like(bases_s), bases_s])
    keep = np.ones(len(bases_s), bool)
    coef = np.array([np.median(bases_z), 0.0])
    for _ in range(3):
        coef, *_ = np.linalg.lstsq(A[keep], bases_z[keep], rcond=None)
        r = bases_z - A @ coef
        mad = np.median(np.abs(r[keep] - np.median(r[keep]))) + 1e-3
        keep = np.abs(r) < max(3.0 * 1.4826 * mad, 0.05)
        if keep.sum() < 2:
            break
    return float(coef[0]), float(coef[1])


def make_stocks(points: np.ndarray, *, voxel_m: float = 0.02, eps_m: float = 0.30, track: np.ndarray | None = None,
                row_plane: tuple[np.ndarray, float] | None = None,
                silhouettes: Any = None) -> tuple[list[StockRecord], list[StockRecord], dict[str, Any], np.ndarray, np.ndarray]:  # fmt: skip
    """(stocks, fragments, row info, voxel points, voxel stock ids (0 = none)) of dense points (local).

    ``row_plane`` (``n . X = delta``, the dense stage's nearest row) drops the clusters of rows behind;
    ``silhouettes`` (``processing.trunk_views.MaskViews``) measure the trunks' radii in the masks."""
    if len(points) == 0:
        raise StocksError("no dense points to make stocks from")
    vox, inverse, counts = voxel_downsample(points, voxel_m)
    labels = dbscan(vox, eps_m, 5)
    origin, d = row_axis(vox, track)
    s = (vox - origin) @ d
    clusters = split_clusters(vox, labels, s, (vox - origin) @ np.array([-d[1], d[0], 0.0]))
    other_rows = 0
    if row_plane is not None:
        n, delta = np.asarray(row_plane[0], float), float(row_plane[1])
        in_row = [c for c in clusters if abs(float(np.median(vox[c.members] @ n)) - delta) <= ROW_BAND_M]
        other_rows = len(clusters) - len(in_row)
        clusters = in_row
    if not clusters:
        logger.warning("stocks: no cluster of %d voxels or more", MIN_CLUSTER_VOXELS)
        row0 = {"origin_local": origin.tolist(), "direction": d.tolist(), "ground_line": None, "clusters_of_other_rows": other_rows}
        return [], [], row0, vox, np.zeros(len(vox), np.int64)
    member_of = np.full(len(vox), -1)
    for k, c in enumerate(clusters):
        member_of[c.members] = k
    zmins = np.array([np.percentile(vox[c.members, 2], 1) for c in clusters])
    spos = np.array([np.median(s[c.members]) for c in clusters])
    big = np.array([len(c.members) for c in clusters]) >= np.median([len(c.members) for c in clusters]) * 0.5 if clusters else np.zeros(0, bool)
    a, b = ground_line(spos[big], zmins[big]) if big.any() else ground_line(spos, zmins)
    lift = zmins - (a + b * spos) if clusters else np.zeros(0)
    is_frag = lift > FRAGMENT_LIFT_M
    order = np.argsort(spos, kind="stable")
    stocks: list[StockRecord] = []
    frags: list[StockRecord] = []
    ids = np.zeros(len(vox), np.int64)
    found: list[tuple[StockRecord, np.ndarray]] = []  # each record with its dense points, for its trunk
    for k in order:
        c = clusters[k]
        P = vox[c.members]
        npts = int(counts[c.members].sum())
        zb = float(np.percentile(P[:, 2], 1))
        foot = P[P[:, 2] < zb + 0.10]
        base = [float(foot[:, 0].mean()), float(foot[:, 1].mean()), zb]
        ss = s[c.members]
        rec = StockRecord(
            id=0, centroid=side_centroid(vox[c.wood] if c.wood is not None else P, d, voxel_m).tolist(), base=base, height_m=float(np.percentile(P[:, 2], 99) - zb),
            axis=principal_axis(P).tolist(), points=npts, voxels=len(P), along_m=float(np.median(ss)),
            extent_along_m=float(np.percentile(ss, 99) - np.percentile(ss, 1)), flags=list(c.flags),
        )
        found.append((rec, points[member_of[inverse] == k]))
        if is_frag[k]:
            rec.flags.append("fragment")
            rec.id = -(len(frags) + 1)
            frags.append(rec)
        else:
            rec.id = len(stocks) + 1
            stocks.append(rec)
            ids[c.members] = rec.id
    _add_trunks(found, origin if track is not None else None, d, silhouettes)
    _flag_wide(stocks)
    for f in frags:  # attach each fragment to the nearest stock along the row
        if stocks:
            near = min(stocks, key=lambda r: abs(r.along_m - f.along_m))
            near.fragments.append(f.id)
    row = {"origin_local": origin.tolist(), "direction": d.tolist(), "ground_line": {"z0": a, "slope": b},
           "clusters_of_other_rows": other_rows}
    return stocks, frags, row, vox, ids


def _add_trunks(found: list[tuple[StockRecord, np.ndarray]], track_origin: np.ndarray | None, along: np.ndarray,
                silhouettes: Any = None) -> None:  # fmt: skip
    """Each stock's trunk cylinder from its dense points, its radius from the masks where ``silhouettes``
    (``processing.trunk_views``) measure it (the axis then fitted again with it), and its position; the
    lane is where the camera track (which passes through ``track_origin``, along ``along``) is, when known."""
    from processing.trunk import band_spread, fit_trunk, stock_position, trunk_band
    from processing.trunk_views import trunk_radii

    across = np.array([-along[1], along[0], 0.0])
    first, wanted = [], {}
    for i, (rec, pts) in enumerate(found):
        side = float(np.median((pts[:, :2] - track_origin[:2]) @ across[:2])) if track_origin is not None and len(pts) else 0.0
        towards = -np.sign(side) * across if side else None
        fit = fit_trunk(pts, rec.base[2], rec.height_m, towards=towards)
        pos = stock_position(pts, rec.base[2], rec.height_m, towards, fit, np.asarray(rec.centroid))
        first.append((towards, fit, pos))
        spread = band_spread(pts, rec.base[2], rec.height_m, towards)
        if silhouettes is not None and pos.source != "centroid" and spread is not None:
            p, heights = np.asarray(pos.xyz), np.linspace(*trunk_band(rec.height_m), 5)
            axis = [fit.axis_at(h) if fit is not None else np.array([p[0], p[1], rec.base[2] + h]) for h in heights]
            wanted[i] = (np.array(axis), spread)
    radii = trunk_radii(silhouettes, wanted) if wanted else {}
    for i, ((rec, pts), (towards, fit, pos)) in enumerate(zip(found, first, strict=True)):
        refit = fit_trunk(pts, rec.base[2], rec.height_m, towards=towards, radius=radii[i].radius_m) if i in radii else None
        if refit is not None:
            fit, pos = refit, stock_position(pts, rec.base[2], rec.height_m, towards, refit, np.asarray(rec.centroid))
        elif i in radii and pos.source == "silhouette":  # no cylinder: the outline, pushed back by the measured radius
            pos = stock_position(pts, rec.base[2], rec.height_m, towards, None, np.asarray(rec.centroid), radii[i].radius_m)
        if fit is not None:
            rec.diameter_m = round(fit.diameter_m, 4)
            rec.trunk = asdict(fit)
        rec.position, rec.position_from, rec.position_height_m = pos.xyz, pos.source, pos.height_m


def _flag_wide(stocks: list[StockRecord]) -> None:
    """A stock much wider along the row than the others holds trunks too close to split: ``wide``."""
    single = [r.extent_along_m for r in stocks if "split" not in r.flags]
    if len(single) < 3:
        return
    typical = float(np.median(single))
    for r in stocks:
        if "split" not in r.flags and r.extent_along_m > 1.8 * typical and r.extent_along_m > 0.6:
            r.flags.append("wide")


# -- the stage --------------------------------------------------------------------------------------------
def run(ctx: StageContext) -> Path:
    """Stocks of the dense points; returns ``work_dir/stocks``."""
    from processing.stages.dense import read_dense

    out = ctx.stage_dir("stocks")
    if (out / "stocks.json").is_file() and (out / "stocks.ply").is_file():
        logger.info("stocks: already done in %s", out)
        return out
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    points, dense = read_dense(ctx)
    track = _track(ctx)
    voxel = float(getattr(ctx.settings, "voxel_m", 0.02))
    eps = float(getattr(ctx.settings, "dbscan_eps_m", 0.30))
    rp = dense.get("row_plane")
    plane = (np.asarray(rp["normal"], float), float(rp["delta"])) if rp else None
    from processing.trunk_views import mask_views

    views = mask_views(ctx)
    stocks, frags, row, vox, ids = make_stocks(points, voxel_m=voxel, eps_m=eps, track=track, row_plane=plane, silhouettes=views)
    origin = np.asarray(dense["origin"], float) if dense.get("origin") is not None else np.zeros(3)
    keep = ids > 0
    write_ply(out / "stocks.ply", vox[keep] + origin, ids[keep])

    def world(v: list[float]) -> list[float]:
        return (np.asarray(v) + origin).tolist()

    def entry(r: StockRecord) -> dict[str, Any]:
        e = asdict(r)
        e["centroid_local"], e["base_local"] = e["centroid"], e["base"]
        e["centroid"], e["base"] = world(r.centroid), world(r.base)
        e["position_local"], e["position"] = e["position"], world(r.position or r.centroid)
        if r.trunk is not None:
            e["trunk"] = {**r.trunk, "axis_point_local": r.trunk["axis_point"], "axis_point": world(r.trunk["axis_point"])}
        return e

    doc = {
        "crs": dense.get("crs"),
        "origin": origin.tolist() if dense.get("origin") is not None else None,
        "voxel_m": voxel,
        "dbscan_eps_m": eps,
        "row": row,
        "stocks": [entry(r) for r in stocks],
        "fragments": [entry(r) for r in frags],
        "dense_points": int(len(points)),
        "voxels": int(len(vox)),
        "seconds": time.perf_counter() - t0,
    }
    (out / "stocks.json.part").write_text(json.dumps(doc, indent=1) + "\n")
    (out / "stocks.json.part").replace(out / "stocks.json")
    logger.info("stocks: %d stocks, %d fragments from %d dense points", len(stocks), len(frags), len(points))
    ctx.report(1.0, f"{len(stocks)} stocks")
    return out


def _track(ctx: StageContext) -> np.ndarray | None:
    path = ctx.stage_dir("georef") / "cameras.json"
    if not path.is_file():
        return None
    cams = json.loads(path.read_text())["cameras"]
    pts = [c["center_local"] for c in cams if c.get("registered")]
    return np.array(pts, float) if len(pts) >= 2 else None


def read_stocks(path: Path) -> dict[str, Any]:
    p = Path(path)
    p = p / "stocks.json" if p.is_dir() else p
    if not p.is_file():
        raise MissingInput(f"no stocks file {p}")
    return json.loads(p.read_text())
