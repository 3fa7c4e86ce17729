"""The evdev Start/Stop key: real input_event bytes through a FIFO standing in for /dev/input/eventN."""

from __future__ import annotations

import os
import queue
import threading
from pathlib import Path

import pytest

from capture.button import EV_KEY, EVENT, Button, decode, encode, key_code

EV_SYN = 0


def test_record_layout_and_codes() -> None:
    assert EVENT.size in (16, 24)  # 32-bit or 64-bit longs in struct timeval
    rec = encode(EV_KEY, 28, 1, when=12.5)
    assert decode(rec + rec[:5]) == [(12.5, EV_KEY, 28, 1)]  # a trailing partial record is kept for later
    assert key_code("KEY_ENTER") == 28 and key_code("key_space") == 57 and key_code("0x1c") == 28
    assert key_code("BTN_0") == 0x100
    with pytest.raises(ValueError, match="unknown key"):
        key_code("KEY_NOPE")


def test_press_debounce_and_partial_records() -> None:
    presses: list[int] = []
    b = Button("/nonexistent", lambda: presses.append(1), key="KEY_SPACE", debounce_s=10)
    stream = (
        encode(EV_KEY, 57, 1) + encode(EV_SYN, 0, 0) + encode(EV_KEY, 57, 2) + encode(EV_KEY, 57, 0)
        + encode(EV_KEY, 28, 1)  # another key
        + encode(EV_KEY, 57, 1)  # inside the debounce window
    )  # fmt: skip
    for i in range(0, len(stream), 7):  # bytes arrive in odd pieces
        b.feed(stream[i : i + 7])
    assert presses == [1] and b.presses == 1 and b.ignored == 1


def test_reader_thread_survives_device_going_away(tmp_path: Path) -> None:
    fifo = tmp_path / "event0"
    os.mkfifo(fifo)
    got: queue.Queue[int] = queue.Queue()
    alive = threading.Event()

    def raising() -> None:
        got.put(1)
        raise RuntimeError("handler bug")  # must not kill the reader

    with Button(str(fifo), raising, key="KEY_ENTER", debounce_s=0, reopen_min_s=0.05, on_alive=alive.set):
        for _ in range(2):  # a writer comes, presses, leaves (EOF): the reader reopens
            fd = os.open(fifo, os.O_WRONLY)
            os.write(fd, encode(EV_KEY, 28, 1) + encode(EV_KEY, 28, 0))
            assert got.get(timeout=5) == 1
            os.close(fd)
        assert alive.is_set()
