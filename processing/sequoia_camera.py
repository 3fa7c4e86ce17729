"""The Parrot Sequoia's factory camera models, read from each image's own XMP and EXIF.

Facts, sources and measurements: ``processing/SEQUOIA_OPTICS.md``. In short:

- RGB (``Camera:ModelType="perspective"``): focal length and principal point in millimetres, turned into
  pixels by EXIF ``FocalPlaneX/YResolution`` (unit 4 = mm); ``PerspectiveDistortion`` = k1 k2 k3 p1 p2 of
  the Brown model (OpenCV's tangential convention).
- Bands (``ModelType="fisheye"``): normalised (X, Y), r = |(X, Y)|, theta = (2/pi) atan(r),
  rho = p0 + p1 theta + p2 theta^2 + p3 theta^3, pixel = [[C, D], [E, F]] (X, Y) rho / r + principal point.
- Band images are stored rotated 180 degrees against the RGB: the band's camera frame is the rig frame
  turned half a turn about the optical axis (:attr:`SensorModel.stored_rotation`).

Pixel convention: OpenCV's, the top-left pixel's centre at (0, 0). Camera frame: x right, y down, z ahead.
"""

from __future__ import annotations

import logging
import re
from dataclasses import dataclass, replace
from fractions import Fraction
from pathlib import Path
from typing import Any

import numpy as np

from processing.calibration import Calibration
from processing.sequoia_meta import read_xmp_tags

logger = logging.getLogger(__name__)

PERSPECTIVE_TAGS = ("ModelType", "PerspectiveFocalLength", "PerspectiveDistortion", "PrincipalPoint")
FISHEYE_TAGS = ("ModelType", "FisheyePolynomial", "FisheyeAffineMatrix", "PrincipalPoint")
EXIF_TAGS = ("FocalPlaneXResolution", "FocalPlaneYResolution")
BAND_CODES = {"Green": "GRE", "Red": "RED", "Red edge": "REG", "NIR": "NIR"}


class CameraTagsMissing(ValueError):
    """An image without the tags its factory camera model needs (other firmware, another camera)."""

    def __init__(self, path: Path, missing: list[str]):
        self.path, self.missing = Path(path), list(missing)
        super().__init__(f"{Path(path).name}: no factory camera model, missing tag(s) {', '.join(missing)}")


@dataclass(frozen=True)
class Perspective:
    """Pinhole with Brown distortion (k1 k2 k3 radial, p1 p2 tangential), pixels."""

    fx: float
    fy: float
    cx: float
    cy: float
    k: tuple[float, float, float] = (0.0, 0.0, 0.0)
    p: tuple[float, float] = (0.0, 0.0)

    def distort(self, xy: np.ndarray) -> np.ndarray:
        x, y = xy[:, 0], xy[:, 1]
        r2 = x * x + y * y
        radial = 1 + r2 * (self.k[0] + r2 * (self.k[1] + r2 * self.k[2]))
        p1, p2 = self.p
        dx = 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
        dy = p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
        return np.column_stack([x * radial + dx, y * radial + dy])

    def project(self, rays: np.ndarray) -> np.ndarray:
        rays = np.atleast_2d(np.asarray(rays, float))
        d = self.distort(rays[:, :2] / rays[:, 2:3])
        return np.column_stack([self.fx * d[:, 0] + self.cx, self.fy * d[:, 1] + self.cy])

    def unproject(self, uv: np.ndarray) -> np.ndarray:
        """Unit rays of pixels: the distortion inverted by Newton steps on its 2x2 Jacobian."""
        uv = np.atleast_2d(np.asarray(uv, float))
        target = np.column_stack([(uv[:, 0] - self.cx) / self.fx, (uv[:, 1] - self.cy) / self.fy])
        xy = target.copy()
        k1, k2, k3 = self.k
        p1, p2 = self.p
        for _ in range(30):
            f = self.distort(xy) - target
            if np.max(np.abs(f), initial=0.0) < 1e-13:
                break
            x, y = xy[:, 0], xy[:, 1]
            r2 = x * x + y * y
            radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
            g = k1 + r2 * (2 * k2 + 3 * k3 * r2)  # d radial / d r2
            jxx = radial + 2 * x * x * g + 2 * p1 * y + 6 * p2 * x
            jyy = radial + 2 * y * y * g + 6 * p1 * y + 2 * p2 * x
            jxy = 2 * x * y * g + 2 * p1 * x + 2 * p2 * y
            det = jxx * jyy - jxy * jxy
            xy = xy - np.column_stack([(jyy * f[:, 0] - jxy * f[:, 1]) / det, (jxx * f[:, 1] - jxy * f[:, 0]) / det])
        return _unit(np.column_stack([xy, np.ones(len(xy))]))

    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0, self.cx], [0, self.fy, self.cy], [0, 0, 1.0]])

    def opencv_dist(self) -> np.ndarray:
        """OpenCV's coefficient order k1 k2 p1 p2 k3."""
        return np.array([self.k[0], self.k[1], self.p[0], self.p[1], self.k[2]])


@dataclass(frozen=True)
class Fisheye:
    """Parrot's fisheye: theta = (2/pi) atan(r), rho = poly(theta), affine [[C, D], [E, F]], pixels."""

    poly: tuple[float, float, float, float]
    affine: tuple[float, float, float, float]
    cx: float
    cy: float

    def _rho(self, theta: np.ndarray) -> np.ndarray:
        p0, p1, p2, p3 = self.poly
        return p0 + theta * (p1 + theta * (p2 + theta * p3))

    def project(self, rays: np.ndarray) -> np.ndarray:
        rays = np.atleast_2d(np.asarray(rays, float))
        X, Y = rays[:, 0] / rays[:, 2], rays[:, 1] / rays[:, 2]
        r = np.hypot(X, Y)
        theta = (2 / np.pi) * np.arctan(r)
        scale = np.where(r > 1e-12, self._rho(theta) / np.maximum(r, 1e-12), self.poly[1] * 2 / np.pi)
        x, y = X * scale, Y * scale
        C, D, E, F = self.affine
        return np.column_stack([C * x + D * y + self.cx, E * x + F * y + self.cy])

    def unproject(self, uv: np.ndarray) -> np.ndarray:
        uv = np.atleast_2d(np.asarray(uv, float))
        C, D, E, F = self.affine
        inv = np.linalg.inv(np.array([[C, D], [E, F]]))
        xy = (uv - [self.cx, self.cy]) @ inv.T
        rho = np.hypot(xy[:, 0], xy[:, 1])
        p0, p1, p2, p3 = self.poly
        theta = (rho - p0) / p1
        for _ in range(30):  # rho(theta) rises monotonically over the lens' field: Newton converges
            f = self._rho(theta) - rho
            theta = theta - f / (p1 + theta * (2 * p2 + 3 * p3 * theta))
            if np.max(np.abs(f), initial=0.0) < 1e-14:
                break
        r = np.tan(theta * np.pi / 2)
        scale = np.where(rho > 1e-12, r / np.maximum(rho, 1e-12), 2 / (np.pi * p1))
        return _unit(np.column_stack([xy * scale[:, None], np.ones(len(xy))]))

    def K(self) -> np.ndarray:
        """The pinhole with the fisheye's focal length at the centre (for resampling grids)."""
        f = self.poly[1] * 2 / np.pi
        C, D, E, F = self.affine
        return np.array([[C * f, D * f, self.cx], [E * f, F * f, self.cy], [0, 0, 1.0]])


@dataclass(frozen=True)
class SensorModel:
    """One Sequoia sensor: its lens model in the stored image's pixels, and where it sits on the rig.

    ``stored_rotation`` rotates rig-frame rays into the camera frame of the stored image (the bands'
    half turn); ``rig_relatives`` are the factory angles in degrees as written (``None`` on the RGB and on
    the rig's reference band, index 0).
    """

    name: str
    size: tuple[int, int]
    lens: Perspective | Fisheye
    pixel_pitch_mm: float
    stored_rotation: np.ndarray
    rig_index: int | None = None
    rig_relatives: tuple[float, float, float] | None = None
    line_readout_s: float | None = None

    @property
    def kind(self) -> str:
        return "perspective" if isinstance(self.lens, Perspective) else "fisheye"

    def project(self, rays: np.ndarray) -> np.ndarray:
        """Stored-image pixels of rays given in the sensor's own (stored-image) camera frame."""
        return self.lens.project(rays)

    def unproject(self, uv: np.ndarray) -> np.ndarray:
        return self.lens.unproject(uv)

    def scaled(self, size: tuple[int, int]) -> SensorModel:
        """The same sensor for images resized to ``size`` (width, height)."""
        sx, sy = size[0] / self.size[0], size[1] / self.size[1]
        lens: Perspective | Fisheye
        if isinstance(self.lens, Perspective):
            lens = replace(self.lens, fx=self.lens.fx * sx, fy=self.lens.fy * sy,
                           cx=(self.lens.cx + 0.5) * sx - 0.5, cy=(self.lens.cy + 0.5) * sy - 0.5)
        else:
            C, D, E, F = self.lens.affine
            lens = replace(self.lens, affine=(C * sx, D * sx, E * sy, F * sy),
                           cx=(self.lens.cx + 0.5) * sx - 0.5, cy=(self.lens.cy + 0.5) * sy - 0.5)
        return replace(self, size=size, lens=lens)


def read_sensor(path: Path) -> SensorModel:
    """The factory model of one Sequoia image (RGB JPEG or band TIFF); :class:`CameraTagsMissing` names
    every tag that is absent."""
    tags = read_xmp_tags(path)
    exif, size = read_exif(path)
    kind = tags.get("ModelType") or ("perspective" if Path(path).suffix.lower() in (".jpg", ".jpeg") else "fisheye")
    needed = PERSPECTIVE_TAGS if kind == "perspective" else FISHEYE_TAGS
    missing = [f"Camera:{t}" for t in needed if not tags.get(t)]
    missing += [f"EXIF {t}" for t in EXIF_TAGS if not exif.get(t)]
    if missing:
        raise CameraTagsMissing(path, missing)
    px_mm = (float(exif["FocalPlaneXResolution"]), float(exif["FocalPlaneYResolution"]))
    pp = _floats(tags["PrincipalPoint"])
    cx, cy = pp[0] * px_mm[0], pp[1] * px_mm[1]
    lens: Perspective | Fisheye
    if kind == "perspective":
        f = _floats(tags["PerspectiveFocalLength"])[0]
        k1, k2, k3, p1, p2 = (_floats(tags["PerspectiveDistortion"]) + [0.0] * 5)[:5]
        lens = Perspective(f * px_mm[0], f * px_mm[1], cx, cy, (k1, k2, k3), (p1, p2))
        name, rotation = "RGB", np.eye(3)
    else:
        poly, aff = _floats(tags["FisheyePolynomial"]), _floats(tags["FisheyeAffineMatrix"])
        if len(poly) != 4 or len(aff) != 4:
            raise CameraTagsMissing(path, ["Camera:FisheyePolynomial (4 values)", "Camera:FisheyeAffineMatrix (4 values)"])
        lens = Fisheye(tuple(poly), tuple(aff), cx, cy)  # type: ignore[arg-type]
        name = BAND_CODES.get(tags.get("BandName", ""), tags.get("BandName", "band"))
        rotation = np.diag([-1.0, -1.0, 1.0])
    rel = _floats(tags.get("RigRelatives", ""))
    readout = _floats(tags.get("LineReadoutTime", ""))
    return SensorModel(
        name=name, size=size, lens=lens, pixel_pitch_mm=1.0 / px_mm[0], stored_rotation=rotation,
        rig_index=int(tags["RigCameraIndex"]) if tags.get("RigCameraIndex") else None,
        rig_relatives=(rel[0], rel[1], rel[2]) if len(rel) == 3 else None,
        line_readout_s=readout[0] * 1e-6 if readout else None,
    )


def factory_calibration(path: Path, native: tuple[int, int], *, refine: bool = False) -> Calibration | None:
    """The RGB's factory model as a COLMAP FULL_OPENCV calibration at the images' size (COLMAP's pixel
    convention: + 0.5), the SfM's default camera where no calibration file is given; ``meta["refine"]``
    says whether the mapper may refine it. None, with a warning naming what is missing, for images
    without the tags (other firmware, other cameras): the mapper then estimates the camera itself."""
    try:
        sensor = read_sensor(path)
    except (CameraTagsMissing, OSError) as err:
        logger.warning("no factory camera model in %s (%s): give a calibration file (vinemap calibrate)", Path(path).name, err)
        return None
    if not isinstance(sensor.lens, Perspective):
        logger.warning("%s has a %s model, not the RGB's perspective one: no factory camera", Path(path).name, sensor.kind)
        return None
    lens = sensor.scaled(native).lens
    assert isinstance(lens, Perspective)
    params = (lens.fx, lens.fy, lens.cx + 0.5, lens.cy + 0.5, lens.k[0], lens.k[1], lens.p[0], lens.p[1], lens.k[2], 0.0, 0.0, 0.0)
    return Calibration("FULL_OPENCV", native[0], native[1], params, {"source": f"XMP of {Path(path).name}", "refine": refine})


def read_exif(path: Path) -> tuple[dict[str, Any], tuple[int, int]]:
    """EXIF focal-plane tags (as exact fractions: the band TIFFs store them as 2147483647/n) and the size."""
    from PIL import Image

    with Image.open(path) as im:
        size = im.size
        ifd = im.getexif().get_ifd(0x8769)
    names = {0x920A: "FocalLength", 0xA20E: "FocalPlaneXResolution", 0xA20F: "FocalPlaneYResolution", 0xA210: "FocalPlaneResolutionUnit"}
    out: dict[str, Any] = {}
    for code, name in names.items():
        if code in ifd:
            v = ifd[code]
            num, den = (v.numerator, v.denominator) if hasattr(v, "numerator") else (v, 1)
            out[name] = Fraction(int(num), int(den)) if den else None
    unit = out.get("FocalPlaneResolutionUnit")
    if unit is not None and unit != 4:  # 2 inch, 3 cm, 4 mm
        per_mm = {2: Fraction(254, 10), 3: Fraction(10)}.get(int(unit))
        for k in EXIF_TAGS:
            if k in out and out[k] is not None and per_mm:
                out[k] = out[k] / per_mm
    return out, (int(size[0]), int(size[1]))


def read_capture(paths: list[Path]) -> dict[str, SensorModel]:
    """The sensors of one capture, by name (RGB, GRE, RED, REG, NIR)."""
    return {(m := read_sensor(p)).name: m for p in paths}


def rotation_from_angles(angles_deg: tuple[float, float, float], order: str = "xyz") -> np.ndarray:
    """The rotation of three angles applied about the named axes in ``order`` (extrinsic, first letter
    first): R = R_last ... R_first."""
    R = np.eye(3)
    for axis, a in zip(order, np.radians(angles_deg), strict=True):
        c, s = np.cos(a), np.sin(a)
        m = {"x": [[1, 0, 0], [0, c, -s], [0, s, c]], "y": [[c, 0, s], [0, 1, 0], [-s, 0, c]], "z": [[c, -s, 0], [s, c, 0], [0, 0, 1]]}[axis]
        R = np.asarray(m) @ R
    return R


def _floats(text: str) -> list[float]:
    return [float(v) for v in re.split(r"[,;\s]+", text.strip()) if v]


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v, axis=1, keepdims=True)
