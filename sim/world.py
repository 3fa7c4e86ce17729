"""The synthetic vineyard: a plot of vine rows whose every stock is known (the ground truth).

A :class:`World` is pure data, saved as ``world.json``; :func:`generate_world` makes one from
:class:`WorldParams` (same seed, same world) and :func:`mutate` gives the same plot on a later date (a few
stocks died, a few were replanted in gaps, vigour changed). Meshes are built from it by ``sim.geometry``.

Coordinates: ``x, y`` are absolute projected coordinates in ``crs`` (UTM 32N, EPSG:32632, the zone of the
vineyards of Bonvillars above Yverdon-les-Bains; ``origin`` is the plot's corner there), ``z`` is the height
above sea level in metres (orthometric; the NMEA writer is given a geoid separation of 0). Every point of the
JSON is absolute; only the ground relief terms are written relative to ``origin`` (see :class:`Ground`).

``world.json`` (``"format": "vinemap-world/1"``)::

    crs, origin [E, N], seed, params {the WorldParams used}, date (null, or the ISO date of a mutation)
    ground  {base_alt, slope [dz/dx, dz/dy], waves [[amp, kx, ky, phase], ...]}  z(x, y) = see Ground.height
    rows    [{name, start [x, y], end [x, y], cordon_height, wire_heights [m above ground], post_ids}]
    stocks  [{id, row, slot, kind normal|young|pair, base [x, y, z] (trunk foot on the ground), height, radius,
              trunk [[x, y, z] * K] (centre line, base to head), trunk_radii [K], arms [{side +1|-1 along the
              row, points [[x, y, z] * M], radii [M]}], vigor 0..1 (leaf health), shape_seed}]
    posts   [{id, row, base [x, y, z], height, width, kind end|line, material wood|metal}]
    gaps    [{row, slot, position [x, y, z]}]   planting slots without a living stock
    history [{date, removed [ids], added [ids]}] mutations applied, oldest first

Stock ids are unique positive integers (< 65535, so the uint16 id buffer of ``sim.acquire`` holds them);
a stock keeps its id on every date; replants get fresh ids above every earlier one.
"""

from __future__ import annotations

import copy
import json
import logging
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

logger = logging.getLogger(__name__)

FORMAT = "vinemap-world/1"
CRS = "EPSG:32632"
# Vineyards of Bonvillars, above Yverdon-les-Bains (46.838 N, 6.672 E) in UTM 32N.
DEFAULT_ORIGIN = (322_400.0, 5_189_800.0)
DEFAULT_ALT = 480.0
MAX_STOCK_ID = 65_534


class WorldError(Exception):
    """A world that cannot be read or made."""


@dataclass
class WorldParams:
    """What a plot looks like; every rate is per planting slot."""

    seed: int = 0
    rows: int = 3
    length_m: float = 60.0
    row_spacing_m: float = 2.2
    stock_spacing_m: float = 1.1
    stock_jitter_m: float = 0.05
    gap_rate: float = 0.05  # dead stocks (empty slots)
    young_rate: float = 0.05  # replanted young stocks
    pair_rate: float = 0.04  # two stocks grown close together (< 0.35 m)
    post_every: int = 5  # slots between line posts (5 x 1.1 m = 5.5 m)
    row_azimuth_deg: float = 25.0  # direction of the rows, degrees from east, counter-clockwise
    origin: tuple[float, float] = DEFAULT_ORIGIN
    base_alt_m: float = DEFAULT_ALT
    slope: tuple[float, float] = (0.03, 0.05)
    relief_m: float = 0.12
    cordon_height_m: float = 0.75
    crs: str = CRS

    def validate(self) -> None:
        if self.rows < 1 or self.rows > 200:
            raise ValueError(f"rows must be 1..200, got {self.rows}")
        if not 1.0 <= self.length_m <= 1000.0:
            raise ValueError(f"length_m must be 1..1000, got {self.length_m}")
        if not 1.2 <= self.row_spacing_m <= 5.0:
            raise ValueError(f"row_spacing_m must be 1.2..5, got {self.row_spacing_m}")
        if not 0.7 <= self.stock_spacing_m <= 2.0:
            raise ValueError(f"stock_spacing_m must be 0.7..2, got {self.stock_spacing_m}")
        for name in ("gap_rate", "young_rate", "pair_rate"):
            v = getattr(self, name)
            if not 0.0 <= v <= 1.0:
                raise ValueError(f"{name} must be in [0, 1], got {v}")
        if self.gap_rate + self.young_rate + self.pair_rate > 1.0:
            raise ValueError("gap_rate + young_rate + pair_rate must be <= 1")
        if self.post_every < 2:
            raise ValueError("post_every must be >= 2")
        if not 0.0 <= self.stock_jitter_m <= 0.2:
            raise ValueError("stock_jitter_m must be in [0, 0.2]")


@dataclass
class Ground:
    """``z(x, y) = base_alt + slope . (p - origin) + sum amp * sin(kx*(x - E0) + ky*(y - N0) + phase)``."""

    base_alt: float
    slope: tuple[float, float]
    waves: list[tuple[float, float, float, float]]

    def height_local(self, x: np.ndarray | float, y: np.ndarray | float) -> np.ndarray:
        """Height at coordinates relative to the world origin."""
        x = np.asarray(x, dtype=np.float64)
        y = np.asarray(y, dtype=np.float64)
        z = self.base_alt + self.slope[0] * x + self.slope[1] * y
        for amp, kx, ky, ph in self.waves:
            z = z + amp * np.sin(kx * x + ky * y + ph)
        return z


@dataclass
class Arm:
    side: int  # +1 along the row direction, -1 against it
    points: np.ndarray  # (M, 3) absolute
    radii: np.ndarray  # (M,)


@dataclass
class Stock:
    id: int
    row: str
    slot: int
    kind: str  # normal | young | pair
    base: np.ndarray  # (3,) absolute trunk foot
    height: float
    radius: float
    trunk: np.ndarray  # (K, 3) absolute centre line
    trunk_radii: np.ndarray  # (K,)
    arms: list[Arm]
    vigor: float
    shape_seed: int

    def skeleton(self) -> list[tuple[np.ndarray, np.ndarray]]:
        """Centre lines with radii of every woody part (trunk first, then arms)."""
        return [(self.trunk, self.trunk_radii)] + [(a.points, a.radii) for a in self.arms]


@dataclass
class Post:
    id: int
    row: str
    base: np.ndarray
    height: float
    width: float
    kind: str  # end | line
    material: str  # wood | metal


@dataclass
class Gap:
    row: str
    slot: int
    position: np.ndarray


@dataclass
class Row:
    name: str
    start: np.ndarray  # (2,) absolute
    end: np.ndarray
    cordon_height: float
    wire_heights: list[float]
    post_ids: list[int] = field(default_factory=list)

    @property
    def length(self) -> float:
        return float(np.linalg.norm(self.end - self.start))

    @property
    def direction(self) -> np.ndarray:
        d = self.end - self.start
        return d / np.linalg.norm(d)

    @property
    def normal(self) -> np.ndarray:
        """Unit vector across the row, to the left of its direction."""
        d = self.direction
        return np.array([-d[1], d[0]])


@dataclass
class World:
    crs: str
    origin: np.ndarray  # (2,) E, N
    seed: int
    params: dict[str, Any]
    ground: Ground
    rows: list[Row]
    stocks: list[Stock]
    posts: list[Post]
    gaps: list[Gap]
    date: str | None = None
    history: list[dict[str, Any]] = field(default_factory=list)

    # -- look-ups -----------------------------------------------------------------------------------------
    def row(self, name: str) -> Row:
        for r in self.rows:
            if r.name == name:
                return r
        raise WorldError(f"no row {name!r} in this world (rows: {', '.join(r.name for r in self.rows)})")

    def stock(self, stock_id: int) -> Stock:
        for s in self.stocks:
            if s.id == stock_id:
                return s
        raise KeyError(stock_id)

    def stocks_in_row(self, name: str) -> list[Stock]:
        return [s for s in self.stocks if s.row == name]

    def ground_height(self, x: np.ndarray | float, y: np.ndarray | float) -> np.ndarray:
        """Ground height at absolute coordinates."""
        return self.ground.height_local(np.asarray(x) - self.origin[0], np.asarray(y) - self.origin[1])

    def max_id(self) -> int:
        added = [i for h in self.history for i in h.get("added", [])]
        removed = [i for h in self.history for i in h.get("removed", [])]
        return max([s.id for s in self.stocks] + added + removed + [0])

    # -- JSON ---------------------------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        return {
            "format": FORMAT,
            "crs": self.crs,
            "origin": [float(v) for v in self.origin],
            "seed": self.seed,
            "date": self.date,
            "params": self.params,
            "ground": {"base_alt": self.ground.base_alt, "slope": list(self.ground.slope),
                       "waves": [list(w) for w in self.ground.waves]},
            "rows": [{"name": r.name, "start": _l(r.start), "end": _l(r.end), "cordon_height": r.cordon_height,
                      "wire_heights": r.wire_heights, "post_ids": r.post_ids} for r in self.rows],
            "stocks": [_stock_dict(s) for s in self.stocks],
            "posts": [{"id": p.id, "row": p.row, "base": _l(p.base), "height": p.height, "width": p.width,
                       "kind": p.kind, "material": p.material} for p in self.posts],
            "gaps": [{"row": g.row, "slot": g.slot, "position": _l(g.position)} for g in self.gaps],
            "history": self.history,
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> World:
        try:
            if d.get("format") != FORMAT:
                raise WorldError(f"not a {FORMAT} document (format={d.get('format')!r})")
            g = d["ground"]
            ground = Ground(float(g["base_alt"]), (float(g["slope"][0]), float(g["slope"][1])),
                            [tuple(float(v) for v in w) for w in g["waves"]])  # type: ignore[misc]
            rows = [Row(str(r["name"]), _a(r["start"]), _a(r["end"]), float(r["cordon_height"]),
                        [float(h) for h in r["wire_heights"]], [int(i) for i in r.get("post_ids", [])])
                    for r in d["rows"]]
            stocks = [_stock_from(s) for s in d["stocks"]]
            posts = [Post(int(p["id"]), str(p["row"]), _a(p["base"]), float(p["height"]), float(p["width"]),
                          str(p["kind"]), str(p["material"])) for p in d["posts"]]
            gaps = [Gap(str(x["row"]), int(x["slot"]), _a(x["position"])) for x in d.get("gaps", [])]
            world = cls(str(d["crs"]), _a(d["origin"]), int(d["seed"]), dict(d.get("params", {})), ground,
                        rows, stocks, posts, gaps, d.get("date"), list(d.get("history", [])))
        except WorldError:
            raise
        except (KeyError, TypeError, ValueError, IndexError) as err:
            raise WorldError(f"malformed world document: {err!r}") from err
        world.check()
        return world

    def check(self) -> None:
        """Raise :class:`WorldError` unless ids are unique, in range, and every stock's row exists."""
        ids = [s.id for s in self.stocks]
        if len(set(ids)) != len(ids):
            raise WorldError("duplicate stock ids")
        if ids and (min(ids) < 1 or max(ids) > MAX_STOCK_ID):
            raise WorldError(f"stock ids must be in 1..{MAX_STOCK_ID}")
        names = {r.name for r in self.rows}
        bad = {s.row for s in self.stocks} - names
        if bad:
            raise WorldError(f"stocks refer to unknown rows {sorted(bad)}")

    def save(self, path: Path) -> Path:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(path.suffix + ".part")
        tmp.write_text(json.dumps(self.to_dict(), indent=1))
        tmp.replace(path)
        return path

    @classmethod
    def load(cls, path: Path) -> World:
        """Read ``world.json`` (or the ``world.json`` inside a folder)."""
        path = Path(path)
        if path.is_dir():
            path = path / "world.json"
        try:
            data = json.loads(path.read_text())
        except FileNotFoundError as err:
            raise WorldError(f"no world at {path}") from err
        except (OSError, json.JSONDecodeError, UnicodeDecodeError) as err:
            raise WorldError(f"cannot read world {path}: {err}") from err
        if not isinstance(data, dict):
            raise WorldError(f"{path} does not hold a JSON object")
        return cls.from_dict(data)


# -- generation -------------------------------------------------------------------------------------------
def generate_world(params: WorldParams | None = None) -> World:
    """A seeded plot: ``params.rows`` parallel rows of stocks, posts, wires and a ground with relief."""
    p = params or WorldParams()
    p.validate()
    rng = np.random.default_rng([p.seed, 0x57A1])
    origin = np.asarray(p.origin, dtype=np.float64)
    ground = _ground(p, rng)
    az = math.radians(p.row_azimuth_deg)
    u = np.array([math.cos(az), math.sin(az)])
    n = np.array([-u[1], u[0]])
    # rows start 6 m in from the plot corner so the headland is inside the plot
    first = origin + 6.0 * u + 6.0 * n
    world = World(p.crs, origin, p.seed, _params_dict(p), ground, [], [], [], [])
    next_id = 1
    next_post = 1
    for i in range(p.rows):
        start = first + i * p.row_spacing_m * n
        end = start + p.length_m * u
        cordon = p.cordon_height_m + float(rng.normal(0.0, 0.02))
        row = Row(str(i + 1), start, end, round(cordon, 4), [round(cordon, 4), round(cordon + 0.35, 4),
                                                              round(cordon + 0.7, 4)])
        world.rows.append(row)
        n_slots = max(1, int(math.floor(p.length_m / p.stock_spacing_m + 1e-9)))
        offset0 = 0.5 * (p.length_m - (n_slots - 1) * p.stock_spacing_m)
        # posts between slots, at both ends and every post_every slots
        post_at = sorted({-0.5, n_slots - 0.5} | {k - 0.5 for k in range(p.post_every, n_slots, p.post_every)})
        material = "wood" if rng.random() < 0.6 else "metal"
        for k in post_at:
            s_along = offset0 + k * p.stock_spacing_m
            xy = start + s_along * u
            end_post = k in (-0.5, n_slots - 0.5)
            base = np.array([xy[0], xy[1], float(world.ground_height(xy[0], xy[1]))])
            post = Post(next_post, row.name, base, round(float(rng.uniform(1.7, 1.9)), 3),
                        0.12 if end_post else round(float(rng.uniform(0.07, 0.09)), 3),
                        "end" if end_post else "line", "wood" if end_post else material)
            world.posts.append(post)
            row.post_ids.append(post.id)
            next_post += 1
        for slot in range(n_slots):
            r = rng.random()
            s_along = offset0 + slot * p.stock_spacing_m + float(rng.normal(0.0, p.stock_jitter_m))
            lateral = float(rng.normal(0.0, 0.02))
            xy = start + s_along * u + lateral * n
            if r < p.gap_rate:
                z = float(world.ground_height(xy[0], xy[1]))
                world.gaps.append(Gap(row.name, slot, np.array([xy[0], xy[1], z])))
                continue
            if r < p.gap_rate + p.young_rate:
                kinds = [("young", xy)]
            elif r < p.gap_rate + p.young_rate + p.pair_rate:
                sep = float(rng.uniform(0.16, 0.32))
                kinds = [("pair", xy - 0.5 * sep * u), ("pair", xy + 0.5 * sep * u + rng.normal(0, 0.02) * n)]
            else:
                kinds = [("normal", xy)]
            for kind, pos in kinds:
                if next_id > MAX_STOCK_ID:
                    raise WorldError(f"more than {MAX_STOCK_ID} stocks")
                shape_seed = int(rng.integers(0, 2**31 - 1))
                world.stocks.append(make_stock(world, row, next_id, slot, kind, pos, shape_seed))
                next_id += 1
    world.check()
    logger.info("world seed %d: %d rows, %d stocks, %d gaps, %d posts", p.seed, len(world.rows),
                len(world.stocks), len(world.gaps), len(world.posts))
    return world


def make_stock(world: World, row: Row, stock_id: int, slot: int, kind: str, xy: np.ndarray,
               shape_seed: int) -> Stock:
    """One stock of a unique shape (drawn from ``shape_seed``) standing at ``xy`` on the ground."""
    rng = np.random.default_rng([shape_seed, 0x5707])
    u3 = np.array([*row.direction, 0.0])
    n3 = np.array([*row.normal, 0.0])
    up = np.array([0.0, 0.0, 1.0])
    z0 = float(world.ground_height(xy[0], xy[1]))
    base = np.array([xy[0], xy[1], z0])
    young = kind == "young"
    if young:
        height = float(rng.uniform(0.2, 0.45))
        radius = float(rng.uniform(0.008, 0.015))
    else:
        height = float(rng.uniform(0.5, 1.0))
        radius = float(rng.uniform(0.03, 0.06))
    k = 9
    t = np.linspace(0.0, 1.0, k)
    lean = rng.normal(0.0, 0.05, 2)  # metres of lean at the head, along / across the row
    bend = rng.normal(0.0, 0.035, (2, 2))
    wig = rng.normal(0.0, 0.006, (k, 2))
    wig[0] = 0.0
    off_u = lean[0] * t + bend[0, 0] * np.sin(np.pi * t) + bend[1, 0] * np.sin(2 * np.pi * t) + wig[:, 0]
    off_n = lean[1] * t + bend[0, 1] * np.sin(np.pi * t) + bend[1, 1] * np.sin(2 * np.pi * t) + wig[:, 1]
    trunk = base + np.outer(off_u, u3) + np.outer(off_n, n3) + np.outer(t * height, up)
    trunk[0, 2] -= 0.05  # the foot goes into the soil: no floating stock on the relief
    bulge = 1.0 + 0.1 * rng.normal(0.0, 1.0, k)
    radii = radius * np.clip((1.15 - 0.3 * t) * bulge, 0.7, 1.4)
    radii[-1] = radius * float(rng.uniform(1.1, 1.35))  # the head is knobby
    arms: list[Arm] = []
    if not young:
        n_arms = 2 if rng.random() < 0.65 else 1
        sides = [-1, 1] if n_arms == 2 else [int(rng.choice([-1, 1]))]
        head = trunk[-1]
        wire_z = z0 + row.cordon_height
        for side in sides:
            length = float(rng.uniform(0.25, 0.5))
            m = 6
            s = np.linspace(0.0, 1.0, m)
            along = side * length * s
            across = rng.normal(0.0, 0.025) * np.sin(np.pi * s) + rng.normal(0.0, 0.01) * s
            # the arm leaves the head rising a little, then follows the cordon wire
            z = head[2] + (wire_z - head[2]) * np.clip(s * 1.6, 0.0, 1.0) + rng.uniform(0.0, 0.05) * np.sin(
                np.pi * np.clip(s * 1.6, 0, 1))
            pts = head + np.outer(along, u3) + np.outer(across, n3)
            pts[:, 2] = z
            ar = radius * float(rng.uniform(0.45, 0.65)) * (1.0 - 0.45 * s)
            arms.append(Arm(side, pts, ar))
    vigor = float(np.clip(rng.normal(0.85, 0.1), 0.3, 1.0))
    return Stock(stock_id, row.name, slot, kind, base, round(height, 4), round(radius, 4), trunk, radii, arms,
                 round(vigor, 3), shape_seed)


def mutate(world: World, *, date: str, seed: int, removed_rate: float = 0.04, added_rate: float = 0.5,
           sick_rate: float = 0.05) -> World:
    """The same plot on ``date``: ``removed_rate`` of the stocks died (slot becomes a gap), ``added_rate`` of
    the gaps were replanted (young stocks with fresh ids), ``sick_rate`` of the stocks lost vigour.

    The input is left untouched; the change is appended to ``history``.
    """
    for name, v in (("removed_rate", removed_rate), ("added_rate", added_rate), ("sick_rate", sick_rate)):
        if not 0.0 <= v <= 1.0:
            raise ValueError(f"{name} must be in [0, 1], got {v}")
    out = copy.deepcopy(world)
    rng = np.random.default_rng([world.seed, seed, _date_key(date), 0xD47E])
    next_id = out.max_id() + 1
    removed = [s for s in out.stocks if rng.random() < removed_rate]
    old_gaps = list(out.gaps)
    for s in removed:
        out.stocks.remove(s)
        out.gaps.append(Gap(s.row, s.slot, s.base.copy()))
    added: list[int] = []
    for g in old_gaps:
        if rng.random() >= added_rate:
            continue
        if next_id > MAX_STOCK_ID:
            raise WorldError(f"more than {MAX_STOCK_ID} stock ids")
        stock = make_stock(out, out.row(g.row), next_id, g.slot, "young", g.position[:2],
                           int(rng.integers(0, 2**31 - 1)))
        out.stocks.append(stock)
        out.gaps.remove(g)
        added.append(next_id)
        next_id += 1
    for s in out.stocks:
        if rng.random() < sick_rate:
            s.vigor = round(float(rng.uniform(0.2, 0.5)), 3)
        else:
            s.vigor = round(float(np.clip(s.vigor + rng.normal(0.0, 0.03), 0.2, 1.0)), 3)
    out.stocks.sort(key=lambda s: (int(s.row) if s.row.isdigit() else 0, s.row, s.slot, s.id))
    out.date = date
    out.history.append({"date": date, "removed": sorted(s.id for s in removed), "added": added})
    out.check()
    logger.info("world mutated for %s: %d removed, %d added", date, len(removed), len(added))
    return out


# -- helpers ----------------------------------------------------------------------------------------------
def _ground(p: WorldParams, rng: np.random.Generator) -> Ground:
    waves: list[tuple[float, float, float, float]] = []
    for amp_frac, lo, hi in ((0.5, 15.0, 40.0), (0.3, 6.0, 15.0), (0.2, 3.0, 6.0)):
        for _ in range(2):
            wl = float(rng.uniform(lo, hi))
            ang = float(rng.uniform(0.0, 2.0 * math.pi))
            k = 2.0 * math.pi / wl
            waves.append((round(p.relief_m * amp_frac * float(rng.uniform(0.5, 1.0)), 4),
                          k * math.cos(ang), k * math.sin(ang), float(rng.uniform(0.0, 2.0 * math.pi))))
    return Ground(p.base_alt_m, (float(p.slope[0]), float(p.slope[1])), waves)


def _params_dict(p: WorldParams) -> dict[str, Any]:
    d = asdict(p)
    d["origin"] = list(p.origin)
    d["slope"] = list(p.slope)
    return d


def _date_key(date: str) -> int:
    return sum((i + 1) * ord(c) for i, c in enumerate(date))


def _l(a: np.ndarray) -> list[float]:
    return [round(float(v), 5) for v in a]


def _a(v: Any) -> np.ndarray:
    arr = np.asarray(v, dtype=np.float64)
    if not np.all(np.isfinite(arr)):
        raise ValueError("non-finite coordinate")
    return arr


def _stock_dict(s: Stock) -> dict[str, Any]:
    return {
        "id": s.id, "row": s.row, "slot": s.slot, "kind": s.kind, "base": _l(s.base), "height": s.height,
        "radius": s.radius, "trunk": [_l(p) for p in s.trunk], "trunk_radii": _l(s.trunk_radii),
        "arms": [{"side": a.side, "points": [_l(p) for p in a.points], "radii": _l(a.radii)} for a in s.arms],
        "vigor": s.vigor, "shape_seed": s.shape_seed,
    }


def _stock_from(d: dict[str, Any]) -> Stock:
    trunk = _a(d["trunk"]).reshape(-1, 3)
    radii = _a(d["trunk_radii"]).reshape(-1)
    if len(trunk) < 2 or len(radii) != len(trunk):
        raise ValueError(f"stock {d.get('id')}: trunk and trunk_radii disagree")
    arms = []
    for a in d.get("arms", []):
        pts = _a(a["points"]).reshape(-1, 3)
        r = _a(a["radii"]).reshape(-1)
        if len(pts) < 2 or len(r) != len(pts):
            raise ValueError(f"stock {d.get('id')}: arm points and radii disagree")
        arms.append(Arm(int(a["side"]), pts, r))
    return Stock(int(d["id"]), str(d["row"]), int(d.get("slot", 0)), str(d.get("kind", "normal")),
                 _a(d["base"]).reshape(3), float(d["height"]), float(d["radius"]), trunk, radii, arms,
                 float(d.get("vigor", 1.0)), int(d.get("shape_seed", 0)))
