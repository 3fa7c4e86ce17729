"""``vinemap doctor``: what a field install needs, one line each, green or red with the fix in plain words.

The camera and the GNSS receiver are opened through the same calls the daemon and ``vinemap camera`` /
``vinemap gnss`` use (``Sequoia.open``, ``GnssReceiver``), so the virtual devices are checked like real ones.
While the capture daemon runs it owns both devices: they are then judged from its status instead of being
opened a second time. Exit status 1 when any line is red; ``--json`` for the office page and support.
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import datetime as dt
import grp
import json
import logging
import os
import shutil
import sqlite3
import ssl
import subprocess
import threading
import time
import urllib.request
from collections.abc import Iterator
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any
from urllib.parse import urlsplit

import click

if TYPE_CHECKING:
    from device.nmea import Fix
    from device.sequoia import Sequoia
    from vinemap.config import VinemapConfig

OK, FAIL, SKIP = "ok", "fail", "skip"  # skip: does not apply here (no systemd, a virtual device...)
UNITS = ("vinemap-capture", "vinemap-worker", "vinemap-server")
CAMERA_GROUP = "plugdev"  # the udev rule's GROUP
SERVICE_USER = "vinemap"  # the units' User=
CONFIG_HINT = "/etc/vinemap/vinemap.toml"


@dataclass(frozen=True)
class Check:
    name: str
    status: str
    detail: str
    fix: str = ""


def _gb(n: float) -> str:
    return f"{n / 1e9:.1f} GB"


# -- camera ---------------------------------------------------------------------------------------------
def check_camera_usb(url: str) -> Check:
    """The camera's USB ids on the bus and its device node readable as the udev rule makes it."""
    from device.sequoia import SEQUOIA_PRODUCT, SEQUOIA_VENDOR
    from device.usb import find_devices

    parts = urlsplit(url)
    if parts.scheme != "usb":
        return Check("camera usb", SKIP, f"{parts.scheme}:// camera: no USB device to check")
    try:
        vid, pid = (int(x, 16) for x in (parts.netloc or f"{SEQUOIA_VENDOR:x}:{SEQUOIA_PRODUCT:x}").split(":"))
        devices = find_devices(vid, pid)
    except ValueError:
        return Check("camera usb", SKIP, f"camera.url {url!r} names no USB ids (see the camera line)")
    except Exception as err:  # DeviceNotFound: no libusb backend, enumeration failed
        return Check("camera usb", FAIL, str(err), "install libusb: sudo apt-get install libusb-1.0-0")
    ids = f"{vid:04x}:{pid:04x}"
    if not devices:
        return Check(
            "camera usb", FAIL, f"no USB device {ids} (Parrot Sequoia) on the bus",
            "plug the camera's USB cable into the computer and power the camera (it needs ~30 s to boot); "
            "`lsusb` must list 19cf:5039",
        )  # fmt: skip
    dev = devices[0]
    return _node_access(Path(f"/dev/bus/usb/{dev.bus:03d}/{dev.address:03d}"), ids)


def _node_access(node: Path, ids: str) -> Check:
    try:
        st = node.stat()
    except OSError:
        return Check("camera usb", OK, f"{ids} on the bus (no device node {node} to check here)")
    group = _group_name(st.st_gid)
    where = f"{ids} at {node} ({group}, mode {st.st_mode & 0o777:o})"
    if group != CAMERA_GROUP or st.st_mode & 0o060 != 0o060:
        return Check("camera usb", FAIL, f"{where}: the udev rule is not applied",
                     "install the rule (sudo make install), then unplug and replug the camera")  # fmt: skip
    if not _in_group(SERVICE_USER, CAMERA_GROUP) and _user_exists(SERVICE_USER):
        return Check("camera usb", FAIL, f"{where}: user {SERVICE_USER} is not in {CAMERA_GROUP}",
                     f"sudo usermod -aG {CAMERA_GROUP} {SERVICE_USER}, then restart vinemap-capture")  # fmt: skip
    if not os.access(node, os.R_OK | os.W_OK):
        return Check("camera usb", FAIL, f"{where}: this user may not open it",
                     f"run the doctor with sudo, or add yourself to {CAMERA_GROUP}")  # fmt: skip
    return Check("camera usb", OK, where)


def _group_name(gid: int) -> str:
    try:
        return grp.getgrgid(gid).gr_name
    except KeyError:
        return str(gid)


def _user_exists(user: str) -> bool:
    import pwd

    try:
        pwd.getpwnam(user)
    except KeyError:
        return False
    return True


def _in_group(user: str, group: str) -> bool:
    import pwd

    try:
        g = grp.getgrnam(group)
        return user in g.gr_mem or pwd.getpwnam(user).pw_gid == g.gr_gid
    except KeyError:
        return False


@contextlib.contextmanager
def open_camera(url: str, timeout_s: float) -> Iterator[tuple[Check, Sequoia | None]]:
    """The camera line (the PTP session opens) and the open camera, closed afterwards."""
    from device.errors import DeviceError, DeviceNotFound
    from device.sequoia import Sequoia

    fix_url = f"set camera.url in {CONFIG_HINT}: usb://19cf:5039 for the Sequoia (sim://sequoia?... virtual)"
    try:
        cam = Sequoia.open(url, timeout_s=timeout_s)
    except ValueError as err:
        yield Check("camera", FAIL, f"camera.url {url!r} is wrong: {err}", fix_url), None
        return
    except DeviceNotFound as err:
        yield Check("camera", FAIL, f"no camera at {url}: {err}",
                    f"plug in and power the camera; {fix_url}"), None  # fmt: skip
        return
    except (DeviceError, OSError) as err:
        yield Check("camera", FAIL, f"{url}: the PTP session does not open: {err}",
                    "another program may hold the camera (stop it: sudo systemctl stop vinemap-capture; a "
                    "desktop automounter: sudo make install keeps it off); else unplug and replug the camera"), None  # fmt: skip
        return
    try:
        di = cam.device_info()
        yield Check("camera", OK, f"{di.manufacturer} {di.model} serial {di.serial_number}, firmware "
                    f"{di.device_version}: PTP session open"), cam  # fmt: skip
    finally:
        cam.close()


def check_camera_storage(cam: Sequoia, need: int) -> Check:
    from device.errors import DeviceError

    try:
        stores = cam.storages()
    except DeviceError as err:
        return Check("camera storage", FAIL, f"the camera does not list its storage: {err}",
                     "unplug and replug the camera; power-cycle it if that does not help")  # fmt: skip
    if not stores:
        return Check("camera storage", FAIL, "the camera reports no storage",
                     "insert the SD card or power-cycle the camera")  # fmt: skip
    text = ", ".join(f"{s.description or hex(s.storage_id)} {_gb(s.free_space_bytes)} free" for s in stores)
    if max(s.free_space_bytes for s in stores) < need:
        return Check("camera storage", FAIL, f"{text}; a row needs {_gb(need)} (doctor.camera_free_bytes)",
                     "download the files (vinemap camera download --all --dest DIR), then delete them "
                     "or format the card in the camera")  # fmt: skip
    return Check("camera storage", OK, text)


def camera_checks(conf: VinemapConfig, daemon: dict[str, Any] | None) -> list[Check]:
    if daemon is not None:
        cam = daemon.get("camera") or {}
        held = "held by the capture daemon"
        line = (Check("camera", OK, f"{held}: serial {cam.get('serial')} connected") if cam.get("connected")
                else Check("camera", FAIL, f"{held}, not connected: {cam.get('error')}",
                           "plug in and power the camera; journalctl -u vinemap-capture says more"))  # fmt: skip
        return [check_camera_usb(conf.camera.url), line, Check("camera storage", SKIP, held)]
    checks = [check_camera_usb(conf.camera.url)]
    with open_camera(conf.camera.url, min(conf.camera.timeout_s, 5.0)) as (line, cam):
        checks.append(line)
        if cam is None:
            checks.append(Check("camera storage", SKIP, "camera not open"))
        else:
            checks.append(check_camera_storage(cam, conf.doctor.camera_free_bytes))
    return checks


# -- GNSS -----------------------------------------------------------------------------------------------
@dataclass
class Listening:
    """What the receiver said during the doctor's window."""

    port: Check
    fixes: list[Fix]
    counts: dict[str, int]
    seconds: float


def listen_gnss(conf: VinemapConfig) -> Listening:
    from device.gnss import GnssError, GnssReceiver

    gs = conf.gnss
    fixes: list[Fix] = []
    rx = GnssReceiver(gs.port, baudrate=gs.baudrate, on_fix=fixes.append, silence_s=0,
                      accept_simulated=gs.accept_simulated)  # fmt: skip
    fix_port = f"set gnss.port in {CONFIG_HINT} (a device such as /dev/ttyACM0, or sim://gnss?... virtual)"
    try:
        with _quiet("device.gnss"):  # its "retrying" warning: the red line says it
            rx.start()
    except GnssError as err:
        return Listening(Check("gnss port", FAIL, str(err), fix_port), [], {}, 0.0)
    try:
        if not rx.connected:
            return Listening(Check("gnss port", FAIL, f"{gs.port}: {rx.last_error}", _port_fix(rx.last_error,
                                   fix_port)), [], {}, 0.0)  # fmt: skip
        start = time.monotonic()
        threading.Event().wait(conf.doctor.gnss_seconds)  # the listening window itself
        seconds = time.monotonic() - start
    finally:
        rx.close()
    return Listening(Check("gnss port", OK, f"{gs.port} open at {gs.baudrate} baud"), fixes, rx.counts, seconds)


@contextlib.contextmanager
def _quiet(name: str) -> Iterator[None]:
    log = logging.getLogger(name)
    level = log.level
    log.setLevel(logging.ERROR)
    try:
        yield
    finally:
        log.setLevel(level)


def _port_fix(error: str | None, fix_port: str) -> str:
    text = (error or "").lower()
    if "permission" in text:
        return f"add the user to dialout: sudo usermod -aG dialout {SERVICE_USER} (and yourself), log in again"
    if "no such file" in text or "could not open" in text:
        return f"plug the GNSS receiver in (ls /dev/ttyACM* /dev/ttyUSB* shows where it is); {fix_port}"
    return f"check the receiver's cable and power; {fix_port}"


def check_gnss_sentences(heard: Listening, min_rate_hz: float) -> Check:
    sentences = heard.counts.get("sentences", 0)
    bad = sum(heard.counts.get(k, 0) for k in ("checksum", "truncated", "malformed", "garbage"))
    if not sentences:
        return Check("gnss sentences", FAIL, f"no NMEA sentence in {heard.seconds:.1f} s ({bad} bad lines)",
                     "check gnss.baudrate matches the receiver and that it outputs NMEA (GGA, RMC, GST)")  # fmt: skip
    spans = [f.recv_mono for f in heard.fixes]
    rate = (len(spans) - 1) / (spans[-1] - spans[0]) if len(spans) > 1 and spans[-1] > spans[0] else 0.0
    text = f"{sentences} sentences, {len(heard.fixes)} fixes at {rate:.1f} Hz, {bad} bad lines"
    if rate < min_rate_hz:
        return Check("gnss sentences", FAIL, f"{text}; the distance trigger needs {min_rate_hz:g} Hz or more",
                     "set the receiver's output rate to 10 Hz (GGA, RMC, GST each epoch)")  # fmt: skip
    return Check("gnss sentences", OK, text)


def check_gnss_fix(fixes: list[Fix]) -> Check:
    from server.routers.status import QUALITY_NAMES

    last = next((f for f in reversed(fixes) if f.has_position), None)
    if last is None:
        return Check("gnss fix", FAIL, "no position fix", "give the antenna open sky (roof of the cab, away "
                     "from the frame) and wait for the receiver to acquire satellites")  # fmt: skip
    quality = QUALITY_NAMES.get(last.quality, f"quality {last.quality}")
    return Check("gnss fix", OK, f"{quality}, {last.sats} satellites, hdop {last.hdop}")


def check_gnss_accuracy(fixes: list[Fix]) -> Check:
    last = next((f for f in reversed(fixes) if f.sigma_lat_m is not None and f.sigma_lon_m is not None), None)
    if last is None:
        return Check("gnss accuracy", SKIP, "the receiver sends no GST: accuracy from the fix quality only",
                     "enable GST output on the receiver for its own per-fix accuracy")  # fmt: skip
    return Check("gnss accuracy", OK, f"receiver claims {last.sigma_lat_m:.2f} m N, {last.sigma_lon_m:.2f} m E "
                 f"(GST){'' if last.sigma_alt_m is None else f', {last.sigma_alt_m:.2f} m up'}")  # fmt: skip


def gnss_from_daemon(status: dict[str, Any], logged: dict[str, Any] | None) -> list[Check]:
    """The GNSS lines from the daemon's status, the accuracy from the latest fix it logged."""
    g = status.get("gnss") or {}
    held = "held by the capture daemon"
    if not g.get("connected"):
        return [Check("gnss port", FAIL, f"{held}, not connected",
                      "check the receiver's cable; journalctl -u vinemap-capture says more")]  # fmt: skip
    port = Check("gnss port", OK, f"{held}, connected")
    counts = g.get("counts") or {}
    sentences = Check("gnss sentences", OK if counts.get("sentences") else FAIL,
                      f"{counts.get('sentences', 0)} sentences, {counts.get('fixes', 0)} fixes so far")  # fmt: skip
    fixed = g.get("lat") is not None and not g.get("fix_lost")
    fix = (Check("gnss fix", OK, f"quality {g.get('quality')}, {g.get('age_s')} s old") if fixed else
           Check("gnss fix", FAIL, "no current position fix", "give the antenna open sky and wait"))  # fmt: skip
    if logged is None or logged.get("sigma_lat_m") is None or logged.get("sigma_lon_m") is None:
        accuracy = Check("gnss accuracy", SKIP, "no logged fix with GST sigmas")
    else:
        accuracy = Check("gnss accuracy", OK, f"receiver claims {logged['sigma_lat_m']:.2f} m N, "
                         f"{logged['sigma_lon_m']:.2f} m E (GST, logged {logged['recv_wall']})")  # fmt: skip
    return [port, sentences, fix, accuracy]


def logged_fix(path: Path) -> dict[str, Any] | None:
    """The latest fix in the logbook (the daemon's), or None."""
    from logbook.api_queries import latest_fix

    if not path.exists():
        return None
    try:
        with contextlib.closing(sqlite3.connect(f"file:{path}?mode=ro", uri=True, timeout=5)) as db:
            return latest_fix(db)
    except sqlite3.Error:
        return None


def _wall(text: str | None) -> dt.datetime | None:
    if not text or "T" not in text:  # a time of day without its date cannot be compared
        return None
    return dt.datetime.fromisoformat(text.replace("Z", "+00:00"))


# -- clock ----------------------------------------------------------------------------------------------
TIME_ERROR = 5  # adjtimex(2): the clock is not synchronised


def kernel_clock_synced() -> bool | None:
    """adjtimex(2) with no changes: whether NTP, chrony or gpsd discipline the clock (None: not on Linux)."""
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c"), use_errno=True)
        state = libc.adjtimex(ctypes.create_string_buffer(512))  # modes = 0: read only
    except (OSError, AttributeError):
        return None
    return None if state < 0 else state != TIME_ERROR


def gnss_offset_s(fixes: list[Fix]) -> float | None:
    """GNSS time minus the system clock at receipt, from the latest dated fix."""
    last = next((f for f in reversed(fixes) if f.time is not None), None)
    received = _wall(last.recv_wall) if last is not None else None
    if last is None or last.time is None or received is None:
        return None
    return (last.time - received).total_seconds()


def logged_offset_s(logged: dict[str, Any] | None) -> float | None:
    gnss, received = (_wall(logged.get("utc")), _wall(logged.get("recv_wall"))) if logged else (None, None)
    return None if gnss is None or received is None else (gnss - received).total_seconds()


def clock_checks(synced: bool | None, offset: float | None, tolerance: float) -> list[Check]:
    fix_time = "sudo apt-get install chrony, with the GNSS receiver as a time source (or NTP when online)"
    if offset is None:
        vs = Check("clock vs gnss", SKIP, "no dated GNSS fix (RMC or ZDA) to compare with")
    elif abs(offset) > tolerance:
        vs = Check("clock vs gnss", FAIL, f"system clock {offset:+.2f} s from GNSS time",
                   f"set the clock (sudo date -s ...) and keep it set: {fix_time}")  # fmt: skip
    else:
        vs = Check("clock vs gnss", OK, f"system clock within {abs(offset):.2f} s of GNSS time")
    if synced:
        sync = Check("clock sync", OK, "synchronised (the kernel clock is disciplined)")
    elif vs.status == OK:
        sync = Check("clock sync", OK, "not disciplined by NTP or chrony, but it agrees with GNSS time")
    elif synced is None:
        sync = Check("clock sync", SKIP, "the kernel's clock state is unreadable here")
    else:
        sync = Check("clock sync", FAIL, "not synchronised, and no GNSS time confirms it", fix_time)
    return [sync, vs]


# -- disk, services, server, logbook, model ------------------------------------------------------------
def check_disk(data_dir: Path, need: int) -> Check:
    from capture.downloader import free_bytes

    free = free_bytes(data_dir)
    text = f"{_gb(free)} free for {data_dir}"
    if free < need:
        return Check("disk", FAIL, f"{text}; a day of rows needs {_gb(need)} (doctor.day_bytes)",
                     "make room: copy finished acquisitions to the office and delete them, or clear the "
                     "worker's work/ folder; or set capture.data_dir to a bigger disk")  # fmt: skip
    return Check("disk", OK, f"{text}, a day of rows needs {_gb(need)}")


def service_checks() -> list[Check]:
    if shutil.which("systemctl") is None or not Path("/run/systemd/system").is_dir():
        return [Check(f"service {u}", SKIP, "not installed: systemd is not running on this machine")
                for u in UNITS]  # fmt: skip
    return [_service(u, _systemctl("show", "-p", "LoadState,ActiveState,SubState,UnitFileState", u)) for u in UNITS]


def _systemctl(*args: str) -> str:
    return subprocess.run(["systemctl", *args], capture_output=True, text=True, timeout=10).stdout


def _service(unit: str, show: str) -> Check:
    p = dict(line.split("=", 1) for line in show.splitlines() if "=" in line)
    name = f"service {unit}"
    state = f"{p.get('ActiveState')} ({p.get('SubState')}), {p.get('UnitFileState')}"
    if p.get("LoadState") != "loaded":
        return Check(name, FAIL, "not installed", "sudo make install (from the vinemap checkout)")
    if p.get("ActiveState") == "failed":
        return Check(name, FAIL, state, f"journalctl -u {unit} -b says why; then sudo systemctl restart {unit}")
    if p.get("ActiveState") != "active":
        return Check(name, FAIL, state, f"sudo systemctl enable --now {unit}")
    return Check(name, OK, state)


def check_server(conf: VinemapConfig) -> Check:
    s = conf.server
    tls = s.tls_cert is not None and s.tls_key is not None
    host = "127.0.0.1" if s.host in ("0.0.0.0", "::", "") else s.host
    host = f"[{host.strip('[]')}]" if ":" in host else host  # an IPv6 address in a URL
    url = f"{'https' if tls else 'http'}://{host}:{s.port}/api/v1/health"
    context = ssl._create_unverified_context() if tls else None  # liveness only; the certificate is the farm's
    try:
        with urllib.request.urlopen(url, timeout=3, context=context) as resp:
            body = json.loads(resp.read())
    except Exception as err:  # refused, timeout, TLS, not JSON: it does not answer as the server would
        return Check("server", FAIL, f"no answer at {url}: {err}",
                     "sudo systemctl start vinemap-server (journalctl -u vinemap-server says why it stopped); "
                     "server.port must match")  # fmt: skip
    return Check("server", OK, f"answers at {url} (version {body.get('version')})")


def check_logbook(path: Path) -> Check:
    if not path.exists():
        return Check("logbook", SKIP, f"{path} not created yet (the capture daemon creates it at start)")
    try:
        with sqlite3.connect(f"file:{path}?mode=ro", uri=True, timeout=5) as db:
            rows = [r[0] for r in db.execute("PRAGMA integrity_check")]
    except sqlite3.Error as err:
        rows = [str(err)]
    if rows != ["ok"]:
        return Check("logbook", FAIL, f"{path}: integrity_check: {'; '.join(rows[:3])}",
                     "stop vinemap-capture and vinemap-worker, copy the file away, then "
                     f"sqlite3 {path.name} .recover | sqlite3 recovered.sqlite and put that in its place")  # fmt: skip
    return Check("logbook", OK, f"{path}: integrity_check ok, {path.stat().st_size / 1e6:.1f} MB")


def check_model(model: Path | None) -> Check:
    from processing.model_contract import ModelContractError, load_contract
    from processing.models import DEFAULT_MODEL

    path = model or DEFAULT_MODEL
    try:
        c, _ = load_contract(path)
    except ModelContractError as err:
        return Check("detection model", FAIL, str(err),
                     "set processing.model to an ONNX model that declares the vinemap contract "
                     "(processing/models/README.md), or unset it for the shipped one")  # fmt: skip
    return Check("detection model", OK, f"{path.name}: contract {c.name or 'unnamed'}, {c.width}x{c.height} "
                 f"{c.channels}, {c.output}")  # fmt: skip


# -- the command ----------------------------------------------------------------------------------------
def daemon_status(socket: Path) -> dict[str, Any] | None:
    from capture.control import ControlClient, ControlError

    try:
        return ControlClient(socket, timeout=2.0).status()
    except ControlError:
        return None


def run_checks(conf: VinemapConfig) -> list[Check]:
    daemon = daemon_status(conf.capture.socket)
    checks = camera_checks(conf, daemon)
    offset = None
    if daemon is not None:
        logged = logged_fix(conf.logbook.path)
        checks += gnss_from_daemon(daemon, logged)
        offset = logged_offset_s(logged)
    else:
        heard = listen_gnss(conf)
        checks.append(heard.port)
        if heard.port.status == OK:
            checks += [check_gnss_sentences(heard, conf.doctor.gnss_min_rate_hz), check_gnss_fix(heard.fixes),
                       check_gnss_accuracy(heard.fixes)]  # fmt: skip
            offset = gnss_offset_s(heard.fixes)
    checks += clock_checks(kernel_clock_synced(), offset, conf.doctor.clock_tolerance_s)
    checks.append(check_disk(conf.capture.data_dir, conf.doctor.day_bytes))
    checks += service_checks()
    checks += [check_server(conf), check_logbook(conf.logbook.path), check_model(conf.processing.model)]
    return checks


_STYLE = {OK: ("  ok", "green"), FAIL: ("FAIL", "red"), SKIP: ("  --", "yellow")}


@click.command()
@click.option("--camera", "camera_url", metavar="URL", help="Camera URL instead of camera.url.")
@click.option("--gnss", "gnss_port", metavar="PORT", help="GNSS port or URL instead of gnss.port.")
@click.option("--json", "as_json", is_flag=True, help="One JSON object: ok and the checks.")
def doctor(camera_url: str | None, gnss_port: str | None, as_json: bool) -> None:
    """Check what a field install needs; each line green or red with the fix. Exit 1 when any is red."""
    from vinemap import config as cfg

    try:
        conf = cfg.load()
    except PermissionError as err:
        checks = [Check("config", FAIL, f"{cfg.config_path()}: {err}",
                        "run it with sudo: the config is readable by root and the vinemap group only")]  # fmt: skip
    except Exception as err:  # pydantic ValidationError or TOML syntax: nothing else can be checked
        checks = [Check("config", FAIL, f"{cfg.config_path()}: {err}", "fix the file; vinemap config show")]
    else:
        if camera_url:
            conf.camera.url = camera_url
        if gnss_port:
            conf.gnss.port = gnss_port
        checks = [Check("config", OK, str(cfg.config_path()) if cfg.config_path().exists() else "defaults"),
                  *run_checks(conf)]  # fmt: skip
    failed = any(c.status == FAIL for c in checks)
    if as_json:
        click.echo(json.dumps({"ok": not failed, "checks": [asdict(c) for c in checks]}))
    else:
        for c in checks:
            label, colour = _STYLE[c.status]
            fix = f"  -> {c.fix}" if c.fix and c.status != OK else ""
            click.echo(f"{click.style(label, fg=colour, bold=True)}  {c.name:<24} {c.detail}{fix}")
    if failed:
        raise SystemExit(1)
