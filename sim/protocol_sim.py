"""A pyserial port ``sim://gnss?...`` whose far end is a :class:`sim.gnss.VirtualReceiver`.

The device room opens it through its URL-scheme registry (``device.schemes``; the shell, ``vinemap.devices``,
registers it), so the same driver code reads a real receiver and this one. The URL's options, and the
receiver they describe, are in ``sim.urls``. A port opened, or reopened, on a scenario (wall-clock epochs)
starts at the epoch of now.
"""

from __future__ import annotations

import datetime as dt
import math
import threading
import time
from typing import Any

import serial
from serial.serialutil import PortNotOpenError, SerialBase, SerialException

from sim.gnss import VirtualReceiver
from sim.urls import on_wall_clock, receiver_from_url

__all__ = ["Serial", "receiver_from_url"]


class Serial(SerialBase):
    """A read-mostly serial port producing the virtual receiver's NMEA; writes are accepted and ignored."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        self._receiver: VirtualReceiver | None = None
        self._realtime = True
        self._t0 = 0.0
        self._next = 0
        self._buf = bytearray()
        self._cond = threading.Condition()
        super().__init__(*args, **kwargs)

    def open(self) -> None:
        if self.is_open:
            raise SerialException("port is already open")
        if self._port is None:
            raise SerialException("port must be configured before it can be used")
        # a bad URL stays a ValueError (as pyserial's own unknown protocol): no device will ever fix it
        self._receiver, self._realtime = receiver_from_url(str(self._port))
        self._t0 = time.monotonic()
        self._next = 0
        if on_wall_clock(str(self._port)):
            # epoch k is due at receiver.start + k / rate on the wall clock: start at the epoch of now
            late = (dt.datetime.now(dt.UTC) - self._receiver.start).total_seconds()
            self._t0 -= late
            self._next = math.ceil(late * self._receiver.rate_hz - 1e-9)
        self._buf.clear()
        self.is_open: bool = True

    def close(self) -> None:
        with self._cond:
            self.is_open = False
            self._cond.notify_all()

    def _reconfigure_port(self) -> None:
        pass  # speed and framing mean nothing to a virtual line

    def _produce(self, need: int = 1) -> float | None:
        """Append every epoch due by now (realtime) or enough for ``need`` bytes (not realtime); return
        seconds until the next epoch is due (None if one was added)."""
        assert self._receiver is not None
        if not self._realtime:
            while len(self._buf) < need:
                self._buf += self._receiver.epoch(self._next).data
                self._next += 1
            return None
        now = time.monotonic() - self._t0
        added = False
        while self._next / self._receiver.rate_hz <= now:
            self._buf += self._receiver.epoch(self._next).data
            self._next += 1
            added = True
        return None if added else self._next / self._receiver.rate_hz - now

    @property
    def in_waiting(self) -> int:
        if not self.is_open:
            raise PortNotOpenError()
        self._produce()
        return len(self._buf)

    def read(self, size: int = 1) -> bytes:
        if not self.is_open:
            raise PortNotOpenError()
        deadline = None if self._timeout is None else time.monotonic() + self._timeout
        with self._cond:
            while len(self._buf) < size and self.is_open:
                wait = self._produce(size)
                if len(self._buf) >= size:
                    break
                if deadline is not None:
                    left = deadline - time.monotonic()
                    if left <= 0:
                        break
                    wait = left if wait is None else min(wait, left)
                if wait:
                    self._cond.wait(wait)  # the receiver's clock: the next epoch is not due yet
            out = bytes(self._buf[:size])
            del self._buf[:size]
        return out

    def write(self, data: bytes) -> int:
        if not self.is_open:
            raise PortNotOpenError()
        return len(serial.to_bytes(data))

    def reset_input_buffer(self) -> None:
        self._buf.clear()

    def reset_output_buffer(self) -> None:
        pass

    @property
    def out_waiting(self) -> int:
        return 0

    def _update_break_state(self) -> None:
        pass

    def _update_rts_state(self) -> None:
        pass

    def _update_dtr_state(self) -> None:
        pass

    @property
    def cts(self) -> bool:
        return True

    @property
    def dsr(self) -> bool:
        return True

    @property
    def ri(self) -> bool:
        return False

    @property
    def cd(self) -> bool:
        return True
