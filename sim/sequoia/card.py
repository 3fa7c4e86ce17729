"""The virtual Sequoia's storages: objects, the DCIM/NNNNSET/MMM folders, and the card on disk (``card_dir``,
``internal/`` and ``sd/`` under it) that outlives the process as a real camera's memory and SD card do."""

from __future__ import annotations

import contextlib
import os
from datetime import UTC, datetime
from pathlib import Path

import device.ptp as ptp
from sim.sequoia.identity import INTERNAL_STORAGE, SD_STORAGE
from sim.sequoia.state import CameraState, CardObject, Storage

R = ptp.ResponseCode
_CARD_FOLDERS = {INTERNAL_STORAGE: "internal", SD_STORAGE: "sd"}  # under ``card_dir``


class CardStore(CameraState):
    """Objects and folders on the storages, mirrored on disk when ``card_dir`` is set."""

    # -- inspection

    def files(self) -> list[tuple[str, int]]:
        """(path, size) of every file, in creation order."""
        with self._cond:
            return [(self._path(o), len(o.data)) for o in self.objects.values() if not o.association]

    def file_bytes(self, name: str) -> bytes:
        with self._cond:
            for o in self.objects.values():
                if o.name == name:
                    return o.data
        raise KeyError(name)

    def _path(self, obj: CardObject) -> str:
        parts = [obj.name]
        parent = obj.parent
        while parent and parent in self.objects:
            parts.append(self.objects[parent].name)
            parent = self.objects[parent].parent
        return "/".join(reversed(parts))

    def _select(self, storage_id: int, fmt: int, parent: int) -> list[int] | int:
        if storage_id != 0xFFFFFFFF and storage_id not in self.storages:
            return R.InvalidStorageID
        if parent not in (0, 0xFFFFFFFF) and parent not in self.objects:
            return R.InvalidParentObject
        out = []
        for h, o in self.objects.items():
            if storage_id != 0xFFFFFFFF and o.storage_id != storage_id:
                continue
            if fmt and o.fmt != fmt:
                continue
            if parent == 0xFFFFFFFF and o.parent != 0:
                continue
            if parent not in (0, 0xFFFFFFFF) and o.parent != parent:
                continue
            out.append(h)
        return out

    def _remove(self, handle: int) -> None:
        o = self.objects.get(handle)
        if o is None:
            return
        for child in [h for h, c in self.objects.items() if c.parent == handle]:
            self._remove(child)  # children first, while their paths on the card are whole
        if self.card_dir is not None:
            path = self._on_card(o)
            if o.association:
                with contextlib.suppress(OSError):
                    path.rmdir()
            else:
                path.unlink(missing_ok=True)
        del self.objects[handle]
        st = self.storages[o.storage_id]
        st.used -= len(o.data)
        st.handles.remove(handle)
        for attr in ("dcim", "set_folder", "sub_folder"):
            if getattr(st, attr) == handle:
                setattr(st, attr, None)

    def _add_object(self, st: Storage, parent: int, fmt: int, name: str, blob: bytes, date: str, *,
                    persist: bool = True) -> CardObject:
        obj = CardObject(
            self._next_handle,
            st.storage_id,
            parent,
            fmt,
            name,
            blob,
            date,
            fmt == ptp.ObjectFormat.Association,
        )
        self._next_handle += 1
        self.objects[obj.handle] = obj
        st.handles.append(obj.handle)
        st.used += len(blob)
        if self.card_dir is not None and persist:
            self._write_card(obj)
        return obj

    # -- the card on disk (``card_dir``)

    def _on_card(self, obj: CardObject) -> Path:
        assert self.card_dir is not None
        return self.card_dir / _CARD_FOLDERS[obj.storage_id] / self._path(obj)

    def _write_card(self, obj: CardObject) -> None:
        path = self._on_card(obj)
        if obj.association:
            path.mkdir(parents=True, exist_ok=True)
            return
        tmp = path.with_name(path.name + ".tmp")
        tmp.write_bytes(obj.data)
        os.replace(tmp, path)  # a file is on the card whole or not at all

    def _load_card(self, card: Path) -> None:
        """The files a previous run left under ``card``: objects with new handles (PTP handles last one
        session), folders before their files; the next capture opens a new NNNNSET, as after a boot."""
        for storage_id, folder in _CARD_FOLDERS.items():
            st = self.storages.get(storage_id)
            root = card / folder
            if st is None or not root.is_dir():
                continue
            parents = {root: 0}
            for path in sorted(root.rglob("*")):
                if path.name.endswith(".tmp"):
                    path.unlink()  # torn by the cut: the camera never finished writing it
                    continue
                stamp = datetime.fromtimestamp(path.stat().st_mtime, UTC)
                parent = parents[path.parent]
                if path.is_dir():
                    obj = self._add_object(st, parent, ptp.ObjectFormat.Association, path.name, b"",
                                           ptp.format_datetime(stamp), persist=False)  # fmt: skip
                    parents[path] = obj.handle
                    if path.parent == root and path.name == "DCIM":
                        st.dcim = obj.handle
                    elif path.parent.name == "DCIM" and path.name[:4].isdigit():
                        st.sets = max(st.sets, int(path.name[:4]) + 1)
                    continue
                fmt = ptp.ObjectFormat.EXIF_JPEG if path.suffix.upper() == ".JPG" else ptp.ObjectFormat.TIFF
                self._add_object(st, parent, fmt, path.name, path.read_bytes(), ptp.format_datetime(stamp),
                                 persist=False)  # fmt: skip

    def _folder_for_capture(self, st: Storage, tid: int) -> int:
        """DCIM/NNNNSET/MMM: a set per boot, a sub-folder every ``folder_size`` captures (NNNN restarts)."""
        date = ptp.format_datetime(self.now())
        assoc = ptp.ObjectFormat.Association
        if st.dcim is None:
            st.dcim = self._add_object(st, 0, assoc, "DCIM", b"", date).handle
            self._queue_event(ptp.EventCode.ObjectAdded, tid, st.dcim)
        if st.set_folder is None:
            st.set_folder = self._add_object(st, st.dcim, assoc, f"{st.sets:04d}SET", b"", date).handle
            st.sets += 1
            st.subs = 0
            st.sub_folder = None
            self._queue_event(ptp.EventCode.ObjectAdded, tid, st.set_folder)
        if st.sub_folder is None or st.counter >= self.folder_size:
            st.sub_folder = self._add_object(st, st.set_folder, assoc, f"{st.subs:03d}", b"", date).handle
            st.subs += 1
            st.counter = 0
            self._queue_event(ptp.EventCode.ObjectAdded, tid, st.sub_folder)
        return st.sub_folder
