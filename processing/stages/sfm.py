"""SfM stage: camera poses of a row's images with pycolmap (CPU), GNSS positions as pose priors.

The whole image is used (stock masks only restrict the dense step: stock-only SfM distorts the geometry).
Features are SIFT at a reduced working resolution (``settings.sfm_image_size``, long side) and written at
the image's native pixel coordinates, so the model's camera is the calibrated native camera. Images are
matched in driving order with their ``settings.sfm_overlap`` successors (a row is a loop-free strip), the
calibrated camera is held fixed, and GNSS positions enter the incremental mapper's bundle adjustment as
``PosePrior`` rows with their sigmas (``use_prior_position``), in the row's local frame (working CRS minus
a local origin, see :mod:`processing.geo`).

:class:`FeatureStore` is the incremental entry point: ``add(image)`` extracts one image's features and
matches it against the previous ones as soon as it arrives, so this work can run while the row is still
being driven; :func:`run` then only adds the images not yet in the store and maps.

A row the mapper cannot chain into one model (a missed trigger, a few long steps) keeps every model of at
least 3 images when there are positions: ``models/<k>`` each as mapped, ``model/`` all of them together
(joined and levelled model by model in the georef stage).

Output ``work_dir/sfm/``: ``database.db``, ``model/`` (COLMAP binary model, local frame), ``models/`` (a
split row's), ``frame.json`` (the local frame: CRS and origin), ``summary.json`` (written last: its presence
marks the stage done; ``models``: the images of each model mapped).
"""

from __future__ import annotations

import json
import logging
import shutil
import time
from collections import deque
from concurrent.futures import Future
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from processing.calibration import Calibration, read_calibration
from processing.context import MissingInput, StageContext, StageError
from processing.geo import GeoFile, LocalFrame, read_captures, read_geo, transform, working_crs
from processing.procpool import ProcessPool
from processing.threads import limit_blas

logger = logging.getLogger(__name__)

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".tif", ".tiff")


class SfmError(StageError):
    """Structure from motion could not pose the images."""


@dataclass(frozen=True)
class SfmOptions:
    image_size: int = 800  # working long side, pixels (features are written at native coordinates)
    max_features: int = 4096
    first_octave: int = 0  # -1 doubles the image first: 4x the time for features we do not need
    peak_threshold: float = 0.004  # below COLMAP's 0.0067: bark and soil are low-contrast
    overlap: int = 2  # successors each image is matched with (beyond the 2nd: ~20 matches, no help)
    threads: int = 2
    min_inliers: int = 15
    seed: int = 0

    @classmethod
    def from_settings(cls, settings: Any) -> SfmOptions:
        return cls(
            image_size=getattr(settings, "sfm_image_size", cls.image_size),
            max_features=getattr(settings, "sfm_max_features", cls.max_features),
            overlap=getattr(settings, "sfm_overlap", cls.overlap),
            threads=getattr(settings, "threads", cls.threads),
        )


@dataclass(frozen=True)
class Prior:
    position: tuple[float, float, float]  # local frame, metres
    sigma_h: float
    sigma_v: float


# -- inputs -----------------------------------------------------------------------------------------------
def ordered_images(images_dir: Path, acq_dir: Path | None = None) -> list[Path]:
    """The RGB images in driving order: captures.json order when there is one, else by name."""
    if acq_dir is not None and (acq_dir / "captures.json").is_file():
        names = [c["rgb"] for c in read_captures(acq_dir / "captures.json")]
        paths = [images_dir / n for n in names]
        missing = [p.name for p in paths if not p.is_file()]
        if missing:
            logger.warning("%d captured images missing from %s (first: %s)", len(missing), images_dir, missing[0])
        return [p for p in paths if p.is_file()]
    if not images_dir.is_dir():
        raise MissingInput(f"no image folder {images_dir}")
    paths = sorted(p for p in images_dir.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES and p.is_file())
    rgb = [p for p in paths if p.stem.upper().endswith("_RGB")]
    return rgb or paths


def read_gray(path: Path, long_side: int) -> tuple[np.ndarray, tuple[int, int]]:
    """The image in grey at about ``long_side`` pixels, and its native (width, height) (``read_scaled``)."""
    return read_scaled(path, long_side)


def read_scaled(path: Path, long_side: int, *, color: bool = False, error: type[StageError] = SfmError) -> tuple[np.ndarray, tuple[int, int]]:
    """The image (grey, or BGR with ``color``) at about ``long_side`` pixels, and its native (width, height).

    JPEGs are decoded at 1/2, 1/4 or 1/8 scale by libjpeg where that still covers ``long_side``, which is
    several times faster than decoding a 4608x3456 Sequoia frame in full (measured: 0.03 against 0.12 CPU
    s to an 800x600 colour image, the resize included)."""
    import cv2

    native = image_size(path)
    scale = max(native) / float(long_side)
    flag = cv2.IMREAD_COLOR if color else cv2.IMREAD_GRAYSCALE
    if path.suffix.lower() in (".jpg", ".jpeg"):
        reduced = ((8, cv2.IMREAD_REDUCED_COLOR_8), (4, cv2.IMREAD_REDUCED_COLOR_4), (2, cv2.IMREAD_REDUCED_COLOR_2)) if color else \
            ((8, cv2.IMREAD_REDUCED_GRAYSCALE_8), (4, cv2.IMREAD_REDUCED_GRAYSCALE_4), (2, cv2.IMREAD_REDUCED_GRAYSCALE_2))
        for r, f in reduced:
            if scale >= r:
                flag = f
                break
    img = cv2.imread(str(path), flag)
    if img is None:
        raise error(f"cannot read image {path}")
    if max(img.shape[:2]) > long_side * 1.01:
        s = long_side / max(img.shape[:2])
        img = cv2.resize(img, (round(img.shape[1] * s), round(img.shape[0] * s)), interpolation=cv2.INTER_AREA)
    return np.ascontiguousarray(img), native


def image_size(path: Path) -> tuple[int, int]:
    """(width, height) from the file header, without decoding the pixels."""
    from PIL import Image

    try:
        with Image.open(path) as im:
            return int(im.width), int(im.height)
    except OSError as err:
        raise SfmError(f"cannot read image {path}: {err}") from err


def resolve_camera(ctx: StageContext, native: tuple[int, int], first: Path | None = None) -> Calibration | None:
    """The calibration to hold fixed, scaled to the images' size; without a file, the factory model in
    the ``first`` image's XMP (``processing.sequoia_camera``); None when there is neither."""
    given = ctx.camera_path or getattr(ctx.settings, "camera", None)
    path = Path(given) if given is not None else ctx.acq_dir / "camera.json"
    if not path.is_file():
        if given is not None:
            raise MissingInput(f"no calibration file {path}")
        from processing.sequoia_camera import factory_calibration

        refine = bool(getattr(ctx.settings, "sfm_refine_factory_camera", False))
        return factory_calibration(first, native, refine=refine) if first is not None else None
    cal = read_calibration(path)
    if (cal.width, cal.height) != native:
        if abs(cal.width / cal.height - native[0] / native[1]) > 0.01:
            raise SfmError(f"calibration {path} is {cal.width}x{cal.height}; images are {native[0]}x{native[1]}")
        cal = cal.scaled(*native)
    return cal


def resolve_geo(ctx: StageContext) -> Path | None:
    """The geo.txt of the input: given, in the acquisition, or written from its GNSS log; None if none."""
    from processing.geo import geo_from_acquisition, write_geo

    if ctx.geo_path is not None:
        if not ctx.geo_path.is_file():
            raise MissingInput(f"no geolocation file {ctx.geo_path}")
        return ctx.geo_path
    if (ctx.acq_dir / "geo.txt").is_file():
        return ctx.acq_dir / "geo.txt"
    if (ctx.acq_dir / "gnss.nmea").is_file() and (ctx.acq_dir / "captures.json").is_file():
        out = ctx.stage_dir("sfm") / "geo.txt"
        if not out.is_file():
            write_geo(out, geo_from_acquisition(ctx.acq_dir))
        return out
    return None


def priors_from_geo(geo: GeoFile, default_sigma: tuple[float, float] = (2.0, 3.5)) -> tuple[LocalFrame, dict[str, Prior]]:
    """Positions of geo.txt in the row's local frame (working CRS minus a rounded mean origin)."""
    xyz = geo.xyz()
    z_missing = ~np.isfinite(xyz[:, 2])
    xyz[z_missing, 2] = 0.0
    crs = working_crs(geo.crs, xyz)
    world = transform(xyz, geo.crs, crs)
    frame = LocalFrame.around(crs, world)
    local = frame.to_local(world)
    priors = {}
    for e, p, zm in zip(geo.entries, local, z_missing, strict=True):
        h = e.h_acc if e.h_acc is not None else default_sigma[0]
        v = e.v_acc if e.v_acc is not None else default_sigma[1]
        priors[e.name] = Prior((float(p[0]), float(p[1]), float(p[2])), h, 1e3 if zm else v)
    return frame, priors


# -- incremental feature store ----------------------------------------------------------------------------
@dataclass
class Features:
    """One image's SIFT features at native pixel coordinates."""

    name: str
    native: tuple[int, int]  # (width, height)
    keypoints: np.ndarray  # (N, 4) float32 x, y, scale, orientation
    descriptors: np.ndarray  # (N, 128) uint8


_EXTRACTORS: dict[tuple[Any, ...], Any] = {}


def _extractor(options: SfmOptions) -> Any:
    import pycolmap

    key = (options.max_features, options.first_octave, options.peak_threshold)
    if key not in _EXTRACTORS:
        ex = pycolmap.FeatureExtractionOptions()
        ex.num_threads = 1
        ex.sift.max_num_features = options.max_features
        ex.sift.first_octave = options.first_octave
        ex.sift.peak_threshold = options.peak_threshold
        _EXTRACTORS[key] = pycolmap.FeatureExtractor.create(ex, pycolmap.Device.cpu)
    return _EXTRACTORS[key]


def extract(path: Path, options: SfmOptions) -> Features:
    """SIFT of one image at the working resolution, keypoints scaled to native pixels. A plain function
    of its arguments, so it runs in a worker process: pycolmap's extractor holds the GIL."""
    import pycolmap

    path = Path(path)
    gray, native = read_gray(path, options.image_size)
    kp, desc = _extractor(options).extract_from_uint8_array(gray)
    mat = np.array(pycolmap.keypoints_to_matrix(kp), dtype=np.float32).reshape(-1, 4)
    mat[:, :3] *= native[0] / gray.shape[1]  # x, y, scale to native pixels; orientation unchanged
    return Features(path.name, native, mat, np.ascontiguousarray(np.asarray(desc.data, dtype=np.uint8)))


class Extractors:
    """Feature extraction in ``workers`` worker processes (0: in this one); futures resolve in order.

    pycolmap's extractor keeps the GIL for its whole run, so threads would not overlap it with the
    matching; worker processes (:class:`processing.procpool.ProcessPool`) do."""

    def __init__(self, options: SfmOptions, workers: int = 1):
        self.options = options
        self._pool = ProcessPool(workers, error=SfmError)

    def submit(self, path: Path) -> Future[Features]:
        return self._pool.submit(extract, Path(path), self.options)

    def close(self) -> None:
        self._pool.close()


@dataclass
class _Recent:
    image_id: int
    unit: np.ndarray  # (N, 128) float32 unit descriptors
    points: np.ndarray  # (N, 2) float64 native pixel coordinates

    @classmethod
    def of(cls, image_id: int, keypoints: np.ndarray, descriptors: np.ndarray) -> _Recent:
        return cls(image_id, unit_descriptors(descriptors), np.asarray(keypoints)[:, :2].astype(np.float64))


class FeatureStore:
    """A COLMAP database filled one image at a time (``commit`` of its ``extract``-ed features): features,
    pose prior, matches with the previous ``options.overlap`` images, two-view geometry. Safe to reopen
    (images already in it are skipped; the last ones are matched with the next)."""

    def __init__(self, db_path: Path, camera: Calibration | None, options: SfmOptions, *, native: tuple[int, int] | None = None):
        import pycolmap

        self.options = options
        self.db_path = Path(db_path)
        self.db_path.parent.mkdir(parents=True, exist_ok=True)
        self.db = pycolmap.Database.open(str(self.db_path))
        self.calibration = camera
        self._recent: deque[_Recent] = deque(maxlen=max(1, options.overlap))
        self.seconds: dict[str, float] = {"match": 0.0}
        self._tvg = pycolmap.TwoViewGeometryOptions()
        self._tvg.min_num_inliers = options.min_inliers
        self._tvg.ransac.random_seed = options.seed
        self._camera_id: int | None = None
        self._rig_id: int | None = None
        self._camera: Any = None
        self._names = {im.name: im.image_id for im in self.db.read_all_images()}
        cams = self.db.read_all_cameras()
        if cams:
            self._camera = cams[0]
            self._camera_id = cams[0].camera_id
            rigs = self.db.read_all_rigs()
            self._rig_id = rigs[0].rig_id if rigs else None
        elif native is not None:
            self._ensure_camera(native)
        self._reload_recent()

    # public
    def __contains__(self, name: str) -> bool:
        return name in self._names

    def names(self) -> list[str]:
        return list(self._names)

    def commit(self, feats: Features, prior: Prior | None = None) -> int:
        """Store and match one image's features (driving order); returns its image id."""
        with limit_blas(1):
            return self._commit(feats, prior)

    def _commit(self, feats: Features, prior: Prior | None) -> int:
        import pycolmap

        if feats.name in self._names:
            return self._names[feats.name]
        t0 = time.perf_counter()
        self._ensure_camera(feats.native)
        if (self._camera.width, self._camera.height) != feats.native:
            raise SfmError(f"{feats.name} is {feats.native[0]}x{feats.native[1]}, the row's camera {self._camera.width}x{self._camera.height}")
        image = pycolmap.Image(name=feats.name, camera_id=self._camera_id)
        image_id = self.db.write_image(image)
        image = self.db.read_image(image_id)
        frame = pycolmap.Frame()
        assert self._rig_id is not None
        frame.rig_id = self._rig_id
        frame.add_data_id(image.data_id)
        self.db.write_frame(frame)
        self.db.write_keypoints(image_id, feats.keypoints)
        self.db.write_descriptors(image_id, pycolmap.FeatureDescriptors(pycolmap.FeatureExtractorType.SIFT, feats.descriptors))
        if prior is not None:
            self._write_prior(image, prior)
        self._names[feats.name] = image_id
        cur = _Recent.of(image_id, feats.keypoints, feats.descriptors)
        for prev in self._recent:
            self._match(prev, cur)
        self._recent.append(cur)
        self.seconds["match"] += time.perf_counter() - t0
        return image_id

    def write_priors(self, priors: dict[str, Prior]) -> int:
        """Pose priors for the stored images that have none yet (features may be extracted while the row
        is driven, before the GNSS log is complete); returns how many were written."""
        have = {p.corr_data_id.id for p in self.db.read_all_pose_priors()}
        n = 0
        for name, image_id in self._names.items():
            if image_id not in have and name in priors:
                self._write_prior(self.db.read_image(image_id), priors[name])
                n += 1
        return n

    def _write_prior(self, image: Any, prior: Prior) -> None:
        import pycolmap

        pp = pycolmap.PosePrior()
        pp.corr_data_id = image.data_id
        pp.position = np.array(prior.position, dtype=np.float64)
        pp.position_covariance = np.diag([prior.sigma_h**2, prior.sigma_h**2, prior.sigma_v**2])
        pp.coordinate_system = pycolmap.PosePriorCoordinateSystem.CARTESIAN
        self.db.write_pose_prior(pp)

    def close(self) -> None:
        if self.db is not None:
            self.db.close()
            self.db = None  # type: ignore[assignment]

    def __enter__(self) -> FeatureStore:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # private
    def _reload_recent(self) -> None:
        """On reopening (a row followed live, a resumed stage), the last images stored are the next one's
        neighbours: without them the chain of matches would break where the store was closed."""
        for image_id in sorted(self._names.values())[-max(1, self.options.overlap) :]:
            self._recent.append(
                _Recent.of(image_id, self.db.read_keypoints(image_id), self.db.read_descriptors(image_id).data)
            )

    def _ensure_camera(self, native: tuple[int, int]) -> None:
        import pycolmap

        if self._camera_id is not None:
            return
        if self.calibration is not None:
            cam = self.calibration.scaled(*native).to_colmap() if (self.calibration.width, self.calibration.height) != native else self.calibration.to_colmap()
        else:  # unknown camera: COLMAP's default guess, refined by the mapper
            f = 1.2 * max(native)
            cam = pycolmap.Camera(model="SIMPLE_RADIAL", width=native[0], height=native[1], params=[f, native[0] / 2, native[1] / 2, 0.0])
        self._camera_id = self.db.write_camera(cam)
        self._camera = self.db.read_camera(self._camera_id)
        rig = pycolmap.Rig()
        rig.add_ref_sensor(pycolmap.sensor_t(pycolmap.SensorType.CAMERA, self._camera_id))
        self._rig_id = self.db.write_rig(rig)

    def _match(self, a: _Recent, b: _Recent) -> None:
        import pycolmap

        matches = match_descriptors(a.unit, b.unit)
        if len(matches) < self.options.min_inliers:
            return
        self.db.write_matches(a.image_id, b.image_id, matches)
        if self.calibration is not None:
            tvg = pycolmap.estimate_calibrated_two_view_geometry(self._camera, a.points, self._camera, b.points, matches, self._tvg)
        else:
            tvg = pycolmap.estimate_two_view_geometry(self._camera, a.points, self._camera, b.points, matches, self._tvg)
        if len(tvg.inlier_matches) >= self.options.min_inliers:
            self.db.write_two_view_geometry(a.image_id, b.image_id, tvg)


def unit_descriptors(desc: np.ndarray) -> np.ndarray:
    d = np.asarray(desc, dtype=np.float32).reshape(-1, 128)
    n = np.linalg.norm(d, axis=1, keepdims=True)
    return d / np.maximum(n, 1e-12)


def match_descriptors(a: np.ndarray, b: np.ndarray, *, max_ratio: float = 0.8, max_angle: float = 0.7) -> np.ndarray:
    """Mutual nearest neighbours of unit SIFT descriptors passing COLMAP's tests (angle <= ``max_angle``
    radians, ratio of best to second-best angle < ``max_ratio``), as (M, 2) uint32 index pairs.

    One BLAS product instead of pycolmap's per-call matcher, whose set-up costs ~0.3 s a pair here."""
    if len(a) < 2 or len(b) < 2:
        return np.zeros((0, 2), np.uint32)
    sim = a @ b.T
    rows = np.arange(len(a))
    j1 = np.argmax(sim, axis=1)
    s1 = sim[rows, j1].copy()
    back = np.argmax(b @ a.T, axis=1)  # a second product: numpy's argmax down columns is 3x slower
    sim[rows, j1] = -2.0
    s2 = sim.max(axis=1)
    a1 = np.arccos(np.clip(s1, -1.0, 1.0))
    a2 = np.arccos(np.clip(s2, -1.0, 1.0))
    ok = (a1 <= max_angle) & (a1 < max_ratio * a2) & (back[j1] == rows)
    idx = np.nonzero(ok)[0]
    return np.column_stack([idx, j1[idx]]).astype(np.uint32)


# -- mapping ----------------------------------------------------------------------------------------------
@dataclass
class SfmSummary:
    images: int
    registered: int
    registered_names: list[str]
    unregistered_names: list[str]
    points3d: int
    mean_reprojection_px: float
    priors: int
    fixed_camera: bool
    models: list[int] = field(default_factory=list)  # images of each model the mapper made (several: models/<k>)
    seconds: dict[str, float] = field(default_factory=dict)


def map_database(db_path: Path, images_dir: Path, out_dir: Path, *, fixed_camera: bool, use_priors: bool, options: SfmOptions, scale: float = 1.0) -> tuple[list[Any], list[int]]:
    """Incremental mapping of the database; returns the reconstructions (pycolmap.Reconstruction) kept, the
    largest first, and the sizes of all the mapper made: where the row split into several and there are
    positions, all of them (to be joined), else the largest.

    ``scale`` is native / working resolution: pixel thresholds are scaled with it since the features are
    stored at native coordinates."""
    import pycolmap

    pycolmap.set_random_seed(options.seed)
    ip = pycolmap.IncrementalPipelineOptions()
    # one thread: Ceres sums a multi-threaded bundle adjustment in a different order each run (two runs
    # on the 11 castle photographs at 2000 px, past COLMAP's 50,000 residuals where it goes multi-threaded,
    # differed by 5e-15; on one thread they are equal), and the incremental mapper's thresholds can turn
    # such differences into other points and registrations: the same input must give the same model.
    # Measured cost there: 13.3 s against 8.7-13.6 s on two threads (a loaded machine); none below 50,000.
    ip.num_threads = 1
    ip.random_seed = options.seed
    ip.multiple_models = True
    ip.min_model_size = 3
    ip.extract_colors = False
    ip.min_num_matches = options.min_inliers
    if fixed_camera:
        ip.ba_refine_focal_length = False
        ip.ba_refine_principal_point = False
        ip.ba_refine_extra_params = False
        ip.mapper.abs_pose_refine_focal_length = False
        ip.mapper.abs_pose_refine_extra_params = False
    # fewer bundle adjustments (measured 7.2 -> 4.6 CPU s for 62 images, same registration)
    ip.ba_global_frames_ratio = 1.4
    ip.ba_global_points_ratio = 1.4
    ip.ba_local_max_refinements = 1
    ip.ba_global_max_refinements = 2
    ip.use_prior_position = use_priors
    ip.use_robust_loss_on_prior_position = True
    m = ip.mapper
    # neighbours 0.5 m apart at ~1 m from the row share few features beyond the next image: accept
    # poses and initial pairs on fewer inliers than COLMAP's defaults (30, 100)
    m.abs_pose_min_num_inliers = 15
    m.init_min_num_inliers = 50
    m.init_max_error *= scale
    m.abs_pose_max_error *= scale
    m.filter_max_reproj_error *= scale
    t = ip.triangulation
    t.merge_max_reproj_error *= scale
    t.complete_max_reproj_error *= scale
    tmp = out_dir.with_name(out_dir.name + ".part")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    recs = pycolmap.incremental_mapping(str(db_path), str(images_dir), str(tmp), ip)
    if not recs:
        shutil.rmtree(tmp, ignore_errors=True)
        raise SfmError("incremental mapping found no initial image pair")
    models = sorted(recs.values(), key=lambda r: -r.num_reg_images())
    shutil.rmtree(tmp, ignore_errors=True)
    sizes = [m.num_reg_images() for m in models]
    if len(models) == 1:
        return models, sizes
    if not use_priors:  # no common frame to join them in
        logger.warning("row split into %d models (%s images) and no positions to join them: keeping the largest", len(models), sizes)
        return models[:1], sizes
    models = distinct_models(models)
    logger.warning("row split into %d models (%s images; %d kept): joined through their positions", len(sizes), sizes, len(models))
    return models, sizes


def join_models(models: list[Any]) -> Any:
    """One reconstruction of the sub-models a row split into (a missed trigger, a long step, a blurred
    frame), the largest first, each where the mapper put it: in the frame of the positions. A strip's
    positions are nearly collinear and leave each model's roll about the row axis to chance (measured 4.5
    and 9.8 degrees on the two halves of a demo row), which the georef stage levels model by model
    (``georef.level_models``); returns a new reconstruction."""
    import pycolmap

    base = pycolmap.Reconstruction(models[0])
    for m in models[1:]:
        _add_model(base, m)
    return base


def _add_model(base: Any, m: Any) -> None:
    """Frames, images and points of ``m`` added to ``base`` (one database: ids do not collide). Frames
    ``base`` has already (the mapper may pose an image in two models) keep ``base``'s pose, and ``m``'s
    points lose their observations in them."""
    import pycolmap

    added = set()
    for fid in m.reg_frame_ids():
        if base.exists_frame(fid):
            continue
        f = m.frame(fid)
        frame = pycolmap.Frame()
        frame.frame_id = fid
        frame.rig_id = f.rig_id
        for d in f.data_ids:
            frame.add_data_id(d)
        frame.rig_from_world = f.rig_from_world
        base.add_frame(frame)
        for d in f.data_ids:
            img = m.image(d.id)
            points = [pycolmap.Point2D(p.xy) for p in img.points2D]
            new = pycolmap.Image(name=img.name, points2D=points, camera_id=img.camera_id, image_id=img.image_id)
            new.frame_id = fid
            base.add_image(new)
            added.add(img.image_id)
        base.register_frame(fid)
    for p in m.points3D.values():
        track = pycolmap.Track()
        for el in p.track.elements:
            if el.image_id in added:
                track.add_element(el.image_id, el.point2D_idx)
        if track.length() >= 2:
            base.add_point3D(p.xyz, track, p.color)


def distinct_models(models: list[Any], min_new: int = 3) -> list[Any]:
    """The models (largest first) that pose at least ``min_new`` images no larger one poses."""
    kept: list[Any] = []
    seen: set[int] = set()
    for m in models:
        new = set(m.reg_image_ids()) - seen
        if not kept or len(new) >= min_new:
            kept.append(m)
            seen |= new
    return kept


def run(ctx: StageContext) -> Path:
    """Pose the row's images; returns ``work_dir/sfm`` (skipped when its summary.json exists)."""
    out = ctx.stage_dir("sfm")
    if (out / "summary.json").is_file() and (out / "model").is_dir():
        logger.info("sfm: already done in %s", out)
        return out
    out.mkdir(parents=True, exist_ok=True)
    options = SfmOptions.from_settings(ctx.settings)
    t0 = time.perf_counter()
    images = ordered_images(ctx.images(), ctx.acq_dir if ctx.images_dir is None else None)
    if len(images) < 2:
        raise MissingInput(f"sfm needs at least 2 images, found {len(images)} in {ctx.images()}")
    native = image_size(images[0])
    camera = resolve_camera(ctx, native, images[0])
    fixed_camera = camera is not None and not camera.meta.get("refine", False)
    geo_path = resolve_geo(ctx)
    priors: dict[str, Prior] = {}
    frame: LocalFrame | None = None
    if geo_path is not None:
        frame, priors = priors_from_geo(read_geo(geo_path))
        (out / "frame.json").write_text(json.dumps({**frame.to_json(), "geo": str(geo_path)}, indent=2) + "\n")
    known = sum(1 for p in images if p.name in priors)
    if priors and known == 0:
        raise SfmError(f"none of the {len(images)} images is named in {geo_path}")
    with FeatureStore(out / "database.db", camera, options, native=native) as store:
        n_before = len(store.names())
        todo = [p for p in images if p.name not in store]
        t_ex = time.perf_counter()
        pool = Extractors(options, workers=min(options.threads, 2) if len(todo) > 4 else 0)
        try:
            futures = [pool.submit(p) for p in todo]
            for i, (path, fut) in enumerate(zip(todo, futures, strict=True)):
                store.commit(fut.result(), priors.get(path.name))
                ctx.report(0.7 * (i + 1) / len(todo), f"features {i + 1}/{len(todo)}")
        finally:
            pool.close()
        store.write_priors(priors)
        seconds = dict(store.seconds)
        seconds["extract"] = time.perf_counter() - t_ex - seconds["match"]
    logger.info("sfm: %d images (%d were already extracted)", len(images), n_before)
    ctx.report(0.7, "mapping")
    t1 = time.perf_counter()
    use_priors = known >= 3
    scale = max(native) / min(options.image_size, max(native))
    parts, models = map_database(out / "database.db", ctx.images(), out / "model", fixed_camera=fixed_camera, use_priors=use_priors, options=options, scale=scale)
    seconds["map"] = time.perf_counter() - t1
    rec = join_models(parts)
    _write_model(rec, out / "model")
    shutil.rmtree(out / "models", ignore_errors=True)
    if len(parts) > 1:  # each as the mapper made it, for the georef stage to level one by one
        for k, part in enumerate(parts):
            _write_model(part, out / "models" / str(k))
    reg = {rec.image(i).name for i in rec.reg_image_ids()}
    summary = SfmSummary(
        images=len(images),
        registered=len(reg),
        registered_names=[p.name for p in images if p.name in reg],
        unregistered_names=[p.name for p in images if p.name not in reg],
        points3d=rec.num_points3D(),
        mean_reprojection_px=float(rec.compute_mean_reprojection_error()),
        priors=known,
        fixed_camera=fixed_camera,
        models=models,
        seconds={**seconds, "total": time.perf_counter() - t0},
    )
    (out / "summary.json").write_text(json.dumps(asdict(summary), indent=2) + "\n")
    logger.info("sfm: %d of %d images registered, %d points, %.2f px", summary.registered, summary.images, summary.points3d, summary.mean_reprojection_px)
    ctx.report(1.0, f"{summary.registered}/{summary.images} images posed")
    return out


def _write_model(rec: Any, path: Path) -> None:
    tmp = path.with_name(path.name + ".part")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    rec.write_binary(str(tmp))
    shutil.rmtree(path, ignore_errors=True)
    tmp.rename(path)


def read_model(sfm_dir: Path) -> Any:
    import pycolmap

    model = Path(sfm_dir) / "model"
    if not model.is_dir():
        raise MissingInput(f"no SfM model in {sfm_dir}")
    return pycolmap.Reconstruction(str(model))


def read_models(sfm_dir: Path) -> list[Any]:
    """The models a split row was mapped in (``models/<k>``, the largest first), else the one model."""
    import pycolmap

    parts = sorted((p for p in (Path(sfm_dir) / "models").glob("*") if p.is_dir()), key=lambda p: int(p.name))
    return [pycolmap.Reconstruction(str(p)) for p in parts] if len(parts) > 1 else [read_model(sfm_dir)]


def read_frame(sfm_dir: Path) -> LocalFrame | None:
    path = Path(sfm_dir) / "frame.json"
    return LocalFrame.from_json(json.loads(path.read_text())) if path.is_file() else None
