"""PTP datasets: DeviceInfo, StorageInfo, ObjectInfo and DevicePropDesc, encoded and decoded."""

from __future__ import annotations

import struct
from collections.abc import Sequence
from dataclasses import dataclass
from enum import IntEnum
from typing import Any

from device.errors import ProtocolError
from device.ptp.codec import Reader, pack_array, pack_string, pack_value
from device.ptp.codes import ObjectFormat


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

