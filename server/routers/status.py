"""GET /api/v1/status: what the driver's page shows, from the capture daemon and the logbook.

The daemon's status reply is read tolerantly, since it is another process's JSON. Keys used when present:
``state``, ``message``, ``acquisition_id``, ``row``, ``role``, ``camera`` (``{"connected", "temperatures"}``)
or ``camera_connected``, and ``gnss`` (``{"quality", "sats", "hdop", "lat", "lon", "sigma_h_m", "age_s"}``).
What the daemon does not say comes from the logbook: the newest fix, the active acquisition and its
capture count, the newest capture's temperatures. An unreachable daemon is a state, not an error.
"""

from __future__ import annotations

import datetime as dt
import logging
import shutil
import sqlite3
from typing import Any

from fastapi import APIRouter

from capture.control import ControlError
from logbook import api_queries as q
from server.auth import CanSeeStatus
from server.context import Ctx, Reader, ServerContext
from server.errors import ERROR_RESPONSES
from server.models import Acquisition, CameraStatus, DaemonStatus, DiskStatus, GnssStatus, Light, Status
from server.routers.common import now_text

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


@router.get("/status", response_model=Status, summary="Daemon, GNSS, camera, disk and capture count")
def get_status(_: CanSeeStatus, ctx: Ctx, conn: Reader) -> Status:
    reply = _daemon_reply(ctx)
    daemon = _daemon(reply)
    acquisition = _acquisition(conn, daemon)
    if acquisition is not None and daemon.acquisition_id is None and daemon.reachable:
        daemon.acquisition_id = acquisition.id
    return Status(
        daemon=daemon,
        gnss=_gnss(reply, conn, ctx),
        camera=_camera(reply, conn, daemon),
        disk=_disk(ctx),
        captures=acquisition.captures if acquisition is not None else 0,
        acquisition=acquisition,
        server_time=now_text(),
    )


def _daemon_reply(ctx: ServerContext) -> dict[str, Any] | None:
    try:
        return ctx.control(ctx.settings.status_timeout_s).status()
    except ControlError as err:
        logger.debug("daemon status: %s", err)
        return {"_error": str(err)}


def _daemon(reply: dict[str, Any] | None) -> DaemonStatus:
    if reply is None or "_error" in reply:
        message = reply.get("_error") if reply else None
        return DaemonStatus(reachable=False, state="unreachable", message=_str(message))
    return DaemonStatus(
        reachable=True,
        state=_str(reply.get("state")) or "unknown",
        message=_str(reply.get("message") or reply.get("state_message")),
        acquisition_id=_int(reply.get("acquisition_id")),
        row=_str(reply.get("row")),
        role=_str(reply.get("role")),
    )


def _acquisition(conn: sqlite3.Connection, daemon: DaemonStatus) -> Acquisition | None:
    if daemon.reachable and daemon.state in ("idle", "error", "unknown"):
        return None
    rec = q.get_acquisition(conn, daemon.acquisition_id) if daemon.acquisition_id is not None else None
    if rec is None:
        rec = q.active_acquisition(conn)
    return Acquisition.from_record(rec) if rec is not None else None


def _gnss(reply: dict[str, Any] | None, conn: sqlite3.Connection, ctx: ServerContext) -> GnssStatus:
    live = reply.get("gnss") if reply else None
    if isinstance(live, dict) and live.get("quality") is not None:
        fix: dict[str, Any] = live
        age = _float(live.get("age_s"))
    else:
        fix = q.latest_fix(conn) or {}
        age = _age(fix.get("recv_wall"))
        s_lat, s_lon = _float(fix.get("sigma_lat_m")), _float(fix.get("sigma_lon_m"))
        fix = {
            **fix,
            "sigma_h_m": (s_lat**2 + s_lon**2) ** 0.5 if s_lat is not None and s_lon is not None else None,
        }
    quality = _int(fix.get("quality"))
    light: Light
    if quality is None:
        light = "grey"
    elif quality == 0 or (age is not None and age > ctx.settings.gnss_stale_s):
        light = "red"
    else:
        light = "green" if quality in (4, 5) else "amber"
    name = QUALITY_NAMES.get(quality, f"quality {quality}") if quality is not None else "unknown"
    if age is not None and age > ctx.settings.gnss_stale_s:
        name = f"{name} (stale)"
    return GnssStatus(
        quality=quality,
        quality_name=name,
        sats=_int(fix.get("sats")),
        hdop=_float(fix.get("hdop")),
        lat=_float(fix.get("lat")),
        lon=_float(fix.get("lon")),
        sigma_h_m=_float(fix.get("sigma_h_m")),
        age_s=age,
        light=light,
    )


def _camera(reply: dict[str, Any] | None, conn: sqlite3.Connection, daemon: DaemonStatus) -> CameraStatus:
    cam = reply.get("camera") if reply else None
    connected = cam.get("connected") if isinstance(cam, dict) else (reply or {}).get("camera_connected")
    connected = connected if isinstance(connected, bool) and daemon.reachable else None
    temps = cam.get("temperatures") if isinstance(cam, dict) else None
    if not isinstance(temps, list):
        latest = q.latest_capture(conn)
        temps = _json_floats(latest.get("temperatures")) if latest else []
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


def _json_floats(text: Any) -> list[Any]:
    import json

    try:
        value = json.loads(text) if isinstance(text, str) else None
    except json.JSONDecodeError:
        return []
    return value if isinstance(value, list) else []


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
