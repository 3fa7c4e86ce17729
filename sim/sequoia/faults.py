"""Fault injection on the virtual Sequoia, for the hardware-in-the-loop tests: each method arms a fault that
strikes the next transfers or commands (``tests/hil_mocks/sequoia.py`` names them for where they strike)."""

from __future__ import annotations

import device.ptp as ptp
from sim.sequoia.state import CameraState, Message


class FaultInjection(CameraState):
    """``unplug``/``replug``, ``stall``, ``busy``, ``store_full``, ``corrupt_next``, ``drop_next_event``,
    ``hang_next`` and ``inject``."""

    def unplug(self, *, after_in_bytes: int | None = None, on_operation: int | None = None) -> None:
        """Pull the cable now, or once ``after_in_bytes`` more bytes went to the host, or when the
        command ``on_operation`` arrives (then ``after_in_bytes`` counts from that command)."""
        with self._cond:
            if on_operation is not None:
                self._unplug_on = int(on_operation)
                self._unplug_after_armed = after_in_bytes
            elif after_in_bytes is not None:
                self._unplug_after = after_in_bytes
            else:
                self._disconnect()

    def replug(self) -> None:
        """Plug the cable back: a new USB address, no session; files and handles are kept. The camera
        boots again, so the next capture opens a new NNNNSET folder."""
        with self._cond:
            if self._connected:
                return
            self._connected = True
            self._address += 1
            self._reset_transport()
            for st in self.storages.values():
                st.set_folder = st.sub_folder = None
            self._cond.notify_all()

    @property
    def plugged(self) -> bool:
        return self._connected

    def stall(self, endpoint: int, *, on_operation: int | None = None) -> None:
        """Halt ``endpoint`` now (or when the command ``on_operation`` arrives) until the host clears it."""
        with self._cond:
            if on_operation is None:
                self._halted.add(endpoint)
            else:
                self._stall_on.append((int(on_operation), endpoint))
            self._cond.notify_all()

    def busy(self, n: int = 1, operation: int | None = ptp.OperationCode.InitiateCapture) -> None:
        """Answer DeviceBusy to the next ``n`` commands of ``operation`` (None: of any operation)."""
        with self._cond:
            self._busy.append((None if operation is None else int(operation), n))

    def store_full(self, *, event: bool = False) -> None:
        """Fill every storage. The next InitiateCapture answers StoreFull, or with ``event=True`` it is
        accepted and a StoreFull event with its transaction id comes instead of files."""
        with self._cond:
            if event:
                self._store_full_event = True
            else:
                for st in self.storages.values():
                    st.capacity = st.used

    def corrupt_next(self, kind: str = "header") -> None:
        """Garble the next container on bulk-IN: ``header`` (bad type), ``length`` (shorter than a
        header), ``tid`` (a transaction never sent) or ``truncate`` (data phase cut in half)."""
        if kind not in ("header", "length", "tid", "truncate"):
            raise ValueError(f"unknown corruption {kind!r}")
        with self._cond:
            self._corrupt.append(kind)

    def hang_next(self, n: int = 1) -> None:
        """Swallow the next ``n`` commands without any answer (a firmware that hangs mid-command)."""
        with self._cond:
            self._hang += n

    def inject(self, raw: bytes) -> None:
        """Queue raw bytes on bulk-IN, as one transfer (garbage, or a stale container)."""
        with self._cond:
            self._in.append(Message([memoryview(bytes(raw))], len(raw)))
            self._cond.notify_all()

    def drop_next_event(self, code: int | None = None) -> None:
        """Lose the next event (of ``code`` if given) instead of sending it."""
        with self._cond:
            self._drop.append(code)
