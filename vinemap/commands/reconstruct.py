"""``vinemap reconstruct`` (3D stocks from a folder of images) and ``vinemap calibrate`` (camera intrinsics)."""

from __future__ import annotations

import json
from pathlib import Path

import click


class _Bar:
    """tqdm bar fed by a (fraction, message) progress callback."""

    def __init__(self, desc: str) -> None:
        from tqdm import tqdm

        self.bar = tqdm(total=1000, desc=desc, dynamic_ncols=True, bar_format="{l_bar}{bar}| {elapsed} {postfix}")

    def __call__(self, fraction: float, message: str) -> None:
        n = round(fraction * 1000)
        self.bar.update(max(0, n - self.bar.n))
        self.bar.set_postfix_str(message[-50:], refresh=False)

    def close(self) -> None:
        self.bar.close()


@click.command()
@click.argument("images_dir", type=click.Path(exists=True, file_okay=False, path_type=Path))
@click.option("--geo", type=click.Path(exists=True, dir_okay=False, path_type=Path),
              help="Image positions, OpenDroneMap geo.txt (first line the CRS).")
@click.option("--gcp", type=click.Path(exists=True, dir_okay=False, path_type=Path),
              help="Ground control points, OpenDroneMap gcp_list.txt.")
@click.option("--masks", type=click.Path(exists=True, file_okay=False, path_type=Path),
              help="Stock masks <image name>.png (255 = stock); without them every pixel is reconstructed.")
@click.option("--camera", type=click.Path(exists=True, dir_okay=False, path_type=Path),
              help="Calibration JSON (vinemap calibrate); held fixed. Default: estimated by SfM.")
@click.option("--out", "out", required=True, type=click.Path(file_okay=False, path_type=Path),
              help="Output folder: model/ (COLMAP), cameras.json, stocks.ply, stocks.json; stage folders in work/.")
@click.option("--quiet", "-q", is_flag=True, help="No progress bar.")
def reconstruct(images_dir: Path, geo: Path | None, gcp: Path | None, masks: Path | None, camera: Path | None,
                out: Path, quiet: bool) -> None:
    """3D stocks from IMAGES_DIR: SfM with GNSS priors, levelled georeferencing, dense points, DBSCAN stocks.

    Every stage is resumable: run it again on the same --out and finished stages are skipped."""
    from processing.context import StageError
    from processing.reconstruct import reconstruct_folder, summary
    from vinemap import config as cfg

    settings = cfg.load().processing
    bar = None if quiet else _Bar("reconstruct")
    try:
        result = reconstruct_folder(images_dir, out, geo=geo, gcp=gcp, masks=masks, camera=camera or settings.camera,
                                    settings=settings, progress=bar)
    except (StageError, ValueError) as err:
        raise click.ClickException(str(err)) from err
    finally:
        if bar is not None:
            bar.close()
    click.echo(json.dumps(summary(result)))


@click.command()
@click.argument("images", nargs=-1, required=True, type=click.Path(exists=True, path_type=Path))
@click.option("--board", type=click.Choice(["chessboard", "charuco"]), default="chessboard", show_default=True,
              help="Calibration target.")
@click.option("--cols", type=int, required=True, help="Inner corners per row (chessboard) or squares per row (ChArUco).")
@click.option("--rows", type=int, required=True, help="Inner corners per column (chessboard) or squares per column.")
@click.option("--square", type=float, required=True, help="Square side, metres.")
@click.option("--marker", type=float, default=None, help="ChArUco marker side, metres.")
@click.option("--dictionary", default="DICT_5X5_100", show_default=True, help="ChArUco ArUco dictionary (cv2.aruco name).")
@click.option("--legacy", is_flag=True, help="ChArUco board of OpenCV < 4.6 or calib.io with an even row count.")
@click.option("--model", type=click.Choice(["PINHOLE", "OPENCV", "FULL_OPENCV"]), default="OPENCV", show_default=True,
              help="Camera model to solve.")
@click.option("--out", "out", required=True, type=click.Path(dir_okay=False, path_type=Path), help="Calibration JSON to write.")
def calibrate(images: tuple[Path, ...], board: str, cols: int, rows: int, square: float, marker: float | None,
              dictionary: str, legacy: bool, model: str, out: Path) -> None:
    """Camera intrinsics from IMAGES (files or folders) of a chessboard or ChArUco board, to a calibration
    JSON ({"model", "width", "height", "params"}, COLMAP pixel convention) for --camera / processing.camera."""
    from processing.calibration import Board, CalibrationError, write_calibration
    from processing.calibration import calibrate as solve

    suffixes = (".jpg", ".jpeg", ".png", ".tif", ".tiff", ".bmp")
    paths = sorted(p for a in images for p in ([q for q in a.iterdir() if q.suffix.lower() in suffixes] if a.is_dir() else [a]))
    try:
        result = solve(paths, Board(board, cols, rows, square, marker, dictionary, legacy), model=model)  # type: ignore[arg-type]
    except CalibrationError as err:
        raise click.ClickException(str(err)) from err
    write_calibration(out, result.calibration)
    click.echo(json.dumps({"out": str(out), "rms_px": round(result.rms_px, 4), "used": len(result.used),
                           "rejected": result.rejected, **result.calibration.to_json()}))
