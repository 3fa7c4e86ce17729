"""The trigger policy against simulated tracks, event by event (no clock, no sleeping)."""

from __future__ import annotations

import math
import random

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from capture.trigger import (
    LocalFrame,
    TrackPoint,
    Trigger,
    TriggerPolicy,
    default_spacing_m,
    footprint_m,
)


def drive(policy: TriggerPolicy, position, t_end: float, *, rate_hz: float = 10.0, noise_m: float = 0.0,
          lost=lambda t: False, seed: int = 1, lag_s: float = 0.0) -> list[tuple[float, Trigger]]:
    """Run the policy as the daemon does: wake at next_check or at the next fix, poll, fire at once."""
    rng = random.Random(seed)
    fired: list[tuple[float, Trigger]] = []
    next_fix = 0.0
    now = 0.0
    idle_spins = 0
    while now < t_end:
        wake = policy.next_check(now)
        assert wake >= now
        idle_spins = idle_spins + 1 if wake == now and next_fix > now else 0
        assert idle_spins < 3, f"policy spins at t={now}"
        if next_fix <= wake:
            now = next_fix
            next_fix += 1.0 / rate_hz
            if lost(now):
                policy.update(TrackPoint(now, None, None))
            else:
                x, y, v = position(now)
                policy.update(TrackPoint(now, x + rng.gauss(0, noise_m), y + rng.gauss(0, noise_m), v))
        else:
            now = wake
        trig = policy.poll(now)
        if trig is not None:
            now += rng.uniform(0, lag_s)  # a busy host: the camera is triggered a little late
            policy.fired(now, trig)
            fired.append((now, trig))
    return fired


def straight(speed: float):
    return lambda t: (speed * t, 0.0, speed)


def test_default_spacing_from_overlap_and_fov() -> None:
    assert footprint_m(1.5) == pytest.approx(2 * 1.5 * math.tan(math.radians(63.9 / 2)))
    assert footprint_m(1.5) == pytest.approx(1.870, abs=1e-3)
    assert default_spacing_m(0.8, 1.5) == pytest.approx(0.374, abs=1e-3)
    assert default_spacing_m(0.9, 1.5, fov_deg=50.7) == pytest.approx(0.1 * 2 * 1.5 * math.tan(math.radians(25.35)))
    with pytest.raises(ValueError):
        default_spacing_m(1.0, 1.5)
    with pytest.raises(ValueError):
        footprint_m(-1)


@pytest.mark.parametrize("speed", [0.5, 1.0, 1.5, 2.5])
def test_spacing_is_held_between_fixes(speed: float) -> None:
    policy = TriggerPolicy(0.5, min_interval_s=0.1)
    fired = drive(policy, straight(speed), 100.0 / speed)
    xs = [speed * t for t, _ in fired]
    gaps = [b - a for a, b in zip(xs, xs[1:], strict=False)]
    assert len(fired) == pytest.approx(100 / 0.5 + 1, abs=1)
    assert max(abs(g - 0.5) for g in gaps) < 0.005  # dead-reckoned, not quantised to the 10 Hz fixes
    assert all(t.reason == "distance" for _, t in fired)


def test_varying_speed_and_rtk_noise() -> None:
    # 1 -> 1.5 m/s and back, 2 cm noise: spacing error stays a few cm
    def pos(t: float):
        v = 1.25 + 0.25 * math.sin(t / 10)
        x = 1.25 * t - 2.5 * (math.cos(t / 10) - 1)
        return x, 0.0, v
    policy = TriggerPolicy(0.5, min_interval_s=0.1)
    fired = drive(policy, pos, 80.0, noise_m=0.02)
    xs = [pos(t)[0] for t, _ in fired]
    errs = sorted(abs(b - a - 0.5) for a, b in zip(xs, xs[1:], strict=False))
    assert errs[int(0.95 * len(errs))] < 0.06


def test_no_trigger_at_standstill_even_with_jitter() -> None:
    policy = TriggerPolicy(0.5, min_interval_s=0.1)
    fired = drive(policy, lambda t: (3.0, 4.0, 0.0), 60.0, noise_m=0.03)
    assert fired == []
    # a receiver without speed: jitter-derived speeds are small, still nothing
    policy = TriggerPolicy(0.5, min_interval_s=0.1)
    fired = drive(policy, lambda t: (3.0, 4.0, None), 60.0, noise_m=0.005)
    assert fired == []
    assert policy.counts.standstill_polls > 0


def test_stop_and_go() -> None:
    def pos(t: float):
        if t < 10:
            return t, 0.0, 1.0
        if t < 30:
            return 10.0, 0.0, 0.0
        return 10 + (t - 30), 0.0, 1.0
    policy = TriggerPolicy(0.5, min_interval_s=0.1)
    fired = drive(policy, pos, 40.0)
    assert not [t for t, _ in fired if 10.2 < t < 30.0]
    assert len(fired) == pytest.approx(41, abs=1)


def test_time_fallback_while_fix_lost() -> None:
    policy = TriggerPolicy(0.5, min_interval_s=0.1, fallback_interval_s=1.0, fix_timeout_s=0.5)
    fired = drive(policy, straight(1.0), 30.0, lost=lambda t: 10.0 <= t < 20.0)
    during = [(t, trig) for t, trig in fired if 10.6 < t < 20.0]
    assert during and all(trig.reason == "time" for _, trig in during)
    # fallback interval from the last speed: 0.5 m / 1 m/s = 0.5 s
    gaps = [b[0] - a[0] for a, b in zip(during, during[1:], strict=False)]
    assert all(g == pytest.approx(0.5, abs=0.01) for g in gaps)
    assert policy.counts.fix_lost == 1 and policy.counts.time == len(during)
    after = [trig for t, trig in fired if t > 20.5]
    assert after and all(trig.reason == "distance" for trig in after)


def test_fallback_uses_its_interval_without_speed_and_never_at_rest() -> None:
    policy = TriggerPolicy(0.5, min_interval_s=0.1, fallback_interval_s=0.8)
    fired = drive(policy, straight(1.0), 10.0, lost=lambda t: True)
    gaps = [b[0] - a[0] for a, b in zip(fired, fired[1:], strict=False)]
    assert fired and all(g == pytest.approx(0.8, abs=0.01) for g in gaps)
    policy = TriggerPolicy(0.5, min_interval_s=0.1)
    fired = drive(policy, lambda t: (0.0, 0.0, 0.0), 20.0, lost=lambda t: t > 5)
    assert fired == []


def test_min_interval_clamps_and_counts() -> None:
    policy = TriggerPolicy(0.5, min_interval_s=0.5)
    fired = drive(policy, straight(2.0), 20.0)  # wants 0.25 s, camera sustains 0.5 s
    gaps = [b[0] - a[0] for a, b in zip(fired, fired[1:], strict=False)]
    assert min(gaps) >= 0.5 - 1e-9
    assert policy.counts.clamped >= len(fired) - 2


def test_invalid_arguments() -> None:
    with pytest.raises(ValueError):
        TriggerPolicy(0.0)


def test_local_frame_metres() -> None:
    frame = LocalFrame(46.78, 6.64)
    x, y = frame.to_local(46.78 + 1e-5, 6.64 + 1e-5)
    assert y == pytest.approx(1.112, abs=0.002) and x == pytest.approx(0.762, abs=0.002)


@settings(max_examples=40, deadline=None)
@given(
    speeds=st.lists(st.floats(0.0, 3.0), min_size=1, max_size=6),
    lost_from=st.floats(0, 20),
    lost_for=st.floats(0, 5),
    rate=st.sampled_from([1.0, 5.0, 10.0, 20.0]),
    min_interval=st.floats(0.0, 1.0),
)
def test_never_spins_never_too_fast(speeds, lost_from, lost_for, rate, min_interval) -> None:
    seg = 20.0 / len(speeds)

    def pos(t: float):
        i = min(int(t // seg), len(speeds) - 1)
        x = sum(v * seg for v in speeds[:i]) + speeds[i] * (t - i * seg)
        return x, 0.0, speeds[i]
    policy = TriggerPolicy(0.5, min_interval_s=min_interval)
    fired = drive(policy, pos, 20.0, rate_hz=rate, lost=lambda t: lost_from <= t < lost_from + lost_for)
    times = [t for t, _ in fired]
    assert all(b - a >= min_interval - 1e-6 for a, b in zip(times, times[1:], strict=False))


def test_late_triggers_do_not_accumulate() -> None:
    # up to 30 ms late at 5 m/s (15 cm): the count over 100 m stays exact, the mean spacing too
    policy = TriggerPolicy(0.5, min_interval_s=0.05)
    fired = drive(policy, straight(5.0), 20.0, rate_hz=40, lag_s=0.03)
    xs = [5.0 * t for t, _ in fired]
    assert len(fired) == 201
    assert (xs[-1] - xs[0]) / (len(xs) - 1) == pytest.approx(0.5, abs=0.002)
    # more than half a spacing late (a stall): the grid restarts there instead of firing twice at once
    policy = TriggerPolicy(0.5, min_interval_s=0.0)
    policy.update(TrackPoint(0.0, 0.0, 0.0, 1.0))
    first = policy.poll(0.0)
    assert first is not None
    policy.fired(0.0, first)
    policy.update(TrackPoint(0.1, 0.1, 0.0, 1.0))
    policy.update(TrackPoint(0.8, 0.8, 0.0, 1.0))
    late = policy.poll(0.8)
    assert late is not None
    policy.fired(0.8, late)  # 30 cm late
    assert policy.poll(1.25) is None  # not 1.0: the grid restarted at 0.8 m
    assert policy.poll(1.3) is not None


def test_metric_position_jitter_does_not_add_distance() -> None:
    """A metric receiver's positions jitter by decimetres per epoch; its Doppler speed does not. At
    0.3 m/s, 30 cm of white noise summed as travel would trigger several times too often."""
    policy = TriggerPolicy(spacing_m=0.5, min_interval_s=0.1, fallback_interval_s=1.0, standstill_mps=0.05)
    fired = drive(policy, straight(0.3), 60.0, noise_m=0.3)
    assert abs(len(fired) - 0.3 * 60.0 / 0.5) <= 1
