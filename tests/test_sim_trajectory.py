"""The tractor's pass: speed profile with stops, bounded accelerations, camera geometry, trigger spacing."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sim.trajectory import DT, DriveParams, plan_drive
from sim.world import WorldParams, generate_world


@pytest.fixture(scope="module")
def world():
    return generate_world(WorldParams(seed=1, rows=2, length_m=30))


def test_speed_profile_starts_at_rest_stops_and_ends_at_rest(world) -> None:
    tr = plan_drive(world, "1", DriveParams(seed=3, stops=2, cruise_mps=1.5))
    assert tr.v[0] == 0.0 and tr.v[-1] == 0.0
    assert len(tr.stops_at) == 2
    for a, b in tr.stops_at:
        assert 2.0 - 1e-6 <= b - a <= 5.0 + 1e-6
        i = int(round((a + b) / 2 / DT))
        assert tr.v[i] == 0.0
    acc = np.diff(tr.v) / DT
    assert acc.max() <= 0.35 + 1e-6  # accelerates gently
    assert np.percentile(-acc, 99.9) <= 1.2 * 0.6 + 1e-6 and -acc.min() < 2.5  # brakes, jerk at standstill
    assert 1.2 < tr.v.max() < 1.5 * 1.2 and tr.duration > 30 / 1.5
    assert np.all(np.diff(tr.s) >= 0)


def test_camera_looks_sideways_and_down_at_the_row_from_1_5_m(world) -> None:
    tr = plan_drive(world, "2", DriveParams(seed=4))
    row = world.row("2")
    for t in np.linspace(2, tr.duration - 2, 25):
        c, R = tr.pose(float(t))
        assert np.allclose(R @ R.T, np.eye(3), atol=1e-9) and np.isclose(np.linalg.det(R), 1.0)
        lateral = float(np.dot(c[:2] - row.start, row.normal))
        assert abs(abs(lateral) - 1.5) < 0.12
        assert abs(c[2] - float(world.ground_height(c[0], c[1])) - 1.1) < 0.06
        z = R[2]  # optical axis in the world
        toward = -np.sign(lateral) * row.normal
        horiz = z[:2] / np.linalg.norm(z[:2])
        assert math.degrees(math.acos(np.clip(np.dot(horiz, toward), -1, 1))) < 6.0
        # 15 deg on the tractor, which rolls with the 6 % slope and the relief of this plot
        assert 9.0 < -math.degrees(math.asin(z[2])) < 21.0
        assert R[1, 2] < -0.9  # image y points down


def test_vibration_is_small_but_present(world) -> None:
    tr = plan_drive(world, "1", DriveParams(seed=5))
    angles = []
    for t in np.arange(5.0, 6.0, 0.02):
        _, r0 = tr.pose(float(t))
        _, r1 = tr.pose(float(t) + 0.02)
        angles.append(math.degrees(math.acos(np.clip((np.trace(r1 @ r0.T) - 1) / 2, -1, 1))))
    assert 0.01 < max(angles) < 1.0


def test_triggers_every_spacing_along_the_travelled_path(world) -> None:
    for reverse in (False, True):
        tr = plan_drive(world, "1", DriveParams(seed=6, stops=1, reverse=reverse))
        times = tr.trigger_times(0.5, -0.5, 30.5)
        assert 63 <= len(times) <= 64  # 31 m, both ends included
        d = np.array([tr.distance(t) for t in times])
        assert np.allclose(np.diff(d), 0.5, atol=2e-3)
        assert np.all(np.diff(times) > 0.2)  # never two captures while standing
        along = np.array([float(np.dot(tr.mount(t)[:2] - tr.row.start, tr.row.direction)) for t in times])
        if reverse:
            along = tr.row.length - along
        assert abs(along[0] + 0.5) < 0.02 and abs(along[-1] - 30.5) < 0.3
    with pytest.raises(ValueError):
        tr.trigger_times(0.0, 0, 1)


def test_seeded_and_validated(world) -> None:
    a = plan_drive(world, "1", DriveParams(seed=8))
    b = plan_drive(world, "1", DriveParams(seed=8))
    c = plan_drive(world, "1", DriveParams(seed=9))
    assert np.array_equal(a.s, b.s) and not np.array_equal(a.s, c.s)
    with pytest.raises(ValueError):
        plan_drive(world, "1", DriveParams(cruise_mps=0.0))
    with pytest.raises(ValueError):
        plan_drive(world, "1", DriveParams(side=0))
