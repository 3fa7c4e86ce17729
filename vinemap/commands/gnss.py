"""``vinemap gnss``: log a live receiver into the logbook, or replay a recorded NMEA log."""

from __future__ import annotations

import contextlib
import json
import signal
import sys
import threading
import time
from pathlib import Path
from typing import Any, BinaryIO

import click

READ_CHUNK = 64 * 1024


@click.group()
def gnss() -> None:
    """Log or replay a GNSS receiver (NMEA)."""


def _settings() -> Any:
    from vinemap import config as cfg

    try:
        return cfg.load()
    except Exception as err:  # pydantic ValidationError or TOML syntax: say which file
        raise click.ClickException(f"invalid configuration ({cfg.config_path()}): {err}") from err


@gnss.command("log")
@click.option("--port", help="Device path or pyserial URL: /dev/ttyACM0, socket://host:port, sim://gnss?... "
              "(default: gnss.port of the config).")  # fmt: skip
@click.option("--db", "db_path", type=click.Path(dir_okay=False, path_type=Path),
              help="Logbook file (default: logbook.path of the config).")  # fmt: skip
@click.option("--baudrate", type=int, help="Serial speed (default: gnss.baudrate of the config).")
@click.option("--acquisition", type=int, help="Attach the fixes to this acquisition id.")
@click.option("--duration", type=float, help="Stop after this many seconds (default: until Ctrl-C).")
@click.option("--accept-simulated", is_flag=True, help="Keep positions of a receiver in demo mode (quality 8).")
def log(
    port: str | None,
    db_path: Path | None,
    baudrate: int | None,
    acquisition: int | None,
    duration: float | None,
    accept_simulated: bool,
) -> None:
    """Log every fix of a receiver into the logbook with a live status line, until interrupted."""
    from device.gnss import GnssError, GnssReceiver
    from device.settings import GnssSettings
    from logbook.db import Logbook
    from logbook.gnss import FixLogger

    gs = GnssSettings.model_validate({})
    if port is None or db_path is None or baudrate is None:
        conf = _settings()
        gs = conf.gnss
        db_path = db_path or conf.logbook.path
    port = port or gs.port
    baudrate = baudrate or gs.baudrate
    assert db_path is not None
    stop = threading.Event()
    previous = signal.signal(signal.SIGTERM, lambda *_: stop.set())
    try:
        with Logbook(db_path) as book:
            fixlog = FixLogger(book, acquisition_id=acquisition)
            rx = GnssReceiver(
                port,
                baudrate=baudrate,
                on_fix=fixlog.add,
                on_gap=fixlog.gap,
                reconnect_min_s=gs.reconnect_min_s,
                reconnect_max_s=gs.reconnect_max_s,
                silence_s=gs.silence_s,
                accept_simulated=accept_simulated or gs.accept_simulated,
            )
            try:
                rx.start()
            except GnssError as err:
                raise click.ClickException(str(err)) from err
            click.echo(f"logging {port} into {db_path} (session {fixlog.session}); Ctrl-C to stop", err=True)
            started = time.monotonic()
            last_counts = started
            try:
                while not stop.wait(0.5):  # the status line's refresh tick
                    _status(rx)
                    now = time.monotonic()
                    if now - last_counts >= 5.0:
                        fixlog.write_counts(rx.counts)
                        last_counts = now
                    if duration is not None and now - started >= duration:
                        break
            except KeyboardInterrupt:
                pass
            finally:
                rx.close()
                fixlog.close(rx.counts)
            click.echo("", err=True)
            click.echo(json.dumps({"summary": rx.counts, "session": fixlog.session}))
    finally:
        signal.signal(signal.SIGTERM, previous)


def _status(rx: Any) -> None:
    fix, counts = rx.latest, rx.counts
    bad = sum(counts[k] for k in ("checksum", "truncated", "malformed", "garbage"))
    if fix is None:
        where = "no fix yet"
    elif fix.lat is None:
        where = f"{fix.utc} no position (quality {fix.quality})"
    else:
        sig = "" if fix.sigma_lat_m is None else f" sigma {fix.sigma_lat_m:.2f}/{fix.sigma_lon_m or 0:.2f} m"
        where = f"{fix.utc} {fix.lat:.7f} {fix.lon:.7f} q{fix.quality} sats {fix.sats} hdop {fix.hdop}{sig}"
    state = "connected" if rx.connected else f"DISCONNECTED ({rx.last_error})"
    line = f"{where} | {counts['fixes']} fixes, {bad} bad lines, {counts['gaps']} gaps | {state}"
    click.echo("\r\x1b[2K" + line, err=True, nl=False)


@gnss.command("replay")
@click.argument("file", type=click.Path(exists=True, dir_okay=False, allow_dash=True, path_type=Path))
@click.option("--db", "db_path", type=click.Path(dir_okay=False, path_type=Path),
              help="Also write the fixes and counts into this logbook.")  # fmt: skip
@click.option("--jsonl", is_flag=True, help="Print one JSON object per epoch fix, then the summary.")
@click.option("--accept-simulated", is_flag=True, help="Keep positions of a receiver in demo mode (quality 8).")
@click.option("--engine", type=click.Choice(["fast", "pynmea2"]), default="fast", show_default=True,
              help="Sentence decoder (both give the same fixes).")  # fmt: skip
def replay(file: Path, db_path: Path | None, jsonl: bool, accept_simulated: bool, engine: str) -> None:
    """Run a recorded NMEA log through the driver's parser; the last line is {"summary": {counts}}.

    Epochs before the log's first date (GGA/GLL before the first RMC or ZDA) are held until it comes and
    dated then; in a log with no date at all they are dated from this computer's clock ("date_source":
    "host")."""
    from device.gnss import NmeaParser

    # a recorded log: hold undated epochs to its end if need be (no one waits for them)
    parser = NmeaParser(engine=engine, accept_simulated=accept_simulated, hold_s=None)  # type: ignore[arg-type]
    book = fixlog = None
    if db_path is not None:
        from logbook.db import Logbook
        from logbook.gnss import FixLogger

        book = Logbook(db_path)
        fixlog = FixLogger(book)
    out = sys.stdout
    try:
        with _open(file) as fh:
            while True:
                chunk = fh.read(READ_CHUNK)
                fixes = parser.feed(chunk, time.monotonic()) if chunk else parser.flush()
                if fixlog is not None:
                    fixlog.add_many(fixes)
                if jsonl:
                    out.writelines(json.dumps(f.to_json()) + "\n" for f in fixes)
                if not chunk:
                    break
        if fixlog is not None:
            fixlog.close(parser.counts)
    finally:
        if book is not None:
            book.close()
    out.write(json.dumps({"summary": dict(parser.counts)}) + "\n")
    out.flush()


def _open(file: Path) -> contextlib.AbstractContextManager[BinaryIO]:
    if str(file) == "-":
        return contextlib.nullcontext(sys.stdin.buffer)
    return open(file, "rb")
