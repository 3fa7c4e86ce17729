"""``vinemap capture run`` (the daemon) and ``vinemap start`` / ``stop`` / ``status`` (its control socket)."""

from __future__ import annotations

import json
import logging
import signal
import threading
import time
from typing import Any

import click


def _config() -> Any:
    from vinemap import config as cfg

    try:
        return cfg.load()
    except Exception as err:  # pydantic ValidationError or a TOML syntax error: say which file
        raise click.ClickException(f"invalid configuration ({cfg.config_path()}): {err}") from err


def _client(timeout: float = 10.0) -> Any:
    from capture.control import ControlClient

    return ControlClient(_config().capture.socket, timeout=timeout)


def _request(fn: Any, *args: Any, **kwargs: Any) -> dict[str, Any]:
    from capture.control import ControlError

    try:
        return fn(*args, **kwargs)  # type: ignore[no-any-return]
    except ControlError as err:
        raise click.ClickException(str(err)) from err


@click.group()
def capture() -> None:
    """Run the capture daemon (camera + GNSS -> logbook)."""


@capture.command("run")
def run() -> None:
    """Run the daemon in the foreground (systemd: Type=notify). SIGTERM stops it cleanly."""
    from capture.daemon import Daemon, DaemonConfig

    config = _config()
    root = logging.getLogger()
    if root.level > logging.INFO:
        root.setLevel(logging.INFO)  # a daemon's journal wants its state changes
    daemon_config = DaemonConfig(
        capture=config.capture, camera=config.camera, gnss=config.gnss,
        logbook_path=config.logbook.path, logbook_max_batch=config.logbook.max_batch,
    )  # fmt: skip
    logging.getLogger(__name__).info(
        "effective capture settings: %s; camera %s; gnss %s; logbook %s",
        config.capture.model_dump_json(), config.camera.url, config.gnss.port, config.logbook.path,
    )  # fmt: skip
    stop = threading.Event()

    def on_signal(signum: int, _frame: object) -> None:
        logging.getLogger(__name__).info("signal %s: stopping", signal.Signals(signum).name)
        stop.set()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    daemon = Daemon(daemon_config)
    try:
        daemon.start()
        while not stop.wait(1.0):
            pass
    finally:
        daemon.close()


@click.command()
@click.option("--row", "-r", default=None, help="Row name or number (optional; the worker can assign it).")
@click.option(
    "--role",
    type=click.Choice(["reference", "target"]),
    default=None,
    help="Default: reference for the first pass of a named row, else target.",
)
@click.option("--resume", is_flag=True, help="Continue the latest interrupted acquisition instead.")
@click.option("--acquisition", "acquisition_id", type=int, default=None, help="With --resume: which one.")
def start(row: str | None, role: str | None, resume: bool, acquisition_id: int | None) -> None:
    """Start recording a row (asks the capture daemon)."""
    resume_arg: Any = acquisition_id if acquisition_id is not None else (True if resume else None)
    if acquisition_id is not None and not resume:
        raise click.UsageError("--acquisition needs --resume")
    client = _client()
    reply = _request(client.request, "start", row=row, role=role, resume=resume_arg)
    acq = reply.get("acquisition") or {}
    verb = "resumed" if acq.get("resumed") else "recording"
    click.echo(f"{verb}: acquisition {acq.get('id')} row {acq.get('row') or '-'} ({acq.get('role')}) {acq.get('uuid')}")


@click.command()
@click.option("--wait", "wait_s", type=float, default=None, help="Wait up to this many seconds for the close.")
@click.option("--force", is_flag=True, help="While finishing: stop waiting for downloads (acquisition interrupted).")
def stop(wait_s: float | None, force: bool) -> None:
    """Stop recording the current row; it closes once every file is downloaded and checked."""
    from capture.machine import State

    client = _client()
    reply = _request(client.request, "stop", force=force)
    click.echo(f"state: {reply.get('state')}")
    if wait_s is None or reply.get("state") == State.IDLE:
        return
    deadline = time.monotonic() + wait_s
    while time.monotonic() < deadline:
        st = _request(client.status)
        if st["state"] != State.FINISHING:
            click.echo(f"state: {st['state']} {st.get('message', '')}".rstrip())
            return
        time.sleep(0.5)  # the daemon's state: polled over the socket
    raise click.ClickException(f"still finishing after {wait_s:g} s ({st.get('files_pending')} files pending)")


@click.command()
@click.option("--json", "as_json", is_flag=True, help="The daemon's full status as JSON.")
def status(as_json: bool) -> None:
    """Show the capture daemon's status."""
    st = _request(_client().status)
    if as_json:
        click.echo(json.dumps(st, indent=2))
        return
    click.echo(st.get("status", st["state"]))
    acq = st.get("acquisition")
    if acq:
        click.echo(
            f"acquisition {acq['id']} row {acq.get('row') or '-'} ({acq['role']}): {acq['captures']} captures, "
            f"{acq['missed_triggers']} missed, {acq['failed_triggers']} failed, {st.get('files_pending')} files pending"
        )
    trig = st["trigger"]
    click.echo(
        f"spacing {trig['spacing_m']:.3f} m; trigger-to-commit p50 {trig['latency_p50_ms']} ms "
        f"p99 {trig['latency_p99_ms']} ms; counts {trig['counts']}"
    )
    dl = st["downloads"]
    click.echo(f"downloads ({dl['mode']}): {dl['files']} files, {dl['bytes'] / 1e6:.1f} MB; disk free {st['disk_free_mb']} MB")
