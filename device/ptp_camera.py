"""A PTP still camera over one ``PtpUsb`` transport: the session, identity, storages and objects, device
properties, the camera clock, and resumable, verified downloads. ``device.sequoia.Sequoia`` builds the
Parrot Sequoia on it (capture, sensors, vendor operations, URLs)."""

from __future__ import annotations

import hashlib
import logging
import os
from collections.abc import Callable
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path
from typing import IO, Any, Self

import usb.core

from device import ptp
from device.errors import DeviceError, DeviceStalled, DeviceTimeout, ProtocolError, Unsupported
from device.usb import PtpUsb

logger = logging.getLogger(__name__)

DEFAULT_CHUNK = 1 << 20
ALL_STORAGES = 0xFFFFFFFF

Progress = Callable[[int, int], None]


@dataclass(frozen=True)
class Download:
    path: Path
    size: int
    sha256: str
    resumed_from: int = 0


class PtpCamera:
    """A camera over one ``PtpUsb`` transport; a session is opened on construction."""

    def __init__(
        self, transport: PtpUsb | usb.core.Device, *, session_id: int = 1, chunk_size: int = DEFAULT_CHUNK
    ) -> None:
        if chunk_size < 512:
            raise ValueError("chunk_size must be at least 512 bytes")
        if isinstance(transport, usb.core.Device):  # a pyusb device found by the caller
            transport = PtpUsb(transport, read_size=chunk_size + 512)
        self._t = transport
        self.chunk_size = chunk_size
        self._closed = False
        self._info: ptp.DeviceInfo | None = None
        self._objects: dict[int, ptp.ObjectInfo] = {}
        self._props: dict[int, ptp.DevicePropDesc] = {}
        try:
            self._info = self._read_device_info()
            transport.open_session(session_id)
        except BaseException:
            transport.close()
            raise
        logger.info(
            "%s %s firmware %s serial %s",
            self._info.manufacturer,
            self._info.model,
            self._info.device_version,
            self._info.serial_number,
        )

    def close(self) -> None:
        """Close the session and release the camera. Safe to call twice."""
        if self._closed:
            return
        self._closed = True
        self._t.close()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def transport(self) -> PtpUsb:
        return self._t

    @property
    def connected(self) -> bool:
        return self._t.connected

    def reconnect(self, timeout_s: float = 10.0) -> None:
        """After an unplug: wait for the camera, reopen the session and restore the settings.

        Object handles are only valid within a session by the PTP standard, so cached object infos are
        dropped; find files again by name (``find_object``) if handles may have changed.
        """
        self._t.reopen(timeout_s)
        self._after_reconnect()

    def reset(self) -> None:
        """PTP Device Reset (a wedged session), then the settings are restored."""
        self._t.reset()
        self._after_reconnect()

    def _after_reconnect(self) -> None:
        self._objects.clear()
        self._info = self._read_device_info()

    # -- identity and storage

    def _read_device_info(self) -> ptp.DeviceInfo:
        resp = self._t.transaction(ptp.OperationCode.GetDeviceInfo)
        return ptp.DeviceInfo.decode(resp.data or b"")

    def device_info(self) -> ptp.DeviceInfo:
        if self._info is None:
            self._info = self._read_device_info()
        return self._info

    def _require(self, op: int) -> None:
        if not self.device_info().supports(op):
            raise Unsupported(
                f"{ptp.code_name(op)} is not in this camera's OperationsSupported "
                f"(firmware {self.device_info().device_version})"
            )

    def storages(self) -> list[ptp.StorageInfo]:
        ids = ptp.unpack_array(
            self._t.transaction(ptp.OperationCode.GetStorageIDs).data or b"", "I", "StorageIDs"
        )
        out = []
        for sid in ids:
            if sid & 0xFFFF == 0:
                continue  # PTP: a storage id with a zero low half is an empty slot
            resp = self._t.transaction(ptp.OperationCode.GetStorageInfo, (sid,))
            out.append(ptp.StorageInfo.decode(resp.data or b"", storage_id=sid))
        return out

    def object_handles(
        self, storage_id: int = ALL_STORAGES, object_format: int = 0, parent: int = 0
    ) -> list[int]:
        resp = self._t.transaction(ptp.OperationCode.GetObjectHandles, (storage_id, object_format, parent))
        return list(ptp.unpack_array(resp.data or b"", "I", "ObjectHandles"))

    def object_info(self, handle: int) -> ptp.ObjectInfo:
        info = self._objects.get(handle)
        if info is None:
            resp = self._retry_read(ptp.OperationCode.GetObjectInfo, (handle,))
            info = ptp.ObjectInfo.decode(resp.data or b"", handle=handle)
            self._objects[handle] = info
        return info

    def find_object(self, filename: str) -> ptp.ObjectInfo | None:
        """The object of that file name, searching every storage (slow on a full card: one call per file)."""
        for handle in self.object_handles():
            info = self.object_info(handle)
            if info.filename == filename:
                return info
        return None

    def _retry_read(self, op: int, params: tuple[int, ...] = (), retries: int = 2) -> Any:
        """A read-only transaction, retried after a stall or a garbled answer (it changes nothing)."""
        for attempt in range(retries + 1):
            try:
                return self._t.transaction(op, params)
            except (DeviceStalled, ProtocolError) as err:
                if attempt == retries:
                    raise
                logger.warning("%s failed (%s); retrying", ptp.code_name(op), err)
                if attempt:
                    self.reset()  # twice in a row: reset the device's PTP state before the last try
        raise AssertionError("unreachable")

    # -- properties

    def property_desc(self, code: int) -> ptp.DevicePropDesc:
        desc = self._props.get(code)
        if desc is None:
            resp = self._retry_read(ptp.OperationCode.GetDevicePropDesc, (code,))
            desc = ptp.DevicePropDesc.decode(resp.data or b"")
            self._props[code] = desc
        return desc

    def get_property(self, code: int) -> Any:
        datatype = self.property_desc(code).datatype
        resp = self._retry_read(ptp.OperationCode.GetDevicePropValue, (code,))
        return ptp.Reader(resp.data or b"", what=f"property {ptp.code_name(code)}").value(datatype)

    def set_property(self, code: int, value: Any) -> None:
        desc = self.property_desc(code)
        if not desc.writable:
            raise ValueError(f"property {ptp.code_name(code)} is read-only")
        payload = ptp.pack_value(desc.datatype, value)
        self._t.transaction(ptp.OperationCode.SetDevicePropValue, (code,), data=payload)

    def set_datetime(self, dt: datetime) -> None:
        """DateTime 0x5011 from an aware datetime (we set the camera to UTC, from GNSS time)."""
        self.set_property(ptp.PropertyCode.DateTime, ptp.format_datetime(dt))

    def camera_datetime(self) -> datetime | None:
        return ptp.parse_datetime(self.get_property(ptp.PropertyCode.DateTime))

    def next_event(self, timeout_s: float | None) -> ptp.Event | None:
        return self._t.next_event(timeout_s)

    # -- download

    def download(
        self,
        handle: int,
        dest: Path | str,
        offset: int | None = None,
        progress: Progress | None = None,
        *,
        expected_sha256: str | None = None,
        retries: int = 3,
        verify: bool = True,
    ) -> Download:
        """Copy one object to ``dest`` through ``dest.part`` in GetPartialObject chunks.

        ``offset=None`` resumes from what ``dest.part`` already holds (after checking its tail against the
        camera); an int restarts there (0: from scratch). The file is renamed to ``dest`` only once its
        size matches ObjectInfo and the sha256 of the bytes on disk equals that of the bytes received
        (and ``expected_sha256`` when given). A disconnect leaves ``dest.part`` for a later call.
        ``progress(done_bytes, total_bytes)`` is called after each chunk.
        """
        dest = Path(dest)
        part = dest.with_name(dest.name + ".part")
        info = self.object_info(handle)
        if info.is_folder:
            raise ValueError(f"object {handle} is a folder ({info.filename})")
        size = info.compressed_size
        dest.parent.mkdir(parents=True, exist_ok=True)
        have = part.stat().st_size if part.exists() else 0
        start = have if offset is None else offset
        if start < 0 or start > have:
            raise ValueError(f"cannot resume at {start}: {part} holds {have} bytes")
        if start > size:
            logger.warning("%s holds %d bytes, more than the object's %d: starting over", part, have, size)
            start = 0
        partial = self._require_partial()
        if not partial:
            start = 0
        with open(part, "r+b" if part.exists() else "w+b") as f:
            f.truncate(start)
            if start:
                start = self._check_resume(handle, f, start)
            digest = _hash_prefix(f, start)
            f.seek(start)
            if partial:
                digest = self._fetch_chunks(handle, f, digest, start, size, progress, retries)
            else:
                self._fetch_whole(handle, f, digest, size, progress)
            f.flush()
            os.fsync(f.fileno())
        return self._finish(part, dest, size, digest.hexdigest(), expected_sha256, verify, start)

    def _require_partial(self) -> bool:
        if self.device_info().supports(ptp.OperationCode.GetPartialObject):
            return True
        self._require(ptp.OperationCode.GetObject)
        return False

    def _check_resume(self, handle: int, f: IO[bytes], start: int) -> int:
        """Compare the tail of the .part with the camera's bytes: a stale .part of another file restarts."""
        window = min(start, 64 * 1024)
        f.seek(start - window)
        ours = f.read(window)
        resp = self._retry_read(ptp.OperationCode.GetPartialObject, (handle, start - window, window))
        if resp.data != ours:
            logger.warning("%s does not match the camera's bytes before %d: starting over", f.name, start)
            f.truncate(0)
            return 0
        return start

    def _fetch_chunks(
        self,
        handle: int,
        f: IO[bytes],
        digest: Any,
        pos: int,
        size: int,
        progress: Progress | None,
        retries: int,
    ) -> Any:
        """Fetch [pos, size) chunk by chunk; returns the running sha256 (replaced when a chunk is retried)."""
        while pos < size:
            n = min(self.chunk_size, size - pos)
            before = digest.copy()
            for attempt in range(retries + 1):
                try:
                    self._fetch_chunk(handle, f, digest, pos, n)
                    break
                except (DeviceStalled, ProtocolError, DeviceTimeout) as err:
                    f.seek(pos)
                    f.truncate(pos)
                    digest = before.copy()
                    if attempt == retries:
                        raise
                    logger.warning("chunk at %d of object %d failed (%s); retrying", pos, handle, err)
                    if attempt:
                        self.reset()  # twice in a row: reset the device's PTP state before retrying
                except BaseException:
                    f.seek(pos)
                    f.truncate(pos)  # only whole, answered chunks stay in the .part
                    raise
            pos += n
            if progress is not None:
                progress(pos, size)
        return digest

    def _fetch_chunk(self, handle: int, f: IO[bytes], digest: Any, pos: int, n: int) -> None:
        sink = _FileSink(f, digest)
        resp = self._t.transaction(ptp.OperationCode.GetPartialObject, (handle, pos, n), sink=sink)
        sent = resp.params[0] if resp.params else sink.received
        if sink.received != n or sent != sink.received:
            raise ProtocolError(
                f"GetPartialObject({handle}, {pos}, {n}): {sink.received} bytes arrived, the camera says {sent}"
            )

    def _fetch_whole(
        self, handle: int, f: IO[bytes], digest: Any, size: int, progress: Progress | None
    ) -> None:
        sink = _FileSink(f, digest, progress, size)
        self._t.transaction(
            ptp.OperationCode.GetObject, (handle,), sink=sink, timeout_s=max(self._t.timeout_s, 30)
        )
        if sink.received != size:
            raise ProtocolError(f"GetObject({handle}): {sink.received} bytes, ObjectInfo says {size}")

    def _finish(
        self,
        part: Path,
        dest: Path,
        size: int,
        sha: str,
        expected: str | None,
        verify: bool,
        resumed_from: int,
    ) -> Download:
        on_disk = part.stat().st_size
        if on_disk != size:
            raise ProtocolError(f"{part}: {on_disk} bytes on disk, the camera says {size}")
        if verify:
            with open(part, "rb") as f:
                disk_sha = _hash_prefix(f, size).hexdigest()
            if disk_sha != sha:
                part.unlink()
                raise DeviceError(f"{part}: bytes on disk differ from the bytes received (removed)")
        if expected is not None and expected.lower() != sha:
            part.unlink()
            raise ProtocolError(f"{dest.name}: sha256 {sha} differs from the expected {expected} (removed)")
        os.replace(part, dest)
        _fsync_dir(dest.parent)
        return Download(dest, size, sha, resumed_from)


class _FileSink:
    """A data phase straight into the file and the running sha256, counted (and reported to ``progress``)."""

    def __init__(self, f: IO[bytes], digest: Any, progress: Progress | None = None, size: int = 0) -> None:
        self.f, self.digest, self.progress, self.size = f, digest, progress, size
        self.received = 0

    def __call__(self, view: memoryview) -> None:
        self.f.write(view)
        self.digest.update(view)
        self.received += len(view)
        if self.progress is not None:
            self.progress(self.received, self.size)


def _hash_prefix(f: IO[bytes], n: int) -> Any:
    digest = hashlib.sha256()
    f.seek(0)
    left = n
    buf = bytearray(1 << 20)
    view = memoryview(buf)
    while left > 0:
        got = f.readinto(view[: min(len(buf), left)])  # type: ignore[attr-defined]
        if not got:
            raise ProtocolError(f"{getattr(f, 'name', 'file')}: shorter than {n} bytes")
        digest.update(view[:got])
        left -= got
    return digest


def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)

