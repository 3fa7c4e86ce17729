"""Byte-level tests of the PTP codec: every container and dataset, round trips, and hostile bytes."""

from __future__ import annotations

import contextlib
import struct
from datetime import UTC, datetime, timedelta, timezone

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from device import ptp
from device.errors import ProtocolError

u8 = st.integers(0, 0xFF)
u16 = st.integers(0, 0xFFFF)
u32 = st.integers(0, 0xFFFFFFFF)
u64 = st.integers(0, 2**64 - 1)
i32 = st.integers(-(2**31), 2**31 - 1)
# PTP strings: at most 254 UTF-16 units; no surrogates (not text), no NUL inside.
text = st.text(st.characters(exclude_categories=["Cs"], exclude_characters="\x00"), max_size=60)
codes = st.lists(u16, max_size=40).map(tuple)


# -- containers ------------------------------------------------------------------------------------------


def test_command_bytes_are_the_spec_layout() -> None:
    raw = ptp.command(ptp.OperationCode.OpenSession, 0, 1)
    assert raw == bytes.fromhex("10000000010002100000000001000000")
    assert ptp.response(0x2001, 7) == bytes.fromhex("0c0000000300012007000000")
    assert ptp.event(0x4002, 9, 0x55) == bytes.fromhex("10000000040002400900000055000000")
    assert ptp.data(0x1001, 3, b"\xaa\xbb") == bytes.fromhex("0e0000000200011003000000aabb")


def test_decode_container_of_each_type() -> None:
    c = ptp.decode_container(ptp.command(0x101B, 5, 10, 20, 30))
    assert (c.type, c.code, c.transaction_id, c.params) == (
        ptp.ContainerType.COMMAND,
        0x101B,
        5,
        (10, 20, 30),
    )
    d = ptp.decode_container(ptp.data(0x1009, 6, b"xyz"))
    assert d.type == ptp.ContainerType.DATA and d.payload == b"xyz" and d.params == ()
    e = ptp.Event.decode(ptp.event(0x400D, 8))
    assert e == ptp.Event(0x400D, 8, ())


@pytest.mark.parametrize(
    ("raw", "offset", "words"),
    [
        (b"\x0c\x00\x00", 3, "needs 12 bytes"),
        (struct.pack("<IHHI", 12, 9, 0x2001, 1), 4, "unknown container type"),
        (struct.pack("<IHHI", 8, 3, 0x2001, 1), 0, "shorter than its header"),
        (struct.pack("<IHHI", 14, 3, 0x2001, 1) + b"\x00\x00", 0, "not whole u32s"),
        (struct.pack("<IHHI", 36, 1, 0x1001, 1) + b"\x00" * 24, 0, "at most 20"),
        (struct.pack("<IHHI", 20, 2, 0x1001, 1) + b"\x00" * 4, 0, "buffer holds 16"),
    ],
)
def test_malformed_containers_name_the_offset(raw: bytes, offset: int, words: str) -> None:
    with pytest.raises(ProtocolError) as info:
        ptp.decode_container(raw)
    assert info.value.offset == offset and words in str(info.value)


def test_bad_arguments_stay_value_errors() -> None:
    with pytest.raises(ValueError):
        ptp.command(0x1001, 1, 1, 2, 3, 4, 5, 6)
    with pytest.raises(ValueError):
        ptp.command(0x1001, -1)
    with pytest.raises(ValueError):
        ptp.pack_string("x" * 255)
    with pytest.raises(ValueError):
        ptp.pack_value(ptp.DataType.UINT8, 256)
    with pytest.raises(ValueError):
        ptp.format_datetime(datetime(2026, 5, 4, 10, 0, 0))  # naive


def test_event_decode_refuses_other_types() -> None:
    with pytest.raises(ProtocolError):
        ptp.Event.decode(ptp.response(0x2001, 1))


@given(st.sampled_from([1, 3, 4]), u16, u32, st.lists(u32, max_size=5).map(tuple))
def test_param_container_round_trip(ctype: int, code: int, tid: int, params: tuple[int, ...]) -> None:
    c = ptp.Container(ctype, code, tid, params)
    assert ptp.decode_container(c.encode()) == c


@given(u16, u32, st.binary(max_size=2000))
def test_data_container_round_trip(code: int, tid: int, payload: bytes) -> None:
    c = ptp.Container(ptp.ContainerType.DATA, code, tid, payload=payload)
    assert ptp.decode_container(c.encode()) == c


# -- strings, arrays, values -----------------------------------------------------------------------------


def test_strings() -> None:
    assert ptp.pack_string("") == b"\x00"
    assert ptp.pack_string("Ab") == b"\x03A\x00b\x00\x00\x00"
    assert ptp.Reader(ptp.pack_string("Sequoia é 🍇")).string() == "Sequoia é 🍇"
    assert ptp.Reader(b"\x02A\x00b\x00").string() == "Ab"  # a device that omits the NUL
    with pytest.raises(ProtocolError) as info:
        ptp.Reader(b"\x02A\x00B").string()  # 4 bytes announced, 3 present
    assert info.value.offset == 1
    with pytest.raises(ProtocolError):
        ptp.Reader(b"\x02\x00\xd8A\x00").string()  # lone surrogate


def test_arrays_check_their_count() -> None:
    assert ptp.unpack_array(ptp.pack_array("H", [1, 2, 0xFFFF]), "H") == (1, 2, 0xFFFF)
    with pytest.raises(ProtocolError) as info:
        ptp.unpack_array(struct.pack("<I", 1_000_000) + b"\x00" * 8, "I")
    assert info.value.offset == 0


@pytest.mark.parametrize(
    ("dtype", "value"),
    [
        (ptp.DataType.INT8, -128),
        (ptp.DataType.UINT16, 65535),
        (ptp.DataType.INT32, -5),
        (ptp.DataType.UINT64, 2**64 - 1),
        (ptp.DataType.INT128, -(2**127)),
        (ptp.DataType.UINT128, 2**128 - 1),
        (ptp.DataType.STR, "20260504T101112"),
        (ptp.DataType.AUINT32, (1, 2, 3)),
        (ptp.DataType.AINT16, (-1, 1)),
        (ptp.DataType.AUINT128, (0, 2**100)),
    ],
)
def test_values_by_datatype(dtype: int, value: object) -> None:
    assert ptp.Reader(ptp.pack_value(dtype, value)).value(dtype) == value


def test_unknown_datatype() -> None:
    with pytest.raises(ProtocolError):
        ptp.Reader(b"\x00" * 8).value(0x1234)
    with pytest.raises(ValueError):
        ptp.pack_value(0x1234, 1)


# -- datasets --------------------------------------------------------------------------------------------

SEQUOIA_INFO = ptp.DeviceInfo(
    100, 0x1B, 100, "parrot.com: 1.0;", 0, (0x1001, 0x1002, 0x9201), (0x4002, 0x400D), (0xD201, 0x5011),
    (0x3801,), (0x3001, 0x3801, 0x380D), "Parrot S.A.", "Sequoia", "1.2.0", "PI0000000000001234",
)  # fmt: skip


def test_device_info_layout() -> None:
    raw = SEQUOIA_INFO.encode()
    # StandardVersion u16, VendorExtensionID u32, VendorExtensionVersion u16, then the description string
    assert raw[:8] == struct.pack("<HIH", 100, 0x1B, 100)
    assert raw[8] == len("parrot.com: 1.0;") + 1
    assert ptp.DeviceInfo.decode(raw) == SEQUOIA_INFO
    assert SEQUOIA_INFO.supports(0x9201) and not SEQUOIA_INFO.supports(0x9400)


def test_truncated_device_info_points_at_the_missing_field() -> None:
    raw = SEQUOIA_INFO.encode()
    for cut in (0, 5, 9, len(raw) // 2, len(raw) - 1):
        with pytest.raises(ProtocolError) as info:
            ptp.DeviceInfo.decode(raw[:cut])
        assert info.value.offset is not None and info.value.offset <= cut


def test_storage_info_layout() -> None:
    si = ptp.StorageInfo(4, 2, 0, 32 * 10**9, 31 * 10**9, 1900, "SD card", "", storage_id=0x20001)
    raw = si.encode()
    assert raw[:26] == struct.pack("<HHHQQI", 4, 2, 0, 32 * 10**9, 31 * 10**9, 1900)
    assert ptp.StorageInfo.decode(raw, storage_id=0x20001) == si


def test_object_info_layout() -> None:
    oi = ptp.ObjectInfo(
        0x20001, ptp.ObjectFormat.TIFF, 2_459_000, "IMG_260504_101112_0003_NIR.TIF", parent_object=7,
        capture_date="20260504T101112", handle=42,
    )  # fmt: skip
    raw = oi.encode()
    assert struct.unpack_from("<IHHI", raw) == (0x20001, 0x380D, 0, 2_459_000)
    assert struct.unpack_from("<I", raw, 38)[0] == 7  # ParentObject
    back = ptp.ObjectInfo.decode(raw, handle=42)
    assert back == oi and not back.is_folder
    assert ptp.ObjectInfo(1, ptp.ObjectFormat.Association, 0, "000").is_folder


def test_prop_desc_forms() -> None:
    rng = ptp.DevicePropDesc(0xD201, ptp.DataType.UINT32, True, 31, 3, ptp.FormFlag.RANGE, (1, 31, 1))
    enum = ptp.DevicePropDesc(
        0x5003, ptp.DataType.STR, False, "4608x3456", "4608x3456", ptp.FormFlag.ENUM, enum=("4608x3456",)
    )
    free = ptp.DevicePropDesc(0x5011, ptp.DataType.STR, True, "", "20260504T101112")
    for d in (rng, enum, free):
        assert ptp.DevicePropDesc.decode(d.encode()) == d
    assert rng.encode()[:5] == struct.pack("<HHB", 0xD201, 6, 1)
    assert rng.allows(31) and not rng.allows(0) and not rng.allows(32)
    assert enum.allows("4608x3456") and not enum.allows("1x1") and free.allows("anything")


def test_prop_desc_refuses_bad_flags() -> None:
    raw = bytearray(ptp.DevicePropDesc(0xD202, ptp.DataType.UINT32, True, 0, 0).encode())
    raw[-1] = 7  # form flag
    with pytest.raises(ProtocolError) as info:
        ptp.DevicePropDesc.decode(bytes(raw))
    assert info.value.offset == len(raw) - 1
    raw[4] = 9  # GetSet
    with pytest.raises(ProtocolError) as info:
        ptp.DevicePropDesc.decode(bytes(raw))
    assert info.value.offset == 4


# -- dates and the Parrot payloads -----------------------------------------------------------------------


def test_ptp_dates() -> None:
    when = datetime(2026, 5, 4, 10, 11, 12, tzinfo=UTC)
    assert ptp.format_datetime(when) == "20260504T101112"
    assert ptp.format_datetime(when.astimezone(timezone(timedelta(hours=2)))) == "20260504T101112"
    assert ptp.parse_datetime("20260504T101112") == when
    assert ptp.parse_datetime("20260504T101112Z") == when
    assert ptp.parse_datetime("20260504T121112+0200") == when
    assert ptp.parse_datetime("20260504T101112.5") == when + timedelta(milliseconds=500)
    assert ptp.parse_datetime("") is None
    for bad in ("2026-05-04", "20260504T101112.55", "20261304T101112", "20260504T101112+2a00"):
        with pytest.raises(ProtocolError):
            ptp.parse_datetime(bad)


@pytest.mark.parametrize(
    ("lat", "lon", "alt"),
    [
        (46.7785, 6.6412, 437.2),
        (-33.8688, -151.2093, -12.5),
        (-0.5, -0.000123, 0.0),
        (0.0, 179.999999, 8848.0),
    ],
)
def test_gps_values_are_signed(lat: float, lon: float, alt: float) -> None:
    values = ptp.encode_gps(lat, lon, alt)
    assert len(values) == 7
    got = ptp.decode_gps(values)
    assert got == pytest.approx((lat, lon, alt), abs=1e-6)


def test_gps_sign_on_any_part_and_short_arrays() -> None:
    assert ptp.decode_gps([0, -30, 0, -1, 0, 0, 100]) == pytest.approx((-1.0, -0.5, 1.0))
    with pytest.raises(ProtocolError):
        ptp.decode_gps([1, 2, 3])


def test_temperatures_mark_invalid_values() -> None:
    assert ptp.temperatures_c([45_500, -273_150, -300_000, -5_000]) == [45.5, -273.15, None, -5.0]


def test_geotag_layout() -> None:
    g = ptp.Geotag(
        3, 1_777_000_000_000_000, 467_785_000, 66_412_000, 437_200, 14, 20, 35, -100, 2500, 0, 1, -2, 3
    )
    raw = g.encode()
    assert len(raw) == 60 and raw[:12] == struct.pack("<Iq", 3, 1_777_000_000_000_000)
    assert ptp.Geotag.decode(raw) == g
    with pytest.raises(ProtocolError):
        ptp.Geotag.decode(raw[:59])


def test_code_names() -> None:
    assert ptp.code_name(0x2019) == "0x2019 DeviceBusy"
    assert ptp.code_name(0x9201) == "0x9201 GetSunshineValues"
    assert ptp.code_name(0x1234) == "0x1234"


# -- properties: round trips and hostile bytes -----------------------------------------------------------

device_infos = st.builds(
    ptp.DeviceInfo, u16, u32, u16, text, u16, codes, codes, codes, codes, codes, text, text, text, text
)
storage_infos = st.builds(ptp.StorageInfo, u16, u16, u16, u64, u64, u32, text, text)
object_infos = st.builds(
    ptp.ObjectInfo,
    storage_id=u32, object_format=u16, compressed_size=u32, filename=text, protection_status=u16,
    thumb_format=u16, thumb_compressed_size=u32, thumb_pix_width=u32, thumb_pix_height=u32,
    image_pix_width=u32, image_pix_height=u32, image_bit_depth=u32, parent_object=u32, association_type=u16,
    association_desc=u32, sequence_number=u32, capture_date=text, modification_date=text, keywords=text,
)  # fmt: skip
geotags = st.builds(
    ptp.Geotag,
    u32,
    st.integers(-(2**63), 2**63 - 1),
    i32,
    i32,
    i32,
    u32,
    u32,
    u32,
    i32,
    i32,
    i32,
    i32,
    i32,
    i32,
)


@st.composite
def prop_descs(draw: st.DrawFn) -> ptp.DevicePropDesc:
    dtype, values = draw(
        st.sampled_from(
            [
                (ptp.DataType.UINT8, u8),
                (ptp.DataType.INT32, i32),
                (ptp.DataType.UINT64, u64),
                (ptp.DataType.STR, text),
                (ptp.DataType.AUINT16, st.lists(u16, max_size=5).map(tuple)),
            ]
        )
    )
    form = draw(st.sampled_from([ptp.FormFlag.NONE, ptp.FormFlag.RANGE, ptp.FormFlag.ENUM]))
    rng = (draw(values), draw(values), draw(values)) if form == ptp.FormFlag.RANGE else None
    enum = tuple(draw(st.lists(values, max_size=6))) if form == ptp.FormFlag.ENUM else None
    return ptp.DevicePropDesc(
        draw(u16), dtype, draw(st.booleans()), draw(values), draw(values), form, rng, enum
    )


@settings(max_examples=150, deadline=None)
@given(device_infos)
def test_device_info_round_trip(info: ptp.DeviceInfo) -> None:
    assert ptp.DeviceInfo.decode(info.encode()) == info


@settings(max_examples=150, deadline=None)
@given(storage_infos)
def test_storage_info_round_trip(info: ptp.StorageInfo) -> None:
    assert ptp.StorageInfo.decode(info.encode()) == info


@settings(max_examples=150, deadline=None)
@given(object_infos)
def test_object_info_round_trip(info: ptp.ObjectInfo) -> None:
    assert ptp.ObjectInfo.decode(info.encode()) == info


@settings(max_examples=150, deadline=None)
@given(prop_descs())
def test_prop_desc_round_trip(desc: ptp.DevicePropDesc) -> None:
    assert ptp.DevicePropDesc.decode(desc.encode()) == desc


@given(geotags)
def test_geotag_round_trip(g: ptp.Geotag) -> None:
    assert ptp.Geotag.decode(g.encode()) == g


DECODERS = [
    ptp.decode_container,
    ptp.decode_header,
    ptp.Event.decode,
    ptp.DeviceInfo.decode,
    ptp.StorageInfo.decode,
    ptp.ObjectInfo.decode,
    ptp.DevicePropDesc.decode,
    ptp.Geotag.decode,
    lambda b: ptp.unpack_array(b, "I"),
    lambda b: ptp.Reader(b).string(),
    lambda b: ptp.decode_gps(ptp.unpack_array(b, "i")),
    lambda b: ptp.parse_datetime(bytes(b).decode("latin-1")),
]


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=300), st.sampled_from(range(len(DECODERS))))
def test_random_bytes_raise_only_protocol_error(raw: bytes, which: int) -> None:
    with contextlib.suppress(ProtocolError):
        DECODERS[which](raw)


@settings(max_examples=200, deadline=None)
@given(device_infos, st.data())
def test_damaged_datasets_raise_only_protocol_error(info: ptp.DeviceInfo, data: st.DataObject) -> None:
    raw = bytearray(info.encode())
    cut = data.draw(st.integers(0, len(raw)))
    if raw and data.draw(st.booleans()):
        at = data.draw(st.integers(0, len(raw) - 1))
        raw[at] = data.draw(u8)
    with contextlib.suppress(ProtocolError):
        ptp.DeviceInfo.decode(bytes(raw[:cut]))
