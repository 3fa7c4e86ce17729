"""The interrupt endpoint's reader: a thread that turns PTP event containers into ``ptp.Event`` on a queue."""

from __future__ import annotations

import array
import contextlib
import errno
import logging
import queue
import struct
import threading
from collections.abc import Callable

import usb.core

from device import ptp
from device.errors import ProtocolError
from device.usb_find import Endpoints, errno_of

logger = logging.getLogger(__name__)

_EVENT_POLL_MS = 200


class EventReader(threading.Thread):
    """Reads the interrupt endpoint into ``events`` until stopped or the device is gone (then ``on_lost``
    and a ``None`` on the queue)."""

    def __init__(
        self, dev: usb.core.Device, eps: Endpoints, events: queue.Queue[ptp.Event | None], on_lost: Callable[[], None]
    ) -> None:
        super().__init__(name=f"ptp-events-{eps.interrupt_in:02x}", daemon=True)
        self._on_lost = on_lost
        self._dev = dev
        self._ep = eps.interrupt_in
        self._queue = events
        self._stop_event = threading.Event()
        self._buf = array.array("B", bytes(max(64, eps.event_packet)))
        self.bad = 0

    def stop(self) -> None:
        self._stop_event.set()

    def run(self) -> None:
        pending = b""
        while not self._stop_event.is_set():
            try:
                n = self._dev.read(self._ep, self._buf, _EVENT_POLL_MS)
            except usb.core.USBTimeoutError:
                continue
            except usb.core.USBError as err:
                code = errno_of(err)
                if code == errno.ETIMEDOUT:
                    continue
                if code == errno.EPIPE:
                    with contextlib.suppress(usb.core.USBError):
                        self._dev.clear_halt(self._ep)
                    continue
                if self._stop_event.is_set():
                    return
                if code in (errno.ENODEV, errno.EIO, errno.ENOENT, errno.ESHUTDOWN):
                    self._on_lost()  # the transport marks itself disconnected
                    self._queue.put(None)
                    return
                logger.warning("event endpoint error: %s", err)
                self._stop_event.wait(0.1)
                continue
            except (ValueError, AttributeError) as err:  # resources disposed under us during close
                logger.debug("event reader ends: %s", err)
                return
            pending += bytes(self._buf[:n])
            while len(pending) >= 4:
                length = struct.unpack_from("<I", pending)[0]
                if length < ptp.HEADER_SIZE or length > 64:
                    self.bad += 1
                    logger.warning("dropping %d bytes of garbage on the event endpoint", len(pending))
                    pending = b""
                    break
                if len(pending) < length:
                    break
                raw, pending = pending[:length], pending[length:]
                try:
                    ev = ptp.Event.decode(raw)
                except ProtocolError as err:
                    self.bad += 1
                    logger.warning("bad event container: %s", err)
                    continue
                logger.debug(
                    "event %s tid=%d params=%s", ptp.code_name(ev.code), ev.transaction_id, ev.params
                )
                self._queue.put(ev)
