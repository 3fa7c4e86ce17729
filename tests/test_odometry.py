"""Along-row spacing from the odometry: the warp that undoes SfM's scale drift on metre-grade passes."""

from __future__ import annotations

import json

import numpy as np
import pytest

from processing.odometry import AlongTrackWarp, along_track_warp


def _row(n: int = 61, spacing: float = 0.5, heading_deg: float = 35.0) -> tuple[np.ndarray, np.ndarray]:
    d = np.array([np.sin(np.radians(heading_deg)), np.cos(np.radians(heading_deg)), 0.0])
    s = spacing * np.arange(n)
    lateral = np.array([-d[1], d[0], 0.0]) * 0.03 * np.sin(s / 4.0)[:, None]  # a little steering
    return s[:, None] * d + lateral + np.array([10.0, -4.0, 1.1]), d


def test_warp_undoes_a_slow_drift_along_the_row() -> None:
    rng = np.random.default_rng(3)
    truth, d = _row()
    s = (truth - truth[0]) @ d
    drift = 0.07 * np.sin(np.pi * s / s[-1] * 1.5)  # model cameras up to 7 cm ahead/behind, as measured
    model = truth + drift[:, None] * d
    travelled = np.linalg.norm(np.diff(truth[:, :2], axis=0), axis=1) + rng.normal(0, 0.004, len(truth) - 1)
    travelled[[20, 41]] = np.nan  # GNSS dropouts: those steps keep the model's length
    warp = along_track_warp(model, travelled)
    assert warp is not None
    before = (model - truth) @ d
    after = (warp.apply(model) - truth) @ d
    before, after = before - before.mean(), after - after.mean()  # the GNSS fit owns the row's place
    assert np.abs(before).max() > 0.06
    assert np.abs(after).max() < 0.02 and np.abs(after).max() < np.abs(before).max() / 3
    assert abs(float(warp.shift_m.mean())) < 1e-9
    moved = warp.apply(model) - model
    assert np.abs(moved - np.outer(moved @ warp.direction, warp.direction)).max() < 1e-12  # only along the row
    assert abs(float(warp.direction @ d)) > 0.999


def test_no_warp_for_a_pass_that_does_not_go_forward() -> None:
    truth, _ = _row(n=20)
    back_and_forth = np.concatenate([truth[:10], truth[9::-1]])
    assert along_track_warp(back_and_forth, np.full(19, 0.5)) is None
    assert along_track_warp(truth[:4], np.full(3, 0.5)) is None  # too few cameras
    assert along_track_warp(truth, np.full(5, 0.5)) is None  # steps do not match the cameras
    jittery = np.full(19, 0.5)
    jittery[5:9] = 1.5  # odometry from metre-grade positions: 4 m too much over 10 m
    assert along_track_warp(truth, jittery) is None


def test_the_warp_travels_as_json() -> None:
    truth, _ = _row(n=12)
    travelled = np.full(11, 0.5)
    travelled[5] = 0.6  # one step 10 cm longer than the model's
    warp = along_track_warp(truth, travelled, smooth_m=0.2)
    assert warp is not None
    again = AlongTrackWarp.from_json(json.loads(json.dumps(warp.to_json())))
    moved = (again.apply(truth) - truth) @ warp.direction
    assert np.allclose(again.apply(truth), warp.apply(truth))
    assert moved[8] - moved[3] == pytest.approx(0.1, abs=0.01)  # the long step is now in the positions
    above = truth + np.array([0.2, -0.1, 0.6])
    assert np.abs(again.undo(again.apply(above)) - above).max() < 1e-5  # the reflectance stage goes back


def test_rtk_positions_set_the_spacing_a_model_drifted_from() -> None:
    """A model whose cameras drift +-4 cm along the row from RTK positions good to 1 cm (as measured on a
    demo's reference pass): the prior warp puts them back to about a centimetre (its 1 m smoothing)."""
    from processing.stages.georef import Prior, Similarity, prior_warp

    rng = np.random.default_rng(7)
    n = 31
    along = np.linspace(0.0, 15.0, n)
    direction = np.array([0.9, 0.43, 0.0]) / np.linalg.norm([0.9, 0.43, 0.0])
    truth = along[:, None] * direction + [0.0, 0.0, 1.0]
    drift = 0.04 * np.sin(2 * np.pi * along / 7.0)  # metres along the row
    model = truth + drift[:, None] * direction
    names = [f"IMG_{k:04d}.JPG" for k in range(n)]
    priors = {nm: Prior(tuple(p + rng.normal(0, 0.01, 3) * [1, 1, 0]), 0.02, 0.03) for nm, p in zip(names, truth, strict=True)}
    warp = prior_warp(names, dict(zip(names, model, strict=True)), priors, Similarity(1.0, np.eye(3), np.zeros(3)))
    assert warp is not None
    before = np.abs((model - truth) @ direction)
    after = np.abs((warp.apply(model) - truth) @ direction)
    assert before.max() > 0.035 and np.median(after) < 0.4 * np.median(before) and after.max() < 0.025
    assert prior_warp(names[:2], dict(zip(names, model, strict=True)), priors, Similarity(1.0, np.eye(3), np.zeros(3))) is None
