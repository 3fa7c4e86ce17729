"""PTP codes: container types, operations, responses, events, properties, data types, object formats,
storage kinds and the Parrot status bits, with ``code_name`` for logs and errors."""

from __future__ import annotations

from enum import IntEnum, IntFlag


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

