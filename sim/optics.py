"""The real Sequoia's optics for the virtual one: band fisheyes, their stored half turn and rig positions.

Values are the real capture's (``shared/fixtures/sequoia_capture``, firmware 1.4.1; facts and sources in
``processing/SEQUOIA_OPTICS.md``): each band's ``FisheyePolynomial``, ``FisheyeAffineMatrix`` and
``PrincipalPoint`` at 1280x960, its ``RigCameraIndex`` and ``RigRelatives``, and the RGB's perspective
model at 4608x3456. Scaled to whatever size a pass renders, so the angles (field of view, distortion) stay
the real camera's. The lever arms are not in any tag: their directions are the measured ones (a square
of four bands beside the RGB), their sizes a plausible 1-2 cm.

Model (Parrot's fisheye note): r = |(X/Z, Y/Z)|, theta = (2/pi) atan(r), rho = p0 + p1 theta + p2 theta^2
+ p3 theta^3, pixel = [[C, D], [E, F]] (X, Y) rho / r + principal point; the image is stored rotated 180
degrees against the RGB, i.e. the band's camera frame is the RGB-aligned frame turned half a turn about z.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from sim.render import Pose

BAND_SIZE = (1280, 960)
RGB_SIZE = (4608, 3456)
BAND_PX_PER_MM = 2147483647 / 8053064
RGB_PX_PER_MM = 746.2686792733459
# band: (FisheyePolynomial, FisheyeAffineMatrix C, PrincipalPoint mm, RigCameraIndex, RigRelatives deg)
REAL_BANDS: dict[str, tuple[tuple[float, float, float, float], float, tuple[float, float], int, tuple[float, float, float] | None]] = {
    "GRE": ((0.0, 1.0, 0.007360142, -0.137502734), 1657.895610464, (2.331556, 1.804807), 0, None),
    "RED": ((0.0, 1.0, 0.009639876, -0.145491068), 1660.256573442, (2.412921, 1.752421), 1,
            (-0.17691793882714, -0.123928375887953, -0.020731762792937)),
    "REG": ((0.0, 1.0, 0.013662812, -0.147723958), 1656.405139818, (2.304729, 1.872619), 2,
            (-0.00961328322210056, -0.39106471463759, 0.0484988702312383)),
    "NIR": ((0.0, 1.0, 0.013732464, -0.152095545), 1659.160013929, (2.437008, 1.878439), 3,
            (-0.428217331042056, -0.317172020120632, -0.0285496913762841)),
}
REAL_RGB = {"focal_mm": 4.829311, "principal_mm": (3.051434, 2.274263),
            "distortion": (0.179485362, -0.495503284, 0.424831322, -0.000949212, 0.000767722)}  # k1 k2 k3 p1 p2
LINE_READOUT_US = {"RGB": 47500, "band": 23076}
# lens centre in the RGB camera frame (x right, y down, z ahead), metres
LEVER_M = {"GRE": (0.018, 0.0, 0.0), "RED": (0.018, 0.012, 0.0), "REG": (0.030, 0.0, 0.0), "NIR": (0.030, 0.012, 0.0)}
HALF_TURN = np.diag([-1.0, -1.0, 1.0])


@dataclass(frozen=True)
class FisheyeLens:
    """One band camera's lens at a render size (OpenCV pixel convention, top-left pixel centre (0, 0))."""

    width: int
    height: int
    poly: tuple[float, float, float, float]
    affine: tuple[float, float, float, float]
    cx: float
    cy: float

    @property
    def fx(self) -> float:
        """Focal length at the centre (pixels): the renderer's texture footprint."""
        return self.affine[0] * self.poly[1] * 2 / math.pi

    def project(self, pts_cam: np.ndarray) -> np.ndarray:
        X, Y = pts_cam[:, 0] / pts_cam[:, 2], pts_cam[:, 1] / pts_cam[:, 2]
        r = np.hypot(X, Y)
        theta = (2 / math.pi) * np.arctan(r)
        p0, p1, p2, p3 = self.poly
        rho = p0 + theta * (p1 + theta * (p2 + theta * p3))
        s = np.where(r > 1e-12, rho / np.maximum(r, 1e-12), p1 * 2 / math.pi)
        C, D, E, F = self.affine
        return np.stack([C * X * s + D * Y * s + self.cx, E * X * s + F * Y * s + self.cy], -1)

    def ray_directions(self) -> np.ndarray:
        """(H*W, 3) float32 camera-frame directions with z = 1, row-major; rho(theta) inverted on a table."""
        key = self
        if key not in _RAYS:
            u, v = np.meshgrid(np.arange(self.width, dtype=np.float64), np.arange(self.height, dtype=np.float64))
            C, D, E, F = self.affine
            inv = np.linalg.inv(np.array([[C, D], [E, F]]))
            xy = np.stack([u.ravel() - self.cx, v.ravel() - self.cy], -1) @ inv.T
            rho = np.hypot(xy[:, 0], xy[:, 1])
            thetas = np.linspace(0.0, 0.9, 20001)  # 0.9 = 81 degrees off axis, past the image corners
            p0, p1, p2, p3 = self.poly
            table = p0 + thetas * (p1 + thetas * (p2 + thetas * p3))
            theta = np.interp(rho, table, thetas)
            r = np.tan(theta * math.pi / 2)
            s = np.where(rho > 1e-12, r / np.maximum(rho, 1e-12), 2 / (math.pi * p1))
            if len(_RAYS) > 8:
                _RAYS.clear()
            _RAYS[key] = np.concatenate([xy * s[:, None], np.ones((len(xy), 1))], -1).astype(np.float32)
        return _RAYS[key]


_RAYS: dict[FisheyeLens, np.ndarray] = {}


def band_lens(band: str, width: int, height: int) -> FisheyeLens:
    """The real ``band``'s fisheye scaled from 1280x960 to ``width`` x ``height``."""
    poly, c, pp, _, _ = REAL_BANDS[band]
    sx, sy = width / BAND_SIZE[0], height / BAND_SIZE[1]
    return FisheyeLens(width, height, poly, (c * sx, 0.0, 0.0, c * sy),
                       (pp[0] * BAND_PX_PER_MM + 0.5) * sx - 0.5, (pp[1] * BAND_PX_PER_MM + 0.5) * sy - 0.5)


def rig_rotation(band: str) -> np.ndarray:
    """RGB-aligned frame -> the band's lens before its half turn, from ``RigRelatives`` read as MicaSense
    reads its own (Rx Ry Rz, degrees; the order is immaterial at these sizes); identity for GRE."""
    rel = REAL_BANDS[band][4]
    if rel is None:
        return np.eye(3)
    a, b, c = np.radians(rel)
    rx = np.array([[1, 0, 0], [0, math.cos(a), -math.sin(a)], [0, math.sin(a), math.cos(a)]])
    ry = np.array([[math.cos(b), 0, math.sin(b)], [0, 1, 0], [-math.sin(b), 0, math.cos(b)]])
    rz = np.array([[math.cos(c), -math.sin(c), 0], [math.sin(c), math.cos(c), 0], [0, 0, 1]])
    return rx @ ry @ rz


def band_pose(rgb_pose: Pose, band: str) -> Pose:
    """Where the band's lens is and how its stored image is turned, given the RGB's pose."""
    R_rgb = np.asarray(rgb_pose.R_world_to_cam, float)
    center = np.asarray(rgb_pose.center, float) + R_rgb.T @ np.asarray(LEVER_M[band])
    return Pose(center, HALF_TURN @ rig_rotation(band) @ R_rgb)


def band_to_rgb(band: str) -> tuple[np.ndarray, np.ndarray]:
    """(R, t) with X_band = R X_rgb + t: the band's true pose on the rig relative to the RGB."""
    R = HALF_TURN @ rig_rotation(band)
    return R, -R @ np.asarray(LEVER_M[band])


def render_bands(renderer: Any, rgb_pose: Pose, size: tuple[int, int], **kw: Any) -> dict[str, np.ndarray]:
    """Each band rendered through its own fisheye from its own lens position, stored as the real camera
    stores it (half a turn against the RGB): {band: float32 (H, W)}, same units as ``Renderer.render``."""
    out = {}
    for band in REAL_BANDS:
        frame = renderer.render(band_pose(rgb_pose, band), band_lens(band, *size), **kw)
        out[band] = frame["bands"][band]
    return out


def xmp_fisheye(band: str, width: int, height: int) -> dict[str, str]:
    """The band's optics tags as the real camera writes them, for an image of ``width`` x ``height``."""
    lens = band_lens(band, width, height)
    px_mm = BAND_PX_PER_MM * width / BAND_SIZE[0]
    tags = {"ModelType": "fisheye", "RigName": "Sequoia", "RigCameraIndex": str(REAL_BANDS[band][3]),
            "FisheyePolynomial": ",".join(f"{v:.9g}" for v in lens.poly),
            "FisheyeAffineMatrix": ",".join(f"{v:.9f}" for v in lens.affine), "FisheyeAffineSymmetric": "1",
            "PrincipalPoint": f"{lens.cx / px_mm:.6f},{lens.cy / px_mm:.6f}",
            "LineReadoutTime": str(LINE_READOUT_US["band"])}
    rel = REAL_BANDS[band][4]
    if rel is not None:
        tags["RigRelatives"] = ",".join(f"{v:.15g}" for v in rel)
    return tags
