"""What a Sequoia band image says about itself: XMP ``Camera:`` tags and EXIF exposure, and the
radiometry built on them (Parrot application note SEQ-AN-01; facts in shared/docs/SEQUOIA.md).

- Band radiance: ``I = fnumber^2 * (p - B) / (A * exposure_s * ISO + C)`` with A, B, C from
  ``Camera:SensorModel``, after dividing the pixel value p by the vignetting polynomial.
- Sunshine irradiance of the band: ``IrradianceList`` records (CH0 count, gain index, integration ms);
  the sensor is linear with no black level, ``count ~ gain(index) * integration * irradiance``; relative
  gains come from ``IrradianceCalibrationMeasurement`` rows ``(gain index, integration ms, CH0, CH1)``.
- Reflectance = pi * radiance / irradiance of the same band (absolute where the irradiance calibration
  rows are present, proportional otherwise).
"""

from __future__ import annotations

import base64
import re
import struct
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

_XMP = re.compile(rb"<x:xmpmeta.*?</x:xmpmeta>", re.DOTALL)
_TAG = re.compile(r"Camera:(\w+)\s*=\s*\"([^\"]*)\"|<Camera:(\w+)>(.*?)</Camera:\w+>", re.DOTALL)
_IRR_RECORD = struct.Struct("<QHHHHfff")
EXIF_EXPOSURE, EXIF_FNUMBER, EXIF_ISO = 33434, 33437, 34855


class MetadataError(Exception):
    """A band image without the tags radiometry needs."""


@dataclass
class BandMeta:
    band: str | None
    tags: dict[str, str] = field(default_factory=dict)
    exposure_s: float | None = None
    fnumber: float | None = None
    iso: float | None = None

    def floats(self, name: str) -> list[float]:
        text = self.tags.get(name)
        if text is None:
            return []
        return [float(v) for v in re.split(r"[,;\s]+", text.strip()) if v]


def read_xmp_tags(path: Path) -> dict[str, str]:
    """The ``Camera:`` tags of the XMP packet inside a JPEG or TIFF (attribute or element form)."""
    data = Path(path).read_bytes()
    m = _XMP.search(data)
    if not m:
        return {}
    text = m.group(0).decode("utf-8", "replace")
    tags: dict[str, str] = {}
    for attr, value, elem, body in _TAG.findall(text):
        if attr:
            tags[attr] = value
        else:
            items = re.findall(r"<rdf:li>(.*?)</rdf:li>", body, re.DOTALL)
            tags[elem] = ",".join(i.strip() for i in items) if items else body.strip()
    return tags


def read_band(path: Path) -> tuple[np.ndarray, BandMeta]:
    """A band TIFF's pixels (float32) and metadata."""
    import tifffile

    with tifffile.TiffFile(path) as tif:
        page = tif.pages.first
        pixels = page.asarray().astype(np.float32)
        exif = {}
        if "ExifTag" in page.tags:
            exif = {k: v for k, v in page.tags["ExifTag"].value.items()}
        def num(name: str, code: int) -> float | None:
            v = exif.get(name, exif.get(code))
            if v is None and code in page.tags:
                v = page.tags[code].value
            if isinstance(v, tuple):
                v = v[0] / v[1] if len(v) == 2 and v[1] else v[0]
            return float(v) if v is not None else None
        tags = read_xmp_tags(path)
        meta = BandMeta(
            band=tags.get("BandName"),
            tags=tags,
            exposure_s=num("ExposureTime", EXIF_EXPOSURE),
            fnumber=num("FNumber", EXIF_FNUMBER),
            iso=num("ISOSpeedRatings", EXIF_ISO) or num("PhotographicSensitivity", EXIF_ISO),
        )
    return pixels, meta


def vignetting(meta: BandMeta, shape: tuple[int, int]) -> np.ndarray:
    """V(x, y) = sum c_ij (x/W)^i (y/H)^j from ``VignettingPolynomial2DName`` (``x<i>y<j>`` terms) and
    ``VignettingPolynomial2D`` (coefficients); ones where the camera wrote none."""
    h, w = shape
    powers = [int(p) for p in re.findall(r"\d+", meta.tags.get("VignettingPolynomial2DName", ""))]
    coeffs = meta.floats("VignettingPolynomial2D")
    if not coeffs or len(powers) != 2 * len(coeffs):
        return np.ones(shape, dtype=np.float32)
    x = (np.arange(w, dtype=np.float32) / w)[None, :]
    y = (np.arange(h, dtype=np.float32) / h)[:, None]
    v = np.zeros(shape, dtype=np.float32)
    for k, c in enumerate(coeffs):
        v += c * x ** powers[2 * k] * y ** powers[2 * k + 1]
    return np.where(v > 1e-6, v, 1.0)


def radiance(pixels: np.ndarray, meta: BandMeta) -> np.ndarray:
    """Band radiance (arbitrary but consistent units) from raw pixel values."""
    model = meta.floats("SensorModel")
    if len(model) < 3 or not meta.exposure_s or not meta.iso or not meta.fnumber:
        raise MetadataError(f"band {meta.band}: SensorModel, ExposureTime, ISO or FNumber missing")
    a, b, c = model[:3]
    p = pixels / vignetting(meta, pixels.shape[:2])
    return (meta.fnumber**2 * (p - b) / (a * meta.exposure_s * meta.iso + c)).astype(np.float32)


def irradiance(meta: BandMeta) -> float:
    """The band's sunshine irradiance (relative units) at this image, from its IrradianceList."""
    text = meta.tags.get("IrradianceList")
    if not text:
        raise MetadataError(f"band {meta.band}: no IrradianceList")
    try:
        raw = base64.b64decode(text)
    except ValueError as err:
        raise MetadataError(f"band {meta.band}: IrradianceList is not base64") from err
    n = len(raw) // _IRR_RECORD.size
    if n == 0:
        raise MetadataError(f"band {meta.band}: IrradianceList holds no record")
    gains = relative_gains(meta)
    values = []
    for k in range(n):
        _, ch0, _, gain_index, integration_ms, *_ = _IRR_RECORD.unpack_from(raw, k * _IRR_RECORD.size)
        if integration_ms > 0:
            values.append(ch0 / (gains.get(gain_index, 1.0) * integration_ms))
    if not values:
        raise MetadataError(f"band {meta.band}: IrradianceList records have no integration time")
    return float(np.median(values))


def relative_gains(meta: BandMeta) -> dict[int, float]:
    """Counts per millisecond per unit irradiance for each gain index, from IrradianceCalibrationMeasurement
    (the sensor read under a known light, 1 W/m2/nm, at each gain); with it the irradiance comes out in
    W/m2/nm. Empty (no calibration rows) means every gain taken as 1: relative units."""
    rows = meta.floats("IrradianceCalibrationMeasurement")
    per: dict[int, float] = {}
    for k in range(0, len(rows) - 3, 4):
        index, integration, ch0 = int(rows[k]), rows[k + 1], rows[k + 2]
        if integration > 0 and ch0 > 0:
            per[index] = ch0 / integration
    return per
