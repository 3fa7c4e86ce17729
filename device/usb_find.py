"""Finding a PTP camera on USB: devices with a still-image (class 6) interface, by vendor, product and serial
number, the bulk and interrupt endpoints of that interface, and ``errno_of`` (a pyusb error's errno, whatever
the backend filled in)."""

from __future__ import annotations

import errno
import logging
from dataclasses import dataclass
from typing import Any

import usb.core
import usb.util

from device.errors import DeviceError, DeviceNotFound

logger = logging.getLogger(__name__)

PTP_INTERFACE_CLASS = 6  # still image
PTP_INTERFACE_SUBCLASS = 1
PTP_INTERFACE_PROTOCOL = 1


@dataclass(frozen=True)
class Endpoints:
    """The still-image interface and its endpoints, as read from the descriptors."""

    interface: int
    bulk_in: int
    bulk_out: int
    interrupt_in: int | None
    in_packet: int
    out_packet: int
    event_packet: int



def _is_ptp_interface(intf: Any) -> bool:
    return bool(intf.bInterfaceClass == PTP_INTERFACE_CLASS)


def _has_ptp_interface(dev: usb.core.Device) -> bool:
    try:
        return any(_is_ptp_interface(intf) for cfg in dev for intf in cfg)
    except (usb.core.USBError, NotImplementedError, ValueError):
        return False


def serial_of(dev: usb.core.Device) -> str | None:
    try:
        return usb.util.get_string(dev, dev.iSerialNumber) if dev.iSerialNumber else None
    except (usb.core.USBError, ValueError, NotImplementedError) as err:
        logger.debug("cannot read serial number of %04x:%04x: %s", dev.idVendor, dev.idProduct, err)
        return None


def find_devices(
    vendor: int | None = None, product: int | None = None, serial: str | None = None, backend: Any = None
) -> list[usb.core.Device]:
    """Devices with a still-image (class 6) interface, optionally of one vendor/product/serial."""

    def match(dev: usb.core.Device) -> bool:
        if vendor is not None and dev.idVendor != vendor:
            return False
        if product is not None and dev.idProduct != product:
            return False
        if not _has_ptp_interface(dev):
            return False
        return serial is None or serial_of(dev) == serial

    try:
        found = usb.core.find(find_all=True, backend=backend, custom_match=match)
        return list(found) if found is not None else []
    except usb.core.NoBackendError as err:
        raise DeviceNotFound(f"no USB backend available (is libusb-1.0 installed?): {err}") from err
    except usb.core.USBError as err:
        raise DeviceNotFound(f"USB enumeration failed: {err}") from err


def find_device(
    vendor: int | None = None, product: int | None = None, serial: str | None = None, backend: Any = None
) -> usb.core.Device:
    devices = find_devices(vendor, product, serial, backend)
    if not devices:
        ident = f"{vendor or 0:04x}:{product or 0:04x}" if vendor or product else "any PTP device"
        raise DeviceNotFound(f"no USB device {ident}{f' with serial {serial}' if serial else ''}")
    if len(devices) > 1:
        logger.warning(
            "%d matching PTP devices, using the first (give a serial number to choose)", len(devices)
        )
    return devices[0]


def ptp_endpoints(dev: usb.core.Device) -> Endpoints:
    """The class-6 interface of the active configuration and its bulk/interrupt endpoints."""
    cfg = dev.get_active_configuration()
    for intf in cfg:
        if not _is_ptp_interface(intf):
            continue
        bulk_in = bulk_out = intr = None
        for ep in intf:
            kind = usb.util.endpoint_type(ep.bmAttributes)
            inward = usb.util.endpoint_direction(ep.bEndpointAddress) == usb.util.ENDPOINT_IN
            if kind == usb.util.ENDPOINT_TYPE_BULK and inward and bulk_in is None:
                bulk_in = ep
            elif kind == usb.util.ENDPOINT_TYPE_BULK and not inward and bulk_out is None:
                bulk_out = ep
            elif kind == usb.util.ENDPOINT_TYPE_INTR and inward and intr is None:
                intr = ep
        if bulk_in is None or bulk_out is None:
            raise DeviceError(f"still-image interface {intf.bInterfaceNumber} lacks bulk endpoints")
        return Endpoints(
            interface=intf.bInterfaceNumber,
            bulk_in=bulk_in.bEndpointAddress,
            bulk_out=bulk_out.bEndpointAddress,
            interrupt_in=None if intr is None else intr.bEndpointAddress,
            in_packet=int(bulk_in.wMaxPacketSize) or 512,
            out_packet=int(bulk_out.wMaxPacketSize) or 512,
            event_packet=64 if intr is None else int(intr.wMaxPacketSize) or 64,
        )
    raise DeviceNotFound("device has no still-image (class 6) interface")



def errno_of(err: usb.core.USBError) -> int | None:
    code = getattr(err, "backend_error_code", None)
    if err.errno is not None:
        return int(err.errno)
    return {-4: errno.ENODEV, -9: errno.EPIPE, -1: errno.EIO, -7: errno.ETIMEDOUT}.get(code or 0)
