"""When to trigger the camera: a pure policy over the GNSS track and the monotonic clock.

Rules, in order:
- Distance: a capture every ``spacing_m`` metres travelled along the track (the receiver's speed
  integrated over time where it reports one, else the distance between fixes). Between fixes (10 Hz at best,
  15 cm apart at 1.5 m/s) the distance is dead-reckoned from the last fix's speed, so the trigger falls at
  the right place, not at the next fix after it. Trigger positions lie on a grid (start + k * spacing): a
  trigger that fired late (a busy host, a slow capture) does not push the later ones, so the count over a
  row stays right; one more than half a spacing late restarts the grid where it fired.
- Standstill: below ``standstill_mps`` no distance accumulates (GNSS jitter at rest is not travel) and
  nothing fires.
- Time fallback: while the fix is lost (no valid fix for ``fix_timeout_s``), a capture every
  ``D / last speed`` seconds, clamped to ``[min_interval_s, fallback_interval_s]``
  (``fallback_interval_s`` when no speed was known); the last known speed before the loss decides
  standstill too, since nothing newer is known.
- Minimum interval: never two triggers closer than ``min_interval_s`` (what the camera sustains); a trigger
  held back by it is counted as ``clamped``: the spacing stretched because the vehicle is too fast.

The policy owns no thread and no clock: callers feed :class:`TrackPoint` values and ask :meth:`poll` with
``time.monotonic()`` values, so the same code runs against a real receiver, a time-scaled simulation and a
unit test.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field

# Parrot Sequoia RGB (4608x3456, 4.88 mm lens): 63.9 deg horizontal x 50.7 deg vertical. The camera is
# mounted with its long image axis along the row, so the horizontal figure sets the along-track footprint.
# (The four band cameras see a little less, 61.9 x 48.5 deg: overlap for them is a few percent lower.)
SEQUOIA_RGB_HFOV_DEG = 63.9
SEQUOIA_RGB_VFOV_DEG = 50.7
EARTH_RADIUS_M = 6_371_008.8
_EPS = 1e-9  # float slack so a poll at the predicted time fires (no spinning)


def footprint_m(distance_to_row_m: float, fov_deg: float = SEQUOIA_RGB_HFOV_DEG) -> float:
    """Along-track width of the image at the row: ``2 d tan(fov/2)``."""
    if distance_to_row_m <= 0 or not 0 < fov_deg < 180:
        raise ValueError("distance to row must be > 0 and the field of view within (0, 180) degrees")
    return 2.0 * distance_to_row_m * math.tan(math.radians(fov_deg) / 2.0)


def default_spacing_m(overlap: float, distance_to_row_m: float, fov_deg: float = SEQUOIA_RGB_HFOV_DEG) -> float:
    """Metres between captures for the wanted forward ``overlap`` (0..1) at the row's distance.

    With the defaults (80 % overlap, 1.5 m to the row, 63.9 deg): footprint 1.870 m, spacing 0.374 m.
    """
    if not 0 <= overlap < 1:
        raise ValueError("overlap must be in [0, 1)")
    return (1.0 - overlap) * footprint_m(distance_to_row_m, fov_deg)


class LocalFrame:
    """WGS84 to local east/north metres around a first point (equirectangular; < 1 mm error over a row)."""

    def __init__(self, lat0: float, lon0: float) -> None:
        self.lat0 = lat0
        self.lon0 = lon0
        self._kx = math.radians(1.0) * EARTH_RADIUS_M * math.cos(math.radians(lat0))
        self._ky = math.radians(1.0) * EARTH_RADIUS_M

    def to_local(self, lat: float, lon: float) -> tuple[float, float]:
        return (lon - self.lon0) * self._kx, (lat - self.lat0) * self._ky


@dataclass(frozen=True)
class TrackPoint:
    """One GNSS epoch as the policy sees it: received at ``mono``, position in local metres."""

    mono: float
    x: float | None
    y: float | None
    speed_mps: float | None = None  # from the receiver (RMC/VTG); estimated from positions when None

    @property
    def valid(self) -> bool:
        return self.x is not None and self.y is not None


@dataclass(frozen=True)
class Trigger:
    """A trigger that is due: ``reason`` "distance" or "time", at estimated along-track ``distance_m``."""

    due_mono: float
    reason: str
    distance_m: float


@dataclass
class TriggerCounts:
    distance: int = 0
    time: int = 0
    clamped: int = 0  # triggers held back by min_interval_s (vehicle faster than spacing / min interval)
    standstill_polls: int = 0  # polls that found the vehicle at rest
    fix_lost: int = 0  # transitions into fix-lost

    def as_dict(self) -> dict[str, int]:
        return dict(self.__dict__)


@dataclass
class TriggerPolicy:
    spacing_m: float
    min_interval_s: float = 0.5
    fallback_interval_s: float = 1.0
    standstill_mps: float = 0.15
    fix_timeout_s: float = 0.5
    max_extrapolation_s: float = 0.5  # dead-reckon at most this long past the last fix
    speed_window_s: float = 0.5  # baseline of the position-derived speed (receivers without RMC/VTG)
    counts: TriggerCounts = field(default_factory=TriggerCounts)

    def __post_init__(self) -> None:
        if self.spacing_m <= 0 or self.min_interval_s < 0 or self.fallback_interval_s <= 0:
            raise ValueError("spacing and fallback interval must be > 0, min interval >= 0")
        self._last: TrackPoint | None = None  # last valid point
        self._s = 0.0  # along-track metres at the last valid point
        self._v = 0.0  # speed at the last valid point
        self._s_next: float | None = None  # along-track metres of the next distance trigger (None: at once)
        self._t_fired: float | None = None
        self._lost = False
        self._clamped_pending = False
        self._window: deque[TrackPoint] = deque()

    def _windowed_speed(self, p: TrackPoint) -> float:
        # speed over ~speed_window_s, not fix to fix: 5 mm of jitter at 10 Hz reads as 0.1 m/s otherwise
        old = next((q for q in self._window if p.mono - q.mono <= self.speed_window_s * 1.5), None)
        if old is None or p.mono <= old.mono:
            return 0.0
        assert old.x is not None and old.y is not None and p.x is not None and p.y is not None
        return math.hypot(p.x - old.x, p.y - old.y) / (p.mono - old.mono)

    # -- inputs ---------------------------------------------------------------------------------------
    def update(self, p: TrackPoint) -> None:
        """Feed one epoch (valid or not) in arrival order."""
        if not p.valid:
            return
        assert p.x is not None and p.y is not None
        last = self._last
        if last is None:
            self._v = p.speed_mps or 0.0
        else:
            dt = p.mono - last.mono
            if dt <= 0:
                return  # out of order or duplicate
            assert last.x is not None and last.y is not None
            step = math.hypot(p.x - last.x, p.y - last.y)
            speed = p.speed_mps if p.speed_mps is not None else self._windowed_speed(p)
            if dt > self.fix_timeout_s:
                # after a loss the gap's travel is unknown in detail; count the straight line if moving
                moving = step / dt >= self.standstill_mps
            else:
                moving = speed >= self.standstill_mps
            if moving:
                # the receiver's Doppler speed is far steadier than its position differences (a metric
                # receiver's positions jitter by centimetres to decimetres per epoch): integrate it
                self._s += speed * dt if p.speed_mps is not None and dt <= self.fix_timeout_s else step
            self._v = speed
        self._last = p
        self._window.append(p)
        while len(self._window) > 2 and p.mono - self._window[1].mono >= self.speed_window_s:
            self._window.popleft()
        if self._lost:
            self._lost = False

    def fired(self, at_mono: float, trigger: Trigger | None = None) -> None:
        """Record that the camera was triggered at ``at_mono`` (the host's trigger time)."""
        reason = trigger.reason if trigger else "manual"
        if reason == "distance":
            self.counts.distance += 1
        elif reason == "time":
            self.counts.time += 1
        if self._clamped_pending:
            self.counts.clamped += 1
            self._clamped_pending = False
        s = self.distance_at(at_mono)
        if reason == "distance" and self._s_next is not None and s - self._s_next < 0.5 * self.spacing_m:
            self._s_next += self.spacing_m  # on the grid: a late trigger does not push every later one
        else:
            self._s_next = s + self.spacing_m  # first, time, manual, or over half a spacing late: restart here
        self._t_fired = at_mono

    # -- queries --------------------------------------------------------------------------------------
    def distance_at(self, now: float) -> float:
        """Along-track metres travelled by ``now`` (dead-reckoned past the last fix)."""
        if self._last is None:
            return 0.0
        dt = min(max(now - self._last.mono, 0.0), self.max_extrapolation_s)
        v = self._v if self._v >= self.standstill_mps else 0.0
        return self._s + v * dt

    def fix_lost(self, now: float) -> bool:
        lost = self._last is None or now - self._last.mono > self.fix_timeout_s
        if lost and not self._lost and self._last is not None:
            self._lost = True
            self.counts.fix_lost += 1
        return lost

    def speed_mps(self) -> float:
        return self._v

    def fallback_interval(self) -> float:
        v = self._v
        if self._last is None or v < self.standstill_mps:
            return self.fallback_interval_s
        return min(max(self.spacing_m / v, self.min_interval_s), self.fallback_interval_s)

    def poll(self, now: float) -> Trigger | None:
        """The trigger due at ``now``, or None."""
        if self._t_fired is not None and now - self._t_fired < self.min_interval_s - _EPS:
            if self._due_ignoring_interval(now):
                self._clamped_pending = True
            return None
        return self._due_ignoring_interval(now)

    def next_check(self, now: float) -> float:
        """When to poll next if no new fix arrives (a new fix is a reason to poll anyway).

        Never earlier than ``now``; where :meth:`poll` would say None at the returned time, the time is a
        state change (min interval over, fix declared lost), so a caller looping on it never spins.
        """
        horizon = now + 0.25  # keep the caller's loop alive (watchdog) whatever happens
        last = self._last
        if self.fix_lost(now):
            if last is not None and self._v < self.standstill_mps:
                return horizon
            if self._t_fired is None:
                return now
            due = max(self._t_fired + self.fallback_interval(), self._t_fired + self.min_interval_s)
            return min(max(due, now), horizon)
        assert last is not None
        timeout_at = last.mono + self.fix_timeout_s + 1e-6
        if self._v < self.standstill_mps:
            return min(max(timeout_at, now), horizon)
        if self._s_next is None:
            return now
        remaining = self._s_next - self._s
        due = last.mono + max(remaining, 0.0) / self._v
        if due > last.mono + self.max_extrapolation_s:
            due = timeout_at  # out of dead-reckoning reach: wait for the next fix or the loss
        if self._t_fired is not None:
            due = max(due, self._t_fired + self.min_interval_s)
        return min(max(due, now), horizon)

    def _due_ignoring_interval(self, now: float) -> Trigger | None:
        if self.fix_lost(now):
            if self._last is not None and self._v < self.standstill_mps:
                self.counts.standstill_polls += 1
                return None  # at rest when the fix went: nothing suggests it moved
            if self._t_fired is None:
                return Trigger(now, "time", self.distance_at(now))
            due = self._t_fired + self.fallback_interval()
            if now >= due - _EPS:
                return Trigger(min(due, now), "time", self.distance_at(now))
            return None
        if self._v < self.standstill_mps:
            self.counts.standstill_polls += 1
            return None
        s = self.distance_at(now)
        if self._s_next is None:
            return Trigger(now, "distance", s)  # first capture as soon as the vehicle moves
        if s >= self._s_next - _EPS:
            return Trigger(self._crossing(now), "distance", s)
        return None

    def _crossing(self, now: float) -> float:
        """When the track reached the next trigger position (the due time; ``now`` minus it is lateness)."""
        last = self._last
        if last is None or self._s_next is None or self._v <= 0:
            return now
        t = last.mono + (self._s_next - self._s) / self._v
        return min(max(t, last.mono if self._s_next >= self._s else t), now)
