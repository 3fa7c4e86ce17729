"""``vinemap bands``: the Sequoia's four bands as one aligned multispectral stack per capture."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import click


@click.group()
def bands() -> None:
    """Sequoia band images: aligned multispectral stacks."""


@bands.command()
@click.argument("images", nargs=-1, required=True, type=click.Path(exists=True, path_type=Path))
@click.option("--out", "out_dir", required=True, type=click.Path(file_okay=False, path_type=Path), help="Folder for the stacks.")
@click.option("--width", type=click.IntRange(16, 20000), default=None,
              help="Width of the output grid: the RGB's own grid scaled to it (default: the RGB's full size).")
def align(images: tuple[Path, ...], out_dir: Path, width: int | None) -> None:
    """Write per capture one 4-band 16-bit TIFF (GRE, RED, REG, NIR) resampled into the RGB's pixel grid.

    IMAGES: the five files of each capture (``*_RGB.JPG`` and ``*_GRE/RED/REG/NIR.TIF``) or folders holding
    them. The factory camera models from each file's XMP are refined per capture on matched features;
    prints per capture and band the residual in band pixels, the last line one JSON object."""
    from tqdm import tqdm

    from processing.band_align import AlignError, group_captures
    from processing.sequoia_camera import CameraTagsMissing

    files = [f for p in images for f in (sorted(p.iterdir()) if p.is_dir() else [p]) if f.is_file()]
    groups = group_captures(files)
    if not groups:
        raise click.ClickException("no Sequoia capture (IMG_..._RGB.JPG with its four band TIFFs) among the images")
    out_dir.mkdir(parents=True, exist_ok=True)
    report: dict[str, Any] = {"captures": {}, "failed": {}}
    for stem, group in tqdm(groups.items(), desc="align", unit="capture", disable=len(groups) < 2):
        name = Path(stem).name
        try:
            report["captures"][name] = _align_one(group, out_dir / f"{name}_bands.tif", width)
        except (AlignError, CameraTagsMissing) as err:
            report["failed"][name] = str(err)
            click.echo(f"{name}: {err}", err=True)
            continue
        for band, fit in report["captures"][name]["bands"].items():
            click.echo(f"{name} {band}: residual median {_px(fit['median_px'])} band px, p90 {_px(fit['p90_px'])} on {fit['matches']} matched features")
    medians = {b: [c["bands"][b]["median_px"] for c in report["captures"].values() if c["bands"][b]["median_px"] is not None]
               for b in ("GRE", "RED", "REG", "NIR")}
    report["median_px"] = {b: (round(sorted(v)[len(v) // 2], 3) if v else None) for b, v in medians.items()}
    click.echo(json.dumps(report, separators=(",", ":")))
    if not report["captures"]:
        raise SystemExit(1)


def _align_one(group: dict[str, Path], out: Path, width: int | None) -> dict[str, Any]:
    import tifffile

    from processing.band_align import BANDS, align_capture
    from processing.sequoia_camera import read_sensor

    size = None
    if width is not None:
        full = read_sensor(group["RGB"]).size
        size = (width, max(1, round(width * full[1] / full[0])))
    stack, fits = align_capture(group, size)
    tmp = out.with_suffix(".part.tif")
    tifffile.imwrite(tmp, stack.transpose(2, 0, 1), photometric="minisblack", planarconfig="separate",
                     description=json.dumps({"bands": list(BANDS), "grid": "RGB", "source": group["RGB"].name}))
    tmp.replace(out)
    return {"out": str(out), "size": [int(stack.shape[1]), int(stack.shape[0])], "bands": {b: f.summary() for b, f in fits.items()}}


def _px(v: float | None) -> str:
    return "-" if v is None else f"{v:.2f}"
