"""Fault injection over the virtual Sequoia, for hardware-in-the-loop style tests.

Each helper arms a fault on a ``VirtualSequoia`` so that it strikes at a precise point of the PTP
conversation (a command, a byte count of a download, the next container, the next event). They act on the
real bytes and endpoints, not on mocks of our own code.
"""

from __future__ import annotations

import threading
from collections.abc import Iterator
from contextlib import contextmanager
from datetime import datetime
from typing import Any

from device import ptp
from device.sequoia import Sequoia
from device.usb import PtpUsb
from sim.sequoia import ImageSource, VirtualSequoia

OP = ptp.OperationCode


def open_camera(vs: VirtualSequoia, *, chunk_size: int = 64 * 1024, timeout_s: float = 2.0) -> Sequoia:
    """A driver on the virtual camera's backend, with a small chunk so downloads take several chunks."""
    transport = PtpUsb.open(
        0x19CF, 0x5039, backend=vs.backend, timeout_s=timeout_s, read_size=chunk_size + 512
    )
    return Sequoia(transport, chunk_size=chunk_size)


@contextmanager
def virtual_camera(**kwargs: Any) -> Iterator[tuple[VirtualSequoia, Sequoia]]:
    """A fresh virtual Sequoia and an open driver on it; closed afterwards."""
    chunk = kwargs.pop("chunk_size", 64 * 1024)
    timeout = kwargs.pop("timeout_s", 2.0)
    vs = VirtualSequoia(**kwargs)
    cam = open_camera(vs, chunk_size=chunk, timeout_s=timeout)
    try:
        yield vs, cam
    finally:
        cam.close()


def sized_source(rgb_bytes: int = 300_000, band_bytes: int = 120_000) -> ImageSource:
    """Image source of files of given sizes (distinct bytes per capture and band), no codec work."""

    def source(seq: int, when: datetime) -> dict[str, bytes]:
        out = {}
        for i, band in enumerate(("RGB", "GRE", "RED", "REG", "NIR")):
            size = rgb_bytes if band == "RGB" else band_bytes
            head = b"\xff\xd8\xff\xe0" if band == "RGB" else b"II*\x00"
            pattern = bytes((seq * 31 + i * 7 + k) % 251 for k in range(251))
            out[band] = (head + pattern * (size // 251 + 1))[:size]
        return out

    return source


def missing_band_source(band: str = "NIR") -> ImageSource:
    """A camera whose ``band`` sensor fails: that file never appears."""
    base = sized_source(20_000, 10_000)

    def source(seq: int, when: datetime) -> dict[str, bytes]:
        files = base(seq, when)
        files.pop(band)
        return files

    return source


# -- faults, named for where they strike ------------------------------------------------------------------


def unplug_mid_command(vs: VirtualSequoia, operation: int = OP.InitiateCapture) -> None:
    """The cable goes when the command arrives: no answer ever comes."""
    vs.unplug(on_operation=operation)


def unplug_mid_download(vs: VirtualSequoia, after_bytes: int) -> None:
    """The cable goes once ``after_bytes`` of GetPartialObject traffic reached the host."""
    vs.unplug(on_operation=OP.GetPartialObject, after_in_bytes=after_bytes)


def replug_later(vs: VirtualSequoia, delay_s: float = 0.3) -> threading.Timer:
    """Plug the camera back from another thread, as a person would while the driver waits for it."""
    timer = threading.Timer(delay_s, vs.replug)
    timer.daemon = True
    timer.start()
    return timer


def stall_bulk_in(vs: VirtualSequoia, operation: int | None = None) -> None:
    vs.stall(vs.layout.bulk_in, on_operation=operation)


def stall_bulk_out(vs: VirtualSequoia) -> None:
    vs.stall(vs.layout.bulk_out)


def stall_events(vs: VirtualSequoia) -> None:
    vs.stall(vs.layout.interrupt_in)


def busy(vs: VirtualSequoia, n: int, operation: int | None = OP.InitiateCapture) -> None:
    vs.busy(n, operation)


def store_full(vs: VirtualSequoia, *, event: bool = False) -> None:
    vs.store_full(event=event)


def corrupt_next_container(vs: VirtualSequoia, kind: str = "header") -> None:
    vs.corrupt_next(kind)


def truncate_next_container(vs: VirtualSequoia) -> None:
    vs.corrupt_next("truncate")


def drop_next_event(vs: VirtualSequoia, code: int | None = None) -> None:
    vs.drop_next_event(code)


def garbage(vs: VirtualSequoia, raw: bytes = b"\x13\x37" * 40) -> None:
    """Bytes on bulk-IN that are no container at all."""
    vs.inject(raw)


def stale_response(vs: VirtualSequoia, transaction_id: int) -> None:
    """A late answer to an earlier transaction, queued before the next real one."""
    vs.inject(ptp.response(ptp.ResponseCode.OK, transaction_id))
