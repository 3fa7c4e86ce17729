"""The virtual Sequoia's USB descriptors (one still-image interface: bulk-IN, bulk-OUT, interrupt-IN) and the
``USBError`` values a real libusb reports."""

from __future__ import annotations

import errno
import struct
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from usb.core import USBError, USBTimeoutError

from sim.sequoia.identity import PRODUCT_ID, VENDOR_ID


class Desc:
    """A descriptor as pyusb wants it: fields as attributes."""

    def __init__(self, **fields: Any) -> None:
        self.__dict__.update(fields)

    def __getattr__(self, name: str) -> Any:
        raise AttributeError(name)


@dataclass(frozen=True)
class UsbLayout:
    bulk_in: int = 0x81
    bulk_out: int = 0x02
    interrupt_in: int = 0x83
    bulk_packet: int = 512  # high speed
    interrupt_packet: int = 64
    interface: int = 0


def device_descriptor(layout: UsbLayout, address: int) -> Desc:
    return Desc(
        bLength=18, bDescriptorType=1, bcdUSB=0x0200, bDeviceClass=0, bDeviceSubClass=0, bDeviceProtocol=0,
        bMaxPacketSize0=64, idVendor=VENDOR_ID, idProduct=PRODUCT_ID, bcdDevice=0x0120, iManufacturer=1,
        iProduct=2, iSerialNumber=3, bNumConfigurations=1, address=address, bus=1, port_number=1,
        port_numbers=(1,), speed=3,
    )  # fmt: skip


def endpoint_descriptors(layout: UsbLayout) -> list[Desc]:
    def ep(addr: int, attrs: int, size: int, interval: int) -> Desc:
        return Desc(
            bLength=7, bDescriptorType=5, bEndpointAddress=addr, bmAttributes=attrs, wMaxPacketSize=size,
            bInterval=interval, bRefresh=0, bSynchAddress=0, extra_descriptors=[],
        )  # fmt: skip

    return [
        ep(layout.bulk_in, 0x02, layout.bulk_packet, 0),
        ep(layout.bulk_out, 0x02, layout.bulk_packet, 0),
        ep(layout.interrupt_in, 0x03, layout.interrupt_packet, 4),
    ]


def raw_descriptors(layout: UsbLayout, strings: Sequence[str]) -> dict[tuple[int, int], bytes]:
    """GET_DESCRIPTOR answers: (type, index) -> bytes, built from the same fields."""
    d = device_descriptor(layout, 0)
    device = struct.pack(
        "<BBHBBBBHHHBBBB", 18, 1, d.bcdUSB, 0, 0, 0, 64, VENDOR_ID, PRODUCT_ID, d.bcdDevice, 1, 2, 3, 1
    )
    eps = b"".join(
        struct.pack("<BBBBHB", 7, 5, e.bEndpointAddress, e.bmAttributes, e.wMaxPacketSize, e.bInterval)
        for e in endpoint_descriptors(layout)
    )
    intf = struct.pack("<BBBBBBBBB", 9, 4, layout.interface, 0, 3, 6, 1, 1, 0)
    total = 9 + len(intf) + len(eps)
    config = struct.pack("<BBHBBBBB", 9, 2, total, 1, 1, 0, 0xC0, 250) + intf + eps
    out = {(1, 0): device, (2, 0): config, (3, 0): bytes([4, 3, 0x09, 0x04])}
    for i, text in enumerate(strings, start=1):
        raw = text.encode("utf-16-le")
        out[(3, i)] = bytes([2 + len(raw), 3]) + raw
    return out



def usb_error(code: int) -> USBError:
    names = {-4: ("No such device (it may have been disconnected)", errno.ENODEV),
             -9: ("Pipe error", errno.EPIPE), -8: ("Overflow", errno.EOVERFLOW),
             -10: ("Interrupted", errno.EINTR)}  # fmt: skip
    text, err = names[code]
    return USBError(text, code, err)


def timeout_error() -> USBTimeoutError:
    return USBTimeoutError("Operation timed out", -7, errno.ETIMEDOUT)

