"""Sunlight for a pass: where the sun is, passing clouds, and what the Sequoia's sunshine sensor counts.

Units: the renderer works in *relative irradiance*, 1.0 being the clear-sky direct beam on a surface facing
the sun. ``transmission(t)`` (0..1) is the share of the direct beam that passes the clouds at time ``t``;
the diffuse sky adds ``diffuse(t)``. A horizontal sensor receives ``E_h = T sin(elev) + D``. In each band
the absolute irradiance is ``E0[band] * E_h`` W/m2/nm and a Lambertian surface of reflectance rho that
receives relative irradiance ``e`` has radiance ``rho * e * E0[band] / pi``.
"""

from __future__ import annotations

import datetime as dt
import math
from dataclasses import dataclass

import numpy as np

BANDS = ("GRE", "RED", "REG", "NIR")
# clear-sky direct-normal spectral irradiance at the ground, W/m2/nm, roughly per band centre
E0 = {"GRE": 1.45, "RED": 1.38, "REG": 1.22, "NIR": 1.10}
CENTRAL_NM = {"GRE": 550, "RED": 660, "REG": 735, "NIR": 790}
FWHM_NM = {"GRE": 40, "RED": 40, "REG": 10, "NIR": 40}
GAINS = (1.0, 2.0, 4.0, 8.0, 16.0)  # sunshine sensor gain per gain index
SUNSHINE_K = 50.0  # counts per (W/m2/nm) per ms at gain 1 (simulated sensor)


def sun_position(when: dt.datetime, lat_deg: float, lon_deg: float) -> tuple[float, float]:
    """(azimuth from north clockwise, elevation) in degrees (NOAA low-precision formulas, ~0.5 deg)."""
    if when.tzinfo is None:
        raise ValueError("time must be timezone-aware")
    t = when.astimezone(dt.UTC)
    doy = t.timetuple().tm_yday
    hour = t.hour + t.minute / 60 + t.second / 3600
    g = 2 * math.pi / 365 * (doy - 1 + (hour - 12) / 24)
    eqt = 229.18 * (0.000075 + 0.001868 * math.cos(g) - 0.032077 * math.sin(g) - 0.014615 * math.cos(2 * g)
                    - 0.040849 * math.sin(2 * g))
    decl = (0.006918 - 0.399912 * math.cos(g) + 0.070257 * math.sin(g) - 0.006758 * math.cos(2 * g)
            + 0.000907 * math.sin(2 * g) - 0.002697 * math.cos(3 * g) + 0.00148 * math.sin(3 * g))
    tst = hour * 60 + eqt + 4 * lon_deg
    ha = math.radians(tst / 4 - 180)
    lat = math.radians(lat_deg)
    cos_zen = math.sin(lat) * math.sin(decl) + math.cos(lat) * math.cos(decl) * math.cos(ha)
    zen = math.acos(max(-1.0, min(1.0, cos_zen)))
    az = math.degrees(math.atan2(math.sin(ha), math.cos(ha) * math.sin(lat) - math.tan(decl) * math.cos(lat))) + 180
    return az % 360.0, 90.0 - math.degrees(zen)


def sun_vector(azimuth_deg: float, elevation_deg: float, grid_convergence_deg: float = 0.0) -> np.ndarray:
    """Unit vector to the sun in the projected frame (x east, y north, z up)."""
    az = math.radians(azimuth_deg - grid_convergence_deg)
    el = math.radians(elevation_deg)
    return np.array([math.sin(az) * math.cos(el), math.cos(az) * math.cos(el), math.sin(el)])


@dataclass(frozen=True)
class Sky:
    """Clouds over a pass: seeded, a pure function of time."""

    cover: float = 0.2  # 0 clear .. 1 overcast: how often clouds hide the sun
    opacity: float = 0.75  # share of the direct beam a cloud removes
    period_s: float = 40.0  # typical time a cloud shadow takes to pass
    diffuse_clear: float = 0.18
    seed: int = 0

    def __post_init__(self) -> None:
        if not 0.0 <= self.cover <= 1.0 or not 0.0 <= self.opacity <= 1.0 or self.period_s <= 0:
            raise ValueError("cover and opacity must be in [0, 1], period_s > 0")

    def transmission(self, t_s: float | np.ndarray) -> np.ndarray:
        """Share of the direct beam reaching the ground at ``t_s``."""
        t = np.asarray(t_s, dtype=np.float64) / self.period_s
        rng = np.random.default_rng([self.seed, 0xC10D])
        ph = rng.uniform(0, 2 * math.pi, 4)
        fr = np.array([1.0, 1.93, 3.71, 0.47])
        s = sum(np.sin(2 * math.pi * f * t + p) / (1 + i) for i, (f, p) in enumerate(zip(fr, ph, strict=True)))
        s = s / 2.08  # about [-1, 1]
        threshold = 1.0 - 2.0 * self.cover  # cover 0 -> never, 1 -> always
        shade = np.clip((s - threshold) / 0.25 + 0.5, 0.0, 1.0)
        shade = shade * shade * (3 - 2 * shade)
        return 1.0 - self.opacity * shade

    def diffuse(self, t_s: float | np.ndarray) -> np.ndarray:
        """Diffuse sky irradiance (relative units); clouds scatter part of what they take from the beam."""
        return self.diffuse_clear + 0.35 * (1.0 - self.transmission(t_s))


def horizontal_irradiance(sky: Sky, t_s: float, elevation_deg: float) -> float:
    """``E_h``: what a level sensor receives, relative units."""
    return float(sky.transmission(t_s) * math.sin(math.radians(max(elevation_deg, 0.0))) + sky.diffuse(t_s))


def sunshine_counts(e_band: float, gain_index: int, integration_ms: float, rng: np.random.Generator) -> tuple[int,
                                                                                                           int]:
    """Raw (CH0, CH1) counts of one sunshine channel under ``e_band`` W/m2/nm (linear, no black level).

    CH1 is simulated as a second, less sensitive photodiode (the real channel's meaning is undocumented).
    """
    c0 = SUNSHINE_K * GAINS[gain_index] * integration_ms * e_band
    c0 *= 1.0 + rng.normal(0.0, 0.004)
    c1 = 0.37 * c0 * (1.0 + rng.normal(0.0, 0.004))
    return int(max(0, round(c0))), int(max(0, round(c1)))


def pick_gain(e_band: float, integration_ms: float, limit: int = 60_000) -> int:
    """Highest gain index whose CH0 count stays under ``limit``."""
    for k in range(len(GAINS) - 1, -1, -1):
        if SUNSHINE_K * GAINS[k] * integration_ms * e_band < limit:
            return k
    return 0
