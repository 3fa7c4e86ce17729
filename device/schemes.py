"""The URL schemes of the device room: which backend opens a device URL.

A backend is registered by the shell (``vinemap.devices``), which may import any room; the device room names
none of ours, so the virtual devices are chosen by URL like real ones without the drivers importing them.
An opener imports its backend when called (lazily), so a missing optional library fails only when its
scheme is chosen, as ``DeviceNotFound``; a scheme nobody registered is an :class:`UnknownScheme`.

Two kinds of device URLs:

- ``camera``: ``opener(url) -> pyusb backend`` for ``device.sequoia.Sequoia.open`` (``usb://`` is built in);
- ``serial``: ``opener(url, **pyserial_kwargs) -> open serial port`` for ``device.gnss``; other URLs (device
  paths, pyserial's own ``socket://``, ``spy://``, ``loop://`` ...) go to ``serial.serial_for_url``.
"""

from __future__ import annotations

import logging
import pkgutil
from collections.abc import Callable
from typing import Any, Literal

import serial

from device.errors import DeviceNotFound

logger = logging.getLogger(__name__)

Kind = Literal["camera", "serial"]
Opener = Callable[..., Any]

_OPENERS: dict[tuple[Kind, str], Opener] = {}
BUILT_IN: dict[Kind, tuple[str, ...]] = {"camera": ("usb",), "serial": ()}


class UnknownScheme(ValueError):
    """A device URL whose scheme no backend is registered for (a bad argument: a ``ValueError``)."""


def register(kind: Kind, scheme: str, opener: Opener) -> None:
    """Make ``scheme://`` URLs of ``kind`` open through ``opener`` (registering again replaces it)."""
    if not scheme.isidentifier() or scheme in BUILT_IN[kind]:
        raise ValueError(f"cannot register the {kind} URL scheme {scheme!r}")
    _OPENERS[(kind, scheme)] = opener


def schemes(kind: Kind) -> list[str]:
    """The schemes ``kind`` URLs may use: built in, registered, and for serial ports pyserial's own."""
    found = set(BUILT_IN[kind]) | {s for k, s in _OPENERS if k == kind}
    if kind == "serial":
        found |= _pyserial_schemes()
    return sorted(found)


def scheme_of(url: str) -> str:
    """``sim`` of ``sim://gnss?...``; empty for a URL without ``://`` (a device path)."""
    head, sep, _ = url.partition("://")
    return head.lower() if sep else ""


def open_url(kind: Kind, url: str, what: str, **kwargs: Any) -> Any:
    """Call the opener registered for the scheme of ``url`` (``what`` names the URL in errors)."""
    scheme = scheme_of(url)
    opener = _OPENERS.get((kind, scheme))
    if opener is None:
        raise _unknown(kind, url, what)
    try:
        return opener(url, **kwargs)
    except ImportError as err:
        raise DeviceNotFound(f"the backend of {scheme}:// is unavailable ({err}); {url!r} needs it") from err


def serial_for_url(url: str, **kwargs: Any) -> Any:
    """An open serial port for ``url``: a registered scheme's opener, else ``serial.serial_for_url``."""
    scheme = scheme_of(url)
    if ("serial", scheme) in _OPENERS:
        return open_url("serial", url, "serial URL", **kwargs)
    if scheme and scheme not in _pyserial_schemes():
        raise _unknown("serial", url, "serial URL")
    return serial.serial_for_url(url, **kwargs)


def _unknown(kind: Kind, url: str, what: str) -> UnknownScheme:
    scheme = scheme_of(url)
    return UnknownScheme(f"{what} {url!r}: scheme {scheme + '://' if scheme else '(none)'} is not known "
                         f"(known: {', '.join(s + '://' for s in schemes(kind))})")


def _pyserial_schemes() -> set[str]:
    import serial.urlhandler

    return {m.name.removeprefix("protocol_") for m in pkgutil.iter_modules(serial.urlhandler.__path__)
            if m.name.startswith("protocol_")}
