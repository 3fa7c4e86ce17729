"""ISO 15740 (PTP) codec: containers, datasets and codes as pure functions over bytes.

Shared by the driver (``device.usb``, ``device.sequoia``) and the virtual camera (``sim.sequoia``), so both
speak the same bytes. Everything is little-endian (the USB transport). Malformed input raises
``ProtocolError`` carrying the offset where decoding failed, never ``IndexError`` or ``struct.error``.
"""

from __future__ import annotations

import struct
from collections.abc import Sequence
from dataclasses import dataclass, field
from datetime import UTC, datetime, timedelta, timezone
from enum import IntEnum, IntFlag
from typing import Any

from device.errors import ProtocolError

# -- codes -----------------------------------------------------------------------------------------------


class ContainerType(IntEnum):
    COMMAND = 1
    DATA = 2
    RESPONSE = 3
    EVENT = 4


class OperationCode(IntEnum):
    GetDeviceInfo = 0x1001
    OpenSession = 0x1002
    CloseSession = 0x1003
    GetStorageIDs = 0x1004
    GetStorageInfo = 0x1005
    GetNumObjects = 0x1006
    GetObjectHandles = 0x1007
    GetObjectInfo = 0x1008
    GetObject = 0x1009
    GetThumb = 0x100A
    DeleteObject = 0x100B
    SendObjectInfo = 0x100C
    SendObject = 0x100D
    InitiateCapture = 0x100E
    FormatStore = 0x100F
    ResetDevice = 0x1010
    SelfTest = 0x1011
    SetObjectProtection = 0x1012
    PowerDown = 0x1013
    GetDevicePropDesc = 0x1014
    GetDevicePropValue = 0x1015
    SetDevicePropValue = 0x1016
    ResetDevicePropValue = 0x1017
    TerminateOpenCapture = 0x1018
    MoveObject = 0x1019
    CopyObject = 0x101A
    GetPartialObject = 0x101B
    InitiateOpenCapture = 0x101C
    # Parrot "Vendor Extension to PTP v1.0"
    GetSunshineValues = 0x9201
    GetTemperatureValues = 0x9202
    GetAngleValues = 0x9203
    GetGpsValues = 0x9204
    GetGyroscopeValues = 0x9205
    GetAccelerometerValues = 0x9206
    GetMagnetometerValues = 0x9207
    GetImuValues = 0x9208
    GetStatusMask = 0x9209
    EjectStorage = 0x920A
    StartMagnetoCalib = 0x9210
    StopMagnetoCalib = 0x9211
    MagnetoCalibStatus = 0x9212
    SendFirmwareUpdate = 0x9213
    SetGeotag = 0x9400


class ResponseCode(IntEnum):
    Undefined = 0x2000
    OK = 0x2001
    GeneralError = 0x2002
    SessionNotOpen = 0x2003
    InvalidTransactionID = 0x2004
    OperationNotSupported = 0x2005
    ParameterNotSupported = 0x2006
    IncompleteTransfer = 0x2007
    InvalidStorageID = 0x2008
    InvalidObjectHandle = 0x2009
    DevicePropNotSupported = 0x200A
    InvalidObjectFormatCode = 0x200B
    StoreFull = 0x200C
    ObjectWriteProtected = 0x200D
    StoreReadOnly = 0x200E
    AccessDenied = 0x200F
    NoThumbnailPresent = 0x2010
    SelfTestFailed = 0x2011
    PartialDeletion = 0x2012
    StoreNotAvailable = 0x2013
    SpecificationByFormatUnsupported = 0x2014
    NoValidObjectInfo = 0x2015
    InvalidCodeFormat = 0x2016
    UnknownVendorCode = 0x2017
    CaptureAlreadyTerminated = 0x2018
    DeviceBusy = 0x2019
    InvalidParentObject = 0x201A
    InvalidDevicePropFormat = 0x201B
    InvalidDevicePropValue = 0x201C
    InvalidParameter = 0x201D
    SessionAlreadyOpen = 0x201E
    TransactionCancelled = 0x201F
    SpecificationOfDestinationUnsupported = 0x2020


class EventCode(IntEnum):
    CancelTransaction = 0x4001
    ObjectAdded = 0x4002
    ObjectRemoved = 0x4003
    StoreAdded = 0x4004
    StoreRemoved = 0x4005
    DevicePropChanged = 0x4006
    ObjectInfoChanged = 0x4007
    DeviceInfoChanged = 0x4008
    RequestObjectTransfer = 0x4009
    StoreFull = 0x400A
    DeviceReset = 0x400B
    StorageInfoChanged = 0x400C
    CaptureComplete = 0x400D
    UnreportedStatus = 0x400E
    # Parrot
    Status = 0xC201
    MagnetoCalibrationStatus = 0xC202


class PropertyCode(IntEnum):
    BatteryLevel = 0x5001
    FunctionalMode = 0x5002
    ImageSize = 0x5003
    CompressionSetting = 0x5004
    WhiteBalance = 0x5005
    RGBGain = 0x5006
    FNumber = 0x5007
    FocalLength = 0x5008
    FocusDistance = 0x5009
    FocusMode = 0x500A
    ExposureMeteringMode = 0x500B
    FlashMode = 0x500C
    ExposureTime = 0x500D
    ExposureProgramMode = 0x500E
    ExposureIndex = 0x500F
    ExposureBiasCompensation = 0x5010
    DateTime = 0x5011
    CaptureDelay = 0x5012
    StillCaptureMode = 0x5013
    Contrast = 0x5014
    Sharpness = 0x5015
    DigitalZoom = 0x5016
    EffectMode = 0x5017
    BurstNumber = 0x5018
    BurstInterval = 0x5019
    TimelapseNumber = 0x501A
    TimelapseInterval = 0x501B
    FocusMeteringMode = 0x501C
    # Parrot
    PhotoSensorEnableMask = 0xD201
    PhotoSensorsKeepOn = 0xD202
    MultispectralImageSize = 0xD203
    MainBitDepth = 0xD204
    MultispectralBitDepth = 0xD205
    HeatingEnable = 0xD206
    WifiStatus = 0xD207
    WifiSSID = 0xD208
    WifiEncryptionType = 0xD209
    WifiPassphrase = 0xD20A
    WifiChannel = 0xD20B
    Localization = 0xD20C
    WifiMode = 0xD20D
    AntiFlickeringFrequency = 0xD210
    DisplayOverlayMask = 0xD211
    GPSInterval = 0xD212
    MultisensorsExposureMeteringMode = 0xD213
    MultisensorsExposureTime = 0xD214
    MultisensorsExposureProgramMode = 0xD215
    MultisensorsExposureIndex = 0xD216
    MultisensorsIrradianceGain = 0xD217
    MultisensorsIrradianceIntegrationTime = 0xD218
    OverlapRate = 0xD219
    LEDsEnableMask = 0xD220
    GPSEnable = 0xD221
    SelectedStorage = 0xD222
    MediaFolderName = 0xD223
    XMPTag = 0xD224


class DataType(IntEnum):
    UNDEF = 0x0000
    INT8 = 0x0001
    UINT8 = 0x0002
    INT16 = 0x0003
    UINT16 = 0x0004
    INT32 = 0x0005
    UINT32 = 0x0006
    INT64 = 0x0007
    UINT64 = 0x0008
    INT128 = 0x0009
    UINT128 = 0x000A
    AINT8 = 0x4001
    AUINT8 = 0x4002
    AINT16 = 0x4003
    AUINT16 = 0x4004
    AINT32 = 0x4005
    AUINT32 = 0x4006
    AINT64 = 0x4007
    AUINT64 = 0x4008
    AINT128 = 0x4009
    AUINT128 = 0x400A
    STR = 0xFFFF


class ObjectFormat(IntEnum):
    Undefined = 0x3000
    Association = 0x3001
    Script = 0x3002
    Executable = 0x3003
    Text = 0x3004
    HTML = 0x3005
    DPOF = 0x3006
    AIFF = 0x3007
    WAV = 0x3008
    MP3 = 0x3009
    AVI = 0x300A
    MPEG = 0x300B
    ASF = 0x300C
    UndefinedImage = 0x3800
    EXIF_JPEG = 0x3801
    TIFF_EP = 0x3802
    FlashPix = 0x3803
    BMP = 0x3804
    CIFF = 0x3805
    GIF = 0x3807
    JFIF = 0x3808
    PCD = 0x3809
    PICT = 0x380A
    PNG = 0x380B
    TIFF = 0x380D
    TIFF_IT = 0x380E
    JP2 = 0x380F
    JPX = 0x3810


class StorageType(IntEnum):
    Undefined = 0
    FixedROM = 1
    RemovableROM = 2
    FixedRAM = 3
    RemovableRAM = 4


class FilesystemType(IntEnum):
    Undefined = 0
    GenericFlat = 1
    GenericHierarchical = 2
    DCF = 3


class AccessCapability(IntEnum):
    ReadWrite = 0
    ReadOnlyWithoutDeletion = 1
    ReadOnlyWithDeletion = 2


class AssociationType(IntEnum):
    Undefined = 0
    GenericFolder = 1
    Album = 2
    TimeSequence = 3


class ParrotStatus(IntFlag):
    """GetStatusMask bits, LSB first (Parrot vendor extension)."""

    SnapshotRequested = 1 << 0
    BodyImuCalibRunning = 1 << 1
    AuxiliaryImuCalibRunning = 1 << 2
    AuxiliaryConnected = 1 << 3
    AuxiliaryGpsRunning = 1 << 4
    RemoteGpsRunning = 1 << 5
    CamRGBError = 1 << 6
    CamGreenError = 1 << 7
    CamRedError = 1 << 8
    CamRedEdgeError = 1 << 9
    CamNIRError = 1 << 10
    BodySensorsInitDone = 1 << 11
    AuxiliarySensorsInitDone = 1 << 12
    CameraRunning = 1 << 13


def code_name(code: int) -> str:
    """``0x2019 DeviceBusy`` style label for logs and errors, whatever kind of code it is."""
    for enum in (OperationCode, ResponseCode, EventCode, PropertyCode, ObjectFormat):
        try:
            return f"0x{code:04X} {enum(code).name}"
        except ValueError:
            continue
    return f"0x{code:04X}"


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


# -- datasets --------------------------------------------------------------------------------------------


def _tuple16(values: Sequence[int]) -> bytes:
    return pack_array("H", list(values))


@dataclass(frozen=True)
class DeviceInfo:
    standard_version: int
    vendor_extension_id: int
    vendor_extension_version: int
    vendor_extension_desc: str
    functional_mode: int
    operations_supported: tuple[int, ...]
    events_supported: tuple[int, ...]
    device_properties_supported: tuple[int, ...]
    capture_formats: tuple[int, ...]
    image_formats: tuple[int, ...]
    manufacturer: str
    model: str
    device_version: str
    serial_number: str

    def supports(self, operation: int) -> bool:
        return operation in self.operations_supported

    def encode(self) -> bytes:
        try:
            head = struct.pack(
                "<HIH", self.standard_version, self.vendor_extension_id, self.vendor_extension_version
            )
            mode = struct.pack("<H", self.functional_mode)
        except struct.error as err:
            raise ValueError(f"DeviceInfo field out of range: {err}") from err
        return b"".join(
            [
                head,
                pack_string(self.vendor_extension_desc),
                mode,
                _tuple16(self.operations_supported),
                _tuple16(self.events_supported),
                _tuple16(self.device_properties_supported),
                _tuple16(self.capture_formats),
                _tuple16(self.image_formats),
                pack_string(self.manufacturer),
                pack_string(self.model),
                pack_string(self.device_version),
                pack_string(self.serial_number),
            ]
        )

    @classmethod
    def decode(cls, buf: bytes | memoryview) -> DeviceInfo:
        r = Reader(buf, what="DeviceInfo")
        return cls(
            standard_version=r.u16(),
            vendor_extension_id=r.u32(),
            vendor_extension_version=r.u16(),
            vendor_extension_desc=r.string(),
            functional_mode=r.u16(),
            operations_supported=r.array("H"),
            events_supported=r.array("H"),
            device_properties_supported=r.array("H"),
            capture_formats=r.array("H"),
            image_formats=r.array("H"),
            manufacturer=r.string(),
            model=r.string(),
            device_version=r.string(),
            serial_number=r.string(),
        )


@dataclass(frozen=True)
class StorageInfo:
    storage_type: int
    filesystem_type: int
    access_capability: int
    max_capacity: int
    free_space_bytes: int
    free_space_images: int
    description: str
    volume_label: str
    storage_id: int = 0  # not part of the dataset: the id it was asked with

    def encode(self) -> bytes:
        try:
            head = struct.pack(
                "<HHHQQI",
                self.storage_type,
                self.filesystem_type,
                self.access_capability,
                self.max_capacity,
                self.free_space_bytes,
                self.free_space_images,
            )
        except struct.error as err:
            raise ValueError(f"StorageInfo field out of range: {err}") from err
        return head + pack_string(self.description) + pack_string(self.volume_label)

    @classmethod
    def decode(cls, buf: bytes | memoryview, storage_id: int = 0) -> StorageInfo:
        r = Reader(buf, what="StorageInfo")
        return cls(
            storage_type=r.u16(),
            filesystem_type=r.u16(),
            access_capability=r.u16(),
            max_capacity=r.u64(),
            free_space_bytes=r.u64(),
            free_space_images=r.u32(),
            description=r.string(),
            volume_label=r.string(),
            storage_id=storage_id,
        )


@dataclass(frozen=True)
class ObjectInfo:
    storage_id: int
    object_format: int
    compressed_size: int
    filename: str
    protection_status: int = 0
    thumb_format: int = 0
    thumb_compressed_size: int = 0
    thumb_pix_width: int = 0
    thumb_pix_height: int = 0
    image_pix_width: int = 0
    image_pix_height: int = 0
    image_bit_depth: int = 0
    parent_object: int = 0
    association_type: int = 0
    association_desc: int = 0
    sequence_number: int = 0
    capture_date: str = ""
    modification_date: str = ""
    keywords: str = ""
    handle: int = 0  # not part of the dataset: the handle it was asked with

    @property
    def is_folder(self) -> bool:
        return self.object_format == ObjectFormat.Association

    def encode(self) -> bytes:
        try:
            head = struct.pack(
                "<IHHIHIIIIIIIHII",
                self.storage_id,
                self.object_format,
                self.protection_status,
                self.compressed_size,
                self.thumb_format,
                self.thumb_compressed_size,
                self.thumb_pix_width,
                self.thumb_pix_height,
                self.image_pix_width,
                self.image_pix_height,
                self.image_bit_depth,
                self.parent_object,
                self.association_type,
                self.association_desc,
                self.sequence_number,
            )
        except struct.error as err:
            raise ValueError(f"ObjectInfo field out of range: {err}") from err
        return head + b"".join(
            pack_string(s) for s in (self.filename, self.capture_date, self.modification_date, self.keywords)
        )

    @classmethod
    def decode(cls, buf: bytes | memoryview, handle: int = 0) -> ObjectInfo:
        r = Reader(buf, what="ObjectInfo")
        storage_id, fmt, protection, size = r.u32(), r.u16(), r.u16(), r.u32()
        thumb_format, thumb_size, tw, th = r.u16(), r.u32(), r.u32(), r.u32()
        iw, ih, depth, parent = r.u32(), r.u32(), r.u32(), r.u32()
        assoc_type, assoc_desc, seq = r.u16(), r.u32(), r.u32()
        return cls(
            storage_id=storage_id,
            object_format=fmt,
            protection_status=protection,
            compressed_size=size,
            thumb_format=thumb_format,
            thumb_compressed_size=thumb_size,
            thumb_pix_width=tw,
            thumb_pix_height=th,
            image_pix_width=iw,
            image_pix_height=ih,
            image_bit_depth=depth,
            parent_object=parent,
            association_type=assoc_type,
            association_desc=assoc_desc,
            sequence_number=seq,
            filename=r.string(),
            capture_date=r.string(),
            modification_date=r.string(),
            keywords=r.string(),
            handle=handle,
        )


class FormFlag(IntEnum):
    NONE = 0
    RANGE = 1
    ENUM = 2


@dataclass(frozen=True)
class DevicePropDesc:
    """A device property description. ``range`` is (min, max, step); ``enum`` the allowed values."""

    code: int
    datatype: int
    writable: bool
    factory_default: Any
    current: Any
    form: int = FormFlag.NONE
    range: tuple[Any, Any, Any] | None = None
    enum: tuple[Any, ...] | None = None

    def allows(self, value: Any) -> bool:
        """Whether the form admits ``value`` (a device may still refuse it)."""
        if self.form == FormFlag.RANGE and self.range is not None:
            lo, hi, step = self.range
            return bool(lo <= value <= hi and (not step or (value - lo) % step == 0))
        if self.form == FormFlag.ENUM and self.enum is not None:
            return value in self.enum
        return True

    def encode(self) -> bytes:
        try:
            head = struct.pack("<HHB", self.code, self.datatype, 1 if self.writable else 0)
        except struct.error as err:
            raise ValueError(f"DevicePropDesc field out of range: {err}") from err
        out = [head, pack_value(self.datatype, self.factory_default), pack_value(self.datatype, self.current)]
        out.append(bytes([int(self.form)]))
        if self.form == FormFlag.RANGE:
            if self.range is None:
                raise ValueError("range form without a range")
            out += [pack_value(self.datatype, v) for v in self.range]
        elif self.form == FormFlag.ENUM:
            if self.enum is None:
                raise ValueError("enumeration form without values")
            if len(self.enum) > 0xFFFF:
                raise ValueError("too many enumeration values")
            out.append(struct.pack("<H", len(self.enum)))
            out += [pack_value(self.datatype, v) for v in self.enum]
        elif self.form != FormFlag.NONE:
            raise ValueError(f"unknown form flag {self.form}")
        return b"".join(out)

    @classmethod
    def decode(cls, buf: bytes | memoryview) -> DevicePropDesc:
        r = Reader(buf, what="DevicePropDesc")
        code, datatype = r.u16(), r.u16()
        getset_at = r.pos
        getset = r.u8()
        if getset not in (0, 1):
            raise ProtocolError(f"DevicePropDesc: GetSet must be 0 or 1, got {getset}", offset=getset_at)
        default, current = r.value(datatype), r.value(datatype)
        form_at = r.pos
        form = r.u8()
        rng: tuple[Any, Any, Any] | None = None
        enum: tuple[Any, ...] | None = None
        if form == FormFlag.RANGE:
            rng = (r.value(datatype), r.value(datatype), r.value(datatype))
        elif form == FormFlag.ENUM:
            enum = tuple(r.value(datatype) for _ in range(r.u16()))
        elif form != FormFlag.NONE:
            raise ProtocolError(f"DevicePropDesc: unknown form flag {form}", offset=form_at)
        return cls(code, datatype, bool(getset), default, current, FormFlag(form), rng, enum)


# -- Parrot vendor payloads ------------------------------------------------------------------------------

INVALID_TEMPERATURE_MILLI_C = -273150


def temperatures_c(values: Sequence[int]) -> list[float | None]:
    """GetTemperatureValues (i32 millidegree C) to degrees C; below absolute zero means invalid: None."""
    return [v / 1000.0 if v >= INVALID_TEMPERATURE_MILLI_C else None for v in values]


def _dms(deg: int, minutes: int, usec: int) -> float:
    # The manual gives signed i32s; the sign may sit on any non-zero part (e.g. -0 deg 30 min).
    sign = -1.0 if (deg < 0 or minutes < 0 or usec < 0) else 1.0
    return sign * (abs(deg) + abs(minutes) / 60.0 + abs(usec) / 1e6 / 3600.0)


def decode_gps(values: Sequence[int]) -> tuple[float, float, float]:
    """GetGPSValues ``lon deg, min, sec*1e6, lat deg, min, sec*1e6, alt cm`` to (lat, lon, alt m)."""
    if len(values) < 7:
        raise ProtocolError(f"GPS values: 7 numbers expected, got {len(values)}")
    lon = _dms(values[0], values[1], values[2])
    lat = _dms(values[3], values[4], values[5])
    return lat, lon, values[6] / 100.0


def _to_dms(value: float) -> tuple[int, int, int]:
    sign = -1 if value < 0 else 1
    total_us = round(abs(value) * 3600e6)
    deg, rest = divmod(total_us, 3600 * 10**6)
    minutes, usec = divmod(rest, 60 * 10**6)
    # Put the sign on the first non-zero part so that it survives (there is no -0 in an i32).
    if deg:
        return sign * deg, minutes, usec
    if minutes:
        return 0, sign * minutes, usec
    return 0, 0, sign * usec


def encode_gps(lat: float, lon: float, alt_m: float) -> list[int]:
    """Inverse of ``decode_gps`` (used by the virtual camera)."""
    return [*_to_dms(lon), *_to_dms(lat), round(alt_m * 100)]


@dataclass(frozen=True)
class Geotag:
    """SetGeotag 0x9400 host-to-device dataset (Parrot): scaled integers as on the wire."""

    validity_mask: int
    timestamp: int  # microseconds since the Unix epoch (UTC)
    latitude_e7: int
    longitude_e7: int
    altitude_mm: int
    satellites: int
    accuracy_xy_mm: int
    accuracy_z_mm: int
    north_speed_mm_s: int = 0
    east_speed_mm_s: int = 0
    up_speed_mm_s: int = 0
    roll_mdeg: int = 0
    pitch_mdeg: int = 0
    yaw_mdeg: int = 0

    FORMAT = struct.Struct("<IqiiiIIIiiiiii")

    def encode(self) -> bytes:
        try:
            return self.FORMAT.pack(
                self.validity_mask,
                self.timestamp,
                self.latitude_e7,
                self.longitude_e7,
                self.altitude_mm,
                self.satellites,
                self.accuracy_xy_mm,
                self.accuracy_z_mm,
                self.north_speed_mm_s,
                self.east_speed_mm_s,
                self.up_speed_mm_s,
                self.roll_mdeg,
                self.pitch_mdeg,
                self.yaw_mdeg,
            )
        except struct.error as err:
            raise ValueError(f"Geotag field out of range: {err}") from err

    @classmethod
    def decode(cls, buf: bytes | memoryview) -> Geotag:
        r = Reader(buf, what="Geotag")
        return cls(*struct.unpack("<IqiiiIIIiiiiii", r.take(cls.FORMAT.size)))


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
