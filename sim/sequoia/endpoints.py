"""The virtual Sequoia's USB side: bulk-IN, bulk-OUT, the interrupt endpoint and endpoint 0, with the bytes
queued on them, wire time (``usb_mb_per_s``), stalls, unplugs and the corruptions armed by ``faults``."""

from __future__ import annotations

import logging
import struct
import time
from typing import Any

import device.ptp as ptp
from sim.sequoia.descriptors import timeout_error, usb_error
from sim.sequoia.state import CameraState, Message

logger = logging.getLogger(__name__)
R = ptp.ResponseCode


class UsbEndpoints(CameraState):
    """The transport half of the camera (called by ``SequoiaBackend`` with the lock held)."""

    def _disconnect(self) -> None:
        if not self._connected:
            return
        logger.info("virtual Sequoia unplugged")
        self._connected = False
        self._reset_transport()
        self._cond.notify_all()

    def _reset_transport(self) -> None:
        self._session = None
        self._out.clear()
        self._awaiting_data = None
        self._in.clear()
        self._events.clear()
        self._pending.clear()
        self._halted.clear()
        self._claimed = False

    def _check(self, handle: Any) -> None:
        if not self._connected or handle is None or handle.address != self._address:
            raise usb_error(-4)

    def _queue_in(self, *segments: bytes | memoryview) -> None:
        views = [memoryview(s) for s in segments]
        if self._corrupt:
            kind = self._corrupt.popleft()
            head = bytearray(views[0][: ptp.HEADER_SIZE])
            length, ctype, code, tid = ptp.HEADER.unpack(head)
            if kind == "header":
                ptp.HEADER.pack_into(head, 0, length, 0x7777, code, tid)
            elif kind == "length":
                ptp.HEADER.pack_into(head, 0, 6, ctype, code, tid)
            elif kind == "tid":
                ptp.HEADER.pack_into(head, 0, length, ctype, code, tid + 0x10000)
            views[0] = memoryview(bytes(head) + bytes(views[0][ptp.HEADER_SIZE :]))
            if kind == "truncate":  # keep the announced length, send half of the payload
                payload = sum(len(v) for v in views) - ptp.HEADER_SIZE
                cut = ptp.HEADER_SIZE + payload // 2
                joined = b"".join(bytes(v) for v in views)[:cut]
                if len(joined) % self.layout.bulk_packet == 0:
                    joined = joined[:-1]  # end on a short packet, as a device that gave up does
                views = [memoryview(joined)]
            logger.info("virtual Sequoia corrupts the next container (%s)", kind)
        self._in.append(Message(views, sum(len(v) for v in views)))
        self._cond.notify_all()

    def _queue_event(self, code: int, tid: int, *params: int, due: float | None = None) -> None:
        if self._drop and self._drop[0] in (None, code):
            self._drop.popleft()
            logger.info("virtual Sequoia drops event %s", ptp.code_name(code))
            return
        self._events.append((time.monotonic() if due is None else due, ptp.event(code, tid, *params)))
        self._cond.notify_all()

    def _bulk_read(self, handle: Any, ep: int, buff: Any, timeout_ms: int) -> int:
        with self._cond:
            self._check(handle)
            if ep != self.layout.bulk_in:
                raise usb_error(-9)
            deadline = None if timeout_ms == 0 else time.monotonic() + timeout_ms / 1000
            while True:
                self._check(handle)
                if ep in self._halted:
                    self._in.clear()  # the device cancels the transaction it was in
                    raise usb_error(-9)
                self._advance()
                if self._in:
                    break
                left = None if deadline is None else deadline - time.monotonic()
                if left is not None and left <= 0:
                    raise timeout_error()
                due = self._next_due_in()
                self._cond.wait(due if left is None else min(left, due))
            msg = self._in[0]
            avail = msg.total - msg.pos
            n = min(len(buff), avail)
            packet = self.layout.bulk_packet
            if n < avail and len(buff) % packet:
                raise usb_error(-8)  # the device's next packet does not fit: libusb reports overflow
            if self._unplug_after is not None:
                if n > self._unplug_after:
                    self._unplug_after = None
                    self._disconnect()
                    raise usb_error(-4)
                self._unplug_after -= n
            if n:
                msg.copy_into(memoryview(buff).cast("B"), n)
            if msg.pos >= msg.total:
                self._in.popleft()
                if n == len(buff) and msg.total % packet == 0:
                    self._in.appendleft(Message([], 0))  # its zero-length packet is still to come
                if self._power_down and not self._in:
                    self._power_down = False
                    self._disconnect()  # PowerDown: off once its answer is out
            wait = 0.0
            if self.usb_mb_per_s and n:
                now = time.monotonic()
                self._in_ready_at = max(now, self._in_ready_at) + n / (self.usb_mb_per_s * 1e6)
                wait = self._in_ready_at - now
        if wait > 0:
            time.sleep(wait)  # emulated wire time: nothing to await
        return n

    def _bulk_write(self, handle: Any, ep: int, data: Any) -> int:
        with self._cond:
            self._check(handle)
            if ep != self.layout.bulk_out or ep in self._halted:
                raise usb_error(-9)
            self._out += bytes(data)
            while len(self._out) >= 4:
                length = struct.unpack_from("<I", self._out)[0]
                if length < ptp.HEADER_SIZE:
                    logger.warning(
                        "virtual Sequoia: garbage from the host (%d bytes) dropped", len(self._out)
                    )
                    self._out.clear()
                    break
                if len(self._out) < length:
                    break
                raw = bytes(self._out[:length])
                del self._out[:length]
                self._on_container(raw)
                if not self._connected:
                    break
            return len(data)

    def _intr_read(self, handle: Any, ep: int, buff: Any, timeout_ms: int) -> int:
        with self._cond:
            deadline = None if timeout_ms == 0 else time.monotonic() + timeout_ms / 1000
            while True:
                self._check(handle)
                if not self._claimed:
                    raise usb_error(-10)
                if ep in self._halted:
                    raise usb_error(-9)
                self._advance()
                now = time.monotonic()
                if self._events and self._events[0][0] <= now:
                    break
                left = None if deadline is None else deadline - now
                if left is not None and left <= 0:
                    raise timeout_error()
                waits = [w for w in (left, self._next_due_in()) if w is not None]
                if self._events:
                    waits.append(self._events[0][0] - now)
                self._cond.wait(max(0.0, min(waits)) if waits else None)
            _due, raw = self._events.popleft()
            n = min(len(buff), len(raw))
            memoryview(buff).cast("B")[:n] = raw[:n]
            return n

    def _next_due_in(self) -> float:
        if not self._pending:
            return 3600.0
        return max(0.0, min(p.due for p in self._pending) - time.monotonic())

    def _ctrl(self, handle: Any, request_type: int, request: int, value: int, index: int, data: Any) -> int:
        with self._cond:
            self._check(handle)
            if request_type == 0x80 and request == 6:  # GET_DESCRIPTOR
                raw = self._raw.get((value >> 8, value & 0xFF))
                if raw is None:
                    raise usb_error(-9)
                n = min(len(data), len(raw))
                memoryview(data).cast("B")[:n] = raw[:n]
                return n
            if request_type == 0xA1 and request == 0x67:  # PTP GetDeviceStatus
                halted = sorted(self._halted)
                raw = struct.pack(f"<HH{len(halted)}I", 4 + 4 * len(halted), R.OK, *halted)
                n = min(len(data), len(raw))
                memoryview(data).cast("B")[:n] = raw[:n]
                return n
            if request_type == 0x21 and request == 0x64:  # PTP Cancel Request
                self._in.clear()
                self._out.clear()
                self._awaiting_data = None
                return len(data) if data is not None else 0
            if request_type == 0x21 and request == 0x66:  # PTP Device Reset Request
                logger.info("virtual Sequoia: device reset request")
                claimed = self._claimed
                self._reset_transport()
                self._claimed = claimed
                return 0
            raise usb_error(-9)  # a control request we do not know stalls endpoint 0
