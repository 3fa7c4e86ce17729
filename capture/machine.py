"""The capture daemon's states and the machine that moves between them.

::

    idle -> starting -> recording -> finishing -> idle
              |            |            |
              +-> error <--+------------+          error -> idle (stop) | starting (start)
    recording/finishing -> idle only on shutdown: the acquisition is then marked interrupted

These are the daemon's states, not an acquisition's (``logbook.acquisitions.AcquisitionState``).
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from enum import StrEnum

from logbook.times import utc_iso

logger = logging.getLogger(__name__)


class State(StrEnum):
    IDLE = "idle"
    STARTING = "starting"
    RECORDING = "recording"
    FINISHING = "finishing"
    ERROR = "error"


TRANSITIONS: dict[State, frozenset[State]] = {
    State.IDLE: frozenset({State.STARTING}),
    State.STARTING: frozenset({State.RECORDING, State.ERROR, State.IDLE}),
    State.RECORDING: frozenset({State.FINISHING, State.ERROR, State.IDLE}),
    State.FINISHING: frozenset({State.IDLE, State.ERROR}),
    State.ERROR: frozenset({State.IDLE, State.STARTING}),
}


class CaptureError(Exception):
    """The daemon cannot do what was asked (no camera, disk full, wrong state)."""


class TransitionError(CaptureError):
    """A state change the machine does not allow."""


@dataclass(frozen=True)
class Transition:
    old: State
    new: State
    message: str
    at_mono: float
    at_wall: str


class StateMachine:
    """The daemon's state; ``to()`` checks the transition and tells ``on_change`` (logbook, systemd)."""

    def __init__(self, on_change: Callable[[Transition], object] | None = None) -> None:
        self.state = State.IDLE
        self.message = ""
        self.since_mono = time.monotonic()
        self.history: deque[Transition] = deque(maxlen=200)
        self.on_change = on_change
        self._cond = threading.Condition(threading.RLock())

    def to(self, new: State, message: str = "") -> Transition:
        with self._cond:
            if new not in TRANSITIONS[self.state]:
                raise TransitionError(f"no transition {self.state} -> {new}")
            tr = Transition(self.state, new, message, time.monotonic(), utc_iso())
            logger.info("state %s -> %s%s", tr.old, tr.new, f": {message}" if message else "")
            if self.on_change is not None:
                try:
                    self.on_change(tr)  # queued before anyone can see the new state: events stay in order
                except Exception:
                    logger.exception("state change not recorded")
            self.state, self.message, self.since_mono = new, message, tr.at_mono
            self.history.append(tr)
            self._cond.notify_all()
        return tr

    def wait_for(self, states: set[State], timeout: float | None = None) -> bool:
        with self._cond:
            return self._cond.wait_for(lambda: self.state in states, timeout)
