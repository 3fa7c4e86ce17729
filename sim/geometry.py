"""Triangle meshes of a :class:`~sim.world.World`: ground, stocks, posts, wires, canopy, a distant treeline.

Everything is built in *local* coordinates (absolute minus ``(E0, N0, 0)`` of the world origin) as float32,
so that ray casting keeps sub-millimetre precision (float32 at UTM-sized coordinates would not).
Each triangle carries a material, the id of the stock whose woody part it is (0 for everything else: the
canopy is not the stock), the stock it belongs to at all (``owner``, for leaf vigour) and a random
``variant`` in [0, 1) that varies the texture per leaf. Vertex normals let the renderer shade tubes smoothly.

The canopy is made per date from :class:`Canopy` (``leaf-on`` with a density, or ``leaf-off`` with sparse
pruned canes) and seeded by the stock's shape seed and the canopy seed, so two passes of one date agree.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field

import numpy as np

from sim.world import Row, Stock, World

logger = logging.getLogger(__name__)

# materials (uint8 per triangle); 0 is reserved for "no hit" (sky)
SKY, GROUND, BARK, YOUNG_BARK, CANE, SHOOT, LEAF, POST_WOOD, POST_METAL, WIRE, STAKE, TREES = range(12)
MATERIAL_NAMES = ["sky", "ground", "bark", "young_bark", "cane", "shoot", "leaf", "post_wood", "post_metal",
                  "wire", "stake", "trees"]
UP = np.array([0.0, 0.0, 1.0])
TREELINE_MARGIN = 60.0  # metres from the plot to the forest edge
LEAF_FAN = 10  # triangles per leaf


@dataclass(frozen=True)
class Canopy:
    """State of the vegetation on one date."""

    state: str = "leaf-on"  # leaf-on | leaf-off
    density: float = 0.7  # 0..1, leaf-on only: shoot length and leaf count/size
    seed: int = 0

    def __post_init__(self) -> None:
        if self.state not in ("leaf-on", "leaf-off"):
            raise ValueError(f"canopy state must be leaf-on or leaf-off, got {self.state!r}")
        if not 0.0 <= self.density <= 1.0:
            raise ValueError(f"canopy density must be in [0, 1], got {self.density}")


@dataclass
class MeshSet:
    """Growing list of triangle soups with per-triangle attributes, concatenated by :meth:`finish`."""

    verts: list[np.ndarray] = field(default_factory=list)
    normals: list[np.ndarray] = field(default_factory=list)
    tris: list[np.ndarray] = field(default_factory=list)
    material: list[np.ndarray] = field(default_factory=list)
    stock: list[np.ndarray] = field(default_factory=list)
    owner: list[np.ndarray] = field(default_factory=list)
    variant: list[np.ndarray] = field(default_factory=list)
    _nv: int = 0

    def add(self, v: np.ndarray, n: np.ndarray, t: np.ndarray, material: int, *, stock: int = 0,
            owner: int = 0, variant: np.ndarray | float = 0.0) -> None:
        m = len(t)
        self.verts.append(np.asarray(v, np.float64))
        self.normals.append(np.asarray(n, np.float64))
        self.tris.append(np.asarray(t, np.int64) + self._nv)
        self.material.append(np.full(m, material, np.uint8))
        self.stock.append(np.full(m, stock, np.int32))
        self.owner.append(np.full(m, owner, np.int32))
        self.variant.append(np.broadcast_to(np.asarray(variant, np.float32), (m,)).copy())
        self._nv += len(v)

    def finish(self) -> SceneMesh:
        return SceneMesh(
            vertices=np.concatenate(self.verts).astype(np.float32),
            normals=_unit(np.concatenate(self.normals)).astype(np.float32),
            triangles=np.concatenate(self.tris).astype(np.uint32),
            material=np.concatenate(self.material),
            stock=np.concatenate(self.stock),
            owner=np.concatenate(self.owner),
            variant=np.concatenate(self.variant),
        )


@dataclass
class SceneMesh:
    vertices: np.ndarray  # (V, 3) float32 local
    normals: np.ndarray  # (V, 3) float32
    triangles: np.ndarray  # (T, 3) uint32
    material: np.ndarray  # (T,) uint8
    stock: np.ndarray  # (T,) int32: stock id of woody stock parts, else 0
    owner: np.ndarray  # (T,) int32: stock the triangle grows on (canopy too), else 0
    variant: np.ndarray  # (T,) float32 in [0, 1)

    @property
    def n_triangles(self) -> int:
        return len(self.triangles)


def build_scene(world: World, canopy: Canopy, rows: list[str] | None = None, *, treeline: bool = True) -> SceneMesh:
    """All meshes of ``rows`` (default every row) plus the ground under the whole plot."""
    origin = np.array([world.origin[0], world.origin[1], 0.0])
    names = [r.name for r in world.rows] if rows is None else rows
    ms = MeshSet()
    _ground_mesh(ms, world, origin)
    for name in names:
        row = world.row(name)
        _row_furniture(ms, world, row, origin)
        for stock in world.stocks_in_row(name):
            _stock_mesh(ms, stock, origin)
            _canopy_mesh(ms, world, row, stock, canopy, origin)
    if treeline:
        _treeline(ms, world, origin)
    mesh = ms.finish()
    logger.debug("scene: %d triangles, %d vertices", mesh.n_triangles, len(mesh.vertices))
    return mesh


# -- primitives -------------------------------------------------------------------------------------------
def tube(line: np.ndarray, radii: np.ndarray, sides: int, *, cap_end: bool = True, cap_start: bool = False,
         twist: float = 0.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A generalised cylinder around a polyline: (vertices, vertex normals, triangles)."""
    line = np.asarray(line, np.float64)
    k = len(line)
    tang = np.gradient(line, axis=0)
    tang = _unit(tang)
    # parallel-transported frame, so rings do not twist where the line bends
    ref = np.array([1.0, 0.0, 0.0]) if abs(tang[0, 2]) > 0.9 else UP
    a = _unit(np.cross(tang[0], ref))
    frames = []
    for i in range(k):
        a = a - np.dot(a, tang[i]) * tang[i]
        a = a / np.linalg.norm(a)
        frames.append((a, np.cross(tang[i], a)))
    ang = np.linspace(0.0, 2.0 * math.pi, sides, endpoint=False) + twist
    ca, sa = np.cos(ang), np.sin(ang)
    v = np.empty((k, sides, 3))
    nrm = np.empty((k, sides, 3))
    for i, (e1, e2) in enumerate(frames):
        d = np.outer(ca, e1) + np.outer(sa, e2)
        nrm[i] = d
        v[i] = line[i] + radii[i] * d
    v_flat = v.reshape(-1, 3)
    n_flat = nrm.reshape(-1, 3)
    i0 = np.arange(k - 1)[:, None] * sides
    j = np.arange(sides)[None, :]
    j1 = (j + 1) % sides
    a0, b0, a1, b1 = i0 + j, i0 + j1, i0 + sides + j, i0 + sides + j1
    tris = np.concatenate([np.stack([a0, b0, b1], -1).reshape(-1, 3), np.stack([a0, b1, a1], -1).reshape(-1, 3)])
    verts = [v_flat]
    norms = [n_flat]
    extra = [tris]
    nv = len(v_flat)
    if cap_end:
        tip = line[-1] + tang[-1] * radii[-1] * 0.6
        ring = (k - 1) * sides + np.arange(sides)
        verts.append(tip[None])
        norms.append(tang[-1][None])
        extra.append(np.stack([ring, np.roll(ring, -1), np.full(sides, nv)], -1))
        nv += 1
    if cap_start:
        tip = line[0] - tang[0] * radii[0] * 0.6
        ring = np.arange(sides)
        verts.append(tip[None])
        norms.append(-tang[0][None])
        extra.append(np.stack([np.roll(ring, -1), ring, np.full(sides, nv)], -1))
    return np.concatenate(verts), np.concatenate(norms), np.concatenate(extra)


def tubes(lines: np.ndarray, radii: np.ndarray, sides: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Many open tubes at once: ``lines`` (S, K, 3), ``radii`` (S, K); capped at the far end."""
    s_n, k, _ = lines.shape
    tang = _unit(np.gradient(lines, axis=1))
    ref = np.where(np.abs(tang[:, 0, 2:3]) > 0.9, [[1.0, 0.0, 0.0]], [UP])
    a = _unit(np.cross(tang[:, 0], ref))
    e1 = np.empty_like(lines)
    for i in range(k):
        a = a - np.einsum("ij,ij->i", a, tang[:, i])[:, None] * tang[:, i]
        a = _unit(a)
        e1[:, i] = a
    e2 = np.cross(tang, e1)
    ang = np.linspace(0.0, 2.0 * math.pi, sides, endpoint=False)
    d = np.cos(ang)[None, None, :, None] * e1[:, :, None, :] + np.sin(ang)[None, None, :, None] * e2[:, :, None, :]
    v = lines[:, :, None, :] + radii[:, :, None, None] * d  # (S, K, sides, 3)
    ring = np.arange(k * sides).reshape(k, sides)
    a0, b0 = ring[:-1], np.roll(ring[:-1], -1, axis=1)
    a1, b1 = ring[1:], np.roll(ring[1:], -1, axis=1)
    side_t = np.concatenate([np.stack([a0, b0, b1], -1).reshape(-1, 3), np.stack([a0, b1, a1], -1).reshape(-1, 3)])
    tip_idx = k * sides
    last = ring[-1]
    cap_t = np.stack([last, np.roll(last, -1), np.full(sides, tip_idx)], -1)
    per = np.concatenate([side_t, cap_t])  # triangles of one tube
    nv_per = k * sides + 1
    tips = lines[:, -1] + tang[:, -1] * radii[:, -1:] * 0.6
    verts = np.concatenate([v.reshape(s_n, -1, 3), tips[:, None]], axis=1).reshape(-1, 3)
    norms = np.concatenate([d.reshape(s_n, -1, 3), tang[:, -1][:, None]], axis=1).reshape(-1, 3)
    tris = (per[None] + (np.arange(s_n) * nv_per)[:, None, None]).reshape(-1, 3)
    return verts, norms, tris


def leaves(center: np.ndarray, normal: np.ndarray, size: np.ndarray,
           rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Five-lobed vine leaves, each a fan of 10 triangles around its centre, rim cupped away from it."""
    m = len(center)
    n = _unit(normal)
    e1 = np.cross(UP[None], n)
    bad = np.linalg.norm(e1, axis=1) < 0.2
    e1[bad] = np.cross([1.0, 0.0, 0.0], n[bad])
    e1 = _unit(e1)
    e2 = np.cross(n, e1)
    ang = np.linspace(0.0, 2.0 * math.pi, LEAF_FAN, endpoint=False)[None] + rng.uniform(-0.15, 0.15, (m, 1))
    r = size[:, None] * (0.8 + 0.2 * np.cos(5.0 * (ang - math.pi / 2))) * rng.uniform(0.92, 1.08, (m, LEAF_FAN))
    cup = (rng.uniform(0.0, 0.25, m) * size)[:, None, None]
    ring = (center[:, None] + (r * np.cos(ang))[..., None] * e1[:, None] + (r * np.sin(ang))[..., None] * e2[:, None]
            - cup * n[:, None])
    v = np.concatenate([center[:, None], ring], axis=1).reshape(-1, 3)
    nv = np.repeat(n, LEAF_FAN + 1, axis=0)
    idx = np.arange(1, LEAF_FAN + 1)
    fan = np.stack([np.zeros(LEAF_FAN, np.int64), idx, np.roll(idx, -1)], -1)
    t = (fan[None] + (np.arange(m) * (LEAF_FAN + 1))[:, None, None]).reshape(-1, 3)
    return v, nv, t


# -- parts ------------------------------------------------------------------------------------------------
def _plot_frame(world: World, origin: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, tuple[float, float],
                                                           tuple[float, float]]:
    """Start of row 1 (local), along and across unit vectors, along and across extents of the rows."""
    r0 = world.rows[0]
    u, n = r0.direction, r0.normal
    start = r0.start - origin[:2]
    lat = [float(np.dot(r.start - origin[:2] - start, n)) for r in world.rows]
    length = max(r.length for r in world.rows)
    return start, u, n, (0.0, length), (min(lat), max(lat))


def _ground_mesh(ms: MeshSet, world: World, origin: np.ndarray) -> None:
    """A row-aligned grid: fine (0.3 m) over the plot, coarse out to the treeline."""
    start, u, n, (a0, a1), (c0, c1) = _plot_frame(world, origin)
    a = _axis(a0 - 6.0, a1 + 6.0, 0.3, TREELINE_MARGIN + 15.0, 5.0)
    c = _axis(c0 - 4.0, c1 + 4.0, 0.3, TREELINE_MARGIN + 15.0, 5.0)
    aa, cc = np.meshgrid(a, c, indexing="ij")
    x = start[0] + aa * u[0] + cc * n[0]
    y = start[1] + aa * u[1] + cc * n[1]
    z = world.ground.height_local(x, y)
    v = np.stack([x, y, z], -1).reshape(-1, 3)
    # analytic normals from the height gradient
    eps = 0.01
    zx = (world.ground.height_local(x + eps, y) - world.ground.height_local(x - eps, y)) / (2 * eps)
    zy = (world.ground.height_local(x, y + eps) - world.ground.height_local(x, y - eps)) / (2 * eps)
    nrm = np.stack([-zx, -zy, np.ones_like(zx)], -1).reshape(-1, 3)
    na, nc = len(a), len(c)
    idx = np.arange(na * nc).reshape(na, nc)
    p00, p01, p10, p11 = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel()
    tris = np.concatenate([np.stack([p00, p10, p11], -1), np.stack([p00, p11, p01], -1)])
    ms.add(v, nrm, tris, GROUND)


def _axis(lo: float, hi: float, fine: float, margin: float, coarse: float) -> np.ndarray:
    inner = np.linspace(lo, hi, max(2, int(math.ceil((hi - lo) / fine)) + 1))
    left = np.linspace(lo - margin, lo, max(2, int(margin / coarse)) + 1)[:-1]
    right = np.linspace(hi, hi + margin, max(2, int(margin / coarse)) + 1)[1:]
    return np.concatenate([left, inner, right])


def _row_furniture(ms: MeshSet, world: World, row: Row, origin: np.ndarray) -> None:
    posts = [p for p in world.posts if p.row == row.name]
    for p in posts:
        base = p.base - origin
        line = np.array([base - [0, 0, 0.3], base + [0, 0, p.height]])
        if p.material == "wood":
            v, nv, t = tube(line, np.array([p.width / 2, p.width / 2 * 0.95]), 8, cap_end=True)
            ms.add(v, nv, t, POST_WOOD, variant=(p.id * 0.618) % 1.0)
        else:
            v, nv, t = tube(line, np.array([p.width / 2 * 0.7] * 2), 4, cap_end=True, twist=math.pi / 4)
            ms.add(v, nv, t, POST_METAL, variant=(p.id * 0.618) % 1.0)
    if len(posts) < 2:
        return
    posts.sort(key=lambda p: float(np.dot(p.base[:2] - row.start, row.direction)))
    n3 = np.array([*row.normal, 0.0])
    for h in row.wire_heights:
        for side in ((0.0,) if h == row.wire_heights[0] else (-1.0, 1.0)):
            # catch wires run in pairs on both faces of the posts; the cordon wire in the middle
            off = side * (posts[0].width / 2 + 0.004)
            pts = np.array([p.base - origin + [0, 0, h] + off * n3 for p in posts])
            pts = _densify(pts, 1.0)
            v, nv, t = tube(pts, np.full(len(pts), 0.0016), 3, cap_end=False)
            ms.add(v, nv, t, WIRE)


def _densify(pts: np.ndarray, step: float) -> np.ndarray:
    out = [pts[0]]
    for a, b in zip(pts[:-1], pts[1:], strict=True):
        k = max(1, int(math.ceil(np.linalg.norm(b - a) / step)))
        for i in range(1, k + 1):
            out.append(a + (b - a) * i / k)
    return np.array(out)


def _stock_mesh(ms: MeshSet, stock: Stock, origin: np.ndarray) -> None:
    mat = YOUNG_BARK if stock.kind == "young" else BARK
    sides = 7 if stock.kind == "young" else 12
    v, nv, t = tube(stock.trunk - origin, stock.trunk_radii, sides, cap_end=True)
    ms.add(v, nv, t, mat, stock=stock.id, owner=stock.id)
    for arm in stock.arms:
        # arms start inside the head so no crack shows where they join it
        v, nv, t = tube(arm.points - origin, arm.radii, 8, cap_end=True)
        ms.add(v, nv, t, mat, stock=stock.id, owner=stock.id)


def _canopy_mesh(ms: MeshSet, world: World, row: Row, stock: Stock, canopy: Canopy, origin: np.ndarray) -> None:
    """Shoots (leaf-on: green, with leaves; leaf-off: a few pruned brown canes) on the arms, a stake for
    young stocks. Everything of one stock is drawn as one batch."""
    rng = np.random.default_rng([stock.shape_seed, canopy.seed, 0xCA70])
    u3 = np.array([*row.direction, 0.0])
    n3 = np.array([*row.normal, 0.0])
    leaf_on = canopy.state == "leaf-on"
    young = stock.kind == "young"
    step = 0.075 if leaf_on else 0.12
    bases: list[np.ndarray] = []
    for arm in stock.arms:
        pts = arm.points - origin
        seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
        cum = np.concatenate([[0.0], np.cumsum(seg)])
        for d in np.arange(0.05, cum[-1], step) + rng.uniform(-0.02, 0.02):
            if 0.0 < d < cum[-1]:
                bases.append(np.array([np.interp(d, cum, pts[:, i]) for i in range(3)]))
    head = stock.trunk[-1] - origin
    if young:
        foot = stock.base - origin + 0.04 * n3
        v, nv, t = tube(np.array([foot - [0, 0, 0.2], foot + [0, 0, row.cordon_height + 0.05]]),
                        np.array([0.006, 0.005]), 5)
        ms.add(v, nv, t, STAKE, owner=stock.id)
        bases += [head] * int(rng.integers(1, 4))
    elif not stock.arms:
        bases.append(head)
    if not bases or (leaf_on and canopy.density <= 0.0):
        return
    b = np.array(bases)
    if not leaf_on:
        b = b[rng.random(len(b)) > 0.45]  # pruned away
        if not len(b):
            return
        length = np.where(rng.random(len(b)) < 0.8, rng.uniform(0.04, 0.2, len(b)), rng.uniform(0.3, 0.7, len(b)))
    else:
        length = rng.uniform(0.45, 1.0, len(b)) * (0.3 + 0.7 * canopy.density)
    length = length * (0.4 if young else 1.0)
    lines = _shoot_lines(rng, b, length, u3, n3)
    radius = 0.005 if not leaf_on else 0.0045
    v, nv, t = tubes(lines, np.full(lines.shape[:2], radius), 4)
    ms.add(v, nv, t, SHOOT if leaf_on else CANE, owner=stock.id)
    if leaf_on:
        _leaves_on(ms, rng, lines, length, u3, n3, canopy.density, stock)


def _shoot_lines(rng: np.random.Generator, base: np.ndarray, length: np.ndarray, u3: np.ndarray,
                 n3: np.ndarray, k: int = 5) -> np.ndarray:
    """(S, k, 3) polylines of equal segments: mostly upright (trained between the wires), some drooping."""
    s_n = len(base)
    droop = rng.random(s_n) < 0.15
    d0 = (UP[None] * np.where(droop, 0.3, 1.0)[:, None] + rng.normal(0, 0.25, (s_n, 1)) * u3
          + rng.normal(0, 0.2, (s_n, 1)) * n3)
    bend = rng.normal(0, 0.5, (s_n, 3)) * [1, 1, 0] + np.where(droop, -1.6, 0.0)[:, None] * UP
    t = np.linspace(0.0, 1.0, k)
    dirs = _unit(d0[:, None, :] + t[None, :, None] * bend[:, None, :])
    seg = (length / (k - 1))[:, None, None]
    steps = np.concatenate([np.zeros((s_n, 1, 3)), np.cumsum(dirs[:, 1:] * seg, axis=1)], axis=1)
    return base[:, None, :] + steps


def _leaves_on(ms: MeshSet, rng: np.random.Generator, lines: np.ndarray, length: np.ndarray, u3: np.ndarray,
               n3: np.ndarray, density: float, stock: Stock) -> None:
    """Leaves at the nodes of every shoot, alternating sides, facing out of the row and up."""
    k = lines.shape[1]
    spacing = 0.065 / (0.6 + 0.4 * density)
    counts = np.maximum(0, np.floor((length - 0.04) / spacing).astype(int) + 1)
    shoot = np.repeat(np.arange(len(lines)), counts)
    if not len(shoot):
        return
    idx = np.concatenate([np.arange(c) for c in counts])
    arc = 0.04 + idx * spacing
    seg_len = length[shoot] / (k - 1)
    j = np.minimum((arc / seg_len).astype(int), k - 2)
    f = (arc / seg_len - j)[:, None]
    node = lines[shoot, j] * (1 - f) + lines[shoot, j + 1] * f
    m = len(node)
    side = np.where(idx % 2 == 0, 1.0, -1.0)[:, None]
    petiole = side * rng.uniform(0.03, 0.08, (m, 1)) * (u3 * rng.normal(0, 0.6, (m, 1))
                                                        + n3 * rng.choice([-1.0, 1.0], (m, 1)))
    petiole += UP * rng.uniform(-0.01, 0.04, (m, 1))
    size = rng.uniform(0.055, 0.09, m) * (0.65 + 0.35 * density) * (0.55 + 0.45 * stock.vigor)
    face = n3 * rng.choice([-1.0, 1.0], (m, 1)) * 0.8 + UP * rng.uniform(0.0, 0.9, (m, 1)) + rng.normal(0, 0.45, (m, 3))
    v, nv, t = leaves(node + petiole, face, size, rng)
    variant = np.repeat(rng.random(m).astype(np.float32), LEAF_FAN)
    ms.add(v, nv, t, LEAF, owner=stock.id, variant=variant)

def _treeline(ms: MeshSet, world: World, origin: np.ndarray) -> None:
    """A forest edge around the plot, TREELINE_MARGIN out: something other than sky above the far rows."""
    rng = np.random.default_rng([world.seed, 0x7733])
    start, u, n, (a0, a1), (c0, c1) = _plot_frame(world, origin)
    mg = TREELINE_MARGIN
    corners = np.array([[a0 - mg, c0 - mg], [a1 + mg, c0 - mg], [a1 + mg, c1 + mg], [a0 - mg, c1 + mg]])
    ring = _densify(np.vstack([corners, corners[:1]]), 1.5)[:-1]
    m = len(ring)
    x = start[0] + ring[:, 0] * u[0] + ring[:, 1] * n[0]
    y = start[1] + ring[:, 0] * u[1] + ring[:, 1] * n[1]
    k = np.arange(m) * 1.5  # metres along the edge
    # rounded crowns a few metres wide on a slowly varying canopy height
    crowns = np.abs(np.sin(k / rng.uniform(2.5, 3.5) + rng.uniform(0, 6))) ** 0.5 * 1.6
    hgt = 9.0 + 2.0 * np.sin(k / 23.0 + rng.uniform(0, 6)) + 1.2 * np.sin(k / 9.0 + rng.uniform(0, 6)) + crowns
    zg = world.ground.height_local(x, y) - 2.0
    bottom = np.stack([x, y, zg], -1)
    top = np.stack([x, y, zg + hgt], -1)
    v = np.vstack([bottom, top])
    cx, cy = x.mean(), y.mean()
    inward = _unit(np.stack([cx - x, cy - y, np.zeros(m)], -1))
    nrm = np.vstack([inward, inward])
    i = np.arange(m)
    j = (i + 1) % m
    t = np.concatenate([np.stack([i, j, m + j], -1), np.stack([i, m + j, m + i], -1)])
    ms.add(v, nrm, t, TREES)


def _unit(v: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    return v / np.maximum(n, 1e-12)
