"""The URL factories of the virtual devices, in one place: ``sim://sequoia?...`` and ``sim://gnss?...``.

Each URL is data: options with values, and for the camera an image source by its registered name
(``sim.sequoia.IMAGE_SOURCES``), never an import path, so a URL from a configuration file cannot load code.
The device room reaches these through the URL-scheme registry the shell fills (``vinemap.devices``).

``sim://sequoia?id=&latency=&mbps=&serial=&geotag=&sd=&folder_size=&start=&card=&source=NAME``
    ``latency`` in seconds per capture, ``mbps`` in MB/s of bulk-IN (0: instant), ``start`` an ISO camera
    clock, ``card`` a folder holding the camera's files on disk (``card_dir``), ``source`` a registered
    image source (``generated``, ``small``). With ``id`` the camera is kept under that name, so a later open
    (a reconnect, another process part) finds the same files; without it each call makes a fresh camera.
    ``scenario=PATH`` (instead of ``source``) films a ``sim.scenario`` drive of the synthetic vineyard, with
    its sunshine and truth records (``sim.scenario_camera.make_camera``).

``sim://gnss?rate=10&speed=1.2&heading=35&lat=46.78&lon=6.64&alt=435&errors=rtk|metric|none&seed=0&bias=2``
``&walk=1&dgps=0&dropouts=12-14,30-31.5&start=2026-05-04T10:00:00Z&talker=GN&realtime=1``
    The NMEA receiver behind ``sim.protocol_sim.Serial``. ``realtime=1`` (default) paces epochs on the host's
    monotonic clock, as a receiver does; ``realtime=0`` hands out the next epoch on every read.
    ``scenario=PATH[&rate=&talker=&sats=&hdop=&realtime=]`` takes the trajectory, error model and clock from a
    ``sim.scenario`` file: its epochs run on the wall clock.
"""

from __future__ import annotations

import datetime as dt
import urllib.parse
from datetime import UTC, datetime
from typing import Any

from sim.gnss import VirtualReceiver, straight_row
from sim.gnss_errors import ErrorModel, metric, rtk
from sim.sequoia import DEFAULT_SERIAL, SequoiaBackend, VirtualSequoia, image_source, lookup

# -- the camera -------------------------------------------------------------------------------------------

_CAMERA_OPTIONS = {
    "id", "latency", "mbps", "serial", "geotag", "sd", "folder_size", "start", "card", "source", "scenario",
}  # fmt: skip


def camera_from_url(url: str) -> VirtualSequoia:
    """The virtual camera a ``sim://sequoia?...`` URL describes (``ValueError`` if bad; see the module doc)."""
    parts = urllib.parse.urlsplit(url)
    if parts.scheme != "sim" or parts.netloc != "sequoia":
        raise ValueError(f"not a virtual Sequoia URL: {url!r}")
    q = dict(urllib.parse.parse_qsl(parts.query, keep_blank_values=True))
    unknown = set(q) - _CAMERA_OPTIONS
    if unknown:
        raise ValueError(f"{url!r}: unknown parameters {sorted(unknown)} (known: {sorted(_CAMERA_OPTIONS)})")
    name = q.get("id") or None
    if name is not None and (cam := lookup(name)) is not None:
        return cam
    try:
        mbps = float(q.get("mbps", "0") or 0)
        kwargs: dict[str, Any] = {
            "capture_latency_s": float(q.get("latency", "0") or 0),
            "usb_mb_per_s": mbps or None,
            "serial": q.get("serial") or DEFAULT_SERIAL,
            "geotag": q.get("geotag", "0") in ("1", "true", "yes"),
            "sd_card": q.get("sd", "1") not in ("0", "false", "no"),
            "folder_size": int(q.get("folder_size", "200")),
        }
        if q.get("card"):
            kwargs["card_dir"] = q["card"]
        if q.get("start"):
            kwargs["start_time"] = datetime.fromisoformat(q["start"].replace("Z", "+00:00")).astimezone(UTC)
    except ValueError as err:
        raise ValueError(f"{url!r}: {err}") from err
    if q.get("scenario"):
        if q.get("source"):
            raise ValueError(f"{url!r}: scenario and source are exclusive")
        from sim.scenario_camera import make_camera  # here only: it pulls in the renderer

        return make_camera(q["scenario"], name=name, **kwargs)
    if q.get("source"):
        try:
            kwargs["image_source"] = image_source(q["source"])
        except ValueError as err:
            raise ValueError(f"{url!r}: {err}") from err
    return VirtualSequoia(name=name, **kwargs)


def camera_backend_from_url(url: str) -> SequoiaBackend:
    """The pyusb backend of the camera named by a ``sim://sequoia?...`` URL (what ``device.sequoia`` opens)."""
    return camera_from_url(url).backend


# -- the GNSS receiver ------------------------------------------------------------------------------------

_GNSS_OPTIONS = {
    "rate", "speed", "heading", "lat", "lon", "alt", "errors", "seed", "bias", "walk", "dgps", "dropouts",
    "start", "talker", "realtime", "sats", "hdop", "length", "scenario",
}  # fmt: skip
_SCENARIO_OPTIONS = {"scenario", "rate", "talker", "sats", "hdop", "realtime"}


def receiver_from_url(url: str) -> tuple[VirtualReceiver, bool]:
    """The virtual receiver and the realtime flag a ``sim://gnss?...`` URL describes (ValueError if bad)."""
    parts = urllib.parse.urlsplit(url)
    if parts.scheme != "sim" or parts.netloc != "gnss":
        raise ValueError(f"expected sim://gnss?..., not {url!r}")
    q = {k: v[-1] for k, v in urllib.parse.parse_qs(parts.query, keep_blank_values=True).items()}
    unknown = set(q) - _GNSS_OPTIONS
    if unknown:
        raise ValueError(f"unknown sim://gnss option(s): {', '.join(sorted(unknown))}")
    if "scenario" in q:
        return _scenario_receiver(q), q.get("realtime", "1") != "0"
    seed = int(q.get("seed", "0"))
    dropouts = _dropouts(q.get("dropouts", ""))
    kind = q.get("errors", "rtk")
    errors: ErrorModel
    if kind == "rtk":
        errors = rtk(seed, dropouts=dropouts)
    elif kind == "metric":
        errors = metric(
            seed, float(q.get("bias", "2")), float(q.get("walk", "1")), dgps=q.get("dgps", "0") == "1",
            dropouts=dropouts,
        )  # fmt: skip
    elif kind == "none":
        errors = ErrorModel(seed=seed, quality=4, reported_sigma_m=(0.01, 0.01, 0.02), dropouts=dropouts)
    else:
        raise ValueError(f"errors must be rtk, metric or none, not {kind!r}")
    trajectory = straight_row(
        float(q.get("lat", "46.78")), float(q.get("lon", "6.64")), float(q.get("alt", "435")),
        heading_deg=float(q.get("heading", "35")), speed_mps=float(q.get("speed", "1.2")),
        length_m=float(q["length"]) if "length" in q else None,
    )  # fmt: skip
    start = None
    if "start" in q:
        start = dt.datetime.fromisoformat(q["start"].replace("Z", "+00:00"))
    receiver = VirtualReceiver(
        trajectory, rate_hz=float(q.get("rate", "10")), errors=errors, start=start,
        talker=q.get("talker", "GN"), sats=int(q.get("sats", "14")), hdop=float(q.get("hdop", "0.7")),
    )  # fmt: skip
    return receiver, q.get("realtime", "1") != "0"


def _scenario_receiver(q: dict[str, str]) -> VirtualReceiver:
    clash = set(q) - _SCENARIO_OPTIONS
    if clash:
        raise ValueError(f"sim://gnss?scenario= takes its trajectory and errors from the scenario: drop "
                         f"{', '.join(sorted(clash))}")
    from sim.scenario import Scenario  # here only: it pulls in the synthetic vineyard

    return Scenario.load(q["scenario"]).receiver(
        rate_hz=float(q["rate"]) if "rate" in q else None, talker=q.get("talker", "GN"),
        sats=int(q.get("sats", "14")), hdop=float(q.get("hdop", "0.7")),
    )  # fmt: skip


def on_wall_clock(url: str) -> bool:
    """Whether the receiver of this ``sim://gnss`` URL runs on the wall clock (a scenario's does)."""
    return "scenario" in urllib.parse.parse_qs(urllib.parse.urlsplit(url).query)


def _dropouts(spec: str) -> list[tuple[float, float]]:
    out = []
    for item in filter(None, spec.split(",")):
        a, _, b = item.partition("-")
        out.append((float(a), float(b)))
    return out
