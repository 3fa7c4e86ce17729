"""GNSS error models for the virtual receiver: what a position fix gets wrong, reproducibly.

An :class:`ErrorModel` is seeded and a pure function of time: ``offset(t_s)`` gives the same metres for the
same ``t_s`` whatever the order of calls, so a pass rendered twice, or read by two helpers, agrees. The
offset is a constant bias plus a slow random walk (a mean-reverting Gauss-Markov process, so a metric
receiver wanders by about ``walk_m`` but never away) plus white noise per epoch. ``available(t_s)`` is False
inside dropouts (no fix is written there).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

EARTH_RADIUS_M = 6_378_137.0
_WALK_STEP_S = 1.0  # grid of the random walk; linear interpolation between knots


@dataclass
class ErrorModel:
    """A receiver grade: bias + walk + noise (metres, east/north/up), reported sigmas, fix quality, dropouts."""

    seed: int
    quality: int  # GGA quality written while available: 4 RTK fixed, 5 float, 2 DGPS, 1 GPS
    bias_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    walk_m: float = 0.0  # stationary std of the random walk (horizontal; vertical x1.5)
    walk_tau_s: float = 60.0  # correlation time of the walk
    noise_m: float = 0.0  # white noise std per epoch (horizontal; vertical x1.5)
    reported_sigma_m: tuple[float, float, float] | None = None  # GST sigmas; None = from the model
    dropouts: Sequence[tuple[float, float]] = ()  # [start, end) intervals in seconds without a fix
    _walk: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)), init=False, repr=False)
    _walk_rng: np.random.Generator | None = field(default=None, init=False, repr=False)

    def __post_init__(self) -> None:
        if self.walk_m < 0 or self.noise_m < 0 or self.walk_tau_s <= 0:
            raise ValueError("walk_m and noise_m must be >= 0 and walk_tau_s > 0")
        for start, end in self.dropouts:
            if end < start:
                raise ValueError(f"dropout ends before it starts: {(start, end)}")

    # -- the public face --------------------------------------------------------------------------------
    def offset(self, t_s: float) -> tuple[float, float, float]:
        """Error (east, north, up) in metres at ``t_s`` seconds from the start of the pass."""
        walk = self._walk_at(t_s)
        noise = self._noise_at(t_s)
        de, dn, du = (self.bias_m[i] + walk[i] + noise[i] for i in range(3))
        return float(de), float(dn), float(du)

    def sigma(self) -> tuple[float, float, float]:
        """The 1-sigma errors the receiver reports in GST (latitude, longitude, altitude), metres."""
        if self.reported_sigma_m is not None:
            return self.reported_sigma_m
        bias_h = math.hypot(self.bias_m[0], self.bias_m[1]) / math.sqrt(2.0)
        h = math.sqrt(bias_h**2 + self.walk_m**2 + self.noise_m**2)
        v = math.sqrt(self.bias_m[2] ** 2 + (1.5 * self.walk_m) ** 2 + (1.5 * self.noise_m) ** 2)
        return h, h, v

    def available(self, t_s: float) -> bool:
        """False inside a dropout."""
        return not any(start <= t_s < end for start, end in self.dropouts)

    def apply(self, lat: float, lon: float, alt: float, t_s: float) -> tuple[float, float, float]:
        """The true position moved by :meth:`offset` (small-offset local tangent plane)."""
        de, dn, du = self.offset(t_s)
        dlat = math.degrees(dn / EARTH_RADIUS_M)
        dlon = math.degrees(de / (EARTH_RADIUS_M * math.cos(math.radians(lat))))
        return lat + dlat, lon + dlon, alt + du

    # -- the random parts, reproducible per time --------------------------------------------------------
    def _walk_at(self, t_s: float) -> np.ndarray:
        if self.walk_m == 0.0:
            return np.zeros(3)
        x = max(t_s, 0.0) / _WALK_STEP_S
        k = int(x)
        self._extend_walk(k + 2)
        frac = x - k
        return (1.0 - frac) * self._walk[k] + frac * self._walk[k + 1]

    def _extend_walk(self, n: int) -> None:
        """Grow the walk's knots to at least ``n`` (always in order, so a seed gives one walk)."""
        have = len(self._walk)
        if have >= n:
            return
        if self._walk_rng is None:
            self._walk_rng = np.random.default_rng([self.seed, 1])
        scale = self.walk_m * np.array([1.0, 1.0, 1.5])
        a = math.exp(-_WALK_STEP_S / self.walk_tau_s)
        target = max(n, 2 * have, 64)
        knots = np.empty((target, 3))
        knots[:have] = self._walk
        if have == 0:
            knots[0] = self._walk_rng.normal(0.0, 1.0, 3) * scale  # start in the stationary distribution
            have = 1
        steps = self._walk_rng.normal(0.0, 1.0, (target - have, 3)) * scale * math.sqrt(1.0 - a * a)
        for i in range(have, target):
            knots[i] = a * knots[i - 1] + steps[i - have]
        self._walk = knots

    def _noise_at(self, t_s: float) -> np.ndarray:
        if self.noise_m == 0.0:
            return np.zeros(3)
        key = int(round(t_s * 1000.0)) + (1 << 40)  # per millisecond; offset keeps negative times valid
        rng = np.random.default_rng([self.seed, 2, key])
        return rng.normal(0.0, 1.0, 3) * self.noise_m * np.array([1.0, 1.0, 1.5])


def rtk(seed: int, *, noise_m: float = 0.01, dropouts: Sequence[tuple[float, float]] = ()) -> ErrorModel:
    """RTK fixed (quality 4): about 2 cm, no bias, a few millimetres of slow wander."""
    return ErrorModel(
        seed=seed,
        quality=4,
        walk_m=0.005,
        walk_tau_s=30.0,
        noise_m=noise_m,
        reported_sigma_m=(0.014, 0.014, 0.025),
        dropouts=dropouts,
    )


def metric(
    seed: int,
    bias_m: float = 2.0,
    walk: float = 1.0,
    *,
    walk_tau_s: float = 120.0,
    noise_m: float = 0.05,
    dgps: bool = False,
    dropouts: Sequence[tuple[float, float]] = (),
) -> ErrorModel:
    """A metric receiver (quality 1, or 2 with ``dgps``): a ``bias_m`` bias in a seeded horizontal direction,
    a random walk of about ``walk`` metres with ``walk_tau_s`` correlation, and ``noise_m`` per epoch."""
    if bias_m < 0 or walk < 0:
        raise ValueError("bias_m and walk must be >= 0")
    rng = np.random.default_rng([seed, 0])
    heading = rng.uniform(0.0, 2.0 * math.pi)
    bias = (bias_m * math.sin(heading), bias_m * math.cos(heading), bias_m * float(rng.uniform(-1.5, 1.5)))
    return ErrorModel(
        seed=seed,
        quality=2 if dgps else 1,
        bias_m=bias,
        walk_m=walk,
        walk_tau_s=walk_tau_s,
        noise_m=noise_m,
        dropouts=dropouts,
    )


def random_dropouts(
    seed: int, duration_s: float, *, per_minute: float = 0.5, mean_s: float = 2.0
) -> list[tuple[float, float]]:
    """Seeded dropout intervals over ``[0, duration_s)``: Poisson starts, exponential lengths."""
    rng = np.random.default_rng([seed, 3])
    out: list[tuple[float, float]] = []
    t = 0.0
    rate = per_minute / 60.0
    while rate > 0:
        t += float(rng.exponential(1.0 / rate))
        if t >= duration_s:
            break
        length = float(rng.exponential(mean_s))
        out.append((t, min(t + length, duration_s)))
        t += length
    return out
