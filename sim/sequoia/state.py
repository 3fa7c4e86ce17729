"""The virtual Sequoia's state: the records its parts keep (objects, storages, queued containers, pending
captures) and :class:`CameraState`, the attributes and hooks that the parts (``endpoints``, ``operations``,
``card``, ``faults``, ``camera``) share, so each part is typed on its own."""

from __future__ import annotations

import threading
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path
from typing import TYPE_CHECKING

import device.ptp as ptp
from sim.sequoia.descriptors import UsbLayout
from sim.sequoia.sources import FilesListener, ImageSource


@dataclass
class CardObject:
    handle: int
    storage_id: int
    parent: int
    fmt: int
    name: str
    data: bytes = b""
    captured: str = ""
    association: bool = False

    def info(self) -> ptp.ObjectInfo:
        return ptp.ObjectInfo(
            storage_id=self.storage_id,
            object_format=self.fmt,
            compressed_size=len(self.data),
            filename=self.name,
            parent_object=self.parent,
            association_type=ptp.AssociationType.GenericFolder if self.association else 0,
            capture_date=self.captured,
            modification_date=self.captured,
        )


@dataclass
class Storage:
    storage_id: int
    storage_type: int
    description: str
    capacity: int
    used: int = 0
    handles: list[int] = field(default_factory=list)
    dcim: int | None = None  # handle of DCIM
    set_folder: int | None = None  # handle of the current NNNNSET
    sub_folder: int | None = None  # handle of the current MMM under it
    sets: int = 0
    subs: int = 0
    counter: int = 0  # NNNN: restarts in each folder

    @property
    def free(self) -> int:
        return max(0, self.capacity - self.used)

    def info(self) -> ptp.StorageInfo:
        return ptp.StorageInfo(
            storage_type=self.storage_type,
            filesystem_type=ptp.FilesystemType.GenericHierarchical,
            access_capability=ptp.AccessCapability.ReadWrite,
            max_capacity=self.capacity,
            free_space_bytes=self.free,
            free_space_images=self.free // 16_000_000,
            description=self.description,
            volume_label="",
            storage_id=self.storage_id,
        )


@dataclass
class Message:
    """One container queued on bulk-IN, as segments (no copy of object data until the host reads it)."""

    segments: list[memoryview]
    total: int
    pos: int = 0

    def copy_into(self, dst: memoryview, n: int) -> None:
        done = 0
        skip = self.pos
        for seg in self.segments:
            if skip >= len(seg):
                skip -= len(seg)
                continue
            k = min(len(seg) - skip, n - done)
            dst[done : done + k] = seg[skip : skip + k]
            done += k
            skip = 0
            if done == n:
                break
        self.pos += n


@dataclass
class PendingCapture:
    tid: int
    storage: Storage
    when: datetime
    files: dict[str, bytes]
    due: float
    store_full: bool = False
    index: int = -1  # the image source's seq_index



class CameraState:
    """What the parts of :class:`~sim.sequoia.VirtualSequoia` share: set in its ``__init__``, guarded by
    ``_cond``. The hooks below are each implemented by one part and called by the others."""

    # configuration and identity
    image_source: ImageSource
    capture_latency_s: float
    usb_mb_per_s: float | None
    serial: str
    layout: UsbLayout
    folder_size: int
    sunshine_source: Callable[[datetime], Sequence[int]] | None
    files_listener: FilesListener | None
    info: ptp.DeviceInfo
    _info_bytes: bytes
    _raw: dict[tuple[int, int], bytes]
    _cond: threading.Condition
    _clock: tuple[datetime, float]
    # storages, objects, properties, sensors
    storages: dict[int, Storage]
    objects: dict[int, CardObject]
    _next_handle: int
    card_dir: Path | None
    _props: dict[int, ptp.DevicePropDesc]
    position: tuple[float, float, float]
    attitude: tuple[float, float, float]
    temperatures_mc: list[int]
    gyro_urad_s: tuple[int, int, int]
    accel_um_s2: tuple[int, int, int]
    magneto_nt: tuple[int, int, int]
    status_bits: int
    geotags: list[ptp.Geotag]
    commands: deque[tuple[int, int, tuple[int, ...]]]
    captures: int
    # transport
    _connected: bool
    _address: int
    _claimed: bool
    _session: int | None
    _out: bytearray
    _awaiting_data: tuple[int, int, tuple[int, ...]] | None
    _in: deque[Message]
    _events: deque[tuple[float, bytes]]
    _pending: list[PendingCapture]
    _halted: set[int]
    _in_ready_at: float
    _power_down: bool
    # armed faults
    _unplug_after: int | None
    _unplug_on: int | None
    _unplug_after_armed: int | None
    _stall_on: list[tuple[int, int]]
    _busy: list[tuple[int | None, int]]
    _store_full_event: bool
    _corrupt: deque[str]
    _drop: deque[int | None]
    _hang: int

    if TYPE_CHECKING:  # the hooks, for the type checker only: each part implements its own

        def now(self) -> datetime: ...
        def _advance(self) -> None: ...
        def _on_container(self, raw: bytes) -> None: ...
        def _queue_in(self, *segments: bytes | memoryview) -> None: ...
        def _queue_event(self, code: int, tid: int, *params: int, due: float | None = None) -> None: ...
        def _disconnect(self) -> None: ...
        def _reset_transport(self) -> None: ...
        def _next_due_in(self) -> float: ...
        def _path(self, obj: CardObject) -> str: ...
        def _select(self, storage_id: int, fmt: int, parent: int) -> list[int] | int: ...
        def _remove(self, handle: int) -> None: ...
        def _add_object(self, st: Storage, parent: int, fmt: int, name: str, blob: bytes, date: str, *,
                        persist: bool = True) -> CardObject: ...
        def _folder_for_capture(self, st: Storage, tid: int) -> int: ...
