"""An optional physical Start/Stop key: a Linux input device (``/dev/input/eventN``) read without evdev.

The kernel hands out ``struct input_event`` records: ``struct timeval`` (two native longs), ``__u16 type``,
``__u16 code``, ``__s32 value`` (24 bytes on 64-bit Linux). A press of the configured key (``EV_KEY``,
value 1; auto-repeat 2 and release 0 ignored), debounced, calls ``on_press``. The device may come and go
(a USB keypad): the reader reopens it with back-off and never raises into the daemon.
"""

from __future__ import annotations

import contextlib
import errno
import logging
import os
import select
import struct
import threading
import time
from collections.abc import Callable

logger = logging.getLogger(__name__)

EVENT = struct.Struct("@llHHi")  # struct input_event with the native struct timeval
EV_KEY = 0x01
KEY_PRESS, KEY_RELEASE, KEY_REPEAT = 1, 0, 2

# linux/input-event-codes.h, the keys a Start/Stop button or keypad is likely to send
KEY_CODES: dict[str, int] = {
    "KEY_ESC": 1, "KEY_ENTER": 28, "KEY_SPACE": 57, "KEY_KPENTER": 96, "KEY_TAB": 15, "KEY_BACKSPACE": 14,
    **{f"KEY_{d}": 2 + i for i, d in enumerate("123456789")}, "KEY_0": 11,
    **{f"KEY_{c}": n for c, n in zip("QWERTYUIOP", range(16, 26), strict=True)},
    **{f"KEY_{c}": n for c, n in zip("ASDFGHJKL", range(30, 39), strict=True)},
    **{f"KEY_{c}": n for c, n in zip("ZXCVBNM", range(44, 51), strict=True)},
    **{f"KEY_F{i}": 58 + i for i in range(1, 11)}, "KEY_F11": 87, "KEY_F12": 88,
    "KEY_STOP": 128, "KEY_PLAYPAUSE": 164, "KEY_RECORD": 167, "KEY_PLAY": 207, "KEY_POWER": 116,
    "KEY_VOLUMEUP": 115, "KEY_VOLUMEDOWN": 114, "KEY_OK": 0x160, "KEY_SELECT": 0x161,
    **{f"BTN_{i}": 0x100 + i for i in range(10)}, "BTN_LEFT": 0x110, "BTN_RIGHT": 0x111,
    "BTN_TRIGGER": 0x120, "BTN_THUMB": 0x121, "BTN_SOUTH": 0x130, "BTN_EAST": 0x131,
}  # fmt: skip


def key_code(name: str) -> int:
    """``"KEY_ENTER"`` -> 28; a number (``"28"``, ``"0x1c"``) is taken as the code itself."""
    text = name.strip()
    if text.upper() in KEY_CODES:
        return KEY_CODES[text.upper()]
    try:
        code = int(text, 0)
    except ValueError:
        raise ValueError(f"unknown key {name!r}: use a KEY_/BTN_ name or the numeric code") from None
    if not 0 <= code <= 0x2FF:
        raise ValueError(f"key code {code} out of range")
    return code


def decode(data: bytes) -> list[tuple[float, int, int, int]]:
    """Whole ``input_event`` records in ``data`` -> (time s, type, code, value)."""
    out = []
    for off in range(0, len(data) - len(data) % EVENT.size, EVENT.size):
        sec, usec, etype, code, value = EVENT.unpack_from(data, off)
        out.append((sec + usec / 1e6, etype, code, value))
    return out


def encode(etype: int, code: int, value: int, when: float | None = None) -> bytes:
    """One ``input_event`` record (tests and tools feed a device or a FIFO with these)."""
    when = time.time() if when is None else when
    return EVENT.pack(int(when), int((when % 1) * 1e6), etype, code, value)


class Button:
    """A thread that calls ``on_press()`` for each debounced press of ``key`` on ``path``."""

    def __init__(
        self,
        path: str,
        on_press: Callable[[], object],
        *,
        key: int | str = "KEY_ENTER",
        debounce_s: float = 0.5,
        reopen_min_s: float = 0.5,
        reopen_max_s: float = 5.0,
        on_alive: Callable[[], object] | None = None,
    ) -> None:
        self.path = path
        self.code = key if isinstance(key, int) else key_code(key)
        self.on_press = on_press
        self.on_alive = on_alive  # called every turn of the loop (watchdog check-in)
        self.debounce_s = debounce_s
        self.reopen_min_s = reopen_min_s
        self.reopen_max_s = reopen_max_s
        self.presses = 0
        self.ignored = 0  # presses inside the debounce window
        self.opened = threading.Event()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._last_press = -1e9
        self._buf = b""

    def start(self) -> Button:
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, name=f"button:{self.path}", daemon=True)
            self._thread.start()
        return self

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
            self._thread = None

    def __enter__(self) -> Button:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def feed(self, data: bytes) -> int:
        """Decode bytes read from the device; returns the presses it triggered."""
        data = self._buf + data
        cut = len(data) - len(data) % EVENT.size
        self._buf = data[cut:]
        fired = 0
        for _, etype, code, value in decode(data[:cut]):
            if etype != EV_KEY or code != self.code or value != KEY_PRESS:
                continue
            now = time.monotonic()
            if now - self._last_press < self.debounce_s:
                self.ignored += 1
                continue
            self._last_press = now
            self.presses += 1
            fired += 1
            try:
                self.on_press()
            except Exception:  # the key must keep working whatever one press did
                logger.exception("button press handler failed")
        return fired

    def _alive(self) -> None:
        if self.on_alive is not None:
            self.on_alive()

    def _run(self) -> None:
        delay = self.reopen_min_s
        while not self._stop.is_set():
            self._alive()
            try:
                fd = os.open(self.path, os.O_RDONLY | os.O_NONBLOCK | os.O_CLOEXEC)
            except OSError as err:
                logger.debug("button %s not available (%s); retrying in %.1f s", self.path, err, delay)
                self._stop.wait(delay)
                delay = min(delay * 2, self.reopen_max_s)
                continue
            delay = self.reopen_min_s
            self.opened.set()
            logger.info("Start/Stop key %s (code %d) on %s", self.path, self.code, self.path)
            try:
                self._read(fd)
            finally:
                self.opened.clear()
                self._buf = b""
                with contextlib.suppress(OSError):
                    os.close(fd)

    def _read(self, fd: int) -> None:
        while not self._stop.is_set():
            self._alive()
            ready, _, _ = select.select([fd], [], [], 0.5)
            if not ready:
                continue
            try:
                data = os.read(fd, EVENT.size * 64)
            except BlockingIOError:
                continue
            except OSError as err:
                if err.errno == errno.EINTR:
                    continue
                logger.warning("button %s lost: %s", self.path, err)  # ENODEV: unplugged
                return
            if not data:
                return  # the writer went away (a FIFO) or the device closed: reopen
            self.feed(data)
