"""pyserial URL handler ``sim://gnss?...``: a serial port whose far end is a :class:`sim.gnss.VirtualReceiver`.

pyserial finds it by name once ``"sim"`` is in ``serial.protocol_handler_packages`` (the GNSS driver adds it),
so the same driver code reads a real receiver and this one. Options, all optional::

    sim://gnss?rate=10&speed=1.2&heading=35&lat=46.78&lon=6.64&alt=435&errors=rtk|metric|none
              &seed=0&bias=2&walk=1&dgps=0&dropouts=12-14,30-31.5&start=2026-05-04T10:00:00Z&talker=GN
              &realtime=1

``realtime=1`` (default) paces epochs on the host's monotonic clock, as a receiver does; ``realtime=0``
hands out the next epoch on every read, as fast as it is read (replays, benchmarks).

``sim://gnss?scenario=PATH[&rate=&talker=&sats=&hdop=&realtime=]`` takes the trajectory, error model and
clock from a ``sim.scenario`` file (the synthetic vineyard's drive): its epochs run on the wall clock, so
a port opened, or reopened, at any moment starts at the epoch of now.
"""

from __future__ import annotations

import datetime as dt
import math
import threading
import time
import urllib.parse
from typing import Any

import serial
from serial.serialutil import PortNotOpenError, SerialBase, SerialException

from sim.gnss import VirtualReceiver, straight_row
from sim.gnss_errors import ErrorModel, metric, rtk

_OPTIONS = {
    "rate", "speed", "heading", "lat", "lon", "alt", "errors", "seed", "bias", "walk", "dgps", "dropouts",
    "start", "talker", "realtime", "sats", "hdop", "length", "scenario",
}  # fmt: skip
_SCENARIO_OPTIONS = {"scenario", "rate", "talker", "sats", "hdop", "realtime"}


def receiver_from_url(url: str) -> tuple[VirtualReceiver, bool]:
    """The virtual receiver and the realtime flag a ``sim://gnss?...`` URL describes (ValueError if bad)."""
    parts = urllib.parse.urlsplit(url)
    if parts.scheme != "sim" or parts.netloc != "gnss":
        raise ValueError(f"expected sim://gnss?..., not {url!r}")
    q = {k: v[-1] for k, v in urllib.parse.parse_qs(parts.query, keep_blank_values=True).items()}
    unknown = set(q) - _OPTIONS
    if unknown:
        raise ValueError(f"unknown sim://gnss option(s): {', '.join(sorted(unknown))}")
    if "scenario" in q:
        return _scenario_receiver(q), q.get("realtime", "1") != "0"
    seed = int(q.get("seed", "0"))
    dropouts = _dropouts(q.get("dropouts", ""))
    kind = q.get("errors", "rtk")
    errors: ErrorModel
    if kind == "rtk":
        errors = rtk(seed, dropouts=dropouts)
    elif kind == "metric":
        errors = metric(
            seed, float(q.get("bias", "2")), float(q.get("walk", "1")), dgps=q.get("dgps", "0") == "1",
            dropouts=dropouts,
        )  # fmt: skip
    elif kind == "none":
        errors = ErrorModel(seed=seed, quality=4, reported_sigma_m=(0.01, 0.01, 0.02), dropouts=dropouts)
    else:
        raise ValueError(f"errors must be rtk, metric or none, not {kind!r}")
    trajectory = straight_row(
        float(q.get("lat", "46.78")), float(q.get("lon", "6.64")), float(q.get("alt", "435")),
        heading_deg=float(q.get("heading", "35")), speed_mps=float(q.get("speed", "1.2")),
        length_m=float(q["length"]) if "length" in q else None,
    )  # fmt: skip
    start = None
    if "start" in q:
        start = dt.datetime.fromisoformat(q["start"].replace("Z", "+00:00"))
    receiver = VirtualReceiver(
        trajectory, rate_hz=float(q.get("rate", "10")), errors=errors, start=start,
        talker=q.get("talker", "GN"), sats=int(q.get("sats", "14")), hdop=float(q.get("hdop", "0.7")),
    )  # fmt: skip
    return receiver, q.get("realtime", "1") != "0"


def _scenario_receiver(q: dict[str, str]) -> VirtualReceiver:
    clash = set(q) - _SCENARIO_OPTIONS
    if clash:
        raise ValueError(f"sim://gnss?scenario= takes its trajectory and errors from the scenario: drop "
                         f"{', '.join(sorted(clash))}")
    from sim.scenario import Scenario  # here only: it pulls in the synthetic vineyard

    return Scenario.load(q["scenario"]).receiver(
        rate_hz=float(q["rate"]) if "rate" in q else None, talker=q.get("talker", "GN"),
        sats=int(q.get("sats", "14")), hdop=float(q.get("hdop", "0.7")),
    )  # fmt: skip


def _on_wall_clock(url: str) -> bool:
    return "scenario" in urllib.parse.parse_qs(urllib.parse.urlsplit(url).query)


def _dropouts(spec: str) -> list[tuple[float, float]]:
    out = []
    for item in filter(None, spec.split(",")):
        a, _, b = item.partition("-")
        out.append((float(a), float(b)))
    return out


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
        if _on_wall_clock(str(self._port)):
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
