"""GET /api/v1/status: what the driver's page shows, from the capture daemon and the logbook.

The daemon's status reply is another process's JSON, read tolerantly (``_read_reply``). Keys used:
``state``, ``message``; the acquisition as ``acquisition: {id, row, role, captures}`` (capture/daemon.py)
or flat ``acquisition_id``/``row``/``role``; ``camera: {connected, temperatures}``; ``gnss: {connected,
quality, age_s, lat, lon, sats, hdop, sigma_h_m}``. What the daemon does not say comes from the logbook:
satellites, HDOP and GST sigmas of the newest fix, the acquisition and its capture count, the newest
capture's temperatures. An unreachable daemon is a state shown on the page, not an error.
"""

from __future__ import annotations

import datetime as dt
import logging
import shutil
import sqlite3
from dataclasses import dataclass, field
from typing import Any

from fastapi import APIRouter

from capture.control import ControlError
from logbook import api_queries as q
from logbook.times import utc_iso
from server.auth import CanSeeStatus
from server.context import Ctx, Reader, ServerContext
from server.errors import ERROR_RESPONSES
from server.models import (
    Acquisition,
    CameraStatus,
    DaemonStatus,
    DiskStatus,
    GnssStatus,
    Light,
    Status,
    json_list,
)

logger = logging.getLogger(__name__)
router = APIRouter(tags=["status"], responses=ERROR_RESPONSES)

QUALITY_NAMES = {
    0: "no fix",
    1: "GPS",
    2: "DGPS",
    3: "PPS",
    4: "RTK fixed",
    5: "RTK float",
    6: "dead reckoning",
    7: "manual",
    8: "simulation",
}
IDLE_STATES = ("idle", "error", "unknown")


@dataclass
class _Reply:
    """The daemon's status reply, typed."""

    reachable: bool
    state: str
    message: str | None = None
    acquisition_id: int | None = None
    row: str | None = None
    role: str | None = None
    captures: int | None = None
    camera: dict[str, Any] = field(default_factory=dict)
    gnss: dict[str, Any] | None = None


@router.get("/status", response_model=Status, summary="Daemon, GNSS, camera, disk and capture count")
def get_status(_: CanSeeStatus, ctx: Ctx, conn: Reader) -> Status:
    reply = _read_reply(ctx)
    acquisition = _acquisition(conn, reply)
    captures = acquisition.captures if acquisition is not None else (reply.captures or 0)
    daemon = DaemonStatus(
        reachable=reply.reachable,
        state=reply.state,
        message=reply.message,
        acquisition_id=reply.acquisition_id
        if reply.acquisition_id is not None
        else getattr(acquisition, "id", None),
        row=reply.row if reply.row is not None else getattr(acquisition, "row", None),
        role=reply.role if reply.role is not None else getattr(acquisition, "role", None),
    )
    return Status(
        daemon=daemon,
        gnss=_gnss(reply, conn, ctx),
        camera=_camera(reply, conn),
        disk=_disk(ctx),
        captures=captures,
        acquisition=acquisition,
        server_time=utc_iso(),
        last_acquisition=_latest(conn),
    )


def _latest(conn: sqlite3.Connection) -> Acquisition | None:
    rec = q.latest_acquisition(conn)
    return Acquisition.from_record(rec) if rec is not None else None


def _read_reply(ctx: ServerContext) -> _Reply:
    try:
        raw = ctx.control(ctx.settings.status_timeout_s).status()
    except ControlError as err:
        logger.debug("daemon status: %s", err)
        return _Reply(reachable=False, state="unreachable", message=str(err))
    nested = raw.get("acquisition")
    acq: dict[str, Any] = nested if isinstance(nested, dict) else {}
    camera = raw.get("camera")
    gnss = raw.get("gnss")
    return _Reply(
        reachable=True,
        state=_str(raw.get("state")) or "unknown",
        message=_str(raw.get("message") or raw.get("state_message")),
        acquisition_id=_int(acq.get("id", raw.get("acquisition_id"))),
        row=_str(acq.get("row", raw.get("row"))),
        role=_str(acq.get("role", raw.get("role"))),
        captures=_int(acq.get("captures", raw.get("captures"))),
        camera=camera if isinstance(camera, dict) else {"connected": raw.get("camera_connected")},
        gnss=gnss if isinstance(gnss, dict) else None,
    )


def _acquisition(conn: sqlite3.Connection, reply: _Reply) -> Acquisition | None:
    """The acquisition being recorded: the daemon's, or while it is unreachable the logbook's open one."""
    if reply.reachable and reply.state in IDLE_STATES:
        return None
    rec = q.get_acquisition(conn, reply.acquisition_id) if reply.acquisition_id is not None else None
    if rec is None and not reply.reachable:
        rec = q.active_acquisition(conn)
    return Acquisition.from_record(rec) if rec is not None else None


def _gnss(reply: _Reply, conn: sqlite3.Connection, ctx: ServerContext) -> GnssStatus:
    stale_s = ctx.settings.gnss_stale_s
    logged = q.latest_fix(conn) or {}
    logged_age = _age(logged.get("recv_wall"))
    s_lat, s_lon = _float(logged.get("sigma_lat_m")), _float(logged.get("sigma_lon_m"))
    logged_sigma = (s_lat**2 + s_lon**2) ** 0.5 if s_lat is not None and s_lon is not None else None
    live = reply.gnss
    if live is not None:
        # the daemon holds the freshest fix; the logbook adds what its reply leaves out, if recent
        recent = logged_age is not None and logged_age <= stale_s
        quality, age = _int(live.get("quality")), _float(live.get("age_s"))
        sats = _int(live.get("sats", logged.get("sats") if recent else None))
        hdop = _float(live.get("hdop", logged.get("hdop") if recent else None))
        sigma = _float(live.get("sigma_h_m", logged_sigma if recent else None))
        lat, lon = _float(live.get("lat")), _float(live.get("lon"))
        unplugged = live.get("connected") is False
    else:
        quality, age = _int(logged.get("quality")), logged_age
        sats, hdop, sigma = _int(logged.get("sats")), _float(logged.get("hdop")), logged_sigma
        lat, lon = _float(logged.get("lat")), _float(logged.get("lon"))
        unplugged = False
    stale = age is not None and age > stale_s
    light: Light
    if unplugged:
        light, name = "red", "receiver not connected"
    elif quality is None:
        light, name = ("red", "no fix yet") if live is not None else ("grey", "unknown")
    else:
        name = QUALITY_NAMES.get(quality, f"quality {quality}") + (" (stale)" if stale else "")
        light = "red" if quality == 0 or stale else ("green" if quality in (4, 5) else "amber")
    return GnssStatus(
        quality=quality, quality_name=name, sats=sats, hdop=hdop, lat=lat, lon=lon, sigma_h_m=sigma, age_s=age,
        light=light,
    )  # fmt: skip


def _camera(reply: _Reply, conn: sqlite3.Connection) -> CameraStatus:
    connected = reply.camera.get("connected") if reply.reachable else None
    connected = connected if isinstance(connected, bool) else None
    temps = reply.camera.get("temperatures")
    if not isinstance(temps, list):
        latest = q.latest_capture(conn)
        temps = (json_list(latest.get("temperatures"), float, nullable=True) if latest else None) or []
    light: Light = "grey" if connected is None else ("green" if connected else "red")
    return CameraStatus(connected=connected, temperatures=[_float(t) for t in temps], light=light)


def _disk(ctx: ServerContext) -> DiskStatus:
    usage = shutil.disk_usage(ctx.data_dir)
    light: Light = "green"
    if usage.free < ctx.settings.disk_low_bytes:
        light = "red"
    elif usage.free < ctx.settings.disk_warn_bytes:
        light = "amber"
    return DiskStatus(free_bytes=usage.free, total_bytes=usage.total, light=light)


def _age(wall: Any) -> float | None:
    if not isinstance(wall, str):
        return None
    try:
        t = dt.datetime.fromisoformat(wall)
    except ValueError:
        return None
    if t.tzinfo is None:
        t = t.replace(tzinfo=dt.UTC)
    return max(0.0, (dt.datetime.now(dt.UTC) - t).total_seconds())


def _int(v: Any) -> int | None:
    return int(v) if isinstance(v, int | float) and not isinstance(v, bool) and abs(v) < 2**63 else None


def _float(v: Any) -> float | None:
    if isinstance(v, int | float) and not isinstance(v, bool):
        f = float(v)
        return f if f == f and abs(f) != float("inf") else None
    return None


def _str(v: Any) -> str | None:
    return (
        v
        if isinstance(v, str)
        else (str(v) if isinstance(v, int | float) and not isinstance(v, bool) else None)
    )
