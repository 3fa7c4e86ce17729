"""The device room's URL-scheme registry: backends chosen by URL, imported when chosen, our own errors."""

from __future__ import annotations

from typing import Any

import pytest
import serial

from device import schemes
from device.errors import DeviceNotFound
from device.gnss import GnssError, GnssReceiver
from device.sequoia import Sequoia


@pytest.fixture
def bare(monkeypatch: pytest.MonkeyPatch) -> dict[Any, Any]:
    """A registry as the device room has it before the shell registers anything."""
    openers: dict[Any, Any] = {}
    monkeypatch.setattr(schemes, "_OPENERS", openers)
    return openers


def test_without_the_shell_sim_urls_are_unknown_schemes(bare: dict[Any, Any]) -> None:
    with pytest.raises(schemes.UnknownScheme, match=r"scheme sim:// is not known \(known: usb://\)"):
        Sequoia.open("sim://sequoia")
    with pytest.raises(GnssError, match="scheme sim:// is not known"):
        GnssReceiver("sim://gnss?rate=5").start()
    with pytest.raises(schemes.UnknownScheme, match="socket://"):  # the message lists pyserial's own
        schemes.serial_for_url("nosuch://x")


def test_a_registered_scheme_opens_through_its_opener(bare: dict[Any, Any]) -> None:
    seen: list[tuple[str, dict[str, Any]]] = []

    def opener(url: str, **kwargs: Any) -> Any:
        seen.append((url, kwargs))
        return serial.serial_for_url("loop://", **kwargs)

    schemes.register("serial", "bench", opener)
    port = schemes.serial_for_url("bench://line?x=1", timeout=0.1)
    try:
        port.write(b"$GNGGA\r\n")
        assert port.read(8) == b"$GNGGA\r\n"
    finally:
        port.close()
    assert seen == [("bench://line?x=1", {"timeout": 0.1})]
    assert "bench" in schemes.schemes("serial") and "bench" not in schemes.schemes("camera")
    with pytest.raises(ValueError, match="cannot register"):
        schemes.register("camera", "usb", opener)  # built in: not replaceable


def test_a_missing_backend_fails_when_chosen_as_our_error(bare: dict[Any, Any]) -> None:
    def opener(url: str) -> Any:
        import vinemap_no_such_backend  # noqa: F401  # what an absent optional library does

    schemes.register("camera", "gone", opener)
    with pytest.raises(DeviceNotFound, match="gone:// is unavailable"):
        Sequoia.open("gone://camera")


def test_pyserial_urls_and_paths_still_go_to_pyserial(bare: dict[Any, Any]) -> None:
    port = schemes.serial_for_url("loop://", timeout=0.1)
    port.close()
    with pytest.raises(serial.SerialException):
        schemes.serial_for_url("/dev/vinemap-no-such-port")
