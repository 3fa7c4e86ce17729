"""Procedural textures evaluated at 3D points in world coordinates (so every view sees the same surface).

Value noise on an integer lattice hashed with 32-bit integer mixing (no period, unlike a permutation table:
a texture that repeated along a 100 m row would make features match the wrong place). ``fbm`` sums octaves
and fades each one out where its period would fall under 2-4 pixels (``footprint`` is metres per pixel at
the point), so far surfaces do not shimmer from frame to frame.
"""

from __future__ import annotations

import numpy as np

_PX = np.uint32(0x8DA6B343)
_PY = np.uint32(0xD8163841)
_PZ = np.uint32(0xCB1AB31F)
_MIX = np.uint32(0x2C1B3C6D)
_INV24 = np.float32(1.0 / 16777216.0)


def _corner(hx: np.ndarray, hy: np.ndarray, hz: np.ndarray | None = None) -> np.ndarray:
    """Hash of a lattice corner as float32 in [0, 2^24) (scaled once by the caller)."""
    h = hx ^ hy
    if hz is not None:
        h ^= hz
    h ^= h >> np.uint32(15)
    h *= _MIX
    h ^= h >> np.uint32(12)
    h >>= np.uint32(8)
    return h.astype(np.float32)


def _lattice(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Integer cell (uint32, wrapping for negatives) and smoothstep weight of float32 coordinates."""
    f = np.floor(x)
    t = x - f
    i = f.astype(np.int32).view(np.uint32)
    w = np.float32(3.0) - np.float32(2.0) * t
    w *= t
    w *= t
    return i, w


def _lerp(a: np.ndarray, b: np.ndarray, t: np.ndarray) -> np.ndarray:
    b -= a
    b *= t
    b += a
    return b


def value2(x: np.ndarray, y: np.ndarray, seed: int) -> np.ndarray:
    """Smooth value noise in [0, 1] at (x, y) (lattice units)."""
    ix, tx = _lattice(np.asarray(x, np.float32))
    iy, ty = _lattice(np.asarray(y, np.float32))
    s = np.uint32(seed & 0xFFFFFFFF)
    ax0 = ix * _PX
    ax1 = ax0 + _PX
    by0 = iy * _PY
    by1 = by0 + _PY
    by0 ^= s
    by1 ^= s
    a = _lerp(_corner(ax0, by0), _corner(ax1, by0), tx)
    b = _lerp(_corner(ax0, by1), _corner(ax1, by1), tx)
    out = _lerp(a, b, ty)
    out *= _INV24
    return out


def value3(x: np.ndarray, y: np.ndarray, z: np.ndarray, seed: int) -> np.ndarray:
    """Smooth value noise in [0, 1] at (x, y, z) (lattice units)."""
    ix, tx = _lattice(np.asarray(x, np.float32))
    iy, ty = _lattice(np.asarray(y, np.float32))
    iz, tz = _lattice(np.asarray(z, np.float32))
    s = np.uint32(seed & 0xFFFFFFFF)
    ax0 = ix * _PX
    ax1 = ax0 + _PX
    by0 = iy * _PY
    by1 = by0 + _PY
    cz0 = iz * _PZ
    cz1 = cz0 + _PZ
    cz0 ^= s
    cz1 ^= s
    planes = []
    for cz in (cz0, cz1):
        a = _lerp(_corner(ax0, by0, cz), _corner(ax1, by0, cz), tx)
        b = _lerp(_corner(ax0, by1, cz), _corner(ax1, by1, cz), tx)
        planes.append(_lerp(a, b, ty))
    out = _lerp(planes[0], planes[1], tz)
    out *= _INV24
    return out


def dots2(p: np.ndarray, cell_m: float, seed: int, *, density: float = 0.5, radius: float = 0.3,
          edge: float = 0.08, footprint: np.ndarray | None = None) -> np.ndarray:
    """Round dots (pebbles) in [0, 1]: at most one per ``cell_m`` square cell, present with ``density``, at a
    hashed position, radius up to ``radius`` cells with soft ``edge``; evaluated from the four nearest cells.

    With ``footprint`` (metres per pixel) dots under about a pixel fade out, as a lens averages them.
    """
    out = np.zeros(len(p), np.float32)
    if footprint is not None:
        # full while a dot's radius spans 1.5 pixels, gone at half a pixel
        w = np.clip(np.float32(cell_m * radius) / np.maximum(footprint, np.float32(1e-6)) - np.float32(0.5), 0.0, 1.0)
        live = np.flatnonzero(w > 0)
        if len(live) < len(p):
            if len(live):
                out[live] = dots2(p[live], cell_m, seed, density=density, radius=radius, edge=edge) * w[live]
            return out
    x = p[:, 0].astype(np.float32) / np.float32(cell_m) + np.float32(0.37)
    y = p[:, 1].astype(np.float32) / np.float32(cell_m) + np.float32(0.71)
    fx, fy = np.floor(x), np.floor(y)
    # the 2x2 block of cells nearest the point holds every dot that can reach it (radius < 0.5 cell)
    sx = np.where(x - fx > 0.5, np.float32(1.0), np.float32(-1.0))
    sy = np.where(y - fy > 0.5, np.float32(1.0), np.float32(-1.0))
    s = np.uint32(seed & 0xFFFFFFFF)
    for dx, dy in ((0.0, 0.0), (1.0, 0.0), (0.0, 1.0), (1.0, 1.0)):
        cx = fx + sx * np.float32(dx) if dx else fx
        cy = fy + sy * np.float32(dy) if dy else fy
        h = _corner(cx.astype(np.int32).view(np.uint32) * _PX, cy.astype(np.int32).view(np.uint32) * _PY ^ s)
        hb = h.astype(np.uint32)  # 24 hashed bits: presence/size, x and y offsets, 8 bits each
        h1 = (hb & np.uint32(255)).astype(np.float32) * np.float32(1 / 256)
        h2 = ((hb >> np.uint32(8)) & np.uint32(255)).astype(np.float32) * np.float32(1 / 256)
        h3 = (hb >> np.uint32(16)).astype(np.float32) * np.float32(1 / 256)
        dxp = x - (cx + np.float32(0.25) + np.float32(0.5) * h2)
        dyp = y - (cy + np.float32(0.25) + np.float32(0.5) * h3)
        r = np.float32(radius) * (np.float32(0.4) + np.float32(0.6) * h1 / np.float32(max(density, 1e-6)))
        v = (r - np.sqrt(dxp * dxp + dyp * dyp)) * np.float32(1.0 / edge)
        np.clip(v, 0.0, 1.0, out=v)
        v[h1 >= np.float32(density)] = 0.0
        np.maximum(out, v, out=out)
    return out


def _rotation(k: int) -> np.ndarray:
    """A fixed rotation per octave: turned lattices hide the grid's axes and do not line up."""
    a, b = 0.61 + 1.13 * k, 0.37 + 0.71 * k
    rz = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    rx = np.array([[1, 0, 0], [0, np.cos(b), -np.sin(b)], [0, np.sin(b), np.cos(b)]])
    return (rz @ rx).astype(np.float32)


_ROT2 = [np.array([[np.cos(0.61 + 1.13 * k), -np.sin(0.61 + 1.13 * k)],
                   [np.sin(0.61 + 1.13 * k), np.cos(0.61 + 1.13 * k)]], np.float32) for k in range(12)]
_ROT3 = [_rotation(k) for k in range(12)]


def octave(p: np.ndarray, freq: float, seed: int, *, dims: int = 3,
           stretch: tuple[float, float, float] = (1.0, 1.0, 1.0), k: int = 0) -> np.ndarray:
    """One octave of value noise in [0, 1] at points ``p`` (N, 3), ``freq`` cycles per metre."""
    off = np.float32(k * 17.31 + 3.7)  # octaves are shifted so their lattices do not line up
    fx, fy, fz = (np.float32(freq * s) for s in stretch)
    x, y, z = p[:, 0], p[:, 1], p[:, 2]
    # (numpy's matmul is slow for (N, 3) x (3, 3): the rotations are written out)
    if dims == 2:
        r = _ROT2[k % 12] * np.float32(freq)
        return value2(x * r[0, 0] + y * r[0, 1] + off, x * r[1, 0] + y * r[1, 1] + off, seed + 101 * k)
    if stretch == (1.0, 1.0, 1.0):
        r = _ROT3[k % 12] * np.float32(freq)
        return value3(x * r[0, 0] + y * r[0, 1] + z * r[0, 2] + off, x * r[1, 0] + y * r[1, 1] + z * r[1, 2] + off,
                      x * r[2, 0] + y * r[2, 1] + z * r[2, 2] + off, seed + 101 * k)
    # anisotropic (bark fissures along z): stretch in the object's axes, then turn about z only
    r = _ROT2[k % 12]
    sx, sy = x * fx, y * fy
    return value3(sx * r[0, 0] + sy * r[0, 1] + off, sx * r[1, 0] + sy * r[1, 1] + off, z * fz + off,
                  seed + 101 * k)


def lod_weight(footprint: np.ndarray, freq: float) -> np.ndarray:
    """1 while an octave's period spans >= 4 pixels, fading to 0 at 2 pixels (no aliasing from one ray per
    pixel: what the pixel cannot resolve it averages, as a lens and sensor do)."""
    w = np.float32(2.0) - footprint * np.float32(freq * 4.0)
    np.clip(w, 0.0, 1.0, out=w)
    return w


def fbm(p: np.ndarray, freqs: tuple[float, ...], seed: int, *, footprint: np.ndarray | None = None,
        dims: int = 3, gain: float = 0.55, stretch: tuple[float, float, float] = (1.0, 1.0, 1.0)) -> np.ndarray:
    """Sum of octaves of value noise at points ``p`` (N, 3), frequencies in cycles per metre, in ~[0, 1].

    ``stretch`` scales the frequency per axis (bark fissures run along the trunk); octaves whose period is
    below ~2.5 ``footprint`` fade to their mean, and are only evaluated where they still show.
    """
    n = len(p)
    total = np.zeros(n, np.float32)
    norm = 0.0
    amp = 1.0
    for k, f in enumerate(freqs):
        if footprint is None:
            v = octave(p, f, seed, dims=dims, stretch=stretch, k=k)
            v -= np.float32(0.5)
            v *= np.float32(amp)
            total += v
        else:
            w = lod_weight(footprint, f * max(stretch))
            live = np.flatnonzero(w > 0)
            if len(live) == n:
                v = octave(p, f, seed, dims=dims, stretch=stretch, k=k)
                v -= np.float32(0.5)
                v *= w
                v *= np.float32(amp)
                total += v
            elif len(live):
                v = octave(p[live], f, seed, dims=dims, stretch=stretch, k=k)
                v -= np.float32(0.5)
                v *= w[live]
                v *= np.float32(amp)
                total[live] += v
        norm += amp
        amp *= gain
    total *= np.float32(1.0 / (norm * 0.6))
    total += np.float32(0.5)
    return total
