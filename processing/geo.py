"""Geodesy for the reconstruction: CRSs, a row's local frame, and the files that carry positions.

All geometry is done in a projected metric CRS (the UTM zone of the plot unless the input already is metric
and projected) minus a local origin per row, so float32 libraries (Open3D) stay precise. Files:

- ``geo.txt`` (OpenDroneMap image geolocation): first line the CRS (``EPSG:32632``, a PROJ string or
  ``WGS84 UTM 32N``), then ``image_name x y [z] [yaw pitch roll] [horizontal_accuracy vertical_accuracy]
  [extras...]`` (angles in degrees, 0 when unknown; accuracies in metres).
- ``gcp_list.txt`` (OpenDroneMap ground control points): first line the CRS, then ``x y z px py image_name
  [gcp_name] [extras...]``; z in the CRS's linear unit (feet for a feet CRS).
- ``gnss.nmea`` + ``captures.json`` of an acquisition: the fixes interpolated at each capture time give
  the acquisition's geo.txt (see :func:`geo_from_acquisition`).
"""

from __future__ import annotations

import bisect
import datetime as dt
import json
import logging
import math
import re
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from pyproj import CRS, Transformer

from processing.context import StageError

logger = logging.getLogger(__name__)

WGS84 = CRS.from_epsg(4326)
# 1-sigma horizontal / vertical position error assumed per GGA quality when no GST sentence says better
SIGMA_BY_QUALITY: dict[int, tuple[float, float]] = {
    4: (0.02, 0.03),  # RTK fixed
    5: (0.3, 0.5),  # RTK float
    2: (0.7, 1.2),  # DGPS / SBAS
    1: (2.0, 3.5),  # autonomous GPS
    6: (5.0, 8.0),  # dead reckoning
    8: (0.02, 0.03),  # simulation: trust what the GST says, else treat as survey-grade
}
_UTM_NAME = re.compile(r"^\s*WGS\s*84\s+UTM\s+(\d{1,2})\s*([NS])\s*$", re.IGNORECASE)


class GeoError(StageError):
    """A position file, CRS or GNSS log that cannot be used."""


# -- CRS handling -----------------------------------------------------------------------------------------
def parse_crs(text: str) -> CRS:
    """A CRS from what ODM accepts on a file's first line: ``EPSG:n``, a PROJ string or ``WGS84 UTM 16N``."""
    m = _UTM_NAME.match(text)
    try:
        if m:
            zone = int(m.group(1))
            if not 1 <= zone <= 60:
                raise GeoError(f"UTM zone out of range in {text!r}")
            return CRS.from_epsg((32600 if m.group(2).upper() == "N" else 32700) + zone)
        return CRS.from_user_input(text.strip())
    except GeoError:
        raise
    except Exception as err:  # pyproj raises CRSError, and others for junk
        raise GeoError(f"unknown coordinate reference system {text.strip()!r}") from err


def crs_name(crs: CRS) -> str:
    """The shortest text that :func:`parse_crs` reads back as ``crs`` (``EPSG:n`` where there is one)."""
    auth = crs.to_authority()
    return f"{auth[0]}:{auth[1]}" if auth else crs.to_proj4()


def utm_zone(lon: float, lat: float) -> tuple[int, bool]:
    """UTM zone number and northern flag of a point, with the Norway and Svalbard exceptions."""
    if not (-180.0 <= lon <= 180.0 and -90.0 <= lat <= 90.0):
        raise GeoError(f"not a longitude/latitude: {lon}, {lat}")
    zone = int((lon + 180.0) // 6.0) + 1
    zone = min(zone, 60)
    if 56.0 <= lat < 64.0 and 3.0 <= lon < 12.0:
        zone = 32
    if 72.0 <= lat < 84.0:
        for lo, hi, z in ((0.0, 9.0, 31), (9.0, 21.0, 33), (21.0, 33.0, 35), (33.0, 42.0, 37)):
            if lo <= lon < hi:
                zone = z
    return zone, lat >= 0.0


def utm_crs(lon: float, lat: float) -> CRS:
    zone, north = utm_zone(lon, lat)
    return CRS.from_epsg((32600 if north else 32700) + zone)


def is_metric_projected(crs: CRS) -> bool:
    if not crs.is_projected:
        return False
    axes = crs.axis_info
    return bool(axes) and all(abs(a.unit_conversion_factor - 1.0) < 1e-12 for a in axes[:2])


def linear_unit_m(crs: CRS) -> float:
    """Metres per unit of the CRS's horizontal axes (1 for degrees: heights stay in metres)."""
    if crs.is_geographic or not crs.axis_info:
        return 1.0
    return float(crs.axis_info[0].unit_conversion_factor)


def working_crs(crs: CRS, xyz: np.ndarray) -> CRS:
    """The CRS the geometry is done in: ``crs`` if metric and projected, else the UTM zone of the points."""
    if is_metric_projected(crs):
        return crs
    pts = np.asarray(xyz, dtype=float).reshape(-1, 3)
    if len(pts) == 0:
        raise GeoError("no positions to choose a UTM zone from")
    lonlat = Transformer.from_crs(crs, WGS84, always_xy=True).transform(pts[:, 0], pts[:, 1])
    lon, lat = float(np.mean(lonlat[0])), float(np.mean(lonlat[1]))
    return utm_crs(lon, lat)


def transform(xyz: np.ndarray, src: CRS, dst: CRS) -> np.ndarray:
    """(N, 3) coordinates from ``src`` to ``dst``; heights are scaled by the CRSs' linear units (feet)."""
    pts = np.asarray(xyz, dtype=np.float64).reshape(-1, 3)
    if src == dst:
        return pts.copy()
    x, y = Transformer.from_crs(src, dst, always_xy=True).transform(pts[:, 0], pts[:, 1])
    z = pts[:, 2] * linear_unit_m(src) / linear_unit_m(dst)
    out = np.column_stack([np.asarray(x, float), np.asarray(y, float), z])
    if not np.all(np.isfinite(out[:, :2])):
        raise GeoError(f"coordinates outside the domain of {crs_name(dst)}")
    return out


@dataclass(frozen=True)
class LocalFrame:
    """A row's frame: the working CRS minus ``origin`` (metres; x east, y north, z up)."""

    crs: CRS
    origin: tuple[float, float, float]

    @classmethod
    def around(cls, crs: CRS, xyz: np.ndarray) -> LocalFrame:
        """Origin at the points' mean rounded to whole metres (so files stay readable)."""
        pts = np.asarray(xyz, dtype=np.float64).reshape(-1, 3)
        finite = pts[np.all(np.isfinite(pts), axis=1)]
        if len(finite) == 0:
            raise GeoError("no finite positions for a local origin")
        o = np.round(finite.mean(axis=0))
        return cls(crs, (float(o[0]), float(o[1]), float(o[2])))

    def to_local(self, xyz: np.ndarray) -> np.ndarray:
        return np.asarray(xyz, dtype=np.float64).reshape(-1, 3) - np.asarray(self.origin)

    def to_world(self, xyz: np.ndarray) -> np.ndarray:
        return np.asarray(xyz, dtype=np.float64).reshape(-1, 3) + np.asarray(self.origin)

    def to_json(self) -> dict:
        return {"crs": crs_name(self.crs), "origin": list(self.origin)}

    @classmethod
    def from_json(cls, data: dict) -> LocalFrame:
        o = data["origin"]
        return cls(parse_crs(data["crs"]), (float(o[0]), float(o[1]), float(o[2])))


# -- geo.txt ----------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class GeoEntry:
    name: str
    x: float
    y: float
    z: float = math.nan  # nan: not given
    yaw: float = 0.0
    pitch: float = 0.0
    roll: float = 0.0
    h_acc: float | None = None  # metres, 1 sigma
    v_acc: float | None = None
    extras: tuple[str, ...] = ()


@dataclass
class GeoFile:
    crs: CRS
    entries: list[GeoEntry] = field(default_factory=list)

    def by_name(self) -> dict[str, GeoEntry]:
        return {e.name: e for e in self.entries}

    def xyz(self) -> np.ndarray:
        return np.array([[e.x, e.y, e.z] for e in self.entries], dtype=np.float64).reshape(-1, 3)


def _lines(path: Path) -> list[tuple[int, str]]:
    try:
        text = Path(path).read_text(encoding="utf-8-sig")
    except (OSError, UnicodeDecodeError) as err:
        raise GeoError(f"cannot read {path}: {err}") from err
    rows = [(i + 1, ln.strip()) for i, ln in enumerate(text.splitlines())]
    return [(i, ln) for i, ln in rows if ln and not ln.startswith("#")]


def _float(tok: str, path: Path, lineno: int, what: str) -> float:
    try:
        v = float(tok)
    except ValueError as err:
        raise GeoError(f"{path}:{lineno}: {what} is not a number: {tok!r}") from err
    if not math.isfinite(v):
        raise GeoError(f"{path}:{lineno}: {what} is not finite: {tok!r}")
    return v


def read_geo(path: Path) -> GeoFile:
    """Parse an ODM ``geo.txt``; a malformed line is an error naming the file and line."""
    path = Path(path)
    lines = _lines(path)
    if not lines:
        raise GeoError(f"{path}: empty geolocation file")
    crs = parse_crs(lines[0][1])
    entries: list[GeoEntry] = []
    seen: set[str] = set()
    for lineno, ln in lines[1:]:
        tok = ln.split()
        if len(tok) < 3:
            raise GeoError(f"{path}:{lineno}: expected 'image_name x y [z ...]', got {ln!r}")
        name = tok[0]
        if name in seen:
            raise GeoError(f"{path}:{lineno}: image {name!r} listed twice")
        seen.add(name)
        nums = [_float(t, path, lineno, f"column {k + 2}") for k, t in enumerate(tok[1:9])]
        x, y = nums[0], nums[1]
        z = nums[2] if len(nums) > 2 else math.nan
        ypr = (nums[3:6] + [0.0, 0.0, 0.0])[:3]
        h_acc = nums[6] if len(nums) > 6 else None
        v_acc = nums[7] if len(nums) > 7 else None
        for acc in (h_acc, v_acc):
            if acc is not None and acc <= 0:
                raise GeoError(f"{path}:{lineno}: accuracies must be positive, got {acc}")
        entries.append(GeoEntry(name, x, y, z, ypr[0], ypr[1], ypr[2], h_acc, v_acc, tuple(tok[9:])))
    if not entries:
        raise GeoError(f"{path}: no image positions")
    return GeoFile(crs, entries)


def write_geo(path: Path, geo: GeoFile) -> Path:
    """Write ``geo`` in ODM's format (angles 0 when unknown; accuracies written when any entry has them)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    out = [crs_name(geo.crs)]
    with_acc = any(e.h_acc is not None or e.v_acc is not None for e in geo.entries)
    for e in geo.entries:
        if " " in e.name:
            raise GeoError(f"image name with a space cannot be written to geo.txt: {e.name!r}")
        cols = [e.name, f"{e.x:.4f}", f"{e.y:.4f}"]
        if math.isfinite(e.z) or with_acc:
            cols.append(f"{e.z:.4f}" if math.isfinite(e.z) else "0")
        if with_acc:
            h = e.h_acc if e.h_acc is not None else 10.0
            v = e.v_acc if e.v_acc is not None else 10.0
            cols += [f"{e.yaw:.3f}", f"{e.pitch:.3f}", f"{e.roll:.3f}", f"{h:.4f}", f"{v:.4f}"]
        out.append(" ".join(cols + list(e.extras)))
    tmp = path.with_name(path.name + ".part")
    tmp.write_text("\n".join(out) + "\n")
    tmp.replace(path)
    return path


# -- gcp_list.txt -----------------------------------------------------------------------------------------
@dataclass(frozen=True)
class GcpObservation:
    x: float
    y: float
    z: float
    px: float  # pixel column in the full-resolution image (ODM: origin at the top-left corner)
    py: float
    image: str
    name: str | None = None
    extras: tuple[str, ...] = ()


@dataclass
class GcpFile:
    crs: CRS
    observations: list[GcpObservation]

    def points(self) -> dict[str, list[GcpObservation]]:
        """Observations grouped per ground point: by name, else by identical coordinates."""
        groups: dict[str, list[GcpObservation]] = {}
        for o in self.observations:
            key = o.name if o.name else f"{o.x:.4f},{o.y:.4f},{o.z:.4f}"
            groups.setdefault(key, []).append(o)
        return groups


def read_gcp(path: Path) -> GcpFile:
    """Parse an ODM ``gcp_list.txt``."""
    path = Path(path)
    lines = _lines(path)
    if not lines:
        raise GeoError(f"{path}: empty GCP file")
    crs = parse_crs(lines[0][1])
    obs: list[GcpObservation] = []
    for lineno, ln in lines[1:]:
        tok = ln.split()
        if len(tok) < 6:
            raise GeoError(f"{path}:{lineno}: expected 'x y z px py image_name [gcp_name]', got {ln!r}")
        x, y, z, px, py = (_float(t, path, lineno, w) for t, w in zip(tok[:5], ("x", "y", "z", "px", "py"), strict=True))
        obs.append(GcpObservation(x, y, z, px, py, tok[5], tok[6] if len(tok) > 6 else None, tuple(tok[7:])))
    if not obs:
        raise GeoError(f"{path}: no ground control points")
    return GcpFile(crs, obs)


# -- GNSS log -> positions per capture --------------------------------------------------------------------
@dataclass(frozen=True)
class NmeaFix:
    time: dt.datetime  # aware UTC
    lat: float
    lon: float
    alt: float
    quality: int
    sigma_lat_m: float | None = None
    sigma_lon_m: float | None = None
    sigma_alt_m: float | None = None
    speed_mps: float | None = None  # speed over ground (RMC, else VTG): Doppler, unaffected by position walk


@dataclass
class NmeaLog:
    fixes: list[NmeaFix]
    counts: dict[str, int]  # sentences read per type, and "bad" for lines that did not parse


def read_nmea(path: Path, date: dt.date | None = None) -> NmeaLog:
    """Epochs of a NMEA log: GGA position and quality, GST sigmas and RMC date of the same time of day.

    Lines that do not parse (bad checksum, truncated, binary noise) are skipped and counted under "bad".
    ``date`` serves logs without RMC.
    """
    import pynmea2

    counts: dict[str, int] = {}
    epochs: dict[dt.time, dict] = {}
    order: list[dt.time] = []
    current_date = date
    try:
        raw = Path(path).read_bytes()
    except OSError as err:
        raise GeoError(f"cannot read {path}: {err}") from err
    for line in raw.decode("ascii", errors="replace").splitlines():
        line = line.strip()
        if not line.startswith("$"):
            if line and not line.startswith("#"):
                counts["bad"] = counts.get("bad", 0) + 1
            continue
        try:
            msg = pynmea2.parse(line, check=True)
        except (pynmea2.ParseError, ValueError, TypeError, AttributeError):
            counts["bad"] = counts.get("bad", 0) + 1
            continue
        kind = type(msg).__name__
        counts[kind] = counts.get(kind, 0) + 1
        ts = getattr(msg, "timestamp", None)
        if not isinstance(ts, dt.time):
            continue
        ep = epochs.get(ts)
        if ep is None:
            ep = epochs[ts] = {}
            order.append(ts)
        try:
            if kind == "GGA":
                q = int(msg.gps_qual or 0)
                if q > 0 and msg.lat and msg.lon:
                    ep["pos"] = (float(msg.latitude), float(msg.longitude), float(msg.altitude or 0.0), q)
            elif kind == "GST":
                ep["sig"] = tuple(
                    _opt_float(v) for v in (msg.std_dev_latitude, msg.std_dev_longitude, msg.std_dev_altitude)
                )
            elif kind == "RMC":
                if getattr(msg, "datestamp", None):
                    current_date = msg.datestamp
                    ep["date"] = msg.datestamp
                if getattr(msg, "spd_over_grnd", None) not in (None, "") and msg.status == "A":
                    ep["speed"] = float(msg.spd_over_grnd) * 1852.0 / 3600.0
            elif kind == "VTG" and "speed" not in ep and getattr(msg, "spd_over_grnd_kmph", None) not in (None, ""):
                ep["speed_vtg"] = float(msg.spd_over_grnd_kmph) / 3.6
        except (ValueError, TypeError) as err:
            counts["bad"] = counts.get("bad", 0) + 1
            logger.debug("skipping %s: %s", line, err)
            continue
        if "date" not in ep and current_date is not None:
            ep["date"] = current_date
    fixes: list[NmeaFix] = []
    for ts in order:
        ep = epochs[ts]
        if "pos" not in ep or ep.get("date") is None:
            continue
        when = dt.datetime.combine(ep["date"], ts.replace(tzinfo=None), tzinfo=dt.UTC)
        lat, lon, alt, q = ep["pos"]
        s = ep.get("sig", (None, None, None))
        fixes.append(NmeaFix(when, lat, lon, alt, q, s[0], s[1], s[2], speed_mps=ep.get("speed", ep.get("speed_vtg"))))
    fixes.sort(key=lambda f: f.time)
    return NmeaLog(fixes, counts)


def _opt_float(v: object) -> float | None:
    if v in (None, ""):
        return None
    f = float(v)  # type: ignore[arg-type]
    return f if math.isfinite(f) and f > 0 else None


def parse_time(text: str) -> dt.datetime:
    try:
        t = dt.datetime.fromisoformat(text.replace("Z", "+00:00"))
    except ValueError as err:
        raise GeoError(f"not an ISO 8601 time: {text!r}") from err
    return t if t.tzinfo else t.replace(tzinfo=dt.UTC)


def fix_sigmas(f: NmeaFix) -> tuple[float, float]:
    """(horizontal, vertical) 1-sigma metres: GST when present, else by fix quality."""
    h_default, v_default = SIGMA_BY_QUALITY.get(f.quality, (5.0, 8.0))
    if f.sigma_lat_m is not None and f.sigma_lon_m is not None:
        h = math.hypot(f.sigma_lat_m, f.sigma_lon_m) / math.sqrt(2.0)
    else:
        h = h_default
    v = f.sigma_alt_m if f.sigma_alt_m is not None else v_default
    return h, v


def interpolate_fixes(
    fixes: Sequence[NmeaFix], times: Iterable[dt.datetime], crs: CRS, *, max_gap_s: float = 1.0
) -> list[tuple[np.ndarray, float, float] | None]:
    """Per time: (xyz in ``crs``, sigma_h, sigma_v) linearly interpolated, or None outside the log or in a
    gap longer than ``max_gap_s`` (a dropout gives no position rather than an invented one)."""
    if not fixes:
        return [None for _ in times]
    xyz = transform(np.array([[f.lon, f.lat, f.alt] for f in fixes]), WGS84, crs)
    ts = [f.time.timestamp() for f in fixes]
    out: list[tuple[np.ndarray, float, float] | None] = []
    for t in times:
        s = t.timestamp()
        k = bisect.bisect_left(ts, s)
        if k < len(ts) and abs(ts[k] - s) < 1e-6:
            h, v = fix_sigmas(fixes[k])
            out.append((xyz[k], h, v))
            continue
        if k == 0 or k == len(ts) or ts[k] - ts[k - 1] > max_gap_s:
            out.append(None)
            continue
        a = (s - ts[k - 1]) / (ts[k] - ts[k - 1])
        h0, v0 = fix_sigmas(fixes[k - 1])
        h1, v1 = fix_sigmas(fixes[k])
        out.append(((1.0 - a) * xyz[k - 1] + a * xyz[k], max(h0, h1), max(v0, v1)))
    return out


def travelled(fixes: Sequence[NmeaFix], t0: dt.datetime, t1: dt.datetime, *, max_gap_s: float = 5.0) -> float | None:
    """Distance travelled between ``t0`` and ``t1`` by integrating the receiver's speed over ground
    (trapezoids; dropouts up to ``max_gap_s`` bridged linearly: a tractor's speed changes slowly); None
    when speeds are missing or a gap is longer. A Doppler speed does not wander with the position error, so this sets the metric scale
    of a row better than metre-grade positions do (1.3 % scale error measured from positions on a metric
    pass)."""
    a, b = t0.timestamp(), t1.timestamp()
    pts = [(f.time.timestamp(), f.speed_mps) for f in fixes if f.speed_mps is not None]
    if b <= a or len(pts) < 2 or pts[0][0] > a or pts[-1][0] < b:
        return None
    ts = np.array([p[0] for p in pts])
    vs = np.array([p[1] for p in pts], float)
    inner = (ts > a) & (ts < b)
    grid = np.concatenate([[a], ts[inner], [b]])
    if np.max(np.diff(grid)) > max_gap_s:
        return None
    v = np.interp(grid, ts, vs)
    return float(np.sum(0.5 * (v[1:] + v[:-1]) * np.diff(grid)))


def geo_from_acquisition(acq_dir: Path, *, max_gap_s: float = 1.0) -> GeoFile:
    """The geo.txt of an acquisition folder: each capture's RGB image at the GNSS position of its trigger
    time, in the UTM zone of the track, with the receiver's sigmas as accuracies."""
    acq_dir = Path(acq_dir)
    captures = read_captures(acq_dir / "captures.json")
    nmea = acq_dir / "gnss.nmea"
    if not nmea.is_file():
        raise GeoError(f"{acq_dir}: no gnss.nmea (and no geo.txt)")
    first = parse_time(captures[0]["time"])
    log = read_nmea(nmea, date=first.date())
    if not log.fixes:
        raise GeoError(f"{nmea}: no position fix in {sum(log.counts.values())} sentences")
    f0 = log.fixes[len(log.fixes) // 2]
    crs = utm_crs(f0.lon, f0.lat)
    times = [parse_time(c["time"]) for c in captures]
    positions = interpolate_fixes(log.fixes, times, crs, max_gap_s=max_gap_s)
    entries = []
    for cap, pos in zip(captures, positions, strict=True):
        if pos is None:
            logger.info("capture %s (%s) has no GNSS position", cap.get("seq"), cap["rgb"])
            continue
        p, h, v = pos
        entries.append(GeoEntry(cap["rgb"], float(p[0]), float(p[1]), float(p[2]), h_acc=h, v_acc=v))
    if not entries:
        raise GeoError(f"{acq_dir}: no capture falls within the GNSS log")
    logger.info("geo.txt: %d of %d captures positioned from %d fixes", len(entries), len(captures), len(log.fixes))
    return GeoFile(crs, entries)


def read_captures(path: Path) -> list[dict]:
    """captures.json, in capture order; each entry needs "time" and "rgb"."""
    try:
        caps = json.loads(Path(path).read_text())
    except (OSError, ValueError) as err:
        raise GeoError(f"cannot read {path}: {err}") from err
    if not isinstance(caps, list) or not caps:
        raise GeoError(f"{path}: expected a non-empty list of captures")
    for i, c in enumerate(caps):
        if not isinstance(c, dict) or "time" not in c or "rgb" not in c:
            raise GeoError(f"{path}: capture {i} lacks 'time' or 'rgb'")
    return sorted(caps, key=lambda c: (c.get("seq", 0), c["time"]))
