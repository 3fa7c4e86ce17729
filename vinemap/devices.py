"""The shell's devices: it registers the virtual devices' URL schemes with the device room.

``device/`` may not import the rooms above it, so ``sim://`` reaches it only through ``device.schemes``:
:func:`register_virtual_devices` (called by the CLI entry, the tests and the benchmarks) tells it that
``sim://sequoia?...`` cameras and ``sim://gnss?...`` serial ports are ``sim``'s. Each opener imports ``sim``
only when a ``sim://`` URL is opened.
"""

from __future__ import annotations

from typing import Any

from device import schemes


def _sim_camera(url: str) -> Any:
    from sim.urls import camera_backend_from_url

    return camera_backend_from_url(url)


def _sim_serial(url: str, **kwargs: Any) -> Any:
    """An open ``sim://gnss`` port, built as ``serial.serial_for_url`` builds a handler's port."""
    from sim.protocol_sim import Serial

    port = Serial(None, **kwargs)
    port.port = url
    port.open()
    return port


def register_virtual_devices() -> None:
    """Register ``sim://`` for cameras and serial ports (idempotent)."""
    schemes.register("camera", "sim", _sim_camera)
    schemes.register("serial", "sim", _sim_serial)
