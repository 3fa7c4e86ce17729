"""PTP over USB (ISO 15740 USB transport) on pyusb.

One ``PtpUsb`` owns one claimed still-image interface: commands and host-to-device data go out on bulk-OUT,
data and responses come back on bulk-IN (several transfers per container, zero-length packets handled),
events arrive on interrupt-IN, read by a thread of their own into a queue. Transactions are serialised.
Any pyusb backend works (``backend=``), the libusb one by default, the virtual Sequoia's in tests.

Recovery: a stall clears the halted pipes (PTP GetDeviceStatus + ClearFeature) and raises
``DeviceStalled``; ``reset()`` sends the PTP Device Reset class request and reopens the session;
``reopen()`` waits for an unplugged device to come back (same serial number) and claims it again.
Finding the device is in ``device.usb_find``, the event reader in ``device.usb_events``.
"""

from __future__ import annotations

import array
import contextlib
import errno
import logging
import queue
import struct
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import usb.core
import usb.util

from device import ptp
from device.errors import (
    CameraBusy,
    DeviceDisconnected,
    DeviceError,
    DeviceNotFound,
    DeviceStalled,
    DeviceTimeout,
    OperationFailed,
    ProtocolError,
    StoreFull,
    Unsupported,
)
from device.usb_events import EventReader
from device.usb_find import (
    PTP_INTERFACE_CLASS,
    PTP_INTERFACE_PROTOCOL,
    PTP_INTERFACE_SUBCLASS,
    Endpoints,
    errno_of,
    find_device,
    find_devices,
    ptp_endpoints,
    serial_of,
)

logger = logging.getLogger(__name__)

# PTP USB class requests (bmRequestType 0x21 out / 0xA1 in, to the interface)
REQ_CANCEL = 0x64
REQ_GET_EXTENDED_EVENT_DATA = 0x65
REQ_DEVICE_RESET = 0x66
REQ_GET_DEVICE_STATUS = 0x67

DEFAULT_READ_SIZE = (1 << 20) + 512
_STALE_LIMIT = 8

Sink = Callable[[memoryview], None]


@dataclass(frozen=True)
class Response:
    operation: int
    code: int
    transaction_id: int
    params: tuple[int, ...]
    data: bytes | None = None  # None when there was no data phase or the data went to a sink

    @property
    def ok(self) -> bool:
        return self.code == ptp.ResponseCode.OK


def raise_for_response(resp: Response) -> None:
    """Map a non-OK response code onto the DeviceError tree."""
    if resp.ok:
        return
    what = f"{ptp.code_name(resp.operation)} answered {ptp.code_name(resp.code)}"
    if resp.code == ptp.ResponseCode.DeviceBusy:
        raise CameraBusy(what, code=resp.code)
    if resp.code == ptp.ResponseCode.StoreFull:
        raise StoreFull(what, code=resp.code)
    if resp.code in (ptp.ResponseCode.OperationNotSupported, ptp.ResponseCode.DevicePropNotSupported):
        raise Unsupported(what, code=resp.code)
    raise OperationFailed(what, code=resp.code)


# -- the transport ---------------------------------------------------------------------------------------


class _Stall(Exception):
    def __init__(self, endpoint: int) -> None:
        super().__init__(f"endpoint 0x{endpoint:02X} stalled")
        self.endpoint = endpoint



class PtpUsb:
    """PTP transactions over one claimed USB still-image interface."""

    def __init__(
        self,
        device: usb.core.Device,
        *,
        timeout_s: float = 5.0,
        read_size: int = DEFAULT_READ_SIZE,
        backend: Any = None,
        serial: str | None = None,
    ) -> None:
        if timeout_s <= 0:
            raise ValueError("timeout_s must be positive")
        self.timeout_s = timeout_s
        self._read_size = read_size
        self._backend = backend
        self._vendor = int(device.idVendor)
        self._product = int(device.idProduct)
        self._serial = serial
        self._lock = threading.RLock()
        self._events: queue.Queue[ptp.Event | None] = queue.Queue()
        self._reader: EventReader | None = None
        self._leftover = b""
        self._tid = 0
        self.session_id: int | None = None
        self._wanted_session: int | None = None  # the session to restore after a reset or replug
        self._closed = False
        self._connected = False
        self._dev = device
        self._attach(device)
        if self._serial is None:
            self._serial = serial_of(device)

    @classmethod
    def open(
        cls,
        vendor: int | None = None,
        product: int | None = None,
        serial: str | None = None,
        *,
        backend: Any = None,
        timeout_s: float = 5.0,
        read_size: int = DEFAULT_READ_SIZE,
    ) -> PtpUsb:
        dev = find_device(vendor, product, serial, backend)
        return cls(dev, timeout_s=timeout_s, read_size=read_size, backend=backend, serial=serial)

    # -- lifecycle

    def _attach(self, dev: usb.core.Device) -> None:
        try:
            try:
                dev.get_active_configuration()
            except usb.core.USBError:
                dev.set_configuration()
            self.endpoints = ptp_endpoints(dev)
            try:
                if dev.is_kernel_driver_active(self.endpoints.interface):
                    dev.detach_kernel_driver(self.endpoints.interface)
            except (NotImplementedError, usb.core.USBError):
                pass  # not on this platform/backend; claiming will tell
            usb.util.claim_interface(dev, self.endpoints.interface)
        except usb.core.USBError as err:
            raise DeviceError(f"cannot claim the PTP interface: {err}") from err
        self._dev = dev
        packet = self.endpoints.in_packet
        # whole packets, so that a short read means the device ended the transfer
        size = max(packet, -(-self._read_size // packet) * packet)
        self._buf = array.array("B", bytes(size))
        self._leftover = b""
        self._connected = True
        self._events = queue.Queue()
        if self.endpoints.interrupt_in is not None:
            self._reader = EventReader(dev, self.endpoints, self._events, self._lost)
            self._reader.start()

    def _detach(self) -> None:
        reader, self._reader = self._reader, None
        if reader is not None:
            reader.stop()
        # releasing also wakes a reader blocked on the interrupt endpoint
        with contextlib.suppress(usb.core.USBError, ValueError):
            usb.util.release_interface(self._dev, self.endpoints.interface)
        if reader is not None:
            reader.join(timeout=2.0)
        with contextlib.suppress(usb.core.USBError):
            usb.util.dispose_resources(self._dev)

    @property
    def connected(self) -> bool:
        return self._connected and not self._closed

    @property
    def serial(self) -> str | None:
        return self._serial

    def close(self) -> None:
        """Close the session (best effort) and release the interface. Safe to call twice."""
        if self._closed:
            return
        with self._lock:
            if self.session_id is not None and self._connected:
                try:
                    self.transaction(ptp.OperationCode.CloseSession, timeout_s=1.0)
                except DeviceError as err:
                    logger.debug("CloseSession on close failed: %s", err)
            self.session_id = None
            self._closed = True
            self._detach()

    def __enter__(self) -> PtpUsb:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- sessions

    def open_session(self, session_id: int = 1) -> None:
        """OpenSession with transaction id 0; ids count from 1 after it. Reopening an open one is fine."""
        with self._lock:
            self._tid = 0
            resp = self._transact(ptp.OperationCode.OpenSession, (session_id,), None, None, None, tid=0)
            if resp.code == ptp.ResponseCode.SessionAlreadyOpen:
                logger.info("session already open on the device; closing and reopening it")
                self.session_id = session_id
                self._tid = 1
                self.transaction(ptp.OperationCode.CloseSession)
                self._tid = 0
                resp = self._transact(ptp.OperationCode.OpenSession, (session_id,), None, None, None, tid=0)
            raise_for_response(resp)
            self.session_id = self._wanted_session = session_id
            self._tid = 1

    def close_session(self) -> None:
        with self._lock:
            if self.session_id is None:
                return
            try:
                self.transaction(ptp.OperationCode.CloseSession)
            finally:
                self.session_id = self._wanted_session = None
                self._tid = 0

    def _next_tid(self) -> int:
        if self.session_id is None:
            return 0
        tid = self._tid
        self._tid = tid + 1 if tid < 0xFFFFFFFE else 1
        return tid

    # -- transactions

    def transaction(
        self,
        operation: int,
        params: Sequence[int] = (),
        *,
        data: bytes | None = None,
        sink: Sink | None = None,
        timeout_s: float | None = None,
        check: bool = True,
    ) -> Response:
        """One PTP transaction: command, optional host-to-device ``data``, optional data phase, response.

        The device's data phase is returned in ``Response.data``, or, with ``sink``, handed over piece by
        piece as memoryviews into the transport's read buffer (valid only during the call: no copies).
        ``check`` raises the DeviceError matching a non-OK response code.
        """
        with self._lock:
            resp = self._transact(operation, params, data, sink, timeout_s, tid=None)
        if check:
            raise_for_response(resp)
        return resp

    def _transact(
        self,
        op: int,
        params: Sequence[int],
        data: bytes | None,
        sink: Sink | None,
        timeout_s: float | None,
        *,
        tid: int | None,
    ) -> Response:
        if self._closed:
            raise DeviceDisconnected("transport is closed")
        if not self._connected:
            raise DeviceDisconnected("device is disconnected; reopen() it first")
        timeout_ms = max(1, int(1000 * (timeout_s or self.timeout_s)))
        tid = self._next_tid() if tid is None else tid
        try:
            self._send(op, tid, params, data, timeout_ms)
            return self._receive(op, tid, sink, timeout_ms)
        except _Stall as stall:
            self._clear_stall()
            raise DeviceStalled(
                f"{ptp.code_name(op)}: endpoint 0x{stall.endpoint:02X} stalled; pipes cleared, transaction lost"
            ) from None
        except ProtocolError:
            self._resync()
            raise

    def _send(self, op: int, tid: int, params: Sequence[int], data: bytes | None, timeout_ms: int) -> None:
        ep = self.endpoints.bulk_out
        self._usb(self._dev.write, ep, ptp.command(op, tid, *params), timeout_ms)
        if data is None:
            return
        container = ptp.data_header(op, tid, len(data)) + data
        self._usb(self._dev.write, ep, container, timeout_ms)
        if len(container) % self.endpoints.out_packet == 0:
            self._usb(self._dev.write, ep, b"", timeout_ms)  # zero-length packet ends the transfer

    def _read_transfer(self, timeout_ms: int) -> memoryview:
        """The next bulk-IN transfer: a view into the read buffer (or the leftover of the previous one)."""
        if self._leftover:
            view, self._leftover = memoryview(self._leftover), b""
            return view
        n = self._usb(self._dev.read, self.endpoints.bulk_in, self._buf, timeout_ms)
        return memoryview(self._buf)[:n]

    def _read_container_start(self, timeout_ms: int) -> tuple[ptp.Header, memoryview]:
        for _ in range(3):  # a zero-length packet left over from the previous data phase
            view = self._read_transfer(timeout_ms)
            if len(view):
                return ptp.decode_header(view), view
        raise ProtocolError("only zero-length packets where a container should start")

    def _receive(self, op: int, tid: int, sink: Sink | None, timeout_ms: int) -> Response:
        collected: bytearray | None = None
        had_data = False
        for _ in range(_STALE_LIMIT):
            header, view = self._read_container_start(timeout_ms)
            if header.transaction_id != tid and self._is_stale(header.transaction_id, tid):
                logger.warning(
                    "discarding stale %s container of transaction %d (now %d)",
                    ptp.ContainerType(header.type).name,
                    header.transaction_id,
                    tid,
                )
                if header.type == ptp.ContainerType.DATA:
                    self._read_data(header, view, None, timeout_ms, discard=True)
                continue
            if header.transaction_id != tid:
                raise ProtocolError(
                    f"container of transaction {header.transaction_id}, expected {tid}", offset=8
                )
            if header.type == ptp.ContainerType.DATA:
                if had_data:
                    raise ProtocolError("two data phases in one transaction", offset=4)
                if header.code != op:
                    raise ProtocolError(
                        f"data phase for {ptp.code_name(header.code)} in {ptp.code_name(op)}", offset=6
                    )
                had_data = True
                if sink is None:
                    collected = bytearray()
                    sink = collected.extend
                self._read_data(header, view, sink, timeout_ms)
                continue
            if header.type == ptp.ContainerType.RESPONSE:
                container = ptp.decode_container(view)
                return Response(
                    op, container.code, tid, container.params, None if collected is None else bytes(collected)
                )
            raise ProtocolError(
                f"unexpected {ptp.ContainerType(header.type).name} container on bulk-in", offset=4
            )
        raise ProtocolError(f"more than {_STALE_LIMIT} stale containers")

    @staticmethod
    def _is_stale(got: int, now: int) -> bool:
        return got < now and now - got < 1 << 16

    def _read_data(
        self, header: ptp.Header, view: memoryview, sink: Sink | None, timeout_ms: int, discard: bool = False
    ) -> int:
        """Deliver one data phase to ``sink``. A short transfer before the announced length is a truncation."""
        total = None if header.length == 0xFFFFFFFF else header.length - ptp.HEADER_SIZE
        request = len(self._buf)
        short = len(view) < request
        piece = view[ptp.HEADER_SIZE :]
        got = 0
        while True:
            if total is not None and got + len(piece) > total:
                # A device that sent no zero-length packet: the rest starts the next container.
                self._leftover = bytes(piece[total - got :])
                piece = piece[: total - got]
            if len(piece) and sink is not None:
                sink(piece)
            got += len(piece)
            if total is not None and got >= total:
                return got
            if short:
                if total is None:
                    return got
                if discard:
                    return got
                raise ProtocolError(
                    f"data phase truncated: {got} of {total} bytes arrived", offset=ptp.HEADER_SIZE + got
                )
            piece = self._read_transfer(timeout_ms)
            short = len(piece) < request

    # -- USB error mapping and recovery

    def _usb(self, fn: Callable[..., Any], endpoint: int, payload: Any, timeout_ms: int) -> Any:
        try:
            return fn(endpoint, payload, timeout_ms)
        except usb.core.USBTimeoutError as err:
            raise DeviceTimeout(f"USB endpoint 0x{endpoint:02X}: no answer within {timeout_ms} ms") from err
        except usb.core.USBError as err:
            code = errno_of(err)
            if code == errno.EPIPE:
                raise _Stall(endpoint) from err
            if code in (errno.ENODEV, errno.EIO, errno.ENOENT, errno.ESHUTDOWN):
                self._lost()
                raise DeviceDisconnected(f"USB device gone: {err}") from err
            if code == errno.ETIMEDOUT:
                raise DeviceTimeout(f"USB endpoint 0x{endpoint:02X}: {err}") from err
            raise DeviceError(f"USB error on endpoint 0x{endpoint:02X}: {err}") from err

    def _lost(self) -> None:
        if self._connected:
            logger.warning("PTP device %04x:%04x disconnected", self._vendor, self._product)
        self._connected = False
        self.session_id = None

    def device_status(self) -> tuple[int, list[int]]:
        """PTP GetDeviceStatus class request: (response code, halted endpoint addresses)."""
        try:
            raw = self._dev.ctrl_transfer(0xA1, REQ_GET_DEVICE_STATUS, 0, self.endpoints.interface, 64, 1000)
        except usb.core.USBError as err:
            raise DeviceError(f"GetDeviceStatus failed: {err}") from err
        buf = bytes(raw)
        if len(buf) < 4:
            raise ProtocolError(f"GetDeviceStatus: {len(buf)} bytes, at least 4 expected")
        length, code = struct.unpack_from("<HH", buf)
        count = max(0, min(len(buf), length) - 4) // 4
        return code, list(struct.unpack_from(f"<{count}I", buf, 4))

    def _clear_stall(self) -> None:
        halted: list[int] = []
        try:
            _code, halted = self.device_status()
        except DeviceError as err:
            logger.debug("GetDeviceStatus after stall failed: %s", err)
        endpoints = halted or [self.endpoints.bulk_in, self.endpoints.bulk_out]
        for ep in endpoints:
            try:
                self._dev.clear_halt(ep)
            except usb.core.USBError as err:
                logger.debug("clear_halt(0x%02X) failed: %s", ep, err)
        logger.warning("cleared stalled endpoints %s", ", ".join(f"0x{ep:02X}" for ep in endpoints))
        self._resync()

    def _resync(self, quiet_ms: int = 50) -> None:
        """Drop whatever the device still has queued on bulk-IN, so the next transaction starts clean."""
        self._leftover = b""
        dropped = 0
        for _ in range(4096):
            try:
                n = self._dev.read(self.endpoints.bulk_in, self._buf, quiet_ms)
            except usb.core.USBTimeoutError:
                break
            except usb.core.USBError as err:
                if errno_of(err) == errno.ETIMEDOUT:
                    break
                if errno_of(err) in (errno.ENODEV, errno.EIO):
                    self._lost()
                break
            dropped += n
        if dropped:
            logger.info("resync: dropped %d bytes left on bulk-in", dropped)

    def reset(self) -> None:
        """PTP Device Reset class request: the device drops its session and pending transfers; reopen it."""
        with self._lock:
            session = self._wanted_session
            try:
                self._dev.ctrl_transfer(0x21, REQ_DEVICE_RESET, 0, self.endpoints.interface, None, 1000)
            except usb.core.USBError as err:
                if errno_of(err) in (errno.ENODEV, errno.EIO):
                    self._lost()
                    raise DeviceDisconnected(f"device gone during reset: {err}") from err
                raise DeviceError(f"Device Reset request failed: {err}") from err
            for ep in (self.endpoints.bulk_in, self.endpoints.bulk_out):
                with contextlib.suppress(usb.core.USBError):
                    self._dev.clear_halt(ep)
            self._resync()
            self.session_id = None
            self._tid = 0
            if session is not None:
                self.open_session(session)

    def reopen(self, timeout_s: float = 10.0, poll_s: float = 0.2) -> None:
        """Wait for the device (same vendor, product and serial) to come back, claim it, reopen the session."""
        with self._lock:
            if self._closed:
                raise DeviceDisconnected("transport is closed")
            session = self._wanted_session
            self._connected = False
            self._detach()
            deadline = time.monotonic() + timeout_s
            while True:
                try:
                    dev = find_device(self._vendor, self._product, self._serial, self._backend)
                    break
                except DeviceNotFound:
                    if time.monotonic() >= deadline:
                        raise DeviceDisconnected(
                            f"device did not come back within {timeout_s:.1f} s"
                        ) from None
                    time.sleep(poll_s)  # polling enumeration: there is no hotplug callback to await here
            self._attach(dev)
            self.session_id = None
            if session is not None:
                self.open_session(session)
            logger.info("PTP device %04x:%04x reopened", self._vendor, self._product)

    # -- events

    def next_event(self, timeout_s: float | None) -> ptp.Event | None:
        """The next event, or None after ``timeout_s``. Raises DeviceDisconnected once the device is gone."""
        try:
            ev = (
                self._events.get(timeout=timeout_s)
                if timeout_s is None or timeout_s > 0
                else self._events.get_nowait()
            )
        except queue.Empty:
            return None
        if ev is None:
            self._events.put(None)  # keep telling every later caller
            raise DeviceDisconnected("device gone (event endpoint)")
        return ev

    def drain_events(self) -> list[ptp.Event]:
        out: list[ptp.Event] = []
        while True:
            try:
                ev = self._events.get_nowait()
            except queue.Empty:
                return out
            if ev is None:
                self._events.put(None)
                return out
            out.append(ev)


__all__ = [
    "DEFAULT_READ_SIZE", "PTP_INTERFACE_CLASS", "PTP_INTERFACE_PROTOCOL", "PTP_INTERFACE_SUBCLASS", "Endpoints",
    "PtpUsb", "Response", "find_device", "find_devices", "ptp_endpoints", "raise_for_response",
]  # fmt: skip
