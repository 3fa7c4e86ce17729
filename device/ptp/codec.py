"""PTP primitives and containers: a bounds-checked ``Reader``, strings, arrays and typed values, PTP date-times,
and the USB containers (command, data, response, event) with their 12-byte header."""

from __future__ import annotations

import struct
from collections.abc import Sequence
from dataclasses import dataclass, field
from datetime import UTC, datetime, timedelta, timezone
from typing import Any

from device.errors import ProtocolError
from device.ptp.codes import ContainerType, DataType

# -- primitive reading and writing -----------------------------------------------------------------------

_INT_FORMATS: dict[int, str] = {
    DataType.INT8: "b",
    DataType.UINT8: "B",
    DataType.INT16: "h",
    DataType.UINT16: "H",
    DataType.INT32: "i",
    DataType.UINT32: "I",
    DataType.INT64: "q",
    DataType.UINT64: "Q",
}
_INT128: dict[int, bool] = {DataType.INT128: True, DataType.UINT128: False}
MAX_STRING_UNITS = 254  # the u8 length counts UTF-16 units including the terminating NUL


class Reader:
    """A cursor over bytes; every read checks bounds and raises ``ProtocolError`` with the offset."""

    def __init__(self, data: bytes | bytearray | memoryview, offset: int = 0, what: str = "dataset") -> None:
        self.data = memoryview(data).cast("B") if not isinstance(data, bytes) else memoryview(data)
        self.pos = offset
        self.what = what

    def remaining(self) -> int:
        return len(self.data) - self.pos

    def take(self, n: int) -> memoryview:
        if n < 0 or self.pos + n > len(self.data):
            raise ProtocolError(f"{self.what}: needs {n} bytes, {self.remaining()} left", offset=self.pos)
        view = self.data[self.pos : self.pos + n]
        self.pos += n
        return view

    def unpack(self, fmt: str) -> Any:
        s = struct.Struct("<" + fmt)
        return s.unpack(self.take(s.size))[0]

    def u8(self) -> int:
        return int(self.unpack("B"))

    def u16(self) -> int:
        return int(self.unpack("H"))

    def u32(self) -> int:
        return int(self.unpack("I"))

    def i32(self) -> int:
        return int(self.unpack("i"))

    def u64(self) -> int:
        return int(self.unpack("Q"))

    def i64(self) -> int:
        return int(self.unpack("q"))

    def string(self) -> str:
        start = self.pos
        n = self.u8()
        if n == 0:
            return ""
        raw = bytes(self.take(2 * n))
        try:
            text = raw.decode("utf-16-le")
        except UnicodeDecodeError as err:
            raise ProtocolError(f"{self.what}: string is not UTF-16: {err.reason}", offset=start) from err
        # The count includes the NUL terminator; tolerate devices that omit it.
        return text[:-1] if text.endswith("\x00") else text

    def array(self, fmt: str) -> tuple[int, ...]:
        start = self.pos
        count = self.u32()
        s = struct.Struct("<" + fmt)
        if count * s.size > self.remaining():
            raise ProtocolError(
                f"{self.what}: array of {count} x {s.size} bytes, {self.remaining()} left", offset=start
            )
        raw = self.take(count * s.size)
        return tuple(int(v) for v in struct.unpack(f"<{count}{fmt}", raw))

    def value(self, datatype: int) -> Any:
        """One property value of the given PTP datatype (int, tuple of ints, or str)."""
        if datatype in _INT_FORMATS:
            return int(self.unpack(_INT_FORMATS[datatype]))
        if datatype in _INT128:
            return int.from_bytes(self.take(16), "little", signed=_INT128[datatype])
        if datatype == DataType.STR:
            return self.string()
        if datatype & 0x4000 and (datatype & ~0x4000) in _INT_FORMATS:
            return self.array(_INT_FORMATS[datatype & ~0x4000])
        if datatype & 0x4000 and (datatype & ~0x4000) in _INT128:
            start = self.pos
            count = self.u32()
            if count * 16 > self.remaining():
                raise ProtocolError(f"{self.what}: 128-bit array too long", offset=start)
            signed = _INT128[datatype & ~0x4000]
            return tuple(int.from_bytes(self.take(16), "little", signed=signed) for _ in range(count))
        raise ProtocolError(f"{self.what}: unknown datatype 0x{datatype:04X}", offset=self.pos)


def pack_string(text: str) -> bytes:
    """A PTP string: u8 count of UTF-16 units including the NUL, then the units (empty string: one 0)."""
    if not text:
        return b"\x00"
    raw = text.encode("utf-16-le") + b"\x00\x00"
    units = len(raw) // 2
    if units > MAX_STRING_UNITS + 1:
        raise ValueError(f"PTP string too long ({units - 1} UTF-16 units, at most {MAX_STRING_UNITS})")
    return bytes([units]) + raw


def pack_array(fmt: str, values: Sequence[int]) -> bytes:
    try:
        return struct.pack(f"<I{len(values)}{fmt}", len(values), *values)
    except struct.error as err:
        raise ValueError(f"array values out of range for '{fmt}': {err}") from err


def unpack_array(data: bytes | memoryview, fmt: str, what: str = "array") -> tuple[int, ...]:
    return Reader(data, what=what).array(fmt)


def pack_value(datatype: int, value: Any) -> bytes:
    """Encode one property value of a PTP datatype; wrong types or ranges are ``ValueError``."""
    try:
        if datatype in _INT_FORMATS:
            return struct.pack("<" + _INT_FORMATS[datatype], value)
        if datatype in _INT128:
            return int(value).to_bytes(16, "little", signed=_INT128[datatype])
        if datatype == DataType.STR:
            return pack_string(value)
        base = datatype & ~0x4000
        if datatype & 0x4000 and base in _INT_FORMATS:
            return pack_array(_INT_FORMATS[base], list(value))
        if datatype & 0x4000 and base in _INT128:
            return struct.pack("<I", len(value)) + b"".join(
                int(v).to_bytes(16, "little", signed=_INT128[base]) for v in value
            )
    except (struct.error, OverflowError, TypeError) as err:
        raise ValueError(f"value {value!r} does not fit datatype 0x{datatype:04X}: {err}") from err
    raise ValueError(f"unknown datatype 0x{datatype:04X}")


# -- PTP date-time strings -------------------------------------------------------------------------------


def format_datetime(dt: datetime) -> str:
    """``YYYYMMDDThhmmss`` in UTC (the camera keeps UTC: we set it from GNSS time); naive is refused."""
    if dt.tzinfo is None:
        raise ValueError("datetime must be timezone-aware")
    return dt.astimezone(UTC).strftime("%Y%m%dT%H%M%S")


def parse_datetime(text: str) -> datetime | None:
    """Parse ``YYYYMMDDThhmmss[.s][Z|+hhmm|-hhmm]``; no zone means UTC; empty gives ``None``."""
    if not text:
        return None
    body, zone = text, UTC
    if body.endswith("Z"):
        body = body[:-1]
    elif len(body) > 5 and body[-5] in "+-":
        sign = 1 if body[-5] == "+" else -1
        try:
            zone = timezone(sign * timedelta(hours=int(body[-4:-2]), minutes=int(body[-2:])))
        except ValueError as err:
            raise ProtocolError(f"bad time zone in PTP date {text!r}") from err
        body = body[:-5]
    tenths = 0
    if "." in body:
        body, frac = body.split(".", 1)
        if not frac.isdigit() or len(frac) != 1:
            raise ProtocolError(f"bad fraction in PTP date {text!r}")
        tenths = int(frac)
    try:
        dt = datetime.strptime(body, "%Y%m%dT%H%M%S").replace(tzinfo=zone)
    except ValueError as err:
        raise ProtocolError(f"bad PTP date {text!r}") from err
    return (dt + timedelta(milliseconds=100 * tenths)).astimezone(UTC)


# -- containers ------------------------------------------------------------------------------------------

HEADER = struct.Struct("<IHHI")
HEADER_SIZE = HEADER.size  # 12
MAX_PARAMS = 5


@dataclass(frozen=True)
class Container:
    """One USB PTP container. Command, response and event carry ``params``; data carries ``payload``."""

    type: int
    code: int
    transaction_id: int
    params: tuple[int, ...] = ()
    payload: bytes = b""

    def encode(self) -> bytes:
        if self.type == ContainerType.DATA:
            if self.params:
                raise ValueError("a data container carries a payload, not parameters")
            return data_header(self.code, self.transaction_id, len(self.payload)) + self.payload
        if self.payload:
            raise ValueError("only data containers carry a payload")
        return _param_container(self.type, self.code, self.transaction_id, self.params)


def _param_container(ctype: int, code: int, tid: int, params: Sequence[int]) -> bytes:
    if len(params) > MAX_PARAMS:
        raise ValueError(f"at most {MAX_PARAMS} parameters, got {len(params)}")
    try:
        return HEADER.pack(HEADER_SIZE + 4 * len(params), ctype, code, tid) + struct.pack(
            f"<{len(params)}I", *params
        )
    except struct.error as err:
        raise ValueError(f"container field out of range: {err}") from err


def command(code: int, transaction_id: int, *params: int) -> bytes:
    return _param_container(ContainerType.COMMAND, code, transaction_id, params)


def response(code: int, transaction_id: int, *params: int) -> bytes:
    return _param_container(ContainerType.RESPONSE, code, transaction_id, params)


def event(code: int, transaction_id: int, *params: int) -> bytes:
    return _param_container(ContainerType.EVENT, code, transaction_id, params)


def data_header(code: int, transaction_id: int, payload_len: int) -> bytes:
    """Header of a data container; payloads of 4 GiB or more use the 0xFFFFFFFF length marker."""
    total = HEADER_SIZE + payload_len
    return HEADER.pack(total if total < 0xFFFFFFFF else 0xFFFFFFFF, ContainerType.DATA, code, transaction_id)


def data(code: int, transaction_id: int, payload: bytes) -> bytes:
    return data_header(code, transaction_id, len(payload)) + payload


@dataclass(frozen=True)
class Header:
    length: int
    type: int
    code: int
    transaction_id: int


def decode_header(buf: bytes | bytearray | memoryview) -> Header:
    """The 12-byte header at the start of ``buf``, checked for a known type and a sane length."""
    if len(buf) < HEADER_SIZE:
        raise ProtocolError(f"container header needs {HEADER_SIZE} bytes, got {len(buf)}", offset=len(buf))
    length, ctype, code, tid = HEADER.unpack_from(buf, 0)
    if ctype not in (1, 2, 3, 4):
        raise ProtocolError(f"unknown container type {ctype}", offset=4)
    if length < HEADER_SIZE:
        raise ProtocolError(f"container length {length} shorter than its header", offset=0)
    if ctype != ContainerType.DATA and (length - HEADER_SIZE) % 4:
        raise ProtocolError(f"parameter block of {length - HEADER_SIZE} bytes is not whole u32s", offset=0)
    if ctype != ContainerType.DATA and length > HEADER_SIZE + 4 * MAX_PARAMS:
        raise ProtocolError(f"{length - HEADER_SIZE} bytes of parameters, at most {4 * MAX_PARAMS}", offset=0)
    return Header(length, ctype, code, tid)


def decode_container(buf: bytes | bytearray | memoryview) -> Container:
    """One whole container; its length field must match ``len(buf)`` exactly."""
    h = decode_header(buf)
    if h.length != len(buf) and not (h.type == ContainerType.DATA and h.length == 0xFFFFFFFF):
        raise ProtocolError(f"container says {h.length} bytes, buffer holds {len(buf)}", offset=0)
    body = bytes(memoryview(buf)[HEADER_SIZE:])
    if h.type == ContainerType.DATA:
        return Container(h.type, h.code, h.transaction_id, payload=body)
    params = struct.unpack(f"<{len(body) // 4}I", body)
    return Container(h.type, h.code, h.transaction_id, params=tuple(params))



@dataclass(frozen=True)
class Event:
    """An event from the interrupt endpoint."""

    code: int
    transaction_id: int
    params: tuple[int, ...] = field(default_factory=tuple)

    @classmethod
    def decode(cls, buf: bytes | memoryview) -> Event:
        c = decode_container(buf)
        if c.type != ContainerType.EVENT:
            raise ProtocolError(f"expected an event container, got type {c.type}", offset=4)
        return cls(c.code, c.transaction_id, c.params)

    def encode(self) -> bytes:
        return event(self.code, self.transaction_id, *self.params)
