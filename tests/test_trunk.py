"""The trunk cylinder (processing.trunk), its radius from the masks (processing.trunk_views), a stock's position,
their truth counterparts (recon_eval.truth_trunk, truth_position) and the logbook columns."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import sqlite_utils

from logbook import MIGRATIONS, migrate
from processing.recon_eval import TruthStock, truth_position, truth_trunk
from processing.stages.stocks import make_stocks
from processing.trunk import fit_cylinder, fit_trunk, stock_position
from processing.trunk_views import MaskViews, trunk_radii
from processing.twoview import View

LANE = np.array([0.0, 1.0, 0.0])  # the camera looks from +y


def arc(rng: np.random.Generator, r: float, deg: float, *, n: int = 500, noise: float = 0.002,
        tilt: tuple[float, float] = (0.0, 0.0), outliers: float = 0.0, centre: tuple[float, float] = (0.3, -0.1)) -> np.ndarray:
    """Points on the part of a cylinder (axis through ``centre`` at z = 0.15) facing +y, over ``deg`` degrees."""
    a = np.radians(rng.uniform(-deg / 2, deg / 2, n)) + np.pi / 2
    z = rng.uniform(0.05, 0.25, n)
    c = np.asarray(centre) + np.outer(z - 0.15, tilt)
    P = np.column_stack([c[:, 0] + r * np.cos(a), c[:, 1] + r * np.sin(a), z])
    P[:, :2] += rng.normal(0.0, noise, (n, 2))
    m = int(outliers * n)
    P[:m, :2] += rng.uniform(-0.06, 0.06, (m, 2))  # leaves, grass, a neighbour's arm
    return P


@pytest.mark.parametrize("r", [0.012, 0.03, 0.05])
def test_full_and_partial_arcs_give_diameter_and_axis(r: float) -> None:
    rng = np.random.default_rng(int(r * 1000))
    for deg in (360.0, 160.0, 130.0):
        fit = fit_cylinder(arc(rng, r, deg), LANE)
        assert fit is not None, deg
        assert abs(2 * fit.radius - 2 * r) < 0.003, (deg, fit.radius)
        assert np.linalg.norm(fit.axis_at(0.15)[:2] - [0.3, -0.1]) < 0.004, deg


def test_tilted_axis_is_followed() -> None:
    fit = fit_cylinder(arc(np.random.default_rng(3), 0.04, 150.0, tilt=(0.15, -0.05)), LANE)
    assert fit is not None
    assert fit.tilt == pytest.approx([0.15, -0.05], abs=0.03)
    assert np.linalg.norm(fit.axis_at(0.25)[:2] - [0.315, -0.105]) < 0.004


def test_outliers_do_not_move_the_fit() -> None:
    rng = np.random.default_rng(4)
    fit = fit_cylinder(arc(rng, 0.04, 140.0, noise=0.0015, outliers=0.15), LANE)
    assert fit is not None
    assert abs(fit.radius - 0.04) < 0.002 and fit.inliers < 500 * 0.95
    plain = np.linalg.norm(arc(rng, 0.04, 140.0, outliers=0.15)[:, :2].mean(axis=0) - [0.3, -0.1])
    assert np.linalg.norm(fit.axis_at(0.15)[:2] - [0.3, -0.1]) < 0.004 < plain  # a centroid sits on the front


def test_no_cylinder_from_a_flat_arc_or_too_few_points() -> None:
    rng = np.random.default_rng(5)
    assert fit_cylinder(arc(rng, 0.05, 160.0, n=20), LANE) is None
    assert fit_cylinder(arc(rng, 0.05, 80.0), LANE) is None  # too little of the round to tell its radius
    assert fit_cylinder(arc(rng, 0.05, 160.0, noise=0.012), LANE) is None  # not a clean trunk
    flat = rng.uniform(-0.05, 0.05, (300, 3))
    flat[:, 1] = rng.normal(0.0, 0.0005, 300)  # a board, not a trunk
    flat[:, 2] += 0.15
    assert fit_cylinder(flat, LANE) is None  # never a trunk's radius


def test_trunk_band_and_truth_measure_the_same_place() -> None:
    rng = np.random.default_rng(6)
    foot = 0.02
    line = np.array([[0.3, -0.1, foot - 0.05], [0.32, -0.1, foot + 0.6]])  # leaning along x, 2 cm over 65 cm
    radii = np.array([0.045, 0.035])
    truth = TruthStock(1, "normal", "1", np.array([0.3, -0.1, foot]), [(line, radii)])
    # points on that truth trunk's front, from the soil to its head
    z = rng.uniform(foot, foot + 0.6, 4000)
    a = np.radians(rng.uniform(-75, 75, len(z))) + np.pi / 2
    f = (z - line[0, 2]) / (line[1, 2] - line[0, 2])
    c = line[0, :2] + np.outer(f, line[1, :2] - line[0, :2])
    r = radii[0] + f * (radii[1] - radii[0])
    P = np.column_stack([c[:, 0] + r * np.cos(a), c[:, 1] + r * np.sin(a), z])
    P[:, :2] += rng.normal(0.0, 0.0015, (len(z), 2))
    fit = fit_trunk(P, foot, 0.6, towards=LANE)
    assert fit is not None and fit.band_m == [0.08, 0.3]
    axis, diameter = truth_trunk(truth, fit.height_m, (fit.band_m[0], fit.band_m[1]))
    assert axis[2] == pytest.approx(foot + fit.height_m)
    assert abs(fit.diameter_m - diameter) < 0.002
    assert np.linalg.norm(np.asarray(fit.axis_point) - axis) < 0.003


def test_stocks_carry_trunk_axis_and_diameter() -> None:
    rng = np.random.default_rng(7)
    pts = []
    for x, r in ((0.0, 0.03), (1.0, 0.045), (2.0, 0.02)):
        z = rng.uniform(0.0, 0.6, 3000)
        a = np.radians(rng.uniform(-80, 80, len(z))) - np.pi / 2  # seen from -y: the camera track
        pts.append(np.column_stack([x + r * np.cos(a), 1.0 + r * np.sin(a), z]))
    track = np.column_stack([np.linspace(-1.0, 3.0, 10), np.zeros(10), np.full(10, 0.8)])
    stocks, *_ = make_stocks(np.concatenate(pts), track=track)
    assert [s.diameter_m for s in stocks] == pytest.approx([0.06, 0.09, 0.04], abs=0.002)
    for s in stocks:
        assert s.trunk is not None and s.trunk["axis_point"][1] == pytest.approx(1.0, abs=0.002)
        assert s.centroid[1] < 0.99  # the centroid of the seen front leans towards the lane


def test_migrations_add_the_diameter_and_position_columns_to_an_old_logbook() -> None:
    db = sqlite_utils.Database(memory=True)
    names = [name for name, _ in MIGRATIONS]
    first = names.index("0004_trunk_diameter")
    assert names[first:first + 2] == ["0004_trunk_diameter", "0005_position_from"]
    db.table("_migrations").create({"id": int, "name": str, "applied_at": str}, pk="id")
    for name, fn in MIGRATIONS[:first]:  # a logbook written before these migrations
        fn(db)
        db.table("_migrations").insert({"name": name, "applied_at": "2026-06-01T00:00:00+00:00"})
    db.table("stock_observations").insert({"acquisition_id": 1, "stock_id": 1, "status": "matched"})
    assert "diameter_m" not in db.table("stock_observations").columns_dict
    assert migrate(db)[:2] == ["0004_trunk_diameter", "0005_position_from"]
    cols = db.table("stock_observations").columns_dict
    assert cols["diameter_m"] is float and cols["position_from"] is str
    assert [(r["diameter_m"], r["position_from"]) for r in db.table("stock_observations").rows] == [(None, None)]
    assert migrate(db) == []


# -- a stock's position ---------------------------------------------------------------------------------
def test_position_of_a_front_arc_is_its_axis_not_its_front() -> None:
    rng = np.random.default_rng(8)
    P = arc(rng, 0.045, 150.0, n=2000)  # the front half only, as the lane sees it; axis (0.3, -0.1)
    P[:, 2] += 0.05  # foot at z = 0: the band 0.08-0.30 m
    fit = fit_trunk(P, 0.0, 0.8, towards=LANE)
    pos = stock_position(P, 0.0, 0.8, LANE, fit, P.mean(axis=0))
    assert pos.source == "axis" and pos.height_m == pytest.approx(0.19)
    assert np.linalg.norm(np.asarray(pos.xyz[:2]) - [0.3, -0.1]) < 0.003
    assert pos.xyz[2] == pytest.approx(0.19)
    assert P[:, 1].mean() - (-0.1) > 0.6 * 0.045  # where a centroid would put it: towards the lane


def test_position_without_a_cylinder_falls_back_to_the_silhouette_then_the_centroid() -> None:
    rng = np.random.default_rng(9)
    P = arc(rng, 0.045, 100.0, n=2000)  # too flat an arc for a radius
    P[:, 2] += 0.05
    assert fit_trunk(P, 0.0, 0.8, towards=LANE) is None
    pos = stock_position(P, 0.0, 0.8, LANE, None, P.mean(axis=0))
    assert pos.source == "silhouette" and pos.height_m == pytest.approx(0.19)
    off = np.linalg.norm(np.asarray(pos.xyz[:2]) - [0.3, -0.1])
    assert off < 0.5 * np.linalg.norm(P[:, :2].mean(axis=0) - [0.3, -0.1])  # the outline's middle, pushed back
    measured = stock_position(P, 0.0, 0.8, LANE, None, P.mean(axis=0), radius=0.045)  # the masks' radius
    assert measured.source == "silhouette"
    assert np.linalg.norm(np.asarray(measured.xyz[:2]) - [0.3, -0.1]) < min(off, 0.006)
    high = P + [0.0, 0.0, 1.0]  # no points in the trunk's band
    pos = stock_position(high, 0.0, 0.8, LANE, None, high.mean(axis=0))
    assert pos.source == "centroid" and pos.height_m is None and pos.xyz == pytest.approx(high.mean(axis=0).tolist())
    assert stock_position(P, 0.0, 0.8, None, None, P.mean(axis=0)).source == "centroid"  # no lane: no silhouette


def test_known_radius_fits_the_axis_of_a_flat_arc() -> None:
    rng = np.random.default_rng(10)
    P = arc(rng, 0.05, 100.0, n=2000, noise=0.003)
    fit = fit_cylinder(P, LANE, radius=0.05)
    assert fit is not None and fit.radius == 0.05
    assert np.linalg.norm(fit.axis_at(0.15)[:2] - [0.3, -0.1]) < 0.003


def test_truth_position_is_the_truth_axis_where_the_map_has_one() -> None:
    line = np.array([[0.3, -0.1, -0.05], [0.34, -0.1, 0.75]])  # leaning 5 cm along x over 80 cm
    truth = TruthStock(1, "normal", "1", np.array([0.3, -0.1, 0.0]), [(line, np.array([0.04, 0.03]))])
    seen = np.array([0.3, -0.07, 0.4])
    at = truth_position(truth, {"position_from": "axis", "position_height_m": 0.2}, seen)
    assert at == pytest.approx([0.3 + 0.04 * 0.25 / 0.8, -0.1, 0.2])
    assert truth_position(truth, {"position_from": "silhouette", "position_height_m": 0.2}, seen) == pytest.approx(at)
    assert truth_position(truth, {"position_from": "centroid", "position_height_m": None}, seen) == pytest.approx(seen)


def test_mask_silhouettes_give_the_trunk_radius(tmp_path: Path) -> None:
    """A trunk of 5 cm radius 1.5 m from five posed cameras, its masks the outline of its surface: the
    radius from their widths, and the stocks stage fitting the front arc's axis with it."""
    import cv2

    r, axis = 0.05, np.array([0.2, 1.5])
    K = np.array([[800.0, 0, 479.5], [0, 800.0, 359.5], [0, 0, 1]])
    R = np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]])  # looking along +y, image rows down
    ang, z = np.meshgrid(np.linspace(0, 2 * np.pi, 720), np.linspace(0.0, 0.6, 400))
    surface = np.column_stack([axis[0] + r * np.cos(ang.ravel()), axis[1] + r * np.sin(ang.ravel()), z.ravel()])
    views = []
    for k, x in enumerate((-0.3, -0.1, 0.1, 0.3, 0.5)):
        v = View(f"v{k}.jpg", K, R, -R @ np.array([x, 0.0, 0.5]), (960, 720), np.zeros(5))
        uv, _ = v.project(surface)
        mask = np.zeros((720, 960), np.uint8)
        rows = np.round(uv[:, 1]).astype(int)
        for row in np.unique(rows):
            u = uv[rows == row, 0]
            mask[row, int(np.ceil(u.min())):int(np.floor(u.max())) + 1] = 255
        cv2.imwrite(str(tmp_path / f"v{k}.jpg.png"), mask)
        views.append(v)
    mv = MaskViews(views, tmp_path, lambda p: p)
    got = trunk_radii(mv, {7: (np.array([[*axis, h] for h in (0.1, 0.2, 0.3)]), 2 * r)})[7]
    assert got.widths == 15
    assert got.radius_m == pytest.approx(r, abs=0.0015)
    rng = np.random.default_rng(11)
    front = arc(rng, r, 100.0, n=3000, noise=0.003, centre=(0.2, 1.5)) * [1, 1, 3]  # z 0.15-0.75
    front[:, 1] = 3.0 - front[:, 1]  # mirrored: the front faces the cameras at y = 0
    track = np.column_stack([np.linspace(-1.0, 1.0, 10), np.zeros(10), np.full(10, 0.5)])
    stocks, *_ = make_stocks(front, track=track, silhouettes=mv)
    assert stocks[0].trunk is not None and stocks[0].trunk["diameter_from"] == "masks"
    assert stocks[0].diameter_m == pytest.approx(2 * r, abs=0.003)
    assert stocks[0].position_from == "axis"
    assert np.linalg.norm(np.asarray(stocks[0].position)[:2] - axis) < 0.004
