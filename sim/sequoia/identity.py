"""What the virtual Sequoia says it is: its DeviceInfo (firmware 1.2.0, as libgphoto2's ``parrot-sequoia.txt``
lists it), its device properties with their descriptions, its storages and bands."""

from __future__ import annotations

from typing import Any

import device.ptp as ptp

VENDOR_ID = 0x19CF
PRODUCT_ID = 0x5039

# -- what a real Sequoia (firmware 1.2.0) reports in its DeviceInfo, in its order --------------------------

OPERATIONS: tuple[int, ...] = (
    0x1001, 0x1002, 0x1003, 0x1004, 0x1005, 0x1006, 0x1007, 0x1008, 0x1009, 0x100A, 0x100B, 0x100E,
    0x100F, 0x1013, 0x1014, 0x1015, 0x1016, 0x1017, 0x1018, 0x101B, 0x101C,
    0x9201, 0x9202, 0x9203, 0x9204, 0x9205, 0x9206, 0x9207, 0x9208, 0x9209, 0x920A,
    0x9210, 0x9211, 0x9212, 0x9213, 0x9214, 0x9215, 0x9216,
)  # fmt: skip
EVENTS: tuple[int, ...] = (0x4002, 0x4003, 0x4004, 0x4005, 0x4007, 0x400A, 0x400D, 0xC201, 0xC202)
PROPERTIES: tuple[int, ...] = (
    0x5002, 0x5003, 0x5004, 0x5005, 0x5007, 0x5008, 0x5009, 0x500A, 0x500C, 0x5011, 0x5013, 0x501A,
    0x501C, 0x501B, 0xD212, 0xD201, 0xD202, 0xD203, 0xD204, 0xD205, 0xD206, 0xD207, 0xD208, 0xD20A,
    0xD215, 0xD214, 0xD216, 0xD217, 0xD218, 0xD219,
)  # fmt: skip
MANUFACTURER = "Parrot S.A."
MODEL = "Sequoia"
FIRMWARE = "1.2.0"
VENDOR_EXTENSION_ID = 0x1B
VENDOR_EXTENSION_VERSION = 100
VENDOR_EXTENSION_DESC = "parrot.com: 1.0;"
STANDARD_VERSION = 100
FUNCTIONAL_MODE = 0
# Not in the libgphoto2 dump: what the camera writes.
CAPTURE_FORMATS = (ptp.ObjectFormat.EXIF_JPEG, ptp.ObjectFormat.TIFF)
IMAGE_FORMATS = (ptp.ObjectFormat.Association, ptp.ObjectFormat.EXIF_JPEG, ptp.ObjectFormat.TIFF)
DEFAULT_SERIAL = "PISIMULATED0000001"  # the real pattern is PIXXXXXXXXXX00nnnn

BANDS = ("RGB", "GRE", "RED", "REG", "NIR")
INTERNAL_STORAGE = 0x00010001
SD_STORAGE = 0x00020001
# Operations whose command is followed by a host-to-device data phase.
HOST_DATA_OPS = {
    ptp.OperationCode.SetDevicePropValue,
    ptp.OperationCode.SetGeotag,
    ptp.OperationCode.SendFirmwareUpdate,
}


# -- device properties: (code, datatype, writable, default, form, range-or-enum, description) ---------------

_U8, _U16, _U32, _STR = ptp.DataType.UINT8, ptp.DataType.UINT16, ptp.DataType.UINT32, ptp.DataType.STR
_NONE, _RANGE, _ENUM = ptp.FormFlag.NONE, ptp.FormFlag.RANGE, ptp.FormFlag.ENUM
PROPERTY_TABLE: tuple[tuple[int, int, bool, Any, int, Any, str], ...] = (
    (0x5002, _U16, False, 0, _ENUM, (0,), "FunctionalMode: 0 standard"),
    (0x5003, _STR, False, "4608x3456", _ENUM, ("4608x3456",), "ImageSize of the RGB camera"),
    (0x5004, _U8, False, 95, _NONE, None, "CompressionSetting: JPEG quality of the RGB image"),
    (0x5005, _U16, False, 2, _ENUM, (2,), "WhiteBalance: 2 automatic"),
    (0x5007, _U16, False, 220, _NONE, None, "FNumber x100: f/2.2"),
    (0x5008, _U32, False, 488, _NONE, None, "FocalLength in 0.01 mm: 4.88 mm RGB lens"),
    (0x5009, _U16, False, 0xFFFF, _NONE, None, "FocusDistance: fixed focus at infinity"),
    (0x500A, _U16, False, 1, _ENUM, (1,), "FocusMode: 1 manual (fixed)"),
    (0x500C, _U16, False, 2, _ENUM, (2,), "FlashMode: 2 off"),
    (0x5011, _STR, True, "", _NONE, None, "DateTime YYYYMMDDThhmmss (UTC): names the files"),
    (0x5013, _U16, True, 1, _ENUM, (1, 3, 0x8002, 0x8003),
     "StillCaptureMode: 1 single, 3 timelapse, 0x8002 every GPSInterval, 0x8003 OverlapRate"),
    (0x501A, _U32, True, 0, _NONE, None, "TimelapseNumber: 0 unlimited"),
    (0x501C, _U16, False, 1, _ENUM, (1,), "FocusMeteringMode"),
    (0x501B, _U32, True, 1000, _RANGE, (500, 3_600_000, 100), "TimelapseInterval in ms"),
    (0xD212, _U32, True, 500, _RANGE, (100, 100_000, 1), "GPSInterval in cm (StillCaptureMode 0x8002)"),
    (0xD201, _U32, True, 31, _RANGE, (1, 31, 1),
     "PhotoSensorEnableMask: bit0 RGB, bit1 green, bit2 red, bit3 red-edge, bit4 NIR"),
    (0xD202, _U32, True, 0, _ENUM, (0, 1), "PhotoSensorsKeepOn: 1 keeps the sensors powered"),
    (0xD203, _STR, False, "1280x960", _ENUM, ("1280x960",), "MultispectralImageSize"),
    (0xD204, _U32, False, 8, _ENUM, (8,), "MainBitDepth of the RGB image"),
    (0xD205, _U32, False, 16, _ENUM, (10, 16), "MultispectralBitDepth of the band TIFFs"),
    (0xD206, _U32, True, 0, _ENUM, (0, 1), "HeatingEnable"),
    (0xD207, _U32, True, 0, _ENUM, (0, 1), "WifiStatus: 1 access point on"),
    (0xD208, _STR, True, "Sequoia_0001", _NONE, None, "WifiSSID"),
    (0xD20A, _STR, True, "", _NONE, None, "WifiPassphrase"),
    (0xD215, _U32, True, 2, _ENUM, (1, 2), "MultisensorsExposureProgramMode: 1 manual, 2 auto"),
    (0xD214, _U32, True, 1000, _RANGE, (50, 100_000, 1), "MultisensorsExposureTime in us (manual mode)"),
    (0xD216, _U32, True, 100, _RANGE, (100, 3200, 1), "MultisensorsExposureIndex (ISO, manual mode)"),
    (0xD217, _U32, False, 2, _RANGE, (0, 3, 1), "MultisensorsIrradianceGain index of the sunshine sensor"),
    (0xD218, _U32, False, 100, _RANGE, (1, 1000, 1), "MultisensorsIrradianceIntegrationTime in ms"),
    (0xD219, _U32, True, 80, _RANGE, (1, 99, 1), "OverlapRate in percent (StillCaptureMode 0x8003)"),
)  # fmt: skip
PROPERTY_DESCRIPTIONS: dict[int, str] = {row[0]: row[6] for row in PROPERTY_TABLE}


def device_info(serial: str = DEFAULT_SERIAL, *, geotag: bool = False) -> ptp.DeviceInfo:
    """The DeviceInfo of the virtual camera (with SetGeotag 0x9400 only for ``geotag=True``)."""
    ops = OPERATIONS + ((ptp.OperationCode.SetGeotag,) if geotag else ())
    return ptp.DeviceInfo(
        standard_version=STANDARD_VERSION,
        vendor_extension_id=VENDOR_EXTENSION_ID,
        vendor_extension_version=VENDOR_EXTENSION_VERSION,
        vendor_extension_desc=VENDOR_EXTENSION_DESC,
        functional_mode=FUNCTIONAL_MODE,
        operations_supported=tuple(int(o) for o in ops),
        events_supported=EVENTS,
        device_properties_supported=PROPERTIES,
        capture_formats=tuple(int(f) for f in CAPTURE_FORMATS),
        image_formats=tuple(int(f) for f in IMAGE_FORMATS),
        manufacturer=MANUFACTURER,
        model=MODEL,
        device_version=FIRMWARE,
        serial_number=serial,
    )



def property_descs() -> dict[int, ptp.DevicePropDesc]:
    """A fresh camera's device properties, at their factory defaults."""
    return {
        code: ptp.DevicePropDesc(
            code, dtype, writable, default, default, form,
            rng if form == _RANGE else None, rng if form == _ENUM else None,
        )
        for code, dtype, writable, default, form, rng, _text in PROPERTY_TABLE
    }  # fmt: skip
