"""``vinemap camera``: talk to a Parrot Sequoia over PTP (a real one by USB or the virtual one by URL)."""

from __future__ import annotations

import json
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Any

import click

if TYPE_CHECKING:
    from device.sequoia import Sequoia


def _camera_option(fn: Callable[..., Any]) -> Callable[..., Any]:
    return click.option(
        "--camera",
        "camera_url",
        metavar="URL",
        default=None,
        help="usb://19cf:5039[/SERIAL] or sim://sequoia?...; default: camera.url of the configuration.",
    )(fn)


@contextmanager
def _open(url: str | None) -> Iterator[Sequoia]:
    from device.errors import DeviceError
    from device.sequoia import Sequoia

    if url is None:
        from vinemap import config as cfg

        url = cfg.load().camera.url
    try:
        cam = Sequoia.open(url)
    except (DeviceError, ValueError) as err:
        raise click.ClickException(f"cannot open camera {url}: {err}") from err
    try:
        yield cam
    except DeviceError as err:
        raise click.ClickException(f"camera {url}: {err}") from err
    finally:
        cam.close()


@click.group()
def camera() -> None:
    """Talk to a Parrot Sequoia over PTP (info, capture, download, sunshine)."""


@camera.command()
@_camera_option
@click.option("--json", "as_json", is_flag=True, help="Machine-readable output.")
def info(camera_url: str | None, as_json: bool) -> None:
    """Identity, storages and properties of the camera."""
    from dataclasses import asdict

    from device import ptp

    with _open(camera_url) as cam:
        di = cam.device_info()
        stores = cam.storages()
        props = {}
        for code in di.device_properties_supported:
            try:
                props[ptp.code_name(code)] = cam.get_property(code)
            except Exception as err:  # one odd property must not hide the others
                props[ptp.code_name(code)] = f"<{err}>"
        if as_json:
            click.echo(
                json.dumps(
                    {"device": asdict(di), "storages": [asdict(s) for s in stores], "properties": props},
                    default=str,
                )
            )
            return
        click.echo(f"{di.manufacturer} {di.model}  firmware {di.device_version}  serial {di.serial_number}")
        click.echo(f"vendor extension 0x{di.vendor_extension_id:X} {di.vendor_extension_desc!r}")
        click.echo(
            f"{len(di.operations_supported)} operations, {len(di.events_supported)} events, {len(props)} properties"
        )
        click.echo(
            f"SetGeotag: {'yes' if di.supports(ptp.OperationCode.SetGeotag) else 'no (firmware lacks 0x9400)'}"
        )
        for s in stores:
            used = s.max_capacity - s.free_space_bytes
            click.echo(
                f"storage 0x{s.storage_id:08X} {s.description or '?'}: {used / 1e9:.2f} of {s.max_capacity / 1e9:.1f} GB used"
            )
        for name, value in props.items():
            click.echo(f"  {name} = {value!r}")


def _download_all(cam: Sequoia, handles: list[int], dest: Path) -> list[Path]:
    from tqdm import tqdm

    infos = [cam.object_info(h) for h in handles]
    total = sum(i.compressed_size for i in infos)
    out = []
    with tqdm(total=total, unit="B", unit_scale=True, unit_divisor=1024, desc="download", leave=False) as bar:
        for handle, inf in zip(handles, infos, strict=True):
            base = bar.n

            def progress(done: int, size: int, base: int = base) -> None:
                bar.update(base + done - bar.n)

            bar.set_postfix_str(inf.filename)
            got = cam.download(handle, dest / inf.filename, progress=progress)
            bar.update(base + got.size - bar.n)
            out.append(got.path)
            bar.write(f"{got.path}  {got.size} bytes  sha256 {got.sha256}", file=sys.stdout)
    return out


@camera.command()
@_camera_option
@click.option("--count", default=1, show_default=True, type=click.IntRange(min=1), help="Number of captures.")
@click.option(
    "--interval",
    default=0.0,
    show_default=True,
    type=click.FloatRange(min=0),
    help="Seconds between captures.",
)
@click.option(
    "--timeout",
    default=10.0,
    show_default=True,
    type=click.FloatRange(min=0.1),
    help="Longest wait per capture.",
)
@click.option(
    "--sensors",
    type=click.IntRange(1, 31),
    default=None,
    help="PhotoSensorEnableMask to set first (31 = all).",
)
@click.option(
    "--download",
    "download_dir",
    type=click.Path(file_okay=False, path_type=Path),
    default=None,
    help="Also download the files here.",
)
def capture(
    camera_url: str | None,
    count: int,
    interval: float,
    timeout: float,
    sensors: int | None,
    download_dir: Path | None,
) -> None:
    """Trigger captures and list their files (optionally download them)."""
    with _open(camera_url) as cam:
        if sensors is not None:
            cam.set_sensors(sensors)
        for i in range(count):
            if i and interval:
                time.sleep(interval)  # the user asked for a pace
            shot = cam.capture(timeout=timeout)
            took = shot.completed_mono - shot.started_mono
            click.echo(f"capture {shot.transaction_id}: {len(shot.handles)} files in {took:.3f} s")
            for handle, inf in zip(shot.handles, shot.objects, strict=True):
                click.echo(f"  {handle:>6}  {inf.filename}  {inf.compressed_size} bytes")
            if download_dir is not None:
                _download_all(cam, shot.handles, download_dir)


@camera.command()
@_camera_option
@click.argument("handles", nargs=-1, type=int)
@click.option("--all", "all_files", is_flag=True, help="Every file on the camera.")
@click.option("--last", type=click.IntRange(min=1), default=None, help="The last N files on the camera.")
@click.option(
    "--dest", type=click.Path(file_okay=False, path_type=Path), required=True, help="Destination folder."
)
def download(
    camera_url: str | None, handles: tuple[int, ...], all_files: bool, last: int | None, dest: Path
) -> None:
    """Download files by object handle (or --all / --last N), resuming any .part left behind."""
    if not handles and not all_files and last is None:
        raise click.UsageError("give object handles, --all or --last N")
    with _open(camera_url) as cam:
        chosen = list(handles)
        if all_files or last is not None:
            files = [h for h in cam.object_handles() if not cam.object_info(h).is_folder]
            chosen = files if all_files else files[-(last or 0) :]
        if not chosen:
            click.echo("no files on the camera")
            return
        _download_all(cam, chosen, dest)


@camera.command()
@_camera_option
@click.option("--count", default=1, show_default=True, type=click.IntRange(min=1), help="Number of readings.")
@click.option(
    "--interval",
    default=0.2,
    show_default=True,
    type=click.FloatRange(min=0),
    help="Seconds between readings.",
)
@click.option("--json", "as_json", is_flag=True, help="One JSON object per reading.")
def sunshine(camera_url: str | None, count: int, interval: float, as_json: bool) -> None:
    """Read the sunshine sensor (raw u32 per channel), with temperatures and status."""
    from logbook.times import utc_iso

    with _open(camera_url) as cam:
        for i in range(count):
            if i and interval:
                time.sleep(interval)  # the user asked for a pace
            values = cam.sunshine()
            stamp = utc_iso()
            if as_json:
                click.echo(
                    json.dumps(
                        {
                            "time": stamp,
                            "sunshine": values,
                            "status": cam.status(),
                            "temperatures_c": cam.temperatures(),
                        }
                    )
                )
            else:
                click.echo(f"{stamp}  " + " ".join(f"{v:>7}" for v in values))
