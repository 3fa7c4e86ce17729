"""ISO 15740 (PTP) codec: containers, datasets and codes as pure functions over bytes.

Shared by the driver (``device.usb``, ``device.sequoia``) and the virtual camera (``sim.sequoia``), so both
speak the same bytes. Everything is little-endian (the USB transport). Malformed input raises
``ProtocolError`` carrying the offset where decoding failed, never ``IndexError`` or ``struct.error``.

Import it whole (``from device import ptp``); its parts: ``codes``, ``codec`` (primitives, date-times,
containers), ``datasets`` (DeviceInfo, StorageInfo, ObjectInfo, DevicePropDesc), ``parrot`` (vendor payloads).
"""

from __future__ import annotations

from device.errors import ProtocolError
from device.ptp.codec import (
    HEADER,
    HEADER_SIZE,
    MAX_PARAMS,
    MAX_STRING_UNITS,
    Container,
    Event,
    Header,
    Reader,
    command,
    data,
    data_header,
    decode_container,
    decode_header,
    event,
    format_datetime,
    pack_array,
    pack_string,
    pack_value,
    parse_datetime,
    response,
    unpack_array,
)
from device.ptp.codes import (
    AccessCapability,
    AssociationType,
    ContainerType,
    DataType,
    EventCode,
    FilesystemType,
    ObjectFormat,
    OperationCode,
    ParrotStatus,
    PropertyCode,
    ResponseCode,
    StorageType,
    code_name,
)
from device.ptp.datasets import (
    DeviceInfo,
    DevicePropDesc,
    FormFlag,
    ObjectInfo,
    StorageInfo,
)
from device.ptp.parrot import (
    INVALID_TEMPERATURE_MILLI_C,
    Geotag,
    decode_gps,
    encode_gps,
    temperatures_c,
)

__all__ = [
    "AccessCapability",
    "AssociationType",
    "Container",
    "ContainerType",
    "DataType",
    "DeviceInfo",
    "DevicePropDesc",
    "Event",
    "EventCode",
    "FilesystemType",
    "FormFlag",
    "Geotag",
    "HEADER",
    "HEADER_SIZE",
    "Header",
    "INVALID_TEMPERATURE_MILLI_C",
    "MAX_PARAMS",
    "MAX_STRING_UNITS",
    "ObjectFormat",
    "ObjectInfo",
    "OperationCode",
    "ParrotStatus",
    "PropertyCode",
    "ProtocolError",
    "Reader",
    "ResponseCode",
    "StorageInfo",
    "StorageType",
    "code_name",
    "command",
    "data",
    "data_header",
    "decode_container",
    "decode_gps",
    "decode_header",
    "encode_gps",
    "event",
    "format_datetime",
    "pack_array",
    "pack_string",
    "pack_value",
    "parse_datetime",
    "response",
    "temperatures_c",
    "unpack_array",
]
