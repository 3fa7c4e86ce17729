"""The exception tree of the drivers: every failure of a device surfaces as a ``DeviceError``.

Bad arguments stay ``ValueError``; what the device or the wire did wrong is one of these.
"""

from __future__ import annotations


class DeviceError(Exception):
    """A device failed, vanished or answered something we cannot use.

    ``code`` is the PTP response code when the device answered one, else ``None``.
    """

    def __init__(self, message: str, *, code: int | None = None) -> None:
        super().__init__(message)
        self.code = code


class DeviceNotFound(DeviceError):
    """No device matched (vendor/product, class, serial number), or its backend is missing."""


class DeviceTimeout(DeviceError):
    """The device did not answer in time."""


class DeviceDisconnected(DeviceError):
    """The device went away (unplugged, powered down); a reopen may bring it back."""


class DeviceStalled(DeviceError):
    """An endpoint stalled: the pipes were cleared and the transaction was lost (safe to retry a read)."""


class ProtocolError(DeviceError):
    """Bytes that do not follow the protocol. ``offset`` is where decoding failed, when known."""

    def __init__(self, message: str, *, offset: int | None = None, code: int | None = None) -> None:
        super().__init__(message if offset is None else f"{message} (at byte {offset})", code=code)
        self.offset = offset


class OperationFailed(DeviceError):
    """The device answered an operation with a response code other than OK."""


class CameraBusy(OperationFailed):
    """The camera kept answering DeviceBusy."""


class StoreFull(OperationFailed):
    """The camera's storage is full: fatal for an acquisition."""


class Unsupported(OperationFailed):
    """The device does not support this operation (not in OperationsSupported, or answered so)."""


class GnssError(DeviceError):
    """A GNSS receiver that cannot be used (bad URL, port that never opens)."""
