"""Rendering a :class:`~sim.world.World` with Open3D's CPU ray casting: RGB, four bands, stock ids, depth.

One ray per pixel (one ``cast_rays`` per frame, shared by RGB and the bands) plus one shadow ray per lit
pixel (``test_occlusions``). Shading is Lambert sun + hemispherical sky, with view-consistent procedural
textures evaluated at the 3D hit point (``sim.texture``), so SIFT features match across views.

Conventions (the same everywhere in ``sim``):

- World: absolute projected coordinates (x east, y north, z up, metres). The scene is built and traced in
  local coordinates (minus the world origin) for float32 precision; poses are given absolute.
- :class:`Pose`: ``center`` (3,) absolute and ``R_world_to_cam`` (3x3) with ``X_cam = R (X_world - center)``,
  OpenCV camera axes: x right, y down, z forward (the viewing direction).
- :class:`Intrinsics`: OpenCV pinhole + (k1, k2, p1, p2) distortion with OpenCV's pixel convention (the
  top-left pixel's centre is (0, 0)). ``to_json`` writes the calibration-file format of
  ``processing/calibration.py`` (COLMAP convention: cx, cy + 0.5).

``Renderer.render(pose, intrinsics)`` returns:

- ``rgb``: uint8 (H, W, 3) sRGB, auto-exposed (``exposure`` = linear gain, default 1.6 / horizontal
  irradiance), no sensor noise (``sim.acquire`` adds the sensor).
- ``bands``: {"GRE", "RED", "REG", "NIR"} float32 (H, W): reflectance x the relative irradiance the surface
  receives (1.0 = clear-sky direct beam at normal incidence, see ``sim.lighting``), i.e. radiance x pi / E0.
- ``ids``: int32 (H, W): the stock id where the pixel sees the woody part (trunk, head, cordon arms) of a
  stock, 0 elsewhere (ground, canopy, posts, wires, sky).
- ``depth``: float32 (H, W): z in the camera frame (metres along the optical axis), +inf for the sky.
- ``material``: uint8 (H, W): ``sim.geometry`` material per pixel (0 sky).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from sim import geometry as G
from sim.geometry import Canopy, SceneMesh, build_scene
from sim.texture import dots2, fbm, lod_weight, octave, value3
from sim.world import World

logger = logging.getLogger(__name__)

BANDS = ("GRE", "RED", "REG", "NIR")


class Lens(Protocol):
    """What the renderer needs of a camera: :class:`Intrinsics`, or a band's fisheye (``sim.optics``)."""

    @property
    def width(self) -> int: ...

    @property
    def height(self) -> int: ...

    @property
    def fx(self) -> float: ...

    def ray_directions(self) -> np.ndarray: ...


class RenderError(Exception):
    """A pose or camera that cannot be rendered."""


@dataclass(frozen=True)
class Intrinsics:
    width: int
    height: int
    fx: float
    fy: float
    cx: float  # OpenCV convention
    cy: float
    dist: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)  # k1, k2, p1, p2

    def __post_init__(self) -> None:
        if self.width < 8 or self.height < 8 or self.fx <= 0 or self.fy <= 0:
            raise ValueError(f"bad intrinsics {self}")

    @property
    def model(self) -> str:
        return "PINHOLE" if not any(self.dist) else "OPENCV"

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0, self.cx], [0, self.fy, self.cy], [0, 0, 1]], np.float64)

    @property
    def hfov_deg(self) -> float:
        return 2 * math.degrees(math.atan(self.width / 2 / self.fx))

    @classmethod
    def from_hfov(cls, width: int, height: int, hfov_deg: float,
                  dist: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0),
                  principal_offset: tuple[float, float] = (0.0, 0.0)) -> Intrinsics:
        f = width / 2 / math.tan(math.radians(hfov_deg) / 2)
        return cls(width, height, f, f, (width - 1) / 2 + principal_offset[0], (height - 1) / 2 + principal_offset[1],
                   dist)

    def scaled(self, width: int, height: int) -> Intrinsics:
        sx, sy = width / self.width, height / self.height
        return Intrinsics(width, height, self.fx * sx, self.fy * sy, (self.cx + 0.5) * sx - 0.5,
                          (self.cy + 0.5) * sy - 0.5, self.dist)

    def to_json(self) -> dict[str, Any]:
        """Calibration-file format (COLMAP model names and pixel convention)."""
        params = [self.fx, self.fy, self.cx + 0.5, self.cy + 0.5]
        if self.model == "OPENCV":
            params += list(self.dist)
        return {"model": self.model, "width": self.width, "height": self.height,
                "params": [round(float(p), 6) for p in params], "pixel_convention": "colmap"}

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> Intrinsics:
        model, p = d["model"], [float(v) for v in d["params"]]
        if model == "PINHOLE" and len(p) == 4:
            dist = (0.0, 0.0, 0.0, 0.0)
        elif model == "OPENCV" and len(p) == 8:
            dist = (p[4], p[5], p[6], p[7])
        else:
            raise ValueError(f"unsupported camera model {model!r} with {len(p)} params")
        return cls(int(d["width"]), int(d["height"]), p[0], p[1], p[2] - 0.5, p[3] - 0.5, dist)

    def project(self, pts_cam: np.ndarray) -> np.ndarray:
        """Pixel coordinates (N, 2), OpenCV convention, of camera-frame points (z > 0)."""
        x = pts_cam[:, 0] / pts_cam[:, 2]
        y = pts_cam[:, 1] / pts_cam[:, 2]
        k1, k2, p1, p2 = self.dist
        r2 = x * x + y * y
        radial = 1 + k1 * r2 + k2 * r2 * r2
        xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
        yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
        return np.stack([self.fx * xd + self.cx, self.fy * yd + self.cy], -1)

    def ray_directions(self) -> np.ndarray:
        """(H*W, 3) float32 camera-frame directions with z = 1, row-major pixel order."""
        return _ray_cache(self)


_RAYS: dict[Intrinsics, np.ndarray] = {}


def _ray_cache(intr: Intrinsics) -> np.ndarray:
    if intr not in _RAYS:
        u, v = np.meshgrid(np.arange(intr.width, dtype=np.float64), np.arange(intr.height, dtype=np.float64))
        xd = (u.ravel() - intr.cx) / intr.fx
        yd = (v.ravel() - intr.cy) / intr.fy
        xy = np.stack([xd, yd], -1) if intr.model == "PINHOLE" else _undistort(xd, yd, intr.dist)
        d = np.concatenate([xy, np.ones((len(xy), 1))], -1).astype(np.float32)
        if len(_RAYS) > 8:
            _RAYS.clear()
        _RAYS[intr] = d
    return _RAYS[intr]


def _undistort(xd: np.ndarray, yd: np.ndarray, dist: tuple[float, float, float, float]) -> np.ndarray:
    """Invert the OpenCV (k1, k2, p1, p2) model by fixed-point iteration (converges for mild lenses)."""
    k1, k2, p1, p2 = dist
    x, y = xd.copy(), yd.copy()
    for _ in range(30):
        r2 = x * x + y * y
        radial = 1 + k1 * r2 + k2 * r2 * r2
        x = (xd - (2 * p1 * x * y + p2 * (r2 + 2 * x * x))) / radial
        y = (yd - (p1 * (r2 + 2 * y * y) + 2 * p2 * x * y)) / radial
    return np.stack([x, y], -1)


@dataclass(frozen=True)
class Pose:
    center: np.ndarray  # (3,) absolute
    R_world_to_cam: np.ndarray  # (3, 3)

    def to_json(self) -> dict[str, Any]:
        return {"center": [round(float(v), 5) for v in self.center],
                "R_world_to_cam": [[round(float(v), 9) for v in row] for row in self.R_world_to_cam]}

    def to_cam(self, pts: np.ndarray) -> np.ndarray:
        return (np.asarray(pts, np.float64) - self.center) @ self.R_world_to_cam.T


@dataclass(frozen=True)
class Light:
    """Sun and sky for one frame (relative units, see ``sim.lighting``)."""

    sun_dir: np.ndarray  # unit vector to the sun, world frame
    transmission: float = 1.0
    diffuse: float = 0.18
    shadows: bool = True

    @property
    def horizontal(self) -> float:
        return float(self.transmission * max(self.sun_dir[2], 0.0) + self.diffuse)


@dataclass(frozen=True)
class Material:
    rgb: tuple[tuple[float, float, float], tuple[float, float, float]]  # linear albedo, dark .. light
    bands: tuple[tuple[float, float, float, float], tuple[float, float, float, float]]  # GRE RED REG NIR


# plausible reflectances: leaves dark in red, bright in NIR; bark and soil dark and flat
MATERIALS: dict[int, Material] = {
    G.GROUND: Material(((0.10, 0.07, 0.045), (0.26, 0.19, 0.13)), ((0.08, 0.10, 0.13, 0.17), (0.15, 0.20, 0.24, 0.28))),
    G.BARK: Material(((0.06, 0.045, 0.035), (0.24, 0.19, 0.15)), ((0.05, 0.06, 0.09, 0.12), (0.15, 0.18, 0.21, 0.25))),
    G.YOUNG_BARK: Material(((0.16, 0.11, 0.06), (0.32, 0.24, 0.14)), ((0.12, 0.14, 0.19, 0.25),
                                                                        (0.20, 0.23, 0.27, 0.33))),
    G.CANE: Material(((0.14, 0.08, 0.04), (0.30, 0.19, 0.10)), ((0.10, 0.13, 0.18, 0.24), (0.17, 0.22, 0.27, 0.32))),
    G.SHOOT: Material(((0.06, 0.12, 0.03), (0.14, 0.22, 0.06)), ((0.10, 0.07, 0.28, 0.40), (0.14, 0.10, 0.34, 0.46))),
    G.LEAF: Material(((0.035, 0.09, 0.02), (0.10, 0.21, 0.045)), ((0.08, 0.04, 0.32, 0.46), (0.13, 0.07, 0.40, 0.56))),
    G.POST_WOOD: Material(((0.16, 0.13, 0.10), (0.36, 0.31, 0.25)), ((0.14, 0.17, 0.20, 0.24),
                                                                       (0.26, 0.30, 0.33, 0.37))),
    G.POST_METAL: Material(((0.25, 0.26, 0.27), (0.45, 0.46, 0.47)), ((0.26, 0.27, 0.28, 0.29),
                                                                        (0.42, 0.43, 0.44, 0.45))),
    G.WIRE: Material(((0.35, 0.36, 0.37), (0.55, 0.56, 0.57)), ((0.40, 0.41, 0.42, 0.43), (0.50, 0.51, 0.52, 0.53))),
    G.STAKE: Material(((0.32, 0.25, 0.12), (0.48, 0.39, 0.22)), ((0.30, 0.33, 0.40, 0.45), (0.40, 0.45, 0.50, 0.55))),
    G.TREES: Material(((0.05, 0.07, 0.06), (0.11, 0.14, 0.10)), ((0.05, 0.03, 0.25, 0.35), (0.09, 0.06, 0.33, 0.45))),
}
GRASS = Material(((0.04, 0.09, 0.02), (0.20, 0.28, 0.08)), ((0.07, 0.05, 0.26, 0.36), (0.13, 0.11, 0.33, 0.42)))
_STONE = np.array([0.36, 0.33, 0.29, 0.26, 0.29, 0.31, 0.33], np.float32)  # limestone pebbles
DRY = Material(((0.25, 0.22, 0.12), (0.40, 0.35, 0.20)), ((0.20, 0.24, 0.30, 0.34), (0.28, 0.33, 0.38, 0.42)))
CHLOROTIC = ((0.18, 0.20, 0.04), (0.16, 0.14, 0.28, 0.32))  # what a weak stock's leaves drift towards
_CHLOROTIC = np.array(CHLOROTIC[0] + CHLOROTIC[1], np.float32)
# share of the light a leaf lit from behind lets through, relative to what it reflects (R, G, B, bands)
LEAF_TRANSLUCENCY = np.array([0.25, 0.45, 0.15, 0.45, 0.3, 0.8, 0.9], np.float32)
SUN_RGB = np.array([1.0, 0.97, 0.92], np.float32)
SKY_RGB = np.array([0.80, 0.90, 1.15], np.float32)
_SUN7 = np.concatenate([SUN_RGB, np.ones(4, np.float32)])
_SKY7 = np.concatenate([SKY_RGB, np.ones(4, np.float32)])


@dataclass
class _Hits:
    p: np.ndarray  # (N, 3) float32 local
    n: np.ndarray  # (N, 3) shading normal facing the camera
    face: np.ndarray  # (N, 3) face normal facing the camera
    tri: np.ndarray  # (N,)
    mat: np.ndarray  # (N,)
    footprint: np.ndarray  # metres per pixel at the hit
    ray: np.ndarray  # (N, 3) ray direction (z = 1 in the camera frame)


@dataclass
class Renderer:
    """Ray caster and shader of one world state (one date's canopy)."""

    world: World
    canopy: Canopy = field(default_factory=Canopy)
    rows: list[str] | None = None
    light: Light | None = None
    nthreads: int = 0
    mesh: SceneMesh = field(init=False)

    def __post_init__(self) -> None:
        import open3d as o3d

        self._o3c: Any = o3d.core
        self.origin = np.array([self.world.origin[0], self.world.origin[1], 0.0])
        self.mesh = build_scene(self.world, self.canopy, self.rows)
        self.scene = o3d.t.geometry.RaycastingScene(nthreads=self.nthreads)
        self.scene.add_triangles(self._o3c.Tensor(self.mesh.vertices), self._o3c.Tensor(self.mesh.triangles))
        n_ids = max([s.id for s in self.world.stocks] + [0]) + 1
        self._vigor = np.ones(n_ids, np.float32)
        for s in self.world.stocks:
            self._vigor[s.id] = s.vigor
        r0 = self.world.rows[0]
        self._row_start = (r0.start - self.origin[:2]).astype(np.float64)
        self._row_u = r0.direction
        self._row_n = r0.normal
        self._row_lat = np.array(sorted(float(np.dot(r.start - r0.start, r0.normal)) for r in self.world.rows))
        self._row_len = max(r.length for r in self.world.rows)
        self._spacing = float(np.median(np.diff(self._row_lat))) if len(self._row_lat) > 1 else 2.2
        if self.light is None:
            self.light = Light(np.array([0.35, -0.55, 0.76]) / np.linalg.norm([0.35, -0.55, 0.76]))
        logger.info("renderer: %d triangles", self.mesh.n_triangles)

    # -- public -------------------------------------------------------------------------------------------
    def render(self, pose: Pose, intrinsics: Lens, *, light: Light | None = None,
               row_poses: list[Pose] | None = None, exposure: float | None = None) -> dict[str, Any]:
        """Render one frame; ``row_poses`` (one per image row) gives a rolling-shutter exposure."""
        light = light or self.light
        assert light is not None
        h, w = intrinsics.height, intrinsics.width
        d_cam = intrinsics.ray_directions()
        rays = np.empty((h * w, 6), np.float32)
        if row_poses is None:
            r = pose.R_world_to_cam.astype(np.float32)
            for i in range(3):  # d_world = R^T d_cam, written out (numpy's small matmul is slow)
                rays[:, 3 + i] = d_cam[:, 0] * r[0, i] + d_cam[:, 1] * r[1, i] + d_cam[:, 2] * r[2, i]
            rays[:, :3] = (pose.center - self.origin).astype(np.float32)
        else:
            if len(row_poses) != h:
                raise RenderError(f"rolling shutter needs {h} row poses, got {len(row_poses)}")
            Rs = np.stack([p.R_world_to_cam for p in row_poses]).astype(np.float32)
            rays[:, 3:] = np.einsum("hji,hwj->hwi", Rs, d_cam.reshape(h, w, 3)).reshape(-1, 3)
            cs = np.stack([p.center - self.origin for p in row_poses]).astype(np.float32)
            rays[:, :3] = np.repeat(cs, w, axis=0)
        res = self.scene.cast_rays(self._o3c.Tensor(rays), nthreads=self.nthreads)
        t = res["t_hit"].numpy()
        hit = np.isfinite(t)
        idx = np.flatnonzero(hit)
        tri = res["primitive_ids"].numpy()[idx].astype(np.int64)
        hits = self._hits(rays[idx], t[idx], tri, res["primitive_uvs"].numpy()[idx],
                          res["primitive_normals"].numpy()[idx], intrinsics)
        radiance = self._albedo(hits)  # (7, N): R G B GRE RED REG NIR
        radiance *= self._irradiance(hits, light)
        out = np.empty((7, h * w), np.float32)
        out[:, idx] = radiance
        sky = np.flatnonzero(~hit)
        if len(sky):
            out[:, sky] = self._sky(rays[sky, 3:], light)

        gain = exposure if exposure is not None else 1.6 / max(light.horizontal, 1e-3)
        rgb = _srgb(out[:3] * np.float32(gain))
        ids = np.zeros(h * w, np.int32)
        ids[idx] = self.mesh.stock[tri]
        material = np.zeros(h * w, np.uint8)
        material[idx] = hits.mat
        zcam = np.full(h * w, np.inf, np.float32)
        zcam[idx] = t[idx]  # directions have z = 1 in the (row's) camera frame: t is the z-depth
        return {
            "rgb": np.ascontiguousarray(rgb.reshape(3, h, w).transpose(1, 2, 0)),
            "bands": {b: out[3 + i].reshape(h, w) for i, b in enumerate(BANDS)},
            "ids": ids.reshape(h, w),
            "depth": zcam.reshape(h, w),
            "material": material.reshape(h, w),
            "exposure": gain,
        }

    # -- internals ----------------------------------------------------------------------------------------
    def _hits(self, rays: np.ndarray, t: np.ndarray, tri: np.ndarray, uv: np.ndarray, face: np.ndarray,
              intr: Lens) -> _Hits:
        d = rays[:, 3:]
        p = rays[:, :3] + t[:, None] * d
        mat = self.mesh.material[tri]
        n = face.copy()
        # smooth shading where facets would show (tubes); ground, leaves and the treeline stay flat
        sm = np.flatnonzero(~np.isin(mat, (G.GROUND, G.LEAF, G.TREES)))
        if len(sm):
            vn = self.mesh.normals[self.mesh.triangles[tri[sm]]]  # (M, 3, 3)
            b1 = uv[sm, 0:1]
            b2 = uv[sm, 1:2]
            ns = vn[:, 0] * (1 - b1 - b2) + vn[:, 1] * b1 + vn[:, 2] * b2
            n[sm] = ns / np.maximum(np.linalg.norm(ns, axis=1, keepdims=True), 1e-9)
        flip = np.einsum("ij,ij->i", face, d) > 0
        face[flip] *= -1
        n[flip] *= -1
        dn = np.linalg.norm(d, axis=1)
        cos_i = np.abs(np.einsum("ij,ij->i", face, d)) / dn
        footprint = (t * dn / np.float32(intr.fx) / np.maximum(cos_i, np.float32(0.25))).astype(np.float32)
        return _Hits(p, n, face, tri, mat, footprint, d)

    def _albedo(self, h: _Hits) -> np.ndarray:
        out = np.empty((7, len(h.tri)), np.float32)
        for m in np.unique(h.mat):
            sel = np.flatnonzero(h.mat == m)
            p, fp = h.p[sel], h.footprint[sel]
            if m == G.GROUND:
                out[:, sel] = self._ground(p, fp)
                continue
            mat = MATERIALS[int(m)]
            var = self.mesh.variant[h.tri[sel]]
            if m in (G.BARK, G.YOUNG_BARK):
                t = fbm(p, (9.0, 27.0, 80.0, 230.0), 11, footprint=fp, stretch=(1.0, 1.0, 0.3), gain=0.85)
                fiss = value3(p[:, 0] * 160.0, p[:, 1] * 160.0, p[:, 2] * 25.0, 12)
                t = 0.5 + 1.4 * (t - 0.5)
                t = t * np.where(fiss < 0.32, 0.45, 1.0).astype(np.float32)
            elif m == G.LEAF:
                t = 0.7 * var + 0.3 * fbm(p, (40.0, 120.0, 320.0), 21, footprint=fp)
            elif m in (G.SHOOT, G.CANE, G.STAKE):
                t = 0.5 * var + 0.5 * fbm(p, (60.0, 200.0), 31, footprint=fp)
            elif m == G.POST_WOOD:
                t = 0.3 * var + 0.7 * fbm(p, (12.0, 40.0, 140.0, 400.0), 41, footprint=fp, stretch=(1, 1, 0.12))
            elif m == G.POST_METAL:
                t = 0.5 * var + 0.5 * fbm(p, (20.0, 90.0, 300.0), 51, footprint=fp)
            elif m == G.TREES:
                t = fbm(p, (0.4, 1.5, 6.0, 20.0), 61, footprint=fp)
            else:
                t = np.full(len(sel), 0.5, np.float32)
            a = _lerp(mat, np.clip(t, 0.0, 1.0))
            if m in (G.LEAF, G.SHOOT):
                owner = np.minimum(self.mesh.owner[h.tri[sel]], len(self._vigor) - 1)
                weak = np.clip((1.0 - self._vigor[owner]) * 1.2, 0.0, 1.0)
                a += (_CHLOROTIC[:, None] - a) * weak[None, :]
            out[:, sel] = a
        return out

    def _ground(self, p: np.ndarray, fp: np.ndarray) -> np.ndarray:
        """Bare soil under the rows and in the wheel tracks, grass between, dry patches; all from (x, y)."""
        rel = p[:, :2].astype(np.float64) - self._row_start
        along = rel @ self._row_u
        lat = rel @ self._row_n
        rows = self._row_lat
        k = np.clip(np.searchsorted(rows, lat), 1, max(1, len(rows) - 1))
        dist = np.abs(lat - rows[0]) if len(rows) == 1 else np.minimum(np.abs(lat - rows[k - 1]), np.abs(lat - rows[k]))
        inside = (along > -1.0) & (along < self._row_len + 1.0) & (lat > rows[0] - 1.2) & (lat < rows[-1] + 1.2)
        # one set of octaves serves soil, grass, edges and pebbles
        freqs = (1.3, 4.1, 12.5, 38.0, 115.0, 340.0)
        oct_ = []
        for i, f in enumerate(freqs):
            wgt = lod_weight(fp, f)
            live = np.flatnonzero(wgt > 0)
            v = np.full(len(p), 0.5, np.float32)
            if len(live) == len(p):
                v = octave(p, f, 81, dims=2, k=i)
            elif len(live):
                v[live] = octave(p[live], f, 81, dims=2, k=i)
            v -= np.float32(0.5)
            v *= wgt
            oct_.append(v)
        # colour from the coarse octaves; clods, stones and tufts (1-8 cm) from the middle ones, which SIFT
        # sees at any working resolution; crumbs and blades from the fine ones
        soil_t = _weighted(oct_[:3], 0.6)
        grass_t = _weighted(oct_[:3], 0.8)
        mid = oct_[2] * 0.7 + oct_[3]
        fine = oct_[4] * 0.8 + oct_[5]
        edge = oct_[1] + 0.5 * oct_[2]
        grass_w = _smooth((dist + 0.35 * edge - 0.28) / 0.22)
        tyre = np.abs(dist - 0.55) < 0.15 + 0.1 * edge
        grass_w = np.where(tyre, grass_w * 0.35, grass_w)
        grass_w = np.where(inside, grass_w, 1.0).astype(np.float32)
        soil = _lerp(MATERIALS[G.GROUND], np.clip(soil_t, 0, 1))
        soil *= np.clip(1.0 + 0.6 * mid + 1.1 * fine, 0.55, 1.5)[None, :]
        # pebbles and clods: soft-edged blobs one to a few centimetres across
        stone = np.maximum(dots2(p, 0.05, 83, density=0.4, radius=0.33, footprint=fp),
                           dots2(p, 0.016, 84, density=0.45, radius=0.3, footprint=fp)) * np.float32(0.85)
        soil += (_STONE[:, None] * (np.float32(0.8) + np.float32(0.8) * fine[None, :]) - soil) * stone[None, :]
        soil *= (np.float32(1.0) - np.float32(0.25) * _smooth((-mid - 0.25) / 0.1))[None, :]
        soil *= (np.float32(1.0) - np.float32(0.45) * dots2(p, 0.03, 85, density=0.35, radius=0.35,
                                                             footprint=fp))[None, :]
        grass = _lerp(GRASS, np.clip(grass_t, 0, 1))
        dry_w = np.clip((octave(p, 0.35, 92, dims=2) + oct_[0] - 0.6) * 2.5, 0, 1).astype(np.float32)
        grass += (_lerp(DRY, np.clip(grass_t, 0, 1)) - grass) * dry_w[None, :]
        grass *= np.clip(1.0 + 1.3 * mid + 1.5 * fine, 0.35, 1.6)[None, :]
        gw = grass_w * np.clip(0.55 + 1.2 * (grass_t - 0.5) + 1.2 * mid, 0, 1)
        grass -= soil
        grass *= gw[None, :]
        grass += soil
        return grass

    def _irradiance(self, h: _Hits, light: Light) -> np.ndarray:
        """(7, N) irradiance per channel: sun (with shadow rays) + sky + light through back-lit leaves."""
        sun = light.sun_dir.astype(np.float32)
        ndl = h.n @ sun
        fdl = h.face @ sun
        leafy = (h.mat == G.LEAF) | (h.mat == G.TREES)
        front = (ndl > 0) & (fdl > -0.05)
        back = leafy & (fdl < 0)
        lit = front | back
        if light.shadows and light.sun_dir[2] > 0 and lit.any():
            # one shadow ray per hit (cheaper than gathering the lit ones), leaving from the lit side
            side = np.where(back, np.float32(-0.003), np.float32(0.003))
            rays = np.empty((len(ndl), 6), np.float32)
            for i in range(3):
                rays[:, i] = h.face[:, i] * side + h.p[:, i] + sun[i] * np.float32(0.002)
            rays[:, 3:] = sun
            occ = self.scene.test_occlusions(self._o3c.Tensor(rays), nthreads=self.nthreads).numpy()
            lit &= ~occ
        tr = np.float32(light.transmission)
        direct = np.where(lit & front, ndl, np.float32(0.0)) * tr
        through = np.where(lit & back, -fdl, np.float32(0.0)) * tr
        amb = (np.float32(0.55) + np.float32(0.45) * h.n[:, 2]) * np.float32(light.diffuse)
        e = _SUN7[:, None] * direct[None, :]
        e += _SKY7[:, None] * amb[None, :]
        e += LEAF_TRANSLUCENCY[:, None] * through[None, :]
        return e

    def _sky(self, d: np.ndarray, light: Light) -> np.ndarray:
        """(7, M) sky radiance: horizon-to-zenith gradient and clouds, fixed per direction (at infinity)."""
        dn = d / np.linalg.norm(d, axis=1, keepdims=True)
        g = np.clip(dn[:, 2] / 0.5, 0, 1)[None, :]
        horizon = np.array([0.72, 0.78, 0.86, 0.10, 0.07, 0.055, 0.045], np.float32)[:, None]
        zenith = np.array([0.28, 0.42, 0.78, 0.10, 0.07, 0.055, 0.045], np.float32)[:, None]
        q = dn[:, :2] / np.maximum(dn[:, 2:3], 0.05)
        cloud = np.clip((fbm(np.concatenate([q, np.zeros((len(q), 1))], 1).astype(np.float32), (0.8, 2.1, 5.3),
                             7, dims=2) - 0.52) * 3.0, 0, 1)[None, :]
        c = horizon + (zenith - horizon) * g
        c += (np.array([0.92, 0.92, 0.92, 0.32, 0.32, 0.32, 0.32], np.float32)[:, None] - c) * cloud
        return (c * np.float32(0.45 + 0.5 * light.horizontal)).astype(np.float32)


def _lerp(mat: Material, t: np.ndarray) -> np.ndarray:
    """(7, N) albedo between a material's dark and light ends."""
    lo = np.array(mat.rgb[0] + mat.bands[0], np.float32)[:, None]
    hi = np.array(mat.rgb[1] + mat.bands[1], np.float32)[:, None]
    return lo + (hi - lo) * t.astype(np.float32)[None, :]


def _weighted(octaves: list[np.ndarray], gain: float) -> np.ndarray:
    total = np.zeros_like(octaves[0])
    amp, norm = 1.0, 0.0
    for v in octaves:
        total += np.float32(amp) * v
        norm += amp
        amp *= gain
    return np.float32(0.5) + total / np.float32(norm * 0.6)


def _smooth(x: np.ndarray) -> np.ndarray:
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3 - 2 * x)


def _srgb_lut(n: int = 8192) -> np.ndarray:
    x = (np.arange(n) + 0.5) / n
    s = np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)
    return np.round(s * 255.0).astype(np.uint8)


_SRGB = _srgb_lut()


def _srgb(lin: np.ndarray) -> np.ndarray:
    """Linear [0, 1] to 8-bit sRGB through a 13-bit table (a pow per pixel costs more than the shading)."""
    idx = lin * np.float32(len(_SRGB))
    np.clip(idx, 0, len(_SRGB) - 1, out=idx)
    return _SRGB[idx.astype(np.int32)]
