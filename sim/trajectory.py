"""The tractor's pass along a row: speed profile, path, attitude, camera vibration, trigger times.

A :class:`Trajectory` is sampled at 100 Hz and interpolated: position, attitude and speed are pure functions
of time ``t`` (seconds from the start of the pass), so the same pass can be rendered, logged as NMEA and
replayed through the virtual devices and agree everywhere.

- Speed: the tractor starts at rest ``lead_in_m`` before the row, accelerates (``accel_mps2``) to a cruise
  speed that wanders by ``speed_jitter``, brakes (``decel_mps2``) for ``stops`` random stops of a few seconds
  each, and brakes to rest ``lead_out_m`` past the row end.
- Path: parallel to the row at ``distance_m`` (camera to row line), wandering by ``wander_m`` with the
  steering; the camera stays ``height_m`` above the ground under it.
- Attitude: the tractor rolls and pitches with the ground under its wheels (track 1.2 m, wheelbase 2 m);
  the camera looks at the row, level, tilted down by ``pitch_deg``; the mount vibrates (a few sinusoids of
  5-15 Hz, ``vibration_deg`` and ``vibration_mm``, scaled by speed).
- Triggers: :meth:`Trajectory.trigger_times` gives the times at which the camera has travelled each
  multiple of ``spacing_m`` along its real (wandering) path, between two along-row coordinates.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from sim.world import Row, World

DT = 0.01


@dataclass(frozen=True)
class DriveParams:
    cruise_mps: float = 1.4
    speed_jitter: float = 0.12
    accel_mps2: float = 0.35
    decel_mps2: float = 0.6
    stops: int = 1
    stop_s: tuple[float, float] = (2.0, 5.0)
    lead_in_m: float = 3.0
    lead_out_m: float = 2.5
    distance_m: float = 1.5
    height_m: float = 1.1
    pitch_deg: float = 15.0
    side: int = -1  # -1: the tractor drives on the row's right (-normal) side, +1 on its left
    reverse: bool = False  # drive from the row's end to its start
    wander_m: float = 0.05
    vibration_deg: float = 0.3
    vibration_mm: float = 3.0
    seed: int = 0

    def validate(self) -> None:
        if not 0.2 <= self.cruise_mps <= 5.0:
            raise ValueError(f"cruise_mps must be 0.2..5, got {self.cruise_mps}")
        if self.accel_mps2 <= 0 or self.decel_mps2 <= 0:
            raise ValueError("accelerations must be > 0")
        if not 0.3 <= self.distance_m <= 5.0:
            raise ValueError(f"distance_m must be 0.3..5, got {self.distance_m}")
        if self.side not in (-1, 1):
            raise ValueError("side must be -1 or +1")
        if self.stops < 0 or self.stop_s[0] < 0 or self.stop_s[1] < self.stop_s[0]:
            raise ValueError("bad stops")


@dataclass
class Trajectory:
    row: Row
    params: DriveParams
    t: np.ndarray  # (M,) s
    s: np.ndarray  # (M,) metres travelled along the path (non-decreasing)
    v: np.ndarray  # (M,) speed, m/s
    xyz: np.ndarray  # (M, 3) absolute camera mount point (no vibration)
    a_world_tractor: np.ndarray  # (M, 3, 3) tractor frame (columns forward, left, up) in world
    along: np.ndarray  # (M,) along-row coordinate of the mount point (monotonic in the driving direction)
    stops_at: list[tuple[float, float]]  # (t_start, t_end) of each stop inside the row
    _vib: np.ndarray  # (6 axes, 3 sinusoids, [amplitude, frequency, phase])

    @property
    def duration(self) -> float:
        return float(self.t[-1])

    def _interp(self, arr: np.ndarray, t: float) -> np.ndarray:
        t = min(max(t, 0.0), self.duration)
        i = min(int(t / DT), len(self.t) - 2)
        f = (t - self.t[i]) / DT
        return arr[i] * (1 - f) + arr[i + 1] * f

    def mount(self, t: float) -> np.ndarray:
        """Camera mount point (absolute, without vibration): what a GNSS antenna there would follow."""
        return self._interp(self.xyz, t)

    def speed(self, t: float) -> float:
        return float(self._interp(self.v, t))

    def distance(self, t: float) -> float:
        return float(self._interp(self.s, t))

    def velocity(self, t: float) -> np.ndarray:
        """(ve, vn, vu) of the mount point, m/s."""
        return (self.mount(t + 0.02) - self.mount(t - 0.02)) / 0.04 if 0.02 <= t <= self.duration - 0.02 else (
            self.speed(t) * self.forward(t))

    def forward(self, t: float) -> np.ndarray:
        a = self._interp(self.a_world_tractor, t)
        f = a[:, 0]
        return f / np.linalg.norm(f)

    def course_deg(self, t: float) -> float:
        f = self.forward(t)
        return math.degrees(math.atan2(f[0], f[1])) % 360.0

    def pose(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """(camera centre absolute, R_world_to_cam) at ``t``, vibration included (OpenCV camera axes)."""
        a = _orthonormal(self._interp(self.a_world_tractor, t))
        b = self._tractor_from_cam()
        speed_k = min(1.0, self.speed(t) / max(self.params.cruise_mps, 1e-6)) * 0.8 + 0.2
        rot, shift = self._vibration(t, speed_k)
        world_from_cam = a @ b @ rot
        centre = self.mount(t) + world_from_cam @ shift
        return centre, world_from_cam.T

    def trigger_times(self, spacing_m: float, along_from: float, along_to: float) -> np.ndarray:
        """Times at which the travelled distance crosses each ``spacing_m`` from the point where the camera
        passes ``along_from`` (row coordinate, metres from the row start) until it passes ``along_to``."""
        if spacing_m <= 0:
            raise ValueError("spacing_m must be > 0")
        prog = self.along if not self.params.reverse else self.row.length - self.along
        lo, hi = (along_from, along_to)
        i0 = int(np.searchsorted(prog, lo))
        i1 = int(np.searchsorted(prog, hi))
        if i0 >= len(prog) or i1 <= i0:
            return np.zeros(0)
        s0 = self.s[i0]
        targets = np.arange(s0, self.s[min(i1, len(self.s) - 1)] + 1e-9, spacing_m)
        return np.array([self._time_at_distance(x) for x in targets])

    def _time_at_distance(self, target: float) -> float:
        i = int(np.searchsorted(self.s, target, side="left"))
        if i <= 0:
            return 0.0
        if i >= len(self.s):
            return self.duration
        ds = self.s[i] - self.s[i - 1]
        f = 0.0 if ds <= 0 else (target - self.s[i - 1]) / ds
        return float(self.t[i - 1] + f * DT)

    def _tractor_from_cam(self) -> np.ndarray:
        p = self.params
        toward = np.array([0.0, 1.0, 0.0]) * (-p.side)  # the row is on the tractor's left when side=-1
        if p.reverse:
            toward = -toward
        pitch = math.radians(p.pitch_deg)
        up = np.array([0.0, 0.0, 1.0])
        z = toward * math.cos(pitch) - up * math.sin(pitch)
        x = np.cross(z, up)
        x /= np.linalg.norm(x)
        y = np.cross(z, x)
        return np.stack([x, y, z], axis=1)

    def _vibration(self, t: float, k: float) -> tuple[np.ndarray, np.ndarray]:
        amp, freq, phase = self._vib[:, :, 0], self._vib[:, :, 1], self._vib[:, :, 2]
        vals = (amp * np.sin(2 * math.pi * freq * t + phase)).sum(axis=1) * k  # (6,)
        rx, ry, rz = vals[:3]
        rot = _rot_small(rx, ry, rz)
        return rot, vals[3:]


def plan_drive(world: World, row_name: str, params: DriveParams | None = None) -> Trajectory:
    """The pass of one row with ``params`` (seeded): see the module docstring."""
    p = params or DriveParams()
    p.validate()
    row = world.row(row_name)
    rng = np.random.default_rng([p.seed, 0x7AC7])
    length = row.length
    total = length + p.lead_in_m + p.lead_out_m
    # stops somewhere inside the row, not too close to its ends
    stop_s = sorted(float(rng.uniform(0.2, 0.8)) * length + p.lead_in_m for _ in range(p.stops))
    dwell = [float(rng.uniform(*p.stop_s)) for _ in stop_s]
    jit_f = rng.uniform(1 / 40, 1 / 8, 3)
    jit_p = rng.uniform(0, 2 * math.pi, 3)

    def cruise(s: float) -> float:
        j = sum(math.sin(2 * math.pi * f * s + ph) for f, ph in zip(jit_f, jit_p, strict=True)) / 3
        return p.cruise_mps * (1 + p.speed_jitter * j)

    ts, ss, vs = [0.0], [0.0], [0.0]
    t, s, v = 0.0, 0.0, 0.0
    stops_at: list[tuple[float, float]] = []
    targets = stop_s + [total]
    k = 0
    while k < len(targets):
        goal = targets[k]
        v_brake = math.sqrt(max(0.0, 2 * p.decel_mps2 * (goal - s)))
        v_new = min(v + p.accel_mps2 * DT, cruise(s), v_brake)
        v = max(v_new, v - 1.2 * p.decel_mps2 * DT)  # brakes are not infinitely strong
        if s + v * DT >= goal or v < 1e-3:
            s = goal
            v = 0.0
            if k < len(stop_s):
                n_dwell = int(round(dwell[k] / DT))
                t0 = t
                for _ in range(n_dwell):
                    t += DT
                    ts.append(t)
                    ss.append(s)
                    vs.append(0.0)
                stops_at.append((t0, t))
            if k == len(targets) - 1:
                t += DT
                ts.append(t)
                ss.append(s)
                vs.append(0.0)
            k += 1
            continue
        s += v * DT
        t += DT
        ts.append(t)
        ss.append(s)
        vs.append(v)
        if t > 3600:
            raise ValueError("pass longer than an hour: check the speed parameters")
    t_arr = np.array(ts)
    s_arr = np.array(ss)
    v_arr = np.array(vs)
    # the path along the row with steering wander (frequencies in cycles per metre)
    wf = rng.uniform(1 / 25, 1 / 6, 3)
    wp = rng.uniform(0, 2 * math.pi, 3)
    # sum() of arrays is an array (typed as a number): asarray tells the type checker, copies nothing
    wander = np.asarray(p.wander_m * sum(np.sin(2 * math.pi * f * s_arr + ph) for f, ph in zip(wf, wp, strict=True)) / 2)
    along = s_arr - p.lead_in_m
    if p.reverse:
        along = length - along
    u = row.direction
    n = row.normal
    lateral = p.side * (p.distance_m + wander)
    xy = row.start[None] + along[:, None] * u[None] + lateral[:, None] * n[None]
    # heading from the path's shape (not from motion, which is undefined at standstill)
    dlat = np.asarray(p.side * p.wander_m * sum(2 * math.pi * f * np.cos(2 * math.pi * f * s_arr + ph)
                                                for f, ph in zip(wf, wp, strict=True)) / 2)
    sign = -1.0 if p.reverse else 1.0
    fwd2 = sign * u[None] + dlat[:, None] * n[None]
    fwd2 /= np.linalg.norm(fwd2, axis=1, keepdims=True)
    fwd = np.concatenate([fwd2, np.zeros((len(fwd2), 1))], axis=1)
    left = np.stack([-fwd[:, 1], fwd[:, 0], np.zeros(len(fwd))], axis=1)
    up = np.array([0.0, 0.0, 1.0])
    zg = world.ground_height(xy[:, 0], xy[:, 1])
    # attitude from the ground under the wheels
    half_track, half_base = 0.6, 1.0
    z_l = world.ground_height(xy[:, 0] + left[:, 0] * half_track, xy[:, 1] + left[:, 1] * half_track)
    z_r = world.ground_height(xy[:, 0] - left[:, 0] * half_track, xy[:, 1] - left[:, 1] * half_track)
    z_f = world.ground_height(xy[:, 0] + fwd[:, 0] * half_base, xy[:, 1] + fwd[:, 1] * half_base)
    z_b = world.ground_height(xy[:, 0] - fwd[:, 0] * half_base, xy[:, 1] - fwd[:, 1] * half_base)
    roll = np.arctan2(z_l - z_r, 2 * half_track)
    pitch = np.arctan2(z_f - z_b, 2 * half_base)
    f3 = fwd * np.cos(pitch)[:, None] + up[None] * np.sin(pitch)[:, None]
    l3 = left * np.cos(roll)[:, None] + up[None] * np.sin(roll)[:, None]
    u3 = np.cross(f3, l3)
    a = np.stack([f3, l3, u3], axis=2)  # columns forward, left, up
    mount = np.stack([xy[:, 0], xy[:, 1], zg], axis=1) + p.height_m * u3
    # the real horizontal distance travelled by the mount point (wander and attitude included)
    seg = np.linalg.norm(np.diff(mount[:, :2], axis=0), axis=1)
    s_path = np.concatenate([[0.0], np.cumsum(seg)])
    along = (mount[:, :2] - row.start[None]) @ u
    along = np.maximum.accumulate(along) if not p.reverse else np.minimum.accumulate(along)
    vib = np.empty((6, 3, 3))
    for axis in range(6):
        amp = math.radians(p.vibration_deg) if axis < 3 else p.vibration_mm / 1000.0
        vib[axis, :, 0] = amp * rng.uniform(0.3, 0.7, 3)
        vib[axis, :, 1] = rng.uniform(5.0, 15.0, 3)
        vib[axis, :, 2] = rng.uniform(0, 2 * math.pi, 3)
    return Trajectory(row, p, t_arr, s_path, v_arr, mount, a, along, stops_at, vib)


def _rot_small(rx: float, ry: float, rz: float) -> np.ndarray:
    """Rotation by the vector (rx, ry, rz) (Rodrigues)."""
    th = math.sqrt(rx * rx + ry * ry + rz * rz)
    if th < 1e-12:
        return np.eye(3)
    k = np.array([rx, ry, rz]) / th
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(th) * kx + (1 - math.cos(th)) * kx @ kx


def _orthonormal(a: np.ndarray) -> np.ndarray:
    u, _, vt = np.linalg.svd(a)
    return u @ vt
