"""Synthetic vine rows as stock point clouds, for registration tests and benchmarks (numpy only).

A *world* is one row of vine stocks, each with its own shape: a bent trunk with a flared base, one or two
cordon arms along the row, young stocks shorter and thinner. A *pass* is what one acquisition's
reconstruction would give: the surface points of the stocks it saw, with a per-point ``stock_id``, seen
from one side (the far half of each trunk is hidden), with noise and leaf occlusion of its own.

``make_pair`` gives a reference pass (the world as it is, RTK-grade) and a target pass that differs the
way a later metric-GNSS acquisition does: some stocks died, some were planted, the passes start and end at
different stocks, two neighbouring stocks merged into one cluster, and every stock is moved by a smooth
non-rigid drift (offset along and across the row, yaw, roll, slow bends). The truth says, for each target
cluster, which reference stocks it shows and the rigid transform that maps it back onto the reference.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

UTM_ORIGIN = (540_000.0, 5_180_000.0, 430.0)  # near Yverdon, UTM 32N; the default row start
REPLANT = 100_000  # index offset of a young stock planted where an old one died


@dataclass(frozen=True)
class StockShape:
    """One stock in its own frame: z up from the ground at its base, x along the row."""

    trunk: np.ndarray  # (K, 3) centre line of the trunk, from the ground up
    radius: float  # trunk radius above the base flare
    arms: tuple[np.ndarray, ...]  # centre lines of the cordon arms, each (M, 3)
    arm_radius: float
    young: bool = False


@dataclass(frozen=True)
class WorldStock:
    index: int  # position along the row, 0..n-1
    base: np.ndarray  # (3,) absolute position of the trunk foot
    yaw: float  # rotation of the shape about its base, radians
    shape: StockShape
    in_reference: bool
    in_target: bool


@dataclass
class RowPass:
    points: np.ndarray  # (N, 3) float64, absolute projected coordinates
    stock_id: np.ndarray  # (N,) int64


@dataclass
class PairTruth:
    """What a correct registration of ``target`` onto ``reference`` gives."""

    # target id -> reference ids its points belong to ([] for a stock the reference lacks)
    reference_ids: dict[int, list[int]]
    # target id -> 4x4 transform mapping the target cluster onto the reference (absolute coordinates)
    transforms: dict[int, np.ndarray]
    # target id -> its trunk foot in target coordinates; reference id -> its trunk foot in reference ones
    target_base: dict[int, np.ndarray]
    reference_base: dict[int, np.ndarray]
    missing: list[int]  # reference ids absent from the target pass (dead or not covered)
    new: list[int]  # target ids absent from the reference
    merged: list[int] = field(default_factory=list)  # target ids holding two reference stocks


@dataclass(frozen=True)
class Drift:
    """Smooth, non-rigid motion of a later pass: a rigid transform that varies slowly along the row."""

    along_m: float = 0.0
    across_m: float = 0.0
    up_m: float = 0.0
    yaw_deg: float = 0.0
    roll_deg: float = 0.0
    pitch_deg: float = 0.0
    bend_m: float = 0.0  # amplitude of slow sinusoidal wander, metres
    bend_deg: float = 0.0  # amplitude of slow rotation wander, degrees
    wavelength_m: float = 40.0
    phase: float = 0.0


def _rotation(yaw: float, pitch: float, roll: float) -> np.ndarray:
    """R = Rz(yaw) Ry(pitch) Rx(roll); x along the row, so roll turns about the row axis."""
    cy, sy, cp, sp, cr, sr = (
        np.cos(yaw),
        np.sin(yaw),
        np.cos(pitch),
        np.sin(pitch),
        np.cos(roll),
        np.sin(roll),
    )
    rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    return rz @ ry @ rx


def random_shape(rng: np.random.Generator, young: bool = False) -> StockShape:
    """A unique stock: height, lean, bends, arm count, lengths and droop all drawn at random."""
    height = rng.uniform(0.35, 0.6) if young else rng.uniform(0.7, 1.15)
    radius = rng.uniform(0.012, 0.02) if young else rng.uniform(0.025, 0.05)
    k = 7
    t = np.linspace(0.0, 1.0, k)
    lean = rng.normal(0.0, 0.06, 2)
    kink = rng.normal(0.0, 0.04, (2, 2))
    xy = np.outer(t, lean) + np.outer(np.sin(np.pi * t), kink[0]) + np.outer(np.sin(2 * np.pi * t), kink[1])
    trunk = np.column_stack([xy, t * height])
    arms: list[np.ndarray] = []
    if not young:
        sides = [-1.0, 1.0] if rng.random() < 0.7 else [float(rng.choice([-1.0, 1.0]))]
        top = trunk[-1]
        for side in sides:
            length = rng.uniform(0.15, 0.5)
            u = np.linspace(0.0, 1.0, 6)
            rise = rng.uniform(-0.08, 0.1)
            wander = rng.normal(0.0, 0.03)
            arm = np.column_stack(
                [side * length * u, wander * np.sin(np.pi * u) + rng.normal(0, 0.01), rise * u * (1.3 - u)]
            )
            arms.append(top + arm)
    return StockShape(trunk, radius, tuple(arms), rng.uniform(0.012, 0.022), young)


def _tube(
    line: np.ndarray, radius: np.ndarray, n: int, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """``n`` points uniform on the surface of a tube around a polyline, with their outward normals."""
    seg = np.diff(line, axis=0)
    lengths = np.linalg.norm(seg, axis=1)
    r_mid = 0.5 * (radius[:-1] + radius[1:])
    k = rng.choice(len(seg), size=n, p=lengths * r_mid / np.sum(lengths * r_mid))
    u = rng.random(n)
    tang = seg / lengths[:, None]
    ref = np.where(np.abs(tang[:, 2:3]) < 0.9, [[0.0, 0.0, 1.0]], [[1.0, 0.0, 0.0]])
    n1 = np.cross(tang, ref)
    n1 /= np.linalg.norm(n1, axis=1, keepdims=True)
    n2 = np.cross(tang, n1)
    theta = rng.uniform(0.0, 2 * np.pi, n)
    normal = np.cos(theta)[:, None] * n1[k] + np.sin(theta)[:, None] * n2[k]
    r = radius[k] + u * (radius[k + 1] - radius[k])
    centre = line[k] + u[:, None] * seg[k]
    return centre + r[:, None] * normal, normal


def shape_surface(shape: StockShape, n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Surface points and normals of a stock in its own frame; the trunk foot flares out (the base)."""
    t = np.linspace(0.0, 1.0, len(shape.trunk))
    height = shape.trunk[-1, 2]
    flare = 1.0 + 0.8 * np.exp(-t * height / 0.06)
    parts = [(shape.trunk, shape.radius * flare, 3.0 * shape.radius * height)]
    for arm in shape.arms:
        length = float(np.sum(np.linalg.norm(np.diff(arm, axis=0), axis=1)))
        parts.append((arm, np.full(len(arm), shape.arm_radius), shape.arm_radius * length))
    weights = np.array([p[2] for p in parts])
    counts = rng.multinomial(n, weights / weights.sum())
    pts, nrm = zip(
        *(_tube(line, rad, c, rng) for (line, rad, _), c in zip(parts, counts, strict=True)), strict=True
    )
    return np.concatenate(pts), np.concatenate(nrm)


def make_world(
    n_stocks: int,
    seed: int,
    *,
    spacing_m: float = 1.0,
    spacing_jitter_m: float = 0.12,
    origin: tuple[float, float, float] = UTM_ORIGIN,
    heading_deg: float = 30.0,
    dead_frac: float = 0.1,
    new_frac: float = 0.1,
    replant_frac: float = 0.0,
) -> list[WorldStock]:
    """A row of ``n_stocks`` slots; some stocks die before the target pass, some are planted after the reference.

    ``replant_frac`` of the slots have a dead old stock replaced by a young one (two stocks, one per pass).
    """
    rng = np.random.default_rng(seed)
    gaps = spacing_m + rng.uniform(-spacing_jitter_m, spacing_jitter_m, n_stocks)
    s = np.concatenate([[0.0], np.cumsum(gaps[1:])])
    h = np.radians(heading_deg)
    axis = np.array([np.cos(h), np.sin(h), 0.0])
    across = np.array([-np.sin(h), np.cos(h), 0.0])
    n_dead = round(dead_frac * n_stocks)
    n_new = round(new_frac * n_stocks)
    n_replant = round(replant_frac * n_stocks)
    n_both = n_stocks - n_dead - n_new - n_replant
    roles = rng.permutation(
        np.array(["dead"] * n_dead + ["new"] * n_new + ["replant"] * n_replant + ["both"] * n_both)
    )
    stocks = []
    for i in range(n_stocks):
        base = (
            np.asarray(origin)
            + s[i] * axis
            + rng.normal(0.0, 0.03) * across
            + np.array([0.0, 0.0, 0.02 * np.sin(s[i] / 7.0)])
        )
        young = roles[i] == "new"
        yaw = h + rng.normal(0.0, 0.1)
        stocks.append(
            WorldStock(
                i,
                base,
                yaw,
                random_shape(rng, young),
                roles[i] != "new",
                roles[i] != "dead" and roles[i] != "replant",
            )
        )
        if roles[i] == "replant":  # the old stock died and a young one was planted in its place
            young_base = base + rng.normal(0.0, 0.04) * axis
            stocks.append(WorldStock(REPLANT + i, young_base, yaw, random_shape(rng, True), False, True))
    return stocks


def _sample_pass(
    stocks: list[WorldStock],
    motion: list[np.ndarray],
    points_per_stock: int,
    noise_m: float,
    view_dir: np.ndarray,
    rng: np.random.Generator,
) -> list[np.ndarray]:
    """Per stock: its visible surface points (one side, minus leaf occluders) moved by that stock's motion."""
    out = []
    for ws, m in zip(stocks, motion, strict=True):
        n = points_per_stock // 2 if ws.shape.young else points_per_stock
        local, normal = shape_surface(ws.shape, int(2.6 * n), rng)
        rz = _rotation(ws.yaw, 0.0, 0.0)
        world, normal = local @ rz.T + ws.base, normal @ rz.T
        keep = normal @ -view_dir > -0.15  # the far half of a trunk is hidden
        for _ in range(rng.integers(1, 4)):  # leaves in front of this stock
            c = ws.base + rz @ np.array([rng.normal(0, 0.2), 0.0, rng.uniform(0.2, 1.1)])
            keep &= np.linalg.norm(world - c, axis=1) > rng.uniform(0.04, 0.1)
        world = world[keep]
        world = world[rng.permutation(len(world))[:n]]
        world = world + rng.normal(0.0, noise_m, world.shape)
        out.append(world @ m[:3, :3].T + m[:3, 3])
    return out


def drift_transforms(stocks: list[WorldStock], drift: Drift, axis: np.ndarray) -> list[np.ndarray]:
    """World -> target transform of each stock: a rigid motion evaluated at that stock's place on the row.

    A global part (offsets; yaw, pitch and roll about the row's middle) and a slow wander (translation, and
    rotation about the stock's own foot) along the row, as a metric-GNSS georeferencing leaves.
    """
    h = np.arctan2(axis[1], axis[0])
    across = np.array([-axis[1], axis[0], 0.0])
    to_row = _rotation(h, 0.0, 0.0)  # row frame (x along) -> world
    centre = np.mean([ws.base for ws in stocks], axis=0)
    r_global = to_row @ _rotation(*np.radians([drift.yaw_deg, drift.pitch_deg, drift.roll_deg])) @ to_row.T
    out = []
    for ws in stocks:
        s = float((ws.base - centre) @ axis)
        w = np.sin(2 * np.pi * s / drift.wavelength_m + drift.phase)
        w2 = np.cos(2 * np.pi * s / (1.7 * drift.wavelength_m) + drift.phase)
        r_local = (
            to_row
            @ _rotation(*np.radians([drift.bend_deg * w2, drift.bend_deg * w, drift.bend_deg * w2]))
            @ to_row.T
        )
        t = (drift.along_m + drift.bend_m * w) * axis + (drift.across_m + drift.bend_m * w2) * across
        t = t + np.array([0.0, 0.0, drift.up_m + 0.5 * drift.bend_m * w])
        m = np.eye(4)  # p -> r_local (r_global (p - centre) + centre - foot) + foot + t, foot moved globally
        foot = r_global @ (ws.base - centre) + centre
        m[:3, :3] = r_local @ r_global
        m[:3, 3] = r_local @ (centre - r_global @ centre - foot) + foot + t
        out.append(m)
    return out


def make_pair(
    seed: int,
    n_stocks: int = 40,
    *,
    drift: Drift | None = None,
    points_per_stock: int = 1500,
    noise_m: float = 0.002,
    dead_frac: float = 0.1,
    new_frac: float = 0.1,
    replant_frac: float = 0.0,
    merged_pair: bool = True,
    start_shift: tuple[int, int] = (2, 3),
    end_shift: tuple[int, int] = (3, 1),
    origin: tuple[float, float, float] = UTM_ORIGIN,
    spacing_m: float = 1.0,
    sample_seed: int | None = None,
) -> tuple[RowPass, RowPass, PairTruth]:
    """Reference and target passes of one row, and the truth of their registration.

    ``start_shift``/``end_shift``: how many stocks (reference, target) each pass leaves out at the row's
    start and end, so the passes begin and finish at different stocks. ``seed`` makes the world;
    ``sample_seed`` (default: from ``seed``) the noise, the occluding leaves and the target ids, so one
    world can be observed many times.
    """
    rng = np.random.default_rng(seed + 7919 if sample_seed is None else sample_seed)
    stocks = make_world(
        n_stocks, seed, origin=origin, spacing_m=spacing_m, dead_frac=dead_frac, new_frac=new_frac,
        replant_frac=replant_frac,
    )  # fmt: skip
    axis = stocks[-1].base - stocks[0].base
    axis[2] = 0.0
    axis /= np.linalg.norm(axis)
    view = np.array([axis[1], -axis[0], 0.0])  # camera on the left of the row, looking right
    ref_stocks = [ws for ws in stocks[start_shift[0] : len(stocks) - end_shift[0]] if ws.in_reference]
    tgt_stocks = [ws for ws in stocks[start_shift[1] : len(stocks) - end_shift[1]] if ws.in_target]
    drift = drift or Drift()
    motion = drift_transforms(tgt_stocks, drift, axis)
    ref_pts = _sample_pass(ref_stocks, [np.eye(4)] * len(ref_stocks), points_per_stock, noise_m, view, rng)
    tgt_pts = _sample_pass(tgt_stocks, motion, points_per_stock, noise_m, view, rng)

    ref_id = {ws.index: 100 + k for k, ws in enumerate(ref_stocks)}  # numbered along the row
    tgt_id = {
        ws.index: int(v) for ws, v in zip(tgt_stocks, rng.permutation(len(tgt_stocks)) + 500, strict=True)
    }
    merged: list[int] = []
    if merged_pair:  # two neighbours, both in the reference, become one cluster
        cands = [
            k
            for k in range(len(tgt_stocks) - 1)
            if tgt_stocks[k].index + 1 == tgt_stocks[k + 1].index
            and tgt_stocks[k].index in ref_id
            and tgt_stocks[k + 1].index in ref_id
        ]
        k = cands[len(cands) // 2]
        tgt_id[tgt_stocks[k + 1].index] = tgt_id[tgt_stocks[k].index]
        merged.append(tgt_id[tgt_stocks[k].index])

    truth = PairTruth({}, {}, {}, {}, [], [])
    for ws in ref_stocks:
        truth.reference_base[ref_id[ws.index]] = ws.base.copy()
    for ws, m in zip(tgt_stocks, motion, strict=True):
        tid = tgt_id[ws.index]
        refs = truth.reference_ids.setdefault(tid, [])
        if ws.index in ref_id:
            refs.append(ref_id[ws.index])
        if tid not in truth.transforms:
            truth.transforms[tid] = np.linalg.inv(m)
            truth.target_base[tid] = m[:3, :3] @ ws.base + m[:3, 3]
    seen = {r for refs in truth.reference_ids.values() for r in refs}
    truth.missing = sorted(set(ref_id.values()) - seen)
    truth.new = sorted(t for t, refs in truth.reference_ids.items() if not refs)
    truth.merged = merged

    def as_pass(pts: list[np.ndarray], ids: list[int]) -> RowPass:
        return RowPass(
            np.concatenate(pts),
            np.concatenate([np.full(len(p), i, dtype=np.int64) for p, i in zip(pts, ids, strict=True)]),
        )

    return (
        as_pass(ref_pts, [ref_id[ws.index] for ws in ref_stocks]),
        as_pass(tgt_pts, [tgt_id[ws.index] for ws in tgt_stocks]),
        truth,
    )
