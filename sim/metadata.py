"""Image files as the Sequoia writes them: JPEG (RGB) and 16-bit TIFF (bands) with EXIF, GPS and XMP tags.

:func:`encode_jpeg` and :func:`encode_tiff` return the file bytes (the virtual Sequoia serves them over PTP);
:func:`read_xmp` and :func:`read_exif_gps` read them back. The TIFF writer is our own (a baseline
little-endian TIFF: one uncompressed strip, IFD0 + Exif IFD + GPS IFD, XMP in tag 700), so no library
decides where the tags go.

XMP: namespace ``http://pix4d.com/camera/1.0/`` (prefix ``Camera``) with the tags the Sequoia writes:
BandName, CentralWavelength, WavelengthFWHM (rdf:Seq), RigCameraIndex, CaptureUUID, Yaw, Pitch, Roll,
ModelType, PrincipalPoint (mm), PerspectiveFocalLength (mm), PerspectiveDistortion (k1,k2,k3,p1,p2 in the
real camera's order, k3 = 0; the simulated cameras are perspective, not the real band cameras' fisheye), VignettingPolynomial2DName and
VignettingPolynomial2D (none applied: the constant 1), SensorModel (A,B,C of SEQ-AN-01),
IrradianceList (base64 of ``<QHHHHfff`` records), IrradianceCalibrationMeasurement, GPSXYAccuracy and
GPSZAccuracy (metres, from the fix). The RGB file carries no band, rig or sensor-model tags.
"""

from __future__ import annotations

import base64
import datetime as dt
import io
import math
import re
import struct
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from typing import Any

import numpy as np

CAMERA_NS = "http://pix4d.com/camera/1.0/"
RDF_NS = "http://www.w3.org/1999/02/22-rdf-syntax-ns#"
XMP_HEADER = b"http://ns.adobe.com/xap/1.0/\x00"
MAKE = "Parrot"
MODEL = "Sequoia"

# TIFF field types
BYTE, ASCII, SHORT, LONG, RATIONAL, UNDEFINED, SRATIONAL = 1, 2, 3, 4, 5, 7, 10
_SIZES = {BYTE: 1, ASCII: 1, SHORT: 2, LONG: 4, RATIONAL: 8, UNDEFINED: 1, SRATIONAL: 8}


class MetadataError(Exception):
    """Image metadata that cannot be written or read."""


@dataclass
class GpsFix:
    lat: float
    lon: float
    alt: float
    time: dt.datetime  # aware UTC
    xy_accuracy_m: float | None = None
    z_accuracy_m: float | None = None
    dop: float | None = None


@dataclass
class ImageMeta:
    """Everything a Sequoia file says about itself."""

    time: dt.datetime  # aware UTC, capture time
    capture_uuid: str
    serial: str = "PI040416AA0SIM"
    band: str | None = None  # None for the RGB file
    central_nm: int | None = None
    fwhm_nm: int | None = None
    rig_index: int | None = None
    gps: GpsFix | None = None
    yaw_pitch_roll: tuple[float, float, float] = (0.0, 0.0, 0.0)
    exposure_s: float = 1 / 1000
    iso: int = 100
    fnumber: float = 2.2
    focal_mm: float = 3.98
    pixel_mm: float = 0.00375
    principal_mm: tuple[float, float] = (2.4, 1.8)
    distortion: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
    sensor_model: tuple[float, float, float] | None = None  # A, B, C
    irradiance: list[tuple[int, int, int, int, int, float, float, float]] = field(default_factory=list)
    irradiance_calibration: list[tuple[int, int, int, int]] = field(default_factory=list)
    software: str = "vinemap-sim"
    optics: dict[str, str] = field(default_factory=dict)  # lens tags replacing the perspective ones (sim.optics)


# -- public ------------------------------------------------------------------------------------------------
def encode_jpeg(rgb: np.ndarray, meta: ImageMeta, quality: int = 92) -> bytes:
    """JPEG bytes of an (H, W, 3) uint8 RGB image with an Exif APP1 (incl. GPS) and an XMP APP1."""
    import cv2

    if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
        raise MetadataError(f"RGB must be uint8 (H, W, 3), got {rgb.dtype} {rgb.shape}")
    ok, buf = cv2.imencode(".jpg", np.ascontiguousarray(rgb[:, :, ::-1]), [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise MetadataError("JPEG encoding failed")
    data = buf.tobytes()
    exif = b"Exif\x00\x00" + _tiff_blob(_ifd0(meta, rgb.shape[1], rgb.shape[0]), meta, None)
    xmp = XMP_HEADER + build_xmp(meta).encode("utf-8")
    segs = _app1(exif) + _app1(xmp)
    # drop the encoder's JFIF APP0: Exif wants to be the first segment
    body = data[2:]
    if body[:2] == b"\xff\xe0":
        body = body[2 + struct.unpack(">H", body[2:4])[0]:]
    return b"\xff\xd8" + segs + body


def encode_tiff(band: np.ndarray, meta: ImageMeta) -> bytes:
    """Baseline TIFF bytes of an (H, W) uint16 image with Exif, GPS and XMP."""
    if band.dtype != np.uint16 or band.ndim != 2:
        raise MetadataError(f"band must be uint16 (H, W), got {band.dtype} {band.shape}")
    h, w = band.shape
    return _tiff_blob(_ifd0(meta, w, h), meta, np.ascontiguousarray(band).astype("<u2").tobytes())


def build_xmp(meta: ImageMeta) -> str:
    """The XMP packet (UTF-8 text)."""
    attrs: dict[str, str] = {"CaptureUUID": meta.capture_uuid}
    y, p, r = meta.yaw_pitch_roll
    attrs.update({"Yaw": f"{y:.6f}", "Pitch": f"{p:.6f}", "Roll": f"{r:.6f}", "ModelType": "perspective",
                  "PrincipalPoint": f"{meta.principal_mm[0]:.6f},{meta.principal_mm[1]:.6f}",
                  "PerspectiveFocalLength": f"{meta.focal_mm:.6f}",
                  "PerspectiveDistortion": ",".join(f"{v:.8f}" for v in _real_order(meta.distortion))})
    if meta.optics.get("ModelType", "perspective") != "perspective":
        for k in ("PerspectiveFocalLength", "PerspectiveDistortion"):
            del attrs[k]
    attrs.update(meta.optics)
    if meta.gps is not None:
        if meta.gps.xy_accuracy_m is not None:
            attrs["GPSXYAccuracy"] = f"{meta.gps.xy_accuracy_m:.4f}"
        if meta.gps.z_accuracy_m is not None:
            attrs["GPSZAccuracy"] = f"{meta.gps.z_accuracy_m:.4f}"
    seqs: dict[str, list[str]] = {}
    if meta.band is not None:
        attrs["RigCameraIndex"] = str(meta.rig_index if meta.rig_index is not None else 0)
        attrs["VignettingPolynomial2DName"] = "x0y0"
        attrs["VignettingPolynomial2D"] = "1"
        if meta.sensor_model is not None:
            attrs["SensorModel"] = ",".join(f"{v:.6g}" for v in meta.sensor_model)
        if meta.irradiance:
            attrs["IrradianceList"] = base64.b64encode(pack_irradiance(meta.irradiance)).decode("ascii")
        if meta.irradiance_calibration:
            attrs["IrradianceCalibrationMeasurement"] = ";".join(
                ",".join(str(v) for v in row) for row in meta.irradiance_calibration)
        seqs = {"BandName": [meta.band], "CentralWavelength": [str(meta.central_nm)],
                "WavelengthFWHM": [str(meta.fwhm_nm)]}
    a = " ".join(f'Camera:{k}="{_esc(v)}"' for k, v in attrs.items())
    s = "".join(f"<Camera:{k}><rdf:Seq>{''.join(f'<rdf:li>{_esc(x)}</rdf:li>' for x in vals)}</rdf:Seq></Camera:{k}>"
                for k, vals in seqs.items())
    return ('<?xpacket begin="\ufeff" id="W5M0MpCehiHzreSzNTczkc9d"?>'
            '<x:xmpmeta xmlns:x="adobe:ns:meta/">'
            f'<rdf:RDF xmlns:rdf="{RDF_NS}">'
            f'<rdf:Description rdf:about="" xmlns:Camera="{CAMERA_NS}" {a}>{s}</rdf:Description>'
            '</rdf:RDF></x:xmpmeta><?xpacket end="w"?>')


def _real_order(dist: tuple[float, float, float, float]) -> tuple[float, ...]:
    """OpenCV's k1 k2 p1 p2 as the Sequoia writes them: k1 k2 k3 p1 p2."""
    k1, k2, p1, p2 = dist
    return (k1, k2, 0.0, p1, p2)


def pack_irradiance(rows: list[tuple[int, int, int, int, int, float, float, float]]) -> bytes:
    """28-byte ``<QHHHHfff`` records: timestamp us, CH0, CH1, gain index, integration ms, yaw, pitch, roll."""
    return b"".join(struct.pack("<QHHHHfff", *r) for r in rows)


def unpack_irradiance(data: bytes) -> list[tuple[int, int, int, int, int, float, float, float]]:
    if len(data) % 28:
        raise MetadataError(f"IrradianceList of {len(data)} bytes is not a whole number of 28-byte records")
    return [struct.unpack_from("<QHHHHfff", data, i) for i in range(0, len(data), 28)]  # type: ignore[misc]


def read_xmp(data: bytes) -> dict[str, Any]:
    """The ``Camera:`` tags of the XMP packet in JPEG or TIFF bytes: attributes as str, rdf:Seq as lists."""
    m = re.search(rb"<x:xmpmeta.*?</x:xmpmeta>", data, re.S)
    if m is None:
        raise MetadataError("no XMP packet")
    root = ET.fromstring(m.group(0).decode("utf-8"))
    out: dict[str, Any] = {}
    for desc in root.iter(f"{{{RDF_NS}}}Description"):
        for k, v in desc.attrib.items():
            if k.startswith(f"{{{CAMERA_NS}}}"):
                out[k[len(CAMERA_NS) + 2:]] = v
        for child in desc:
            if child.tag.startswith(f"{{{CAMERA_NS}}}"):
                out[child.tag[len(CAMERA_NS) + 2:]] = [li.text or "" for li in child.iter(f"{{{RDF_NS}}}li")]
    return out


def read_exif_gps(data: bytes) -> tuple[float, float, float]:
    """(lat, lon, alt) from the Exif GPS IFD of JPEG or TIFF bytes (read with Pillow)."""
    from PIL import Image

    with Image.open(io.BytesIO(data)) as im:
        exif = im.getexif()
        gps = exif.get_ifd(0x8825)
    if not gps:
        raise MetadataError("no GPS IFD")

    def dms(v: Any) -> float:
        return float(v[0]) + float(v[1]) / 60 + float(v[2]) / 3600

    lat = dms(gps[2]) * (1 if gps[1] == "N" else -1)
    lon = dms(gps[4]) * (1 if gps[3] == "E" else -1)
    alt = float(gps[6]) * (-1 if gps.get(5, 0) in (1, b"\x01") else 1)
    return lat, lon, alt


def yaw_pitch_roll(r_world_to_cam: np.ndarray, grid_convergence_deg: float = 0.0) -> tuple[float, float, float]:
    """Camera angles as an IMU would report them, degrees: yaw of the optical axis from north clockwise,
    pitch of the optical axis above the horizon, roll about it (0 when the image x axis is level)."""
    z = r_world_to_cam[2]
    x = r_world_to_cam[0]
    yaw = (math.degrees(math.atan2(z[0], z[1])) + grid_convergence_deg) % 360.0
    pitch = math.degrees(math.asin(max(-1.0, min(1.0, z[2]))))
    roll = math.degrees(math.asin(max(-1.0, min(1.0, -x[2]))))
    return yaw, pitch, roll


# -- TIFF structure ----------------------------------------------------------------------------------------
Entry = tuple[int, int, Any]  # tag, type, values


def _ifd0(meta: ImageMeta, width: int, height: int) -> list[Entry]:
    stamp = meta.time.astimezone(dt.UTC).strftime("%Y:%m:%d %H:%M:%S")
    return [(256, LONG, [width]), (257, LONG, [height]), (271, ASCII, MAKE), (272, ASCII, MODEL),
            (305, ASCII, meta.software), (306, ASCII, stamp)]


def _exif_ifd(meta: ImageMeta) -> list[Entry]:
    t = meta.time.astimezone(dt.UTC)
    stamp = t.strftime("%Y:%m:%d %H:%M:%S")
    px_per_mm = 1.0 / meta.pixel_mm
    return [
        (33434, RATIONAL, [_rat(meta.exposure_s, 10_000_000)]),
        (33437, RATIONAL, [_rat(meta.fnumber, 1000)]),
        (34855, SHORT, [meta.iso]),
        (36864, UNDEFINED, b"0230"),
        (36867, ASCII, stamp),
        (36868, ASCII, stamp),
        (37386, RATIONAL, [_rat(meta.focal_mm, 100_000)]),
        (37521, ASCII, f"{t.microsecond // 1000:03d}"),
        (41486, RATIONAL, [_rat(px_per_mm, 1000)]),
        (41487, RATIONAL, [_rat(px_per_mm, 1000)]),
        (41488, SHORT, [4]),  # millimetres
        (42033, ASCII, meta.serial),
    ]


def _gps_ifd(g: GpsFix) -> list[Entry]:
    t = g.time.astimezone(dt.UTC)
    e: list[Entry] = [
        (0, BYTE, bytes([2, 3, 0, 0])),
        (1, ASCII, "N" if g.lat >= 0 else "S"),
        (2, RATIONAL, _dms(abs(g.lat))),
        (3, ASCII, "E" if g.lon >= 0 else "W"),
        (4, RATIONAL, _dms(abs(g.lon))),
        (5, BYTE, bytes([0 if g.alt >= 0 else 1])),
        (6, RATIONAL, [_rat(abs(g.alt), 1000)]),
        (7, RATIONAL, [(t.hour, 1), (t.minute, 1), (t.second * 1000 + t.microsecond // 1000, 1000)]),
    ]
    if g.dop is not None:
        e.append((11, RATIONAL, [_rat(g.dop, 100)]))
    e.append((18, ASCII, "WGS-84"))
    e.append((29, ASCII, t.strftime("%Y:%m:%d")))
    if g.xy_accuracy_m is not None:
        e.append((31, RATIONAL, [_rat(g.xy_accuracy_m, 1000)]))
    return e


def _tiff_blob(ifd0: list[Entry], meta: ImageMeta, strip: bytes | None) -> bytes:
    """A little-endian TIFF: IFD0 (+ image tags when ``strip``), Exif IFD, GPS IFD, data, strip."""
    xmp = build_xmp(meta).encode("utf-8")
    entries = list(ifd0)
    if strip is not None:
        h = next(v[0] for tag, _, v in ifd0 if tag == 257)
        entries += [(258, SHORT, [16]), (259, SHORT, [1]), (262, SHORT, [1]), (273, LONG, [0]),
                    (277, SHORT, [1]), (278, LONG, [h]), (279, LONG, [len(strip)]),
                    (282, RATIONAL, [(72, 1)]), (283, RATIONAL, [(72, 1)]), (284, SHORT, [1]),
                    (296, SHORT, [2]), (339, SHORT, [1]), (700, BYTE, xmp)]
    entries += [(34665, LONG, [0])]
    if meta.gps is not None:
        entries += [(34853, LONG, [0])]
    ifds = {"0": sorted(entries), "exif": sorted(_exif_ifd(meta))}
    if meta.gps is not None:
        ifds["gps"] = sorted(_gps_ifd(meta.gps))
    # layout: header | IFD0 | its data | Exif IFD | data | GPS IFD | data | strip
    offsets: dict[str, int] = {}
    pos = 8
    for name, ents in ifds.items():
        offsets[name] = pos
        pos += 2 + 12 * len(ents) + 4
        pos += sum(_pad(_payload_len(t, v)) for _, t, v in ents if _payload_len(t, v) > 4)
    strip_at = pos
    out = bytearray(b"II*\x00" + struct.pack("<I", 8))
    for name, ents in ifds.items():
        fixed: list[Entry] = []
        for tag, typ, val in ents:
            if tag == 34665:
                val = [offsets["exif"]]
            elif tag == 34853:
                val = [offsets["gps"]]
            elif tag == 273:
                val = [strip_at]
            fixed.append((tag, typ, val))
        out += _ifd_bytes(fixed, offsets[name])
    if len(out) != strip_at:
        raise MetadataError(f"TIFF layout error: {len(out)} != {strip_at}")
    if strip is not None:
        out += strip
    return bytes(out)


def _ifd_bytes(entries: list[Entry], at: int) -> bytes:
    head = bytearray(struct.pack("<H", len(entries)))
    data = bytearray()
    data_at = at + 2 + 12 * len(entries) + 4
    for tag, typ, val in entries:
        payload = _payload(typ, val)
        count = len(payload) // _SIZES[typ]
        if len(payload) <= 4:
            head += struct.pack("<HHI", tag, typ, count) + payload.ljust(4, b"\x00")
        else:
            head += struct.pack("<HHII", tag, typ, count, data_at + len(data))
            data += payload
            if len(payload) % 2:
                data += b"\x00"
    head += struct.pack("<I", 0)
    return bytes(head + data)


def _payload(typ: int, val: Any) -> bytes:
    if typ == ASCII:
        return val.encode("ascii") + b"\x00"
    if typ in (BYTE, UNDEFINED):
        return bytes(val)
    if typ == SHORT:
        return struct.pack(f"<{len(val)}H", *val)
    if typ == LONG:
        return struct.pack(f"<{len(val)}I", *val)
    if typ in (RATIONAL, SRATIONAL):
        fmt = "<II" if typ == RATIONAL else "<ii"
        return b"".join(struct.pack(fmt, n, d) for n, d in val)
    raise MetadataError(f"unsupported TIFF type {typ}")


def _payload_len(typ: int, val: Any) -> int:
    return len(_payload(typ, val))


def _pad(n: int) -> int:
    return n + (n % 2)


def _rat(x: float, den: int) -> tuple[int, int]:
    return int(round(x * den)), den


def _dms(deg: float) -> list[tuple[int, int]]:
    d = int(deg)
    m_f = (deg - d) * 60
    m = int(m_f)
    s = (m_f - m) * 60
    return [(d, 1), (m, 1), (int(round(s * 1_000_000)), 1_000_000)]


def _app1(payload: bytes) -> bytes:
    if len(payload) + 2 > 0xFFFF:
        raise MetadataError(f"APP1 segment too large ({len(payload)} bytes)")
    return b"\xff\xe1" + struct.pack(">H", len(payload) + 2) + payload


def _esc(s: str) -> str:
    return s.replace("&", "&amp;").replace("<", "&lt;").replace(">", "&gt;").replace('"', "&quot;")
