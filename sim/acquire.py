"""A pass of the tractor along one row of a synthetic world: what a real acquisition leaves, plus the truth.

    render_pass(world, row, kind, seed, out_dir, *, width=1280, height=960, spacing_m=0.5,
                progress=None, options=None) -> out_dir

``kind`` is ``"reference"`` (RTK-grade GNSS, the world as given, an earlier date) or ``"target"`` (metric
GNSS with bias and drift, a later date: the world mutated -- a few stocks died, a few replanted --, denser
canopy, other light, speed and stops). :class:`PassOptions` overrides any of these; the pass is decided
(``plan_pass``, ``sim.pass_plan``) before its first frame is rendered here.

Pass folder layout (a contract: other stages read it)
----------------------------------------------------

``ACQ_DIR/images/IMG_YYMMDD_HHMMSS_NNNN_<BAND>.<ext>``
    One capture = five files sharing ``YYMMDD_HHMMSS`` (capture time, UTC, as the camera clock set from GNSS)
    and ``NNNN`` (capture sequence number, from 0000): ``_RGB.JPG`` (8-bit sRGB JPEG) and ``_GRE.TIF``,
    ``_RED.TIF``, ``_REG.TIF``, ``_NIR.TIF`` (16-bit grey TIFF). All five are rendered from one ray cast at
    the same time and size (default 1280x960: the real band cameras' size; the real RGB is 4608x3456). The
    RGB is seen through the camera of ``camera.json``; each band through the real Sequoia's own fisheye,
    from its own lens position beside the RGB, stored turned half a turn, with the fisheye and rig XMP tags
    the real camera writes (``sim.optics``; the true rig poses in ``truth.json`` ``band_rig``). Each carries EXIF (capture
    time, exposure, ISO, f-number, focal length), EXIF GPS (the GNSS fix at the capture time, as the
    daemon geotags) and XMP ``Camera:`` tags (see ``sim.metadata``), grouped by ``Camera:CaptureUUID``.
    Band pixel values follow Parrot SEQ-AN-01: ``p = B + L * (A * exposure_s * ISO + C) / fnumber^2`` with
    ``L`` the band radiance (W/m2/sr/nm) and (A, B, C) = ``Camera:SensorModel``; no vignetting is applied
    (``VignettingPolynomial2D`` = 1). Reflectance = ``pi * L / E`` with ``E`` the sunshine irradiance of
    that band (``captures.json`` ``irradiance``, or the sunshine counts / gain / integration time).

``ACQ_DIR/gnss.nmea``
    NMEA 0183 at 10 Hz (GGA, RMC, GST, VTG per epoch, ``sim.nmea``), epochs on whole tenths of a second of
    UTC from 2 s before the tractor starts to 1 s after it stops. Positions are the camera mount point
    (the antenna is taken to sit at the camera: ``antenna_offset_m`` = [0, 0, 0] in ``truth.json``) moved
    by the pass's error model (``sim.gnss_errors``: ``rtk`` for reference, ``metric`` for target); epochs
    inside dropouts have no fix (quality 0). Altitudes are heights above sea level, geoid separation 0.

``ACQ_DIR/captures.json``
    ``[{"seq", "time" (ISO UTC, ms, "Z"), "rgb": RGB file name, "bands": {"GRE": name, ...},
    "sunshine": [8 x u32: GRE CH0, GRE CH1, RED CH0, RED CH1, REG CH0, REG CH1, NIR CH0, NIR CH1 raw counts],
    "sunshine_gain": {band: gain index}, "sunshine_integration_ms", "irradiance": {band: W/m2/nm on a
    level sensor at the capture}, "exposure_s": {"RGB" and each band}, "iso", "gps": {"lat", "lon", "alt",
    "quality"} or null, "uuid"}]`` in capture order.

``ACQ_DIR/camera.json``
    Intrinsics of the camera every image was rendered with, in the calibration-file format of
    ``processing/calibration.py``: ``{"model": "OPENCV" (or "PINHOLE" without distortion), "width",
    "height", "params": [fx, fy, cx, cy, k1, k2, p1, p2], "pixel_convention": "colmap"}`` -- COLMAP pixel
    convention (the centre of the top-left pixel is (0.5, 0.5); OpenCV's cx = cx_colmap - 0.5).

``ACQ_DIR/truth.json``
    ``{"format": "vinemap-pass-truth/1", "world": "world.json" (path relative to ACQ_DIR: the world *as on
    this pass's date*), "row", "kind", "seed", "date", "start" (ISO UTC of t = 0), "camera": camera.json,
    "cameras": [{"name" (RGB file name), "seq", "time" (ISO UTC), "t_s" (seconds from start), "center"
    [x, y, z] absolute (world CRS), "R_world_to_cam" 3x3, "speed_mps", "readout_s"}], "visible": {name:
    [stock ids with >= 1 pixel in ids/]}, "pixels": {name: {id: pixel count}}, "reflectance": {id: {"GRE",
    "RED", "REG", "NIR", "ndvi"}} (per stock, the median over captures of its pixels' reflectance in bands seen
    from the RGB's view: what the reflectance stage should find), "band_rig": {band: {"R", "t"}} (the bands'
    true rig poses, ``X_band = R X_rgb + t``), "mutation": {"removed",
    "added"} (against the input world), "stocks_in_row": [ids], "gnss": {error model}, "drive": {...},
    "light": {...}, "canopy": {...}}``.
    Camera convention: OpenCV -- ``X_cam = R_world_to_cam @ (X_world - center)``, camera x right, y down,
    z forward (the optical axis); pixel ``(u, v) = K distort(X_cam / Z_cam)`` with OpenCV's pixel
    convention for K built from ``camera.json`` minus 0.5 on cx, cy. The RGB has the real camera's rolling
    shutter by default (``PassOptions.rolling_shutter_s`` = ``LineReadoutTime`` 47.5 ms, written in its XMP;
    0 = a global shutter): image row ``v`` was exposed at ``time + (v / (height - 1) - 0.5) * readout_s``
    (``row_exposures``) and the pose given is that of the middle row; with ``readout_s`` = 0 it is exact
    for all rows. Masks, ids and depth come from the same rays; the bands stay global shutter, at ``time``.

``ACQ_DIR/masks/<RGB file name>.png``  (e.g. ``masks/IMG_260520_084012_0003_RGB.JPG.png``)
    8-bit, same size as the RGB: 255 where the pixel sees the woody part of a stock (trunk, head, cordon
    arms), 0 elsewhere (ground, leaves, shoots, posts, wires, stakes, sky). Exact (one ray per pixel).

``ACQ_DIR/ids/<RGB file name>.png``
    16-bit grey PNG, same size: 0 = no stock, otherwise **the stock id itself** (ids are >= 1 and < 65535;
    no offset), the stock of ``world.json`` that the pixel sees. ``mask = 255 * (ids > 0)``.
    Masks and ids hold every stock in view, also those of the rows behind the imaged one (seen through the
    gaps, 2-9 m away); ``truth.json`` ``stocks_in_row`` (or each stock's ``row`` in ``world.json``) tells
    which belong to the imaged row.

``ACQ_DIR/depth/<RGB file name>.png``  (only with ``PassOptions.write_depth``)
    16-bit grey PNG, same size: z of the surface seen, in the camera frame (along the optical axis), in
    millimetres; 0 where nothing is hit (sky) or beyond 65.534 m.

``ACQ_DIR/world.json``  the world on the pass's date (``sim.world`` format).
"""

from __future__ import annotations

import datetime as dt
import json
import logging
import math
import uuid
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any

import numpy as np

from sim import lighting, nmea
from sim.metadata import GpsFix, ImageMeta, encode_jpeg, encode_tiff, yaw_pitch_roll
from sim.optics import BAND_SIZE, REAL_BANDS, band_lens, band_to_rgb, render_bands, xmp_fisheye
from sim.pass_plan import DEFAULTS, KINDS, AcquireError, PassOptions, PassPlan, plan_pass
from sim.render import BANDS, Pose, Renderer
from sim.world import World, WorldError

logger = logging.getLogger(__name__)

TRUTH_FORMAT = "vinemap-pass-truth/1"
RIG_INDEX = {b: REAL_BANDS[b][3] for b in BANDS}  # GRE 0 .. NIR 3, as the real camera
# SEQ-AN-01 sensor model per band: A (gain), B (black level), C
SENSOR_MODEL = {"GRE": (5.8e6, 4096.0, 0.0), "RED": (6.3e6, 4096.0, 0.0), "REG": (7.4e6, 4096.0, 0.0),
                "NIR": (6.9e6, 4096.0, 0.0)}
FNUMBER = 2.2
ISO = 100
PIXEL_MM = 0.00375  # the band cameras' 3.75 um pixels
SUNSHINE_INTEGRATION_MS = 100
NMEA_RATE_HZ = 10


def render_pass(world: World | Path | str, row: str, kind: str, seed: int, out_dir: Path, *, width: int = 1280,
                height: int = 960, spacing_m: float = 0.5, progress: Callable[[int, int], None] | None = None,
                options: PassOptions | None = None) -> Path:
    """Render a whole pass into ``out_dir`` (layout in the module docstring); returns ``out_dir``.

    ``progress(done, total)`` is called after each capture is written.
    """
    out_dir = Path(out_dir)
    opts = options or PassOptions()
    if (out_dir / "captures.json").exists() or (out_dir / "images").exists():
        if not opts.overwrite:
            raise AcquireError(f"{out_dir} already holds a pass (overwrite=True, or --overwrite, replaces it)")
        _clear(out_dir)
    plan = plan_pass(world, row, kind, seed, width=width, height=height, spacing_m=spacing_m, options=opts)
    for sub in ("images", "masks", "ids") + (("depth",) if opts.write_depth else ()):
        (out_dir / sub).mkdir(parents=True, exist_ok=True)
    plan.world.save(out_dir / "world.json")
    _write_text(out_dir / "camera.json", json.dumps(plan.intrinsics.to_json(), indent=1))
    _write_text(out_dir / "gnss.nmea", "".join(nmea_log(plan)))
    renderer = make_renderer(plan)
    plan.intrinsics.ray_directions()  # fill the ray cache before threads share it
    for b in BANDS if opts.bands else ():
        band_lens(b, width, height).ray_directions()
    total = len(plan.times)
    logger.info("pass %s/%s row %s: %d captures at %dx%d, %d triangles", kind, plan.options.date, row, total,
                width, height, renderer.mesh.n_triangles)
    results: list[dict[str, Any]] = []
    done = 0

    def one(seq: int) -> dict[str, Any]:
        cap = render_capture(plan, renderer, seq)
        _write_capture(out_dir, cap)
        return cap["record"]

    workers = max(1, int(opts.workers))
    with ThreadPoolExecutor(max_workers=workers) as pool:
        futures = [pool.submit(one, i) for i in range(total)]
        for fut in futures:
            results.append(fut.result())
            done += 1
            if progress is not None:
                progress(done, total)
    captures = [r["capture"] for r in results]
    truth = _truth(plan, results)
    _write_text(out_dir / "captures.json", json.dumps(captures, indent=1))
    _write_text(out_dir / "truth.json", json.dumps(truth, indent=1))
    logger.info("pass written to %s", out_dir)
    return out_dir


def make_renderer(plan: PassPlan) -> Renderer:
    """A renderer of the rows the camera can see from this pass (the imaged row and those behind it)."""
    row = plan.world.row(plan.row)
    look = -plan.options.side  # the camera looks towards -side * normal... from side * normal
    names = []
    for r in plan.world.rows:
        lat = float(np.dot(r.start - row.start, row.normal)) * look
        if -2.6 <= lat <= 9.0:  # one row behind the camera (its shadows), up to four in view
            names.append(r.name)
    return Renderer(plan.world, canopy=plan.canopy, rows=names, light=plan.light(0.0))


def render_capture(plan: PassPlan, renderer: Renderer, seq: int) -> dict[str, Any]:
    """Render capture ``seq``: file bytes of the five images, mask and ids PNGs, and its records."""
    import cv2

    t_s = float(plan.times[seq])
    when = plan.when(t_s)
    centre, R = plan.drive.pose(t_s)
    pose = Pose(centre, R)
    readout = plan.options.rolling_shutter_s
    row_poses = row_exposures(plan.drive, t_s, readout, plan.intrinsics.height) if readout > 0 else None
    light = plan.light(t_s)
    frame = renderer.render(pose, plan.intrinsics, light=light, row_poses=row_poses)
    rng = np.random.default_rng([plan.seed, seq, 0x5E5])
    stamp = when.strftime("%y%m%d_%H%M%S")
    base = f"IMG_{stamp}_{seq:04d}"
    cap_uuid = str(uuid.UUID(int=int(rng.integers(0, 2**63)) << 64 | int(rng.integers(0, 2**63)), version=4))
    fix = _geotag(plan, t_s)
    gps = None if fix is None else GpsFix(fix[0], fix[1], fix[2], when, plan.gnss.sigma()[0] * math.sqrt(2),
                                          plan.gnss.sigma()[2], 0.9)
    ypr = yaw_pitch_roll(R, plan.north_deg)
    ypr = (ypr[0] + float(rng.normal(0, 1.5)), ypr[1] + float(rng.normal(0, 0.3)), ypr[2] + float(rng.normal(0, 0.3)))
    common: dict[str, Any] = dict(time=when, capture_uuid=cap_uuid, gps=gps, yaw_pitch_roll=ypr, fnumber=FNUMBER, iso=ISO,
                  focal_mm=plan.intrinsics.fx * PIXEL_MM, pixel_mm=PIXEL_MM,
                  principal_mm=(plan.intrinsics.cx * PIXEL_MM, plan.intrinsics.cy * PIXEL_MM),  # OpenCV pixels, as Parrot's
                  distortion=plan.intrinsics.dist)
    e_h = light.horizontal
    files: dict[str, bytes] = {}
    rgb = frame["rgb"]
    if plan.options.sensor_noise:
        rgb = _rgb_sensor(rgb, rng)
    rgb_exposure = _quantise_exposure(1.0 / (900.0 * e_h))
    # the readout on the camera's clock: a scenario's slowed tractor is seen by a camera that reads as slowly
    rgb_tags = {"LineReadoutTime": str(round(readout / plan.time_scale * 1e6))}
    files[f"{base}_RGB.JPG"] = encode_jpeg(rgb, ImageMeta(exposure_s=rgb_exposure, **common, optics=rgb_tags),
                                           quality=plan.options.jpeg_quality)
    irradiance = {b: lighting.E0[b] * e_h for b in BANDS}
    sunshine: list[int] = []
    gains: dict[str, int] = {}
    exposures: dict[str, float] = {"RGB": rgb_exposure}
    prev_t = float(plan.times[seq - 1]) if seq > 0 else t_s - 1.0
    size = (plan.intrinsics.width, plan.intrinsics.height)
    bands = BANDS if plan.options.bands else ()  # without: the RGB alone, 1/5 of the ray casting
    seen = render_bands(renderer, pose, size, light=light) if bands else {}  # global shutter: the capture's own pose
    band_pitch = PIXEL_MM * BAND_SIZE[0] / size[0]
    for b in bands:
        a, blk, c = SENSOR_MODEL[b]
        # auto-exposure: a 50 % reflector under this light reaches ~40 % of the range
        radiance_ref = 0.5 * irradiance[b] / math.pi
        exposure = _quantise_exposure(26000.0 * FNUMBER**2 / (radiance_ref * a * ISO))
        exposures[b] = exposure
        radiance = seen[b] * np.float32(lighting.E0[b] / math.pi)
        dn = radiance * np.float32((a * exposure * ISO + c) / FNUMBER**2)
        band = _band_sensor(dn, blk, rng, plan.options.sensor_noise)
        gain = lighting.pick_gain(irradiance[b], SUNSHINE_INTEGRATION_MS)
        gains[b] = gain
        records = _irradiance_list(plan, b, prev_t, t_s, gain, rng)
        sunshine += [records[-1][1], records[-1][2]]
        meta = ImageMeta(exposure_s=exposure, band=b, central_nm=lighting.CENTRAL_NM[b], fwhm_nm=lighting.FWHM_NM[b],
                         rig_index=RIG_INDEX[b], sensor_model=(a, blk, c), irradiance=records,
                         irradiance_calibration=_calibration_rows(b),
                         **{**common, "focal_mm": band_lens(b, *size).fx * band_pitch, "pixel_mm": band_pitch},
                         optics=xmp_fisheye(b, *size))
        files[f"{base}_{b}.TIF"] = encode_tiff(band, meta)
    ids = frame["ids"]
    if ids.max(initial=0) > 65534:
        raise AcquireError("stock id does not fit the uint16 id buffer")
    ok1, ids_png = cv2.imencode(".png", ids.astype(np.uint16), [cv2.IMWRITE_PNG_COMPRESSION, 1])
    ok2, mask_png = cv2.imencode(".png", np.where(ids > 0, 255, 0).astype(np.uint8), [cv2.IMWRITE_PNG_COMPRESSION, 1])
    if not (ok1 and ok2):
        raise AcquireError("PNG encoding failed")
    rgb_name = f"{base}_RGB.JPG"
    uniq, counts = np.unique(ids[ids > 0], return_counts=True)
    capture = {
        "seq": seq, "time": _iso(when), "rgb": rgb_name, "bands": {b: f"{base}_{b}.TIF" for b in bands},
        "sunshine": sunshine, "sunshine_gain": gains, "sunshine_integration_ms": SUNSHINE_INTEGRATION_MS,
        "irradiance": {b: round(v, 6) for b, v in irradiance.items()}, "exposure_s": exposures, "iso": ISO,
        "gps": None if fix is None else {"lat": fix[0], "lon": fix[1], "alt": round(fix[2], 4),
                                         "quality": plan.gnss.quality},
        "uuid": cap_uuid,
    }
    camera = {"name": rgb_name, "seq": seq, "time": _iso(when), "t_s": round(t_s, 4), **pose.to_json(),
              "speed_mps": round(plan.drive.speed(t_s), 4), "readout_s": readout,
              "sun_transmission": round(light.transmission, 4)}
    return {"files": files, "mask": mask_png.tobytes(), "ids": ids_png.tobytes(), "rgb_name": rgb_name,
            "record": {"capture": capture, "camera": camera,
                       "pixels": {int(k): int(v) for k, v in zip(uniq, counts, strict=True)},
                       "reflectance": _stock_reflectance(frame, ids, uniq[counts >= 20], e_h)},
            "frame": frame}


def row_exposures(drive: Any, t_s: float, readout_s: float, height: int) -> list[Pose]:
    """The pose of each image row under a rolling shutter: row ``v`` at ``t_s + (v / (height - 1) - 0.5) *
    readout_s``, the capture's time at the middle row (the Sequoia's documents do not say which row its
    timestamp names; the middle one keeps a capture's pose that of its whole image on average)."""
    return [Pose(*drive.pose(t_s + (v / (height - 1) - 0.5) * readout_s)) for v in range(height)]


def row_pose_arrays(drive: Any, t_s: float, readout_s: float, height: int) -> tuple[np.ndarray, np.ndarray]:
    """``row_exposures`` as (centres (H, 3), R_world_to_cam (H, 3, 3)): a truth camera's ``row_poses``, as
    ``processing.recon_eval.seen_surfaces`` reads them."""
    poses = row_exposures(drive, t_s, readout_s, height)
    return np.array([p.center for p in poses]), np.array([p.R_world_to_cam for p in poses])


class LiveSource:
    """An ``image_source`` for ``sim.sequoia.VirtualSequoia``: renders the pose at the time asked.

    ``source(seq_index, when)`` -> {"RGB": JPEG bytes, "GRE"/"RED"/"REG"/"NIR": TIFF bytes}; ``when`` is the
    camera's clock (aware UTC), mapped onto the planned drive (clamped to it).
    """

    def __init__(self, plan: PassPlan) -> None:
        self.plan = plan
        self.renderer = make_renderer(plan)

    def __call__(self, seq_index: int, when: dt.datetime) -> dict[str, bytes]:
        t_s = min(max(self.plan.t_of(when), 0.0), self.plan.drive.duration)
        plan = replace(self.plan, times=np.array([t_s]))
        cap = render_capture(plan, self.renderer, 0)
        out: dict[str, bytes] = {}
        for name, blob in cap["files"].items():
            out[name.rsplit("_", 1)[1].split(".")[0]] = blob
        return out


def nmea_log(plan: PassPlan) -> list[str]:
    """The 10 Hz NMEA lines of the pass (see the module docstring)."""
    lines: list[str] = []
    rng = np.random.default_rng([plan.seed, 0x6A55])
    sigma = plan.gnss.sigma()
    k0 = -2 * NMEA_RATE_HZ
    k1 = int(math.ceil((plan.drive.duration + 1.0) * NMEA_RATE_HZ))
    sats = 14
    for k in range(k0, k1 + 1):
        t_s = k / NMEA_RATE_HZ
        if k % NMEA_RATE_HZ == 0 and rng.random() < 0.1:
            sats = int(np.clip(sats + rng.choice([-1, 1]), 9, 19))
        fix = plan.fix(t_s)
        v = plan.drive.velocity(min(max(t_s, 0.0), plan.drive.duration))
        speed = max(0.0, float(np.hypot(v[0], v[1])) + float(rng.normal(0, 0.01)))  # unbiased Doppler noise
        course = (math.degrees(math.atan2(v[0], v[1])) + plan.north_deg) % 360.0 if speed > 0.05 else 0.0
        lat, lon, alt = (None, None, None) if fix is None else fix
        lines += nmea.epoch_sentences(plan.when(t_s), lat, lon, alt, quality=plan.gnss.quality if fix else 0,
                                      sats=sats if fix else 0, hdop=round(0.7 + 0.02 * (19 - sats), 2),
                                      speed_mps=speed, course_deg=course, sigma_lat_m=sigma[0],
                                      sigma_lon_m=sigma[1], sigma_alt_m=sigma[2])
    return lines


def write_preview(acq_dir: Path, out_dir: Path, index: int | None = None) -> list[Path]:
    """One RGB, one NIR (contrast-stretched to 8 bits) and one mask PNG of capture ``index`` (default:
    the middle one), plus an overlay of the mask on the RGB."""
    import cv2

    acq_dir, out_dir = Path(acq_dir), Path(out_dir)
    try:
        captures = json.loads((acq_dir / "captures.json").read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise AcquireError(f"{acq_dir} is not a pass folder: {err}") from err
    if not captures:
        raise AcquireError(f"{acq_dir} holds no capture")
    i = len(captures) // 2 if index is None else index
    if not 0 <= i < len(captures):
        raise AcquireError(f"capture index {i} out of range 0..{len(captures) - 1}")
    cap = captures[i]
    rgb = cv2.imread(str(acq_dir / "images" / cap["rgb"]), cv2.IMREAD_COLOR)
    nir = cv2.imread(str(acq_dir / "images" / cap["bands"]["NIR"]), cv2.IMREAD_UNCHANGED)
    mask = cv2.imread(str(acq_dir / "masks" / f"{cap['rgb']}.png"), cv2.IMREAD_GRAYSCALE)
    if rgb is None or nir is None or mask is None:
        raise AcquireError(f"capture {i} has missing image files")
    lo, hi = np.percentile(nir, [1, 99.5])
    nir8 = np.clip((nir.astype(np.float32) - lo) / max(hi - lo, 1.0) * 255, 0, 255).astype(np.uint8)
    overlay = rgb.copy()
    overlay[mask > 0] = (0.45 * overlay[mask > 0] + 0.55 * np.array([255, 0, 255])).astype(np.uint8)
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = [out_dir / f"{i:04d}_rgb.png", out_dir / f"{i:04d}_nir.png", out_dir / f"{i:04d}_mask.png",
             out_dir / f"{i:04d}_overlay.png"]
    for p, img in zip(paths, (rgb, nir8, mask, overlay), strict=True):
        if not cv2.imwrite(str(p), img):
            raise AcquireError(f"cannot write {p}")
    return paths


# -- internals ------------------------------------------------------------------------------------------------
def _geotag(plan: PassPlan, t_s: float) -> tuple[float, float, float] | None:
    """The last fix the receiver gave at or before ``t_s`` (what the daemon geotags with)."""
    k = math.floor(t_s * NMEA_RATE_HZ + 1e-9)
    for back in range(0, 10 * NMEA_RATE_HZ):
        tk = (k - back) / NMEA_RATE_HZ
        if plan.gnss.available(tk):
            # interpolate between the epoch before and after, as the daemon does
            lo = plan.fix(tk)
            hi = plan.fix(tk + 1 / NMEA_RATE_HZ) if back == 0 else None
            if lo is None:
                continue
            if hi is None:
                return lo
            f = (t_s - tk) * NMEA_RATE_HZ
            return (lo[0] + f * (hi[0] - lo[0]), lo[1] + f * (hi[1] - lo[1]), lo[2] + f * (hi[2] - lo[2]))
    return None


def _stock_reflectance(frame: dict[str, Any], ids: np.ndarray, stocks: np.ndarray, e_h: float) -> dict[int, list[float]]:
    """Per stock in view, the median reflectance of its pixels in each band as seen from the RGB's own view
    (GRE RED REG NIR): what reading the bands at the stock's pixels should give."""
    out = {}
    for sid in stocks:
        sel = ids == sid
        out[int(sid)] = [round(float(np.median(frame["bands"][b][sel])) / e_h, 6) for b in BANDS]
    return out


def _truth_reflectance(results: list[dict[str, Any]]) -> dict[str, dict[str, float | None]]:
    """Per stock, the median over the captures that see it (>= 20 pixels) of its per-capture band medians,
    and its NDVI (the reflectance stage's per-stock figures, from the truth)."""
    per: dict[int, list[list[float]]] = {}
    for r in results:
        for sid, vals in r.get("reflectance", {}).items():
            per.setdefault(int(sid), []).append(vals)
    out = {}
    for sid, rows in sorted(per.items()):
        m = dict(zip(BANDS, np.median(np.asarray(rows), axis=0).tolist(), strict=True))
        m["ndvi"] = (m["NIR"] - m["RED"]) / (m["NIR"] + m["RED"]) if m["NIR"] + m["RED"] > 0 else None
        out[str(sid)] = {k: None if v is None else round(v, 6) for k, v in m.items()}
    return out


def _quantise_exposure(seconds: float) -> float:
    """Nearest 1/3-stop shutter time within 1/20000 .. 1/30 s."""
    stops = round(math.log2(max(seconds, 1e-9)) * 3) / 3
    return float(min(max(2.0**stops, 1 / 20000), 1 / 30))


def _rgb_sensor(rgb: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Optics blur and sensor noise (before the JPEG's own loss)."""
    import cv2

    img = np.asarray(cv2.GaussianBlur(rgb, (0, 0), 0.6), np.float32)
    img += rng.standard_normal(img.shape[:2], dtype=np.float32)[..., None] * np.float32(1.2)
    img += rng.standard_normal(img.shape, dtype=np.float32) * np.float32(0.8)
    img += np.float32(0.5)
    np.clip(img, 0, 255, out=img)
    return img.astype(np.uint8)


def _band_sensor(dn: np.ndarray, black: float, rng: np.random.Generator, noise: bool) -> np.ndarray:
    import cv2

    sig = cv2.GaussianBlur(dn, (0, 0), 0.5)
    if noise:
        # shot noise (~ sqrt of electrons, 4 DN per electron) and read noise
        sig = sig + rng.standard_normal(sig.shape, dtype=np.float32) * np.sqrt(np.maximum(sig, 0) * 4.0 + 64.0)
    return np.clip(sig + np.float32(black) + 0.5, 0, 65535).astype(np.uint16)


def _irradiance_list(plan: PassPlan, band: str, t_prev: float, t_now: float, gain: int,
                     rng: np.random.Generator) -> list[tuple[int, int, int, int, int, float, float, float]]:
    """Sunshine records at 5 Hz since the previous capture, the last one at the capture itself."""
    step = 0.2
    n = max(1, min(50, int((t_now - t_prev) / step)))
    out = []
    boot_us = 1_800_000_000  # the camera has been on for 30 minutes at t = 0
    for i in range(n, 0, -1):
        tk = t_now - (i - 1) * step
        e = lighting.E0[band] * lighting.horizontal_irradiance(plan.sky, tk, plan.sun_az_el[1])
        c0, c1 = lighting.sunshine_counts(e, gain, SUNSHINE_INTEGRATION_MS, rng)
        f = plan.drive.forward(max(tk, 0.0))
        yaw = (math.degrees(math.atan2(f[0], f[1])) + plan.north_deg) % 360.0
        out.append((boot_us + int(round(tk * 1e6)), min(c0, 65535), min(c1, 65535), gain,
                    SUNSHINE_INTEGRATION_MS, float(yaw), float(rng.normal(0, 0.5)), float(rng.normal(0, 0.5))))
    return out


def _calibration_rows(band: str) -> list[tuple[int, int, int, int]]:
    """``IrradianceCalibrationMeasurement``: (gain index, integration ms, CH0, CH1) under 1 W/m2/nm."""
    return [(g, SUNSHINE_INTEGRATION_MS, int(round(lighting.SUNSHINE_K * lighting.GAINS[g] * SUNSHINE_INTEGRATION_MS)),
             int(round(0.37 * lighting.SUNSHINE_K * lighting.GAINS[g] * SUNSHINE_INTEGRATION_MS)))
            for g in range(len(lighting.GAINS))]


def _write_capture(out_dir: Path, cap: dict[str, Any]) -> None:
    for name, blob in cap["files"].items():
        _write_bytes(out_dir / "images" / name, blob)
    _write_bytes(out_dir / "masks" / f"{cap['rgb_name']}.png", cap["mask"])
    _write_bytes(out_dir / "ids" / f"{cap['rgb_name']}.png", cap["ids"])
    frame = cap.pop("frame", None)
    if (out_dir / "depth").is_dir() and frame is not None:
        import cv2

        z = frame["depth"]
        mm = np.where(np.isfinite(z) & (z < 65.534), np.round(z * 1000.0), 0).astype(np.uint16)
        ok, png = cv2.imencode(".png", mm, [cv2.IMWRITE_PNG_COMPRESSION, 1])
        if not ok:
            raise AcquireError("PNG encoding failed")
        _write_bytes(out_dir / "depth" / f"{cap['rgb_name']}.png", png.tobytes())


def _truth(plan: PassPlan, results: list[dict[str, Any]]) -> dict[str, Any]:
    d = plan.drive
    return {
        "format": TRUTH_FORMAT,
        "world": "world.json",
        "row": plan.row,
        "kind": plan.kind,
        "seed": plan.seed,
        "date": plan.options.date,
        "start": _iso(plan.start),
        "camera": plan.intrinsics.to_json(),
        "band_rig": {b: {"R": np.round(R, 12).tolist(), "t": np.round(t, 6).tolist()} for b, (R, t) in
                     ((b, band_to_rgb(b)) for b in BANDS)},  # X_band = R X_rgb + t (processing.band_rig)
        "cameras": [r["camera"] for r in results],
        "visible": {r["camera"]["name"]: sorted(r["pixels"]) for r in results},
        "pixels": {r["camera"]["name"]: {str(k): v for k, v in sorted(r["pixels"].items())} for r in results},
        "reflectance": _truth_reflectance(results),
        "mutation": plan.mutation,
        "stocks_in_row": [s.id for s in plan.world.stocks_in_row(plan.row)],
        "gnss": {"model": plan.gnss_kind, "quality": plan.gnss.quality, "seed": plan.gnss.seed,
                 "bias_m": list(plan.gnss.bias_m), "walk_m": plan.gnss.walk_m, "noise_m": plan.gnss.noise_m,
                 "reported_sigma_m": list(plan.gnss.sigma()), "dropouts": [list(x) for x in plan.gnss.dropouts],
                 "antenna_offset_m": [0.0, 0.0, 0.0], "rate_hz": NMEA_RATE_HZ},
        "drive": {**{k: v for k, v in asdict(d.params).items()}, "duration_s": round(d.duration, 3),
                  "stops_at": [[round(a, 3), round(b, 3)] for a, b in d.stops_at]},
        "light": {"sun_azimuth_deg": round(plan.sun_az_el[0], 3), "sun_elevation_deg": round(plan.sun_az_el[1], 3),
                  "cloud_cover": plan.sky.cover, "E0": lighting.E0, "grid_north_deg": round(plan.north_deg, 5)},
        "canopy": {"state": plan.canopy.state, "density": plan.canopy.density, "seed": plan.canopy.seed},
        "spacing_m": float(np.median(np.diff([d.distance(t) for t in plan.times]))) if len(plan.times) > 1 else None,
    }


def _iso(t: dt.datetime) -> str:
    return t.astimezone(dt.UTC).strftime("%Y-%m-%dT%H:%M:%S.") + f"{t.microsecond // 1000:03d}Z"


def _write_bytes(path: Path, data: bytes) -> None:
    tmp = path.with_name(path.name + ".part")
    tmp.write_bytes(data)
    tmp.replace(path)


def _write_text(path: Path, text: str) -> None:
    _write_bytes(path, text.encode("utf-8"))


def _clear(out_dir: Path) -> None:
    for sub in ("images", "masks", "ids", "depth"):
        d = out_dir / sub
        if d.is_dir():
            for f in d.iterdir():
                f.unlink()
    for name in ("captures.json", "truth.json", "camera.json", "gnss.nmea", "world.json"):
        (out_dir / name).unlink(missing_ok=True)


# public names for what ``sim.scenario`` reuses (the private ones stay for it)
irradiance_records = _irradiance_list
truth_document = _truth

__all__ = ["DEFAULTS", "KINDS", "AcquireError", "LiveSource", "PassOptions", "PassPlan", "WorldError", "make_renderer",
           "irradiance_records", "nmea_log", "plan_pass", "render_capture", "render_pass", "truth_document",
           "write_preview"]
