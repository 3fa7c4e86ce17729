"""Typed settings of the drivers; filled by ``vinemap.config``, never read from files here."""

from __future__ import annotations

from pydantic import BaseModel, Field


class GnssSettings(BaseModel):
    """The GNSS receiver (NMEA 0183 over a serial port or any pyserial URL)."""

    port: str = Field("/dev/ttyACM0", description="Device path or pyserial URL (socket://, spy://, sim://gnss?...).")
    baudrate: int = Field(115200, description="Serial speed; ignored by ptys and sockets.")
    grade: str = Field(
        "auto",
        description="Receiver grade when GST is absent: auto (from fix quality), rtk, dgps or metric.",
    )
    reconnect_min_s: float = Field(0.2, gt=0, description="First back-off after the port is lost.")
    reconnect_max_s: float = Field(5.0, gt=0, description="Longest back-off between reopen attempts.")
    silence_s: float = Field(
        5.0, ge=0, description="Seconds without a byte after which the port counts as lost and is reopened (0: never)."
    )
    accept_simulated: bool = Field(
        False, description="Keep the positions of a receiver in demo mode (GGA quality 8); off: they are no fix."
    )


class CameraSettings(BaseModel):
    """The Parrot Sequoia (PTP over USB)."""

    url: str = Field("usb://19cf:5039", description="usb://VID:PID[/SERIAL] or sim://sequoia?...")
    sensors: int = Field(31, ge=1, le=31, description="PhotoSensorEnableMask: bit per sensor, 31 = all five.")
    keep_sensors_on: bool = Field(True, description="Keep the sensors powered so captures answer faster.")
    timeout_s: float = Field(10.0, gt=0, description="Longest wait for one capture to complete.")
