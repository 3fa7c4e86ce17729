"""Camera calibration files and ``vinemap calibrate``.

A calibration file is JSON, one per sensor: ``{"model", "width", "height", "params"}`` with a COLMAP camera
model name and its parameter list (PINHOLE ``fx fy cx cy``; OPENCV ``fx fy cx cy k1 k2 p1 p2``; also
SIMPLE_PINHOLE, SIMPLE_RADIAL, RADIAL, FULL_OPENCV). Pixel convention: COLMAP's, in which the top-left
pixel's centre is (0.5, 0.5); OpenCV puts it at (0, 0), so ``cx_colmap = cx_opencv + 0.5``. Extra keys
(``"rms_px"``, ``"images"``, ...) are kept as metadata and ignored by readers.

:func:`calibrate` finds chessboard or ChArUco corners with OpenCV and solves the intrinsics with
``cv2.calibrateCamera``.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from processing.context import StageError

logger = logging.getLogger(__name__)

# model -> parameter names (COLMAP order)
MODELS: dict[str, tuple[str, ...]] = {
    "SIMPLE_PINHOLE": ("f", "cx", "cy"),
    "PINHOLE": ("fx", "fy", "cx", "cy"),
    "SIMPLE_RADIAL": ("f", "cx", "cy", "k"),
    "RADIAL": ("f", "cx", "cy", "k1", "k2"),
    "OPENCV": ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2"),
    "FULL_OPENCV": ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6"),
}


class CalibrationError(StageError):
    """A calibration file that cannot be used, or images a calibration cannot be solved from."""


@dataclass(frozen=True)
class Calibration:
    model: str
    width: int
    height: int
    params: tuple[float, ...]
    meta: dict[str, Any] = field(default_factory=dict, compare=False)

    def __post_init__(self) -> None:
        if self.model not in MODELS:
            raise CalibrationError(f"unknown camera model {self.model!r} (known: {', '.join(MODELS)})")
        if len(self.params) != len(MODELS[self.model]):
            raise CalibrationError(
                f"{self.model} takes {len(MODELS[self.model])} params {MODELS[self.model]}, got {len(self.params)}"
            )
        if self.width <= 0 or self.height <= 0:
            raise CalibrationError(f"image size must be positive, got {self.width}x{self.height}")
        if not all(np.isfinite(self.params)) or self.focal()[0] <= 0 or self.focal()[1] <= 0:
            raise CalibrationError(f"invalid camera parameters {self.params}")

    # -- intrinsics -----------------------------------------------------------------------------------
    def focal(self) -> tuple[float, float]:
        p = self.params
        return (p[0], p[0]) if MODELS[self.model][0] == "f" else (p[0], p[1])

    def principal_point(self) -> tuple[float, float]:
        p = self.params
        return (p[1], p[2]) if MODELS[self.model][0] == "f" else (p[2], p[3])

    def K(self) -> np.ndarray:
        """3x3 intrinsic matrix in COLMAP's pixel convention."""
        (fx, fy), (cx, cy) = self.focal(), self.principal_point()
        return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])

    def distortion(self) -> np.ndarray:
        """OpenCV distortion coefficients (k1 k2 p1 p2 [k3 k4 k5 k6]) of the same model."""
        names = MODELS[self.model]
        vals = dict(zip(names, self.params, strict=True))
        if self.model == "SIMPLE_RADIAL":
            return np.array([vals["k"], 0.0, 0.0, 0.0])
        if self.model == "RADIAL":
            return np.array([vals["k1"], vals["k2"], 0.0, 0.0])
        if self.model in ("OPENCV", "FULL_OPENCV"):
            return np.array(self.params[4:], dtype=float)
        return np.zeros(4)

    def opencv(self) -> tuple[np.ndarray, np.ndarray]:
        """(K, dist) in OpenCV's pixel convention (principal point 0.5 px less)."""
        K = self.K()
        K[0, 2] -= 0.5
        K[1, 2] -= 0.5
        return K, self.distortion()

    def is_undistorted(self) -> bool:
        return not np.any(self.distortion())

    def scaled(self, width: int, height: int) -> Calibration:
        """The same camera for images resized to ``width`` x ``height`` (focal and centre scale)."""
        sx, sy = width / self.width, height / self.height
        names = MODELS[self.model]
        out = []
        for n, v in zip(names, self.params, strict=True):
            if n in ("fx", "cx"):
                out.append(v * sx)
            elif n in ("fy", "cy"):
                out.append(v * sy)
            elif n == "f":
                out.append(v * (sx + sy) / 2.0)
            else:
                out.append(v)
        return Calibration(self.model, width, height, tuple(out), dict(self.meta))

    def to_colmap(self) -> Any:
        """A pycolmap camera flagged as calibrated: without ``has_prior_focal_length`` COLMAP estimates the
        focal length again whenever it registers an image (measured: 914 -> 674 px, a row bent by 0.3 m)."""
        import pycolmap

        cam = pycolmap.Camera(model=self.model, width=self.width, height=self.height, params=list(self.params))
        cam.has_prior_focal_length = True
        return cam

    @classmethod
    def from_colmap(cls, camera: Any) -> Calibration:
        return cls(camera.model.name, int(camera.width), int(camera.height), tuple(float(v) for v in camera.params))

    def to_json(self) -> dict[str, Any]:
        return {"model": self.model, "width": self.width, "height": self.height, "params": list(self.params), **self.meta}


def from_json(data: dict[str, Any]) -> Calibration:
    try:
        model = str(data["model"]).upper()
        width, height = int(data["width"]), int(data["height"])
        params = tuple(float(v) for v in data["params"])
    except (KeyError, TypeError, ValueError) as err:
        raise CalibrationError(f"calibration needs model, width, height, params: {err}") from err
    meta = {k: v for k, v in data.items() if k not in ("model", "width", "height", "params")}
    return Calibration(model, width, height, params, meta)


def read_calibration(path: Path) -> Calibration:
    try:
        data = json.loads(Path(path).read_text())
    except (OSError, ValueError) as err:
        raise CalibrationError(f"cannot read calibration {path}: {err}") from err
    if not isinstance(data, dict):
        raise CalibrationError(f"{path}: a calibration is a JSON object")
    try:
        return from_json(data)
    except CalibrationError as err:
        raise CalibrationError(f"{path}: {err}") from err


def write_calibration(path: Path, cal: Calibration) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".part")
    tmp.write_text(json.dumps(cal.to_json(), indent=2) + "\n")
    tmp.replace(path)
    return path


# -- solving a calibration --------------------------------------------------------------------------------
@dataclass(frozen=True)
class Board:
    """A planar target: ``cols`` x ``rows`` inner corners (chessboard) or squares (ChArUco)."""

    kind: Literal["chessboard", "charuco"]
    cols: int
    rows: int
    square_m: float
    marker_m: float | None = None  # ChArUco marker side
    dictionary: str = "DICT_5X5_100"  # ChArUco ArUco dictionary name (cv2.aruco.DICT_*)
    legacy: bool = False  # ChArUco boards made by OpenCV < 4.6 or calib.io with an even row count

    def charuco(self) -> Any:
        import cv2

        if self.marker_m is None or not 0 < self.marker_m < self.square_m:
            raise CalibrationError("a ChArUco board needs 0 < marker size < square size")
        try:
            dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary))
        except AttributeError as err:
            raise CalibrationError(f"unknown ArUco dictionary {self.dictionary!r}") from err
        board = cv2.aruco.CharucoBoard((self.cols, self.rows), self.square_m, self.marker_m, dictionary)
        board.setLegacyPattern(self.legacy)
        return board


@dataclass
class CalibrationResult:
    calibration: Calibration
    rms_px: float
    used: list[str]  # images whose corners entered the solution
    rejected: list[str]  # images where the board was not found (or too few corners)
    per_image_rms_px: dict[str, float] = field(default_factory=dict)


def detect_corners(gray: np.ndarray, board: Board) -> tuple[np.ndarray, np.ndarray] | None:
    """(object points (N,3) float32, image points (N,2) float32, OpenCV convention) or None."""
    import cv2

    if board.kind == "chessboard":
        flags = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE
        found, corners = cv2.findChessboardCorners(gray, (board.cols, board.rows), flags=flags)
        if not found:
            return None
        crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 50, 1e-3)
        corners = cv2.cornerSubPix(gray, corners, (7, 7), (-1, -1), crit)
        grid = np.mgrid[0 : board.cols, 0 : board.rows].T.reshape(-1, 2)
        obj = np.zeros((len(grid), 3), np.float32)
        obj[:, :2] = grid * board.square_m
        return obj, corners.reshape(-1, 2).astype(np.float32)
    cb = board.charuco()
    detector = cv2.aruco.CharucoDetector(cb)
    ch_corners, ch_ids, _, _ = detector.detectBoard(gray)
    if ch_ids is None or len(ch_ids) < 6:
        return None
    obj, img = cb.matchImagePoints(ch_corners, ch_ids)
    return obj.reshape(-1, 3).astype(np.float32), img.reshape(-1, 2).astype(np.float32)


def calibrate(
    images: Sequence[Path],
    board: Board,
    *,
    model: Literal["PINHOLE", "OPENCV", "FULL_OPENCV"] = "OPENCV",
    progress: Callable[[float, str], None] | None = None,
) -> CalibrationResult:
    """Intrinsics from views of ``board``; raises :class:`CalibrationError` with fewer than 3 usable views."""
    import cv2

    obj_pts: list[np.ndarray] = []
    img_pts: list[np.ndarray] = []
    used: list[str] = []
    rejected: list[str] = []
    size: tuple[int, int] | None = None
    for i, path in enumerate(images):
        gray = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
        if gray is None:
            raise CalibrationError(f"cannot read image {path}")
        if size is None:
            size = (gray.shape[1], gray.shape[0])
        elif size != (gray.shape[1], gray.shape[0]):
            raise CalibrationError(f"{path}: {gray.shape[1]}x{gray.shape[0]}, the others are {size[0]}x{size[1]}")
        found = detect_corners(gray, board)
        if found is None:
            rejected.append(Path(path).name)
        else:
            obj_pts.append(found[0])
            img_pts.append(found[1])
            used.append(Path(path).name)
        if progress:
            progress((i + 1) / len(images), f"corners in {len(used)} of {i + 1} images")
    if size is None or len(used) < 3:
        raise CalibrationError(f"the board was found in {len(used)} images; at least 3 are needed ({len(rejected)} rejected)")
    flags = 0
    if model == "PINHOLE":
        flags |= cv2.CALIB_FIX_K1 | cv2.CALIB_FIX_K2 | cv2.CALIB_FIX_K3 | cv2.CALIB_ZERO_TANGENT_DIST
    elif model == "OPENCV":
        flags |= cv2.CALIB_FIX_K3
    else:
        flags |= cv2.CALIB_RATIONAL_MODEL
    rms, K, dist, rvecs, tvecs = cv2.calibrateCamera(obj_pts, img_pts, size, None, None, flags=flags)
    dist = np.asarray(dist, float).ravel()
    per_image = {}
    for name, o, p, r, t in zip(used, obj_pts, img_pts, rvecs, tvecs, strict=True):
        proj, _ = cv2.projectPoints(o, r, t, K, dist)
        per_image[name] = float(np.sqrt(np.mean(np.sum((proj.reshape(-1, 2) - p) ** 2, axis=1))))
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2] + 0.5, K[1, 2] + 0.5  # to COLMAP's pixel convention
    if model == "PINHOLE":
        params: tuple[float, ...] = (fx, fy, cx, cy)
    elif model == "OPENCV":
        params = (fx, fy, cx, cy, *dist[:4])
    else:
        d = np.zeros(8)
        d[: min(8, len(dist))] = dist[:8]
        params = (fx, fy, cx, cy, *d)  # k1 k2 p1 p2 k3 k4 k5 k6: OpenCV's rational order is COLMAP's
    meta = {"rms_px": float(rms), "images": len(used), "board": board.kind}
    cal = Calibration(model, size[0], size[1], tuple(float(v) for v in params), meta)
    logger.info("calibrated %s from %d images: rms %.3f px", model, len(used), rms)
    return CalibrationResult(cal, float(rms), used, rejected, per_image)
