"""How far a reconstruction is from the synthetic vineyard's ground truth (bench and tests only).

Reads ``world.json`` (format ``vinemap-world/1``) and a pass's ``truth.json`` as plain JSON, so
``processing`` needs nothing of ``sim``. Truth of a stock: the surface of its woody skeleton (trunk and
cordon arms as tubes), sampled uniformly per area. Since a pass sees each stock from one side only, the
truth centroid compared with a reconstructed stock is the centroid of the half of that surface facing the
camera lane (``visible_centroid``), voxel-downsampled like the reconstruction; the full-surface centroid
is reported too.

Stock matching: one-to-one (Hungarian) on horizontal centroid distance within ``gate_m``. A reconstructed
stock flagged ``merged`` or ``wide`` that holds several truth stocks counts as correct for each of them
only where they are a truth ``pair``; fragments are not stocks and count for nothing.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np


@dataclass
class TruthStock:
    id: int
    kind: str
    row: str
    base: np.ndarray
    parts: list[tuple[np.ndarray, np.ndarray]]  # (centre line (K,3), radii (K,)) absolute


def load_world(path: Path) -> dict[str, Any]:
    p = Path(path)
    return json.loads((p / "world.json" if p.is_dir() else p).read_text())


def truth_stocks(world: dict[str, Any], row: str | None = None) -> list[TruthStock]:
    out = []
    for s in world["stocks"]:
        if row is not None and str(s["row"]) != str(row):
            continue
        parts = [(np.array(s["trunk"], float), np.array(s["trunk_radii"], float))]
        parts += [(np.array(a["points"], float), np.array(a["radii"], float)) for a in s.get("arms", [])]
        out.append(TruthStock(int(s["id"]), str(s["kind"]), str(s["row"]), np.array(s["base"], float), parts))
    return out


def surface_samples(stock: TruthStock, step: float = 0.004, facing: np.ndarray | None = None, *, normals: bool = False) -> Any:
    """Points on the tubes' surfaces about ``step`` apart; only those whose normal faces ``facing``
    (a horizontal unit vector towards the camera lane) when given. With ``normals``: (points, normals)."""
    pts, nrm = [], []
    for line, radii in stock.parts:
        for a, b, ra, rb in zip(line[:-1], line[1:], radii[:-1], radii[1:], strict=True):
            seg = b - a
            length = float(np.linalg.norm(seg))
            if length < 1e-9:
                continue
            t = seg / length
            ref = np.array([0.0, 0.0, 1.0]) if abs(t[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
            u = np.cross(t, ref)
            u /= np.linalg.norm(u)
            v = np.cross(t, u)
            n_len = max(2, int(math.ceil(length / step)))
            r_mean = 0.5 * (ra + rb)
            n_ang = max(8, int(math.ceil(2 * math.pi * r_mean / step)))
            s = (np.arange(n_len) + 0.5) / n_len
            ang = 2 * math.pi * (np.arange(n_ang) + 0.5) / n_ang
            S, A = np.meshgrid(s, ang, indexing="ij")
            r = ra + (rb - ra) * S
            normal = np.cos(A)[..., None] * u + np.sin(A)[..., None] * v
            p = a + S[..., None] * seg + r[..., None] * normal
            p = p.reshape(-1, 3)
            normal = normal.reshape(-1, 3)
            if facing is not None:
                keep = normal @ facing > 0
                p, normal = p[keep], normal[keep]
            pts.append(p)
            nrm.append(normal)
    P = np.concatenate(pts) if pts else np.zeros((0, 3))
    if normals:
        return P, (np.concatenate(nrm) if nrm else np.zeros((0, 3)))
    return P


def lane_direction(stocks: list[TruthStock], cameras: np.ndarray) -> np.ndarray:
    """Horizontal unit vector from the row towards the camera track."""
    c = cameras.mean(axis=0)
    b = np.array([s.base for s in stocks]).mean(axis=0)
    d = np.array([c[0] - b[0], c[1] - b[1], 0.0])
    return d / np.linalg.norm(d)


def seen_surfaces(stocks: list[TruthStock], truth: dict[str, Any], camera: dict[str, Any], ids_dir: Path, *, min_views: int = 2) -> dict[int, np.ndarray]:
    """Per stock, its surface samples seen (facing the camera and unoccluded: the id buffer shows that
    stock at the sample's pixel) in at least ``min_views`` images of the pass."""
    import cv2

    fx, fy, cx, cy = (float(v) for v in camera["params"][:4])
    cx -= 0.5  # calibration files use COLMAP's pixel convention
    cy -= 0.5
    W, H = int(camera["width"]), int(camera["height"])
    samples = {s.id: surface_samples(s, step=0.006, normals=True) for s in stocks}
    counts = {k: np.zeros(len(v[0]), np.int32) for k, v in samples.items()}
    for cam in truth["cameras"]:
        path = Path(ids_dir) / (cam["name"] + ".png")
        if not path.is_file():
            path = Path(ids_dir) / (Path(cam["name"]).stem + ".png")
        ids = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if ids is None:
            continue
        sy, sx = ids.shape[0] / H, ids.shape[1] / W
        R = np.array(cam["R_world_to_cam"], float)
        C = np.array(cam["center"], float)
        rows = cam.get("row_poses")  # a rolling shutter: (centres (H, 3), R_world_to_cam (H, 3, 3)) per image row
        for sid, (P, N) in samples.items():
            Xc = (P - C) @ R.T
            if rows is not None:  # seen by the row it lands on (one step: the camera moves along the rows)
                r = np.clip(np.round(fy * Xc[:, 1] / np.maximum(Xc[:, 2], 1e-6) + cy), 0, len(rows[0]) - 1).astype(int)
                Xc = np.einsum("nij,nj->ni", rows[1][r], P - rows[0][r])
            front = (Xc[:, 2] > 0.05) & (((C - P) * N).sum(1) > 0)
            u = (fx * Xc[:, 0] / Xc[:, 2] + cx) * sx
            v = (fy * Xc[:, 1] / Xc[:, 2] + cy) * sy
            ok = front & (u >= 0) & (u <= ids.shape[1] - 1) & (v >= 0) & (v <= ids.shape[0] - 1)
            ui, vi = np.round(u[ok]).astype(int), np.round(v[ok]).astype(int)
            hit = np.zeros(len(P), bool)
            hit[np.nonzero(ok)[0]] = ids[vi, ui] == sid
            counts[sid] += hit
    return {sid: samples[sid][0][counts[sid] >= min_views] for sid in samples}


@dataclass
class TruthCentroids:
    visible: dict[int, np.ndarray]
    full: dict[int, np.ndarray]
    kinds: dict[int, str]
    base: dict[int, np.ndarray]


def truth_centroids(stocks: list[TruthStock], facing: np.ndarray, voxel: float = 0.02, seen: dict[int, np.ndarray] | None = None) -> TruthCentroids:
    """Centroids per stock: ``visible`` is the seen surface's where ``seen`` is given (and not empty),
    else the half surface facing the lane, as the stocks stage takes it (``side_centroid``: the side view
    from the lane, in ``voxel`` cells); ``full`` the whole skeleton surface's."""
    from processing.stages.stocks import side_centroid

    along = np.cross(np.asarray(facing, float), [0.0, 0.0, 1.0])
    along /= np.linalg.norm(along)
    vis, full, kinds, base = {}, {}, {}, {}
    for s in stocks:
        pts = seen.get(s.id) if seen is not None else None
        if pts is None or len(pts) < 20:
            pts = surface_samples(s, facing=facing)
        vis[s.id] = side_centroid(pts, along, voxel)
        full[s.id] = surface_samples(s).mean(axis=0)
        kinds[s.id] = s.kind
        base[s.id] = s.base
    return TruthCentroids(vis, full, kinds, base)


def surface_distance(points: np.ndarray, stocks: list[TruthStock], step: float = 0.002) -> np.ndarray:
    """Distance of each point to the nearest truth tube surface (|p - centre line| - radius)."""
    from scipy.spatial import cKDTree

    cl, rad = [], []
    for s in stocks:
        for line, radii in s.parts:
            for a, b, ra, rb in zip(line[:-1], line[1:], radii[:-1], radii[1:], strict=True):
                n = max(2, int(math.ceil(np.linalg.norm(b - a) / step)))
                t = np.linspace(0.0, 1.0, n)[:, None]
                cl.append(a + t * (b - a))
                rad.append(ra + t[:, 0] * (rb - ra))
    C = np.concatenate(cl)
    R = np.concatenate(rad)
    d, i = cKDTree(C).query(points, k=1)
    return np.abs(d - R[i])


# -- stocks ---------------------------------------------------------------------------------------------
@dataclass
class StockScore:
    matched: dict[int, int]  # predicted index -> truth id
    errors_m: list[float]  # 3D centroid errors of matched pairs (visible-surface truth)
    errors_full_m: list[float]  # vs the full-surface centroid
    errors_xy_m: list[float]
    base_errors_m: list[float]
    recall: float
    precision: float
    truth_count: int
    predicted_count: int
    merged_ok: int = 0
    merged_wrong: int = 0
    unmatched_truth: list[int] = field(default_factory=list)
    unmatched_pred: list[int] = field(default_factory=list)

    def summary(self) -> dict[str, Any]:
        e = np.array(self.errors_m) if self.errors_m else np.array([np.nan])
        ef = np.array(self.errors_full_m) if self.errors_full_m else np.array([np.nan])
        eb = np.array(self.base_errors_m) if self.base_errors_m else np.array([np.nan])
        return {
            "truth_stocks": self.truth_count,
            "predicted_stocks": self.predicted_count,
            "recall": round(self.recall, 4),
            "precision": round(self.precision, 4),
            "centroid_err_median_m": round(float(np.median(e)), 4),
            "centroid_err_p95_m": round(float(np.percentile(e, 95)), 4),
            "centroid_err_max_m": round(float(np.max(e)), 4),
            "full_centroid_err_median_m": round(float(np.median(ef)), 4),
            "base_err_median_m": round(float(np.median(eb)), 4),
            "merged_ok": self.merged_ok,
            "merged_wrong": self.merged_wrong,
            "unmatched_truth": self.unmatched_truth,
            "unmatched_pred": self.unmatched_pred,
        }


def score_stocks(pred: list[dict[str, Any]], truth: TruthCentroids, truth_ids: list[int], *, gate_m: float = 0.25, offset: np.ndarray | None = None) -> StockScore:
    """Match predicted stocks (``stocks.json`` entries, absolute ``centroid``) to the truth stocks
    ``truth_ids``; ``offset`` is added to the predictions first (e.g. a rigid fit's effect)."""
    from scipy.optimize import linear_sum_assignment

    P = np.array([p["centroid"] for p in pred], float).reshape(-1, 3)
    if offset is not None:
        P = P + offset
    T = np.array([truth.visible[i] for i in truth_ids]).reshape(-1, 3)
    matched: dict[int, int] = {}
    if len(P) and len(T):
        D = np.linalg.norm(P[:, None, :2] - T[None, :, :2], axis=2)
        r, c = linear_sum_assignment(np.where(gate_m > D, D, 1e3))
        for i, j in zip(r, c, strict=True):
            if D[i, j] < gate_m:
                matched[int(i)] = truth_ids[j]
    got = set(matched.values())
    merged_ok = merged_wrong = 0
    extra_ok: set[int] = set()
    for i, p in enumerate(pred):  # a merged stock may stand for its unmatched pair partner
        if not ({"merged", "wide"} & set(p.get("flags", []))) or i not in matched:
            continue
        tid = matched[i]
        partners = [t for t in truth_ids if t not in got and t != tid and np.linalg.norm(T[truth_ids.index(t), :2] - P[i, :2]) < gate_m + 0.2]
        if partners and truth.kinds[tid] == "pair" and all(truth.kinds[t] == "pair" for t in partners):
            merged_ok += 1
            extra_ok.update(partners)
        elif partners:
            merged_wrong += 1
    tp_truth = len(got) + len(extra_ok)
    errors = [float(np.linalg.norm(P[i] - truth.visible[t])) for i, t in matched.items()]
    errors_full = [float(np.linalg.norm(P[i] - truth.full[t])) for i, t in matched.items()]
    errors_xy = [float(np.linalg.norm(P[i, :2] - truth.visible[t][:2])) for i, t in matched.items()]
    base_err = []
    for i, t in matched.items():
        b = np.array(pred[i]["base"], float) + (offset if offset is not None else 0.0)
        base_err.append(float(np.linalg.norm(b - truth.base[t])))
    return StockScore(
        matched=matched,
        errors_m=errors,
        errors_full_m=errors_full,
        errors_xy_m=errors_xy,
        base_errors_m=base_err,
        recall=tp_truth / max(1, len(truth_ids)),
        precision=len(matched) / max(1, len(pred)),
        truth_count=len(truth_ids),
        predicted_count=len(pred),
        merged_ok=merged_ok,
        merged_wrong=merged_wrong,
        unmatched_truth=[t for t in truth_ids if t not in got and t not in extra_ok],
        unmatched_pred=[i for i in range(len(pred)) if i not in matched],
    )


def rigid_fit(src: np.ndarray, dst: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(R, t) minimising |R src + t - dst| (Kabsch, no scale)."""
    cs, cd = src.mean(axis=0), dst.mean(axis=0)
    U, _, Vt = np.linalg.svd((src - cs).T @ (dst - cd))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    R = Vt.T @ D @ U.T
    return R, cd - R @ cs


def pose_fit(src_R: np.ndarray, src: np.ndarray, dst_R: np.ndarray, dst: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(R, t) taking reconstructed cameras onto true ones: R from their attitudes (``*_R``: (N, 3, 3) world
    to camera; the chordal mean of ``dst_R^T src_R``), t from their centres (N, 3). A row's centres are
    nearly collinear and leave a centres-only fit (``rigid_fit``) free to roll about the row: on a pass
    metres off, stocks 1.2 m from the track then land tens of centimetres from where they are."""
    U, _, Vt = np.linalg.svd(np.einsum("nji,njk->ik", dst_R, src_R))
    R = U @ np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))]) @ Vt
    return R, (dst - src @ R.T).mean(axis=0)


def similarity_fit(src: np.ndarray, dst: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """(s, R, t) minimising |s R src + t - dst| (Umeyama)."""
    ms, md = src.mean(axis=0), dst.mean(axis=0)
    S, T = src - ms, dst - md
    U, sv, Vt = np.linalg.svd(S.T @ T)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    R = Vt.T @ D @ U.T
    s = float((sv * np.diag(D)).sum() / (S**2).sum())
    return s, R, md - s * R @ ms


def camera_pairs(cameras: dict[str, Any], truth: dict[str, Any]) -> tuple[np.ndarray, np.ndarray]:
    """(reconstructed, true) centres of the registered cameras, matched by name, (N, 3) each."""
    tc = {c["name"]: np.array(c["center"], float) for c in truth["cameras"]}
    named = [c for c in cameras["cameras"] if c.get("registered") and "center" in c and c["name"] in tc]
    return np.array([c["center"] for c in named], float).reshape(-1, 3), np.array([tc[c["name"]] for c in named]).reshape(-1, 3)


def scale_error(cameras: dict[str, Any], truth: dict[str, Any]) -> float:
    """Relative scale error of the reconstruction (camera centres against the true ones): s - 1."""
    s, _, _ = similarity_fit(*camera_pairs(cameras, truth))
    return s - 1.0


def rigid_residuals(pred: list[dict[str, Any]], truth: TruthCentroids, score: StockScore) -> dict[str, float]:
    """Centroid errors after the best rigid fit of the matched predictions onto the truth."""
    idx = sorted(score.matched)
    if len(idx) < 3:
        return {"rigid_err_median_m": float("nan")}
    P = np.array([pred[i]["centroid"] for i in idx], float)
    T = np.array([truth.visible[score.matched[i]] for i in idx])
    R, t = rigid_fit(P, T)
    e = np.linalg.norm(P @ R.T + t - T, axis=1)
    s_, Rs, ts = similarity_fit(P, T)
    es = np.linalg.norm(s_ * P @ Rs.T + ts - T, axis=1)
    return {
        "similarity_err_median_m": round(float(np.median(es)), 4),
        "rigid_err_median_m": round(float(np.median(e)), 4),
        "rigid_err_p95_m": round(float(np.percentile(e, 95)), 4),
        "rigid_rotation_deg": round(float(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1)))), 3),
        "rigid_shift_m": round(float(np.linalg.norm(t + (R - np.eye(3)) @ P.mean(axis=0))), 3),
    }


def rigid_from_cameras(cameras: dict[str, Any], truth: dict[str, Any]) -> tuple[np.ndarray, np.ndarray]:
    """Best rigid transform of the reconstructed camera centres onto the true ones (matched by name): how
    far the whole reconstruction sits from the truth (a metric GNSS pass is metres off, rigidly)."""
    src, dst = camera_pairs(cameras, truth)
    if len(src) < 3:
        raise ValueError("fewer than 3 registered cameras")
    return rigid_fit(src, dst)


def moved(pred: list[dict[str, Any]], R: np.ndarray, t: np.ndarray) -> list[dict[str, Any]]:
    """Stock entries with centroid, base and trunk axis moved by (R, t)."""
    out = []
    for p in pred:
        q = dict(p)
        q["centroid"] = (R @ np.asarray(p["centroid"], float) + t).tolist()
        q["base"] = (R @ np.asarray(p["base"], float) + t).tolist()
        if p.get("trunk"):
            q["trunk"] = {**p["trunk"], "axis_point": (R @ np.asarray(p["trunk"]["axis_point"], float) + t).tolist()}
        if p.get("position"):
            q["position"] = (R @ np.asarray(p["position"], float) + t).tolist()
        out.append(q)
    return out


def truth_trunk(stock: TruthStock, height_m: float, band_m: tuple[float, float] | None = None) -> tuple[np.ndarray, float]:
    """(axis point at ``height_m`` above the foot, diameter) of a truth stock's trunk: what
    ``processing.trunk.fit_trunk`` measures. The diameter is the mean of the tube's nominal 2 r over the
    heights ``band_m`` above the foot (the fit's band; default: at ``height_m`` only). The renderer's tube
    is a 12-gon (7 for young stocks) with its vertices at r: its girth / pi is 1.1 % (3.2 %) less."""
    line, radii = stock.parts[0]
    z = line[:, 2] - stock.base[2]  # the trunk rises monotonically from its foot (below the soil) to its head

    def at(h: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        xyz = np.column_stack([np.interp(h, z, line[:, i]) for i in range(3)])
        return xyz, np.interp(h, z, radii)

    axis, _ = at(np.array([height_m]))
    hs = np.linspace(*band_m, 21) if band_m is not None else np.array([height_m])
    return axis[0], float(2 * at(hs)[1].mean())


def truth_position(stock: TruthStock, entry: dict[str, Any], centroid: np.ndarray) -> np.ndarray:
    """The truth of a reconstructed stock's ``position`` (a ``stocks.json`` entry): the truth trunk's axis
    at the same height above the foot where the position is an axis (fitted or from the silhouette, see
    ``processing.trunk.stock_position``); ``centroid`` (the truth's, of the seen surface) where it is one."""
    h = entry.get("position_height_m")
    if entry.get("position_from") in ("axis", "silhouette") and h is not None:
        return truth_trunk(stock, float(h))[0]
    return np.asarray(centroid, float)


def position_errors(pred: list[dict[str, Any]], stocks: list[TruthStock], truth: TruthCentroids, matched: dict[int, int]) -> dict[str, Any]:
    """Matched stocks' ``position`` against ``truth_position``: 3D and horizontal, and how many were
    found each way (``position_from``)."""
    by_id = {s.id: s for s in stocks}
    err, xy = [], []
    sources: dict[str, int] = {}
    for i, t in matched.items():
        p = pred[i]
        if p.get("position") is None:
            continue
        off = np.asarray(p["position"], float) - truth_position(by_id[t], p, truth.visible[t])
        err.append(float(np.linalg.norm(off)))
        xy.append(float(np.linalg.norm(off[:2])))
        sources[str(p.get("position_from"))] = sources.get(str(p.get("position_from")), 0) + 1
    if not err:
        return {"positions": 0}
    return {"positions": len(err), "position_from": sources,
            "position_err_median_m": round(float(np.median(err)), 4),
            "position_err_p95_m": round(float(np.percentile(err, 95)), 4),
            "position_err_horizontal_median_m": round(float(np.median(xy)), 4)}


def trunk_errors(pred: list[dict[str, Any]], stocks: list[TruthStock], matched: dict[int, int]) -> dict[str, Any]:
    """Trunk diameter and axis errors of matched stocks with a trunk fit (``stocks.json``'s ``trunk``):
    absolute diameter errors, and the fitted axis point against the truth axis at the same height."""
    by_id = {s.id: s for s in stocks}
    d_err, a_err, a_xy = [], [], []
    for i, t in matched.items():
        fit = pred[i].get("trunk")
        if not fit:
            continue
        axis, diameter = truth_trunk(by_id[t], fit["height_m"], tuple(fit["band_m"]))
        d_err.append(abs(float(fit["diameter_m"]) - diameter))
        off = np.asarray(fit["axis_point"], float) - axis
        a_err.append(float(np.linalg.norm(off)))
        a_xy.append(float(np.linalg.norm(off[:2])))
    if not d_err:
        return {"trunks_fitted": 0}
    return {
        "trunks_fitted": len(d_err),
        "trunks_matched": len(matched),
        "diameter_abs_err_median_m": round(float(np.median(d_err)), 4),
        "diameter_abs_err_p95_m": round(float(np.percentile(d_err, 95)), 4),
        "diameter_abs_err_max_m": round(float(np.max(d_err)), 4),
        "axis_err_median_m": round(float(np.median(a_err)), 4),
        "axis_err_p95_m": round(float(np.percentile(a_err, 95)), 4),
        "axis_err_horizontal_median_m": round(float(np.median(a_xy)), 4),
    }


def camera_errors(cameras: dict[str, Any], truth: dict[str, Any]) -> dict[str, float]:
    """Registered share and position errors of the cameras (georef cameras.json vs truth.json)."""
    src, dst = camera_pairs(cameras, truth)
    errs = np.linalg.norm(src - dst, axis=1)
    reg = sum(1 for c in cameras["cameras"] if c.get("registered"))
    images = len(truth["cameras"])
    return {
        "images": images,
        "registered": reg,
        "registered_share": round(reg / max(1, images), 4),
        "camera_err_median_m": round(float(np.median(errs)), 4) if len(errs) else float("nan"),
        "camera_err_p95_m": round(float(np.percentile(errs, 95)), 4) if len(errs) else float("nan"),
    }


def pass_truth(acq: Path, cameras: list[dict[str, Any]] | None = None) -> tuple[TruthCentroids, list[int], list[TruthStock]]:
    """A rendered pass's truth stocks to score against: those of its row with >= 300 pixels in >= 2 of its
    images, the truth centroids of the surfaces its images see (``truth.json``, ``ids/``), and the row's
    truth stocks (for the trunk errors). ``cameras``: truth.json's cameras with ``row_poses`` (a rolling
    shutter, each image row seen from its own pose; the sim gives them), instead of one pose per image."""
    truth = json.loads((acq / "truth.json").read_text())
    if cameras is not None:
        truth = {**truth, "cameras": cameras}
    row = truth_stocks(load_world(acq / truth.get("world", "world.json")), truth["row"])
    counts: dict[int, int] = {}
    for px in truth["pixels"].values():
        for sid, n in px.items():
            if n >= 300:
                counts[int(sid)] = counts.get(int(sid), 0) + 1
    ids = [s.id for s in row if counts.get(s.id, 0) >= 2]
    centres = np.array([c["center"] for c in truth["cameras"]])
    seen = seen_surfaces([s for s in row if s.id in ids], truth, json.loads((acq / "camera.json").read_text()), acq / "ids")
    # the lane from the stocks this pass sees: a pass over part of a row (bench/reconstruct --captures) has
    # the rest of the row's stocks far along it, which would turn "across" towards "along"
    facing = lane_direction([s for s in row if s.id in ids] or row, centres)
    return truth_centroids(row, facing, seen=seen), ids, row
