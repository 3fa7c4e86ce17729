"""Labelled synthetic-vineyard images for training and evaluating the stock-segmentation model.

Two sources, both writing the labelled part of the pass-folder layout (``images/*_RGB.JPG``,
``masks/<name>.png`` 255 = stock, ``ids/<name>.png`` uint16 stock id, 0 = none):

- ``render_passes``: real passes through ``sim.acquire.render_pass`` (what the tractor would record), the
  held-out evaluation sets.
- ``render_varied``: frames straight from ``sim.render.Renderer`` with everything the appliance meets
  drawn at random per frame and per world: camera distance, height, pitch, yaw and roll, field of view,
  sun elevation and azimuth, cloud (direct/diffuse share), canopy leaf-on (any density) or leaf-off,
  stock kinds (more pairs than a real plot, they are the hard case), ground relief and slope. Broader
  than one pass, so a model trained on it does not learn one camera mount.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path

import numpy as np

logger = logging.getLogger(__name__)

Log = Callable[[str], None]


def parse_seeds(text: str) -> list[int]:
    """'1-6' -> [1..6]; '1,3,9' -> [1, 3, 9]; '1-3,7' -> [1, 2, 3, 7]."""
    out: list[int] = []
    for part in text.split(","):
        part = part.strip()
        if not part:
            continue
        if "-" in part:
            a, b = part.split("-", 1)
            out += list(range(int(a), int(b) + 1))
        else:
            out.append(int(part))
    if not out:
        raise ValueError(f"no seeds in {text!r}")
    return out


def render_passes(out: Path, seeds: Iterable[int], *, width: int = 640, height: int = 480, spacing_m: float = 0.7,
                  kinds: Iterable[str] = ("reference",), length_m: float = 30.0,
                  log: Log | None = None) -> Iterator[Path]:  # fmt: skip
    """``sim.acquire`` passes along the middle row of a fresh 3-row world per seed, one per kind
    (``reference``: leaf-on 0.55, morning; ``target``: the world mutated, leaf-on 0.9, midday, clouds),
    under ``out/seed_<n>_<kind>``."""
    from sim.acquire import render_pass
    from sim.world import WorldParams, generate_world

    for seed in seeds:
        world = generate_world(WorldParams(seed=seed, rows=3, length_m=length_m))
        for kind in kinds:
            folder = out / f"seed_{seed}_{kind}"
            if log:
                log(f"rendering the {kind} pass of seed {seed} into {folder}")
            yield render_pass(world, world.rows[len(world.rows) // 2].name, kind, seed, folder, width=width,
                              height=height, spacing_m=spacing_m)  # fmt: skip


def _look_at_row(center: np.ndarray, forward: np.ndarray, pitch_deg: float, roll_deg: float) -> np.ndarray:
    """R_world_to_cam (OpenCV axes) looking along ``forward`` (horizontal), pitched down by pitch, rolled."""
    up = np.array([0.0, 0.0, 1.0])
    f = forward / np.linalg.norm(forward)
    p = math.radians(pitch_deg)
    z = f * math.cos(p) - up * math.sin(p)  # pitch > 0 looks down
    x = np.cross(z, up)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    r = math.radians(roll_deg)
    xr = x * math.cos(r) + y * math.sin(r)
    yr = np.cross(z, xr)
    return np.stack([xr, yr, z])


def render_varied(out: Path, seed: int, frames: int, *, width: int = 640, height: int = 480,
                  log: Log | None = None) -> Path:  # fmt: skip
    """``frames`` randomised labelled frames of one random world (seed) under ``out``."""
    import cv2

    from sim.geometry import Canopy
    from sim.render import Intrinsics, Light, Pose, Renderer
    from sim.world import WorldParams, generate_world

    rng = np.random.default_rng([seed, 0xDE7EC7])
    params = WorldParams(
        seed=seed, rows=3, length_m=24.0, pair_rate=float(rng.uniform(0.05, 0.2)),
        young_rate=float(rng.uniform(0.03, 0.12)), gap_rate=float(rng.uniform(0.02, 0.1)),
        stock_spacing_m=float(rng.uniform(0.9, 1.4)), row_spacing_m=float(rng.uniform(1.8, 2.8)),
        relief_m=float(rng.uniform(0.0, 0.25)), slope=(float(rng.normal(0, 0.05)), float(rng.normal(0, 0.05))),
    )  # fmt: skip
    world = generate_world(params)
    leaf_off = rng.random() < 0.4
    canopy = Canopy(
        state="leaf-off" if leaf_off else "leaf-on", density=float(rng.uniform(0.2, 1.0)), seed=seed
    )
    renderer = Renderer(world, canopy=canopy, nthreads=0)
    row = world.rows[len(world.rows) // 2]
    u, n = np.asarray(row.direction, float), np.asarray(row.normal, float)
    for sub in ("images", "masks", "ids"):
        (out / sub).mkdir(parents=True, exist_ok=True)
    for i in range(frames):
        side = 1.0 if rng.random() < 0.5 else -1.0
        along = float(rng.uniform(2.0, row.length - 2.0))
        dist = float(rng.uniform(0.8, 1.7))
        cam_h = float(rng.uniform(0.35, 1.2))
        foot = np.asarray(row.start, float) + along * u
        gz = float(world.ground_height(foot[0] + side * dist * n[0], foot[1] + side * dist * n[1]))
        center = np.array([foot[0] + side * dist * n[0], foot[1] + side * dist * n[1], gz + cam_h])
        yaw = math.radians(float(rng.normal(0, 8)))
        fwd = -side * np.array([n[0], n[1], 0.0])
        fwd = np.array(
            [
                fwd[0] * math.cos(yaw) - fwd[1] * math.sin(yaw),
                fwd[0] * math.sin(yaw) + fwd[1] * math.cos(yaw),
                0.0,
            ]
        )
        R = _look_at_row(center, fwd, float(rng.uniform(-12, 22)) if cam_h > 0.7 else float(rng.uniform(-15, 12)),
                         float(rng.normal(0, 3)))  # fmt: skip
        elev = math.radians(float(rng.uniform(10, 70)))
        az = float(rng.uniform(0, 2 * math.pi))
        sun = np.array([math.cos(elev) * math.cos(az), math.cos(elev) * math.sin(az), math.sin(elev)])
        cloud = float(rng.uniform(0, 1))
        light = Light(sun, transmission=1.0 - 0.8 * cloud, diffuse=0.12 + 0.35 * cloud, shadows=cloud < 0.8)
        intr = Intrinsics.from_hfov(width, height, float(rng.uniform(58, 70)))
        frame = renderer.render(Pose(center, R), intr, light=light, exposure=None)
        name = f"IMG_{seed:06d}_000000_{i:04d}_RGB.JPG"
        rgb = frame["rgb"]
        ids = frame["ids"].astype(np.uint16)
        cv2.imwrite(
            str(out / "images" / name), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 92]
        )
        cv2.imwrite(str(out / "masks" / f"{name}.png"), np.where(ids > 0, 255, 0).astype(np.uint8))
        cv2.imwrite(str(out / "ids" / f"{name}.png"), ids)
    if log:
        log(f"seed {seed}: {frames} frames ({canopy.state}, density {canopy.density:.2f}) in {out}")
    return out
