"""Georef levelling and fit, dense geometry and flow, stock clustering: each on data made here."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest

from processing.stages import dense, georef, stocks


def _rot(axis: str, deg: float | list[float]) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    return Rotation.from_euler(axis, deg, degrees=True).as_matrix()


# -- georef ---------------------------------------------------------------------------------------------
def _row_track(n: int = 40) -> np.ndarray:
    """A straight, slightly climbing row at 25 degrees from east (local frame, metres)."""
    s = np.arange(n) * 0.5
    d = np.array([math.cos(math.radians(25)), math.sin(math.radians(25)), 0.03])
    return s[:, None] * d + np.array([3.0, -2.0, 0.5])


def test_levelled_fit_recovers_the_similarity_and_keeps_the_roll() -> None:
    rng = np.random.default_rng(1)
    world = _row_track()
    # the model: world moved by an arbitrary similarity (tilted by 40 degrees about the row axis: the roll a
    # free Sim3 cannot see on a collinear track)
    R_true = _rot("x", 40.0) @ _rot("z", -70.0)
    s_true, t_true = 0.37, np.array([4.0, -1.0, 2.0])
    model = (world - t_true) @ R_true / s_true  # so that world = s R model + t
    up_model = R_true.T @ np.array([0.0, 0.0, 1.0])  # what levelling finds
    noisy = world + rng.normal(0, 0.02, world.shape)
    obs = [georef.Observation(m, w, 0.02, 0.03, "camera", str(i)) for i, (m, w) in enumerate(zip(model, noisy, strict=True))]
    obs[5].world = obs[5].world + np.array([3.0, -2.0, 1.0])  # one wild fix
    sim, info = georef.fit_levelled(obs, up_model, level_sigma_deg=0.5)
    assert sim.scale == pytest.approx(s_true, rel=0.003)
    err = np.linalg.norm(sim.apply(model) - world, axis=1)
    assert np.median(err) < 0.01 and err.max() < 0.03, err
    # the attitude is right, the roll about the row included
    ang = math.degrees(math.acos(np.clip((np.trace(sim.R @ R_true.T) - 1) / 2, -1, 1)))
    assert ang < 0.3
    assert info["observations"] == {"camera": 40, "gcp": 0}


def _attitude_error_deg(R: np.ndarray, R_true: np.ndarray) -> float:
    return math.degrees(math.acos(np.clip((np.trace(R @ R_true.T) - 1) / 2, -1, 1)))


def _tilted(up: np.ndarray, deg: float, axis: np.ndarray) -> np.ndarray:
    """``up`` turned by ``deg`` about the horizontal part of ``axis`` (a roll about a track)."""
    from scipy.spatial.transform import Rotation

    k = axis - (axis @ up) * up
    return Rotation.from_rotvec(math.radians(deg) * k / np.linalg.norm(k)).apply(up)


@pytest.mark.parametrize(("track", "level_sigma_deg"), [("headland turn", 2.0), ("headland turn", 0.5), ("straight row", 2.0)])
def test_positions_set_the_tilt_where_the_track_is_not_a_line(track: str, level_sigma_deg: float) -> None:
    """A levelling 5 degrees off (ground plane: held at 2 degrees, camera angles: 0.5), RTK-like positions
    (2 cm, 3 cm up): on a curved track (a quarter turn of 12 m radius) the positions set both tilts and the
    attitude comes out right, however firmly the levelling was held; on a straight row they only set the
    along-row tilt, and the roll stays the levelling's (nothing on a line can see it)."""
    rng = np.random.default_rng(2)
    if track == "headland turn":
        a = np.linspace(0.0, math.pi / 2, 30)
        world = np.column_stack([12 * np.sin(a), 12 * (1 - np.cos(a)), 0.02 * np.arange(30)]) + [3.0, -2.0, 0.5]
    else:
        world = _row_track()
    R_true = _rot("x", 40.0) @ _rot("z", -70.0)
    s_true, t_true = 0.37, np.array([4.0, -1.0, 2.0])
    model = (world - t_true) @ R_true / s_true
    along = R_true.T @ (world[-1] - world[0])  # the track's direction in the model
    up_wrong = _tilted(R_true.T @ np.array([0.0, 0.0, 1.0]), 5.0, along)  # off by 5 degrees about the track
    noisy = world + rng.normal(0, 1, world.shape) * [0.02, 0.02, 0.03]
    obs = [georef.Observation(m, w, 0.02, 0.03, "camera", str(i)) for i, (m, w) in enumerate(zip(model, noisy, strict=True))]
    sim, info = georef.fit_levelled(obs, up_wrong, level_sigma_deg=level_sigma_deg)
    err = _attitude_error_deg(sim.R, R_true)
    if track == "headland turn":
        assert info["tilt_set_by"] == "positions" and err < 0.6, (err, info)
        assert np.median(np.linalg.norm(sim.apply(model) - world, axis=1)) < 0.03
    else:
        assert info["tilt_set_by"] == "both", info
        assert 4.0 < err < 6.0, err  # the levelling's roll, unseen by the positions


def test_fit_needs_two_points() -> None:
    with pytest.raises(georef.GeorefError, match="at least 2"):
        georef.fit_levelled([georef.Observation(np.zeros(3), np.zeros(3), 1, 1, "camera", "a")], np.array([0, 0, 1.0]))


def test_rotation_to_z() -> None:
    for up in ([0, 0, 1.0], [0, 0, -1.0], [1.0, 2.0, 0.3], [0, 1.0, 0]):
        u = np.array(up) / np.linalg.norm(up)
        R = georef.rotation_to_z(u)
        np.testing.assert_allclose(R @ u, [0, 0, 1], atol=1e-12)
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)


def _reconstruction(poses: list[tuple[np.ndarray, np.ndarray]], points: np.ndarray) -> object:
    import pycolmap

    rec = pycolmap.Reconstruction()
    rec.add_camera_with_trivial_rig(pycolmap.Camera(model="PINHOLE", width=640, height=480, params=[500, 500, 320, 240], camera_id=1))
    for i, (R, C) in enumerate(poses):
        im = pycolmap.Image(name=f"img_{i}.jpg", camera_id=1, image_id=i + 1)
        rec.add_image_with_trivial_frame(im, pycolmap.Rigid3d(pycolmap.Rotation3d(R), -R @ C))
    for p in points:
        rec.add_point3D(p, pycolmap.Track())
    return rec


def _xmp_image(path: Path, pitch: float, roll: float) -> None:
    path.write_bytes(b"\xff\xd8" + f'<x:xmpmeta><rdf:Description Camera:Yaw="10.0" Camera:Pitch="{pitch:.6f}" Camera:Roll="{roll:.6f}"/></x:xmpmeta>'.encode())


def test_levelling_by_camera_angles_and_by_ground(tmp_path: Path) -> None:
    """A sideways camera pitched 15 degrees down over a ground tilted 3 degrees across the row: the angle
    values level the model exactly, the ground plane only to the terrain's tilt."""
    rng = np.random.default_rng(0)
    # world: cameras along +x at 1.1 m, looking +y (the row), pitched down 15 degrees
    look = np.array([0.0, math.cos(math.radians(15)), -math.sin(math.radians(15))])
    x = np.array([1.0, 0.0, 0.0])
    R_w2c = np.stack([x, np.cross(look, x), look])  # rows: camera x, y, z in world
    centres = [np.array([0.5 * k, 0.0, 1.1]) for k in range(12)]
    tilt = math.radians(3.0)  # ground rises across the row (towards +y)
    gx, gy = rng.uniform(0, 6, 800), rng.uniform(0.3, 5, 800)
    ground = np.column_stack([gx, gy, gy * math.tan(tilt)])
    # the model is the world rotated (what SfM gives): levelling must undo it
    Rm = _rot("xyz", [20.0, -35.0, 50.0])
    poses = [(R_w2c @ Rm.T, Rm @ c) for c in centres]
    rec = _reconstruction(poses, ground @ Rm.T)
    for i in range(len(poses)):
        _xmp_image(tmp_path / f"img_{i}.jpg", -15.0 + rng.normal(0, 0.3), rng.normal(0, 0.3))
    up_true = Rm @ np.array([0.0, 0.0, 1.0])
    up, info = georef.level(rec, tmp_path, "auto")
    assert info["method"] == "imu" and info["imu_images"] == 12
    assert math.degrees(math.acos(min(1.0, up @ up_true))) < 0.3
    g, ginfo = georef.level(rec, tmp_path, "ground")
    assert ginfo["method"] == "ground"
    assert math.degrees(math.acos(min(1.0, g @ up_true))) == pytest.approx(3.0, abs=0.3)
    m, _ = georef.level(rec, tmp_path / "none", "mount")  # y axes only: off by the mount's 15 degrees
    assert math.degrees(math.acos(min(1.0, m @ up_true))) == pytest.approx(15.0, abs=0.1)
    with pytest.raises(georef.GeorefError, match="no camera angle"):
        georef.level(rec, tmp_path / "none", "imu")


def test_a_slow_twist_about_the_row_is_taken_out_by_the_angle_values(tmp_path: Path) -> None:
    """A 25 m strip whose levelled model turns about the track from -0.75 to +0.75 degrees (what SfM leaves on a row):
    stocks 1.5 m away are 2 cm off at its ends; the angle values (0.3 degrees of noise each) take the
    twist out to a few millimetres, the cameras stay put and neighbours' relative turn comes back to none."""
    from processing import twist as tw

    rng = np.random.default_rng(1)
    look = np.array([0.0, math.cos(math.radians(15)), -math.sin(math.radians(15))])
    x = np.array([1.0, 0.0, 0.0])
    R_w2c = np.stack([x, np.cross(look, x), look])
    centres = [np.array([0.5 * k, 0.0, 1.1]) for k in range(51)]
    stocks_true = np.array([[xs, 1.5, z] for xs in np.arange(0.5, 25.0, 1.1) for z in (0.2, 0.5, 0.8)])

    def turned(X: np.ndarray) -> np.ndarray:  # the model: the world turned about the track (y = 0, z = 1.1)
        phi = np.radians(1.5) * (X[:, 0] / 25.0 - 0.5)
        y, z = X[:, 1], X[:, 2] - 1.1
        return np.column_stack([X[:, 0], np.cos(phi) * y - np.sin(phi) * z, np.sin(phi) * y + np.cos(phi) * z + 1.1])

    poses = [(R_w2c @ _rot("x", 1.5 * (c[0] / 25.0 - 0.5)).T, c) for c in centres]
    rec = _reconstruction(poses, turned(stocks_true))
    for i in range(len(poses)):
        _xmp_image(tmp_path / f"img_{i}.jpg", -15.0 + rng.normal(0, 0.3), rng.normal(0, 0.3))
    before = np.array([rec.points3D[k].xyz for k in sorted(rec.points3D)])
    assert np.abs(before - stocks_true).max() > 0.017
    assert tw.imu_twist(rec, tmp_path, {f"img_{i}.jpg" for i in range(30)}) is None  # 15 m: below what the values resolve
    twist = tw.imu_twist(rec, tmp_path)
    assert twist is not None
    np.testing.assert_allclose(np.degrees(twist.knots_rad), -1.5 * (twist.knots_pivot[:, 0] / 25.0 - 0.5), atol=0.15)
    tw.detwist(rec, twist)
    after = np.array([rec.points3D[k].xyz for k in sorted(rec.points3D)])
    assert np.abs(after - stocks_true).max() < 0.006
    moved = [np.linalg.norm(rec.image(i + 1).projection_center() - c) for i, c in enumerate(centres)]
    assert max(moved) < 0.002
    # the true cameras all look the same way: neighbours' relative turn was the twist's, 0.03 degrees
    turns = [(rec.image(i + 2).cam_from_world().rotation * rec.image(i + 1).cam_from_world().rotation.inverse()).angle() for i in range(50)]
    assert np.degrees(np.median(turns)) < 0.01 and np.degrees(np.max(turns)) < 0.035


# -- dense ----------------------------------------------------------------------------------------------
def _view(name: str, C: np.ndarray, K: np.ndarray) -> dense.View:
    R = np.array([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]])  # looking +y, image y down = world -z
    return dense.View(name, K, R, -R @ C, (320, 240), np.zeros(4))


def test_triangulation_and_epipolar_geometry() -> None:
    K = np.array([[250.0, 0, 159.5], [0, 250.0, 119.5], [0, 0, 1]])
    a, b = _view("a", np.zeros(3), K), _view("b", np.array([0.5, 0, 0]), K)
    X = np.array([[0.2, 1.5, 0.1], [-0.3, 2.5, -0.4], [0.6, 1.2, 0.3]])
    xa, _ = a.project(X)
    xb, _ = b.project(X)
    P, ang = dense.triangulate_midpoint(a, b, xa, xb)
    np.testing.assert_allclose(P, X, atol=1e-9)
    assert np.all(ang > 5)
    F = dense.fundamental(a, b)
    np.testing.assert_allclose(dense.epipolar_distance(F, xa, xb), 0, atol=1e-9)
    assert dense.epipolar_distance(F, xa, xb + [0, 3.0])[0] == pytest.approx(3.0, rel=0.01)
    np.testing.assert_allclose(a.backproject(xa, a.project(X)[1]), X, atol=1e-9)


def test_rolling_shutter_jacobian_is_the_projections_derivative() -> None:
    """The row-pose adjustment's analytic derivatives against central differences of the projection."""
    from processing import rolling_shutter as rs

    rng = np.random.default_rng(0)
    R, C = _rot("xyz", [6.0, -11.0, 17.0]), np.array([0.2, -0.1, 0.05])
    K = np.array([[700.0, 0.3, 400], [0, 690, 300], [0, 0, 1]])
    v = np.array([1.4, 0.1, 0.0])
    X = rng.normal(0, 0.5, (50, 3)) + R.T @ np.array([0, 0, 1.6]) + C
    dt = rng.uniform(-0.02, 0.02, 50)
    W, knots = rs._hat(dt, 0.0475), rng.normal(0, 0.01, (rs.KNOTS, 3))

    def pixels(p: np.ndarray) -> np.ndarray:
        return rs._project_rows(R, C + p[-3:], K, v, W @ p[:-3].reshape(rs.KNOTS, 3), X, dt).ravel()

    p0, eps = np.r_[knots.ravel(), np.zeros(3)], 1e-7
    numeric = np.column_stack([(pixels(p0 + eps * e) - pixels(p0 - eps * e)) / (2 * eps) for e in np.eye(len(p0))])
    np.testing.assert_allclose(rs._jacobian_rows(R, C, K, v, W, knots, X, dt), numeric, atol=1e-4 * np.abs(numeric).max())


def test_rolling_shutter_correction_removes_the_row_time_bias() -> None:
    """Two views 0.5 m apart moving at 1.5 m/s along x; each pixel seen by its row's camera (row v read at
    (v / (H - 1) - 0.5) * 47.5 ms): triangulated from the images' poses the points slide along the track by
    velocity x row time (up to 3.5 cm), from each row's own centre they are exact."""
    import datetime as dt

    from processing.rolling_shutter import RowMotion, view_velocities

    K = np.array([[250.0, 0, 159.5], [0, 250.0, 119.5], [0, 0, 1]])
    vel, readout = np.array([1.5, 0.0, 0.0]), 0.0475
    views = [_view(f"v{i}", np.array([0.5 * i, 0, 0]), K) for i in range(3)]
    t0 = dt.datetime(2026, 5, 20, 8, 40, tzinfo=dt.UTC)
    times = [t0 + dt.timedelta(seconds=0.5 * i / 1.5) for i in range(3)]
    est = view_velocities(np.array([v.centre for v in views]), times)
    np.testing.assert_allclose(est, np.tile(vel, (3, 1)), atol=1e-3)
    truth = RowMotion(readout, np.tile(vel, (3, 1)))
    X = np.array([[0.3, 1.5, 0.6], [0.2, 1.6, -0.5], [0.25, 1.4, 0.0], [0.4, 2.0, 0.3]])

    def seen(i: int) -> np.ndarray:  # the pixel where the camera of its own row sees each point
        uv, _ = views[i].project(X)
        for _ in range(20):
            uv, _ = views[i].project(X - truth.shift(i, views[i], uv))
        return uv

    xa, xb = seen(0), seen(1)
    rows = xa[:, 1] / 239 - 0.5
    naive, _ = dense.triangulate_midpoint(views[0], views[1], xa, xb)
    np.testing.assert_allclose(naive[:, 0] - X[:, 0], -1.5 * readout * rows, atol=2e-3)  # the bias, along x
    assert np.abs(naive - X).max() > 0.02
    fixed, _ = dense.triangulate_midpoint(views[0], views[1], xa, xb, truth.shift(0, views[0], xa),
                                          truth.shift(1, views[1], xb))
    np.testing.assert_allclose(fixed, X, atol=1e-6)
    uv, z = truth.project(0, views[0], fixed)  # projected back through the row that saw it
    np.testing.assert_allclose(uv, xa, atol=0.05)
    # a stop between two frames counts little: the frame before it moves at the speed of its other side
    stop = [times[0], times[1], times[1] + dt.timedelta(seconds=30)]
    assert view_velocities(np.array([v.centre for v in views]), stop)[1][0] > 1.3


def test_rolling_shutter_row_poses_turn_rays_and_epipolar_lines() -> None:
    """A vibrating camera turns during its readout: exact correspondences miss the global-shutter epipolar
    line by pixels, but lie on the row poses' one (RowMotion.epipolar) and triangulate exactly."""
    from processing.rolling_shutter import KNOTS, RowMotion

    K = np.array([[250.0, 0, 159.5], [0, 250.0, 119.5], [0, 0, 1]])
    views = [_view(f"v{i}", np.array([0.5 * i, 0, 0]), K) for i in range(2)]
    turns = np.zeros((2, KNOTS, 3))
    turns[0, :, 0] = np.radians(0.4) * np.sin(np.linspace(0, 2 * np.pi, KNOTS))  # pitching at ~20 Hz
    turns[1, :, 2] = np.radians(0.3) * np.linspace(-1, 1, KNOTS)  # rolling
    m = RowMotion(0.0475, np.tile([1.5, 0.0, 0.0], (2, 1)), turns)
    rng = np.random.default_rng(2)
    X = np.column_stack([rng.uniform(-0.2, 0.7, 60), rng.uniform(1.3, 2.5, 60), rng.uniform(-0.6, 0.6, 60)])
    xa, _ = m.project(0, views[0], X)
    xb, _ = m.project(1, views[1], X)
    np.testing.assert_allclose(m.project_through(0, views[0], X, xa)[0], xa, atol=0.01)  # converged rows
    assert np.median(dense.epipolar_distance(dense.fundamental(views[0], views[1]), xa, xb)) > 0.5
    assert np.max(m.epipolar(0, views[0], 1, views[1], xa, xb)) < 0.05
    P, _ = dense.triangulate_midpoint(views[0], views[1], xa, xb, m.shift(0, views[0], xa), m.shift(1, views[1], xb),
                                      m.turn(0, views[0], xa), m.turn(1, views[1], xb))
    np.testing.assert_allclose(P, X, atol=5e-4)


def test_flow_points_of_a_textured_board_lie_on_it() -> None:
    """Two views of a textured vertical board 1.5 m away, 0.3 m apart: every kept point is on the board."""
    import cv2

    rng = np.random.default_rng(3)
    tex = cv2.GaussianBlur((rng.random((600, 600)) * 255).astype(np.uint8), (0, 0), 2.0)
    tex = cv2.resize(tex, (1200, 1200), interpolation=cv2.INTER_CUBIC)
    K = np.array([[250.0, 0, 159.5], [0, 250.0, 119.5], [0, 0, 1]])
    views = [_view(f"v{i}", np.array([0.3 * i, 0, 0]), K) for i in range(3)]
    frames = []
    for v in views:  # board y = 1.5, x in [-1, 2], z in [-1, 1]: texture pixel = 400 px per metre
        ys, xs = np.mgrid[0:240, 0:320].astype(np.float64)
        rays = np.stack([xs, ys, np.ones_like(xs)], -1).reshape(-1, 3) @ np.linalg.inv(K).T @ v.R
        C = v.centre
        t = (1.5 - C[1]) / rays[:, 1]
        P = C + rays * t[:, None]
        mx = ((P[:, 0] + 1.0) * 400).reshape(240, 320).astype(np.float32)
        my = ((1.0 - P[:, 2]) * 400 * 1.5).reshape(240, 320).astype(np.float32)
        img = cv2.remap(tex, mx, my, cv2.INTER_LINEAR)
        mask = np.zeros((240, 320), bool)
        mask[40:200, 60:260] = True  # a "stock" region
        v.sparse = np.array([[160.0, 120.0, 1.5]] * 10)
        frames.append(dense.Frame(v, img, cv2.cvtColor(img, cv2.COLOR_GRAY2BGR), mask, dense.prior_plane(v, mask, None)))
    pps = [dense.pair_points(frames[i], frames[i + 1], dense.pair_flow(frames[i], frames[i + 1], i, i + 1)) for i in range(2)]
    ok = dense.consistent({0: pps[0], 1: pps[1]}, 0, views)
    P = pps[0].X[ok]
    assert len(P) > 5000
    assert np.median(np.abs(P[:, 1] - 1.5)) < 0.003 and np.abs(P[:, 1] - 1.5).max() < 0.05
    # the chain broken after the pair (its neighbour has almost no points): what nothing contradicts is kept
    k = slice(None, None, 60)  # one point in 60, all over the board
    few = dataclasses.replace(pps[1], X=pps[1].X[k], xa=pps[1].xa[k], xb=pps[1].xb[k], za=pps[1].za[k], zb=pps[1].zb[k],
                              depth_a=dense._raster(pps[1].xa[k], pps[1].za[k], (320, 240)),
                              depth_b=dense._raster(pps[1].xb[k], pps[1].zb[k], (320, 240)))
    alone = dense.consistent({0: pps[0], 1: few}, 0, views)
    assert alone.sum() > 0.9 * len(alone) > 0.9 * ok.sum()
    assert dense.consistent({0: pps[0]}, 0, views).all()  # a pair with no neighbour at all
    wrong = dataclasses.replace(few, depth_a=0.5 * few.depth_a, depth_b=0.5 * few.depth_b)
    contradicted = dense.consistent({0: pps[0], 1: wrong}, 0, views)
    assert 0.005 * len(alone) < (alone & ~contradicted).sum() < 0.05 * len(alone)  # where it says otherwise, dropped


def test_row_plane_and_prior_depth() -> None:
    K = np.array([[250.0, 0, 159.5], [0, 250.0, 119.5], [0, 0, 1]])
    v = _view("a", np.zeros(3), K)
    n_cam, d = dense.prior_plane(v, np.ones((240, 320), bool), (np.array([0.0, 1.0, 0.0]), 1.5))

    def depth(u: float, w: float) -> float:  # where the pixel's ray meets the prior plane
        return float(d / (n_cam @ np.linalg.inv(K) @ np.array([u, w, 1.0])))

    assert depth(160, 120) == pytest.approx(1.5, abs=1e-6) and depth(0, 0) == pytest.approx(1.5, abs=1e-6)


# -- stocks ---------------------------------------------------------------------------------------------
def _tube(rng: np.random.Generator, a: np.ndarray, b: np.ndarray, r: float, n: int) -> np.ndarray:
    t = rng.random(n)
    ang = rng.uniform(-math.pi / 2, math.pi / 2, n)  # the half facing the camera (-y)
    axis = b - a
    u = np.cross(axis, [0, 0, 1.0]) if abs(axis[2]) < 0.9 * np.linalg.norm(axis) else np.array([1.0, 0, 0])
    u /= np.linalg.norm(u)
    w = np.cross(axis / np.linalg.norm(axis), u)
    if w[1] > 0:
        w = -w
    return a + t[:, None] * axis + r * (np.sin(ang)[:, None] * u + np.cos(ang)[:, None] * w)


def _stock(rng: np.random.Generator, x: float, height: float = 0.7, arms: tuple[float, float] = (0.3, 0.3)) -> np.ndarray:
    foot = np.array([x, 0.0, 0.0])
    head = np.array([x, 0.0, height])
    parts = [_tube(rng, foot, head, 0.045, 6000)]
    for side, length in zip((-1, 1), arms, strict=True):
        if length > 0:
            parts.append(_tube(rng, head, head + [side * length, 0, 0.02], 0.025, int(4000 * length)))
    return np.concatenate(parts)


def test_stocks_are_split_flagged_and_ordered() -> None:
    rng = np.random.default_rng(7)
    pts = np.concatenate([
        _stock(rng, 0.0, arms=(0.3, 0.4)),
        _stock(rng, 1.1, arms=(0.5, 0.3)),  # its arm reaches within 0.25 m of the previous one's: DBSCAN joins them
        _stock(rng, 2.2 + 0.45 + 0.2),  # alone
        _stock(rng, 4.0, height=0.6, arms=(0.2, 0.0)),  # a pair, 0.24 m apart
        _stock(rng, 4.24, height=0.65, arms=(0.0, 0.2)),
        _stock(rng, 5.6, height=0.3, arms=(0.0, 0.0)),  # young
        _tube(rng, np.array([6.15, 0.0, 0.55]), np.array([6.4, 0.0, 0.56]), 0.02, 400),  # an arm piece in the air
        _stock(rng, 7.0, arms=(0.0, 0.3)),
    ])
    track = np.column_stack([np.linspace(-1, 8, 20), np.full(20, -1.5), np.full(20, 1.1)])
    recs, frags, row, vox, ids = stocks.make_stocks(pts, voxel_m=0.02, eps_m=0.30, track=track)
    xs = [r.base[0] for r in recs]
    assert len(recs) == 7, [(round(x, 2), r.flags) for x, r in zip(xs, recs, strict=True)]
    np.testing.assert_allclose(xs, [0.0, 1.1, 2.85, 4.0, 4.24, 5.6, 7.0], atol=0.05)
    assert [r.id for r in recs] == list(range(1, 8))
    assert "split" in recs[0].flags and "split" in recs[1].flags and not recs[2].flags
    assert "pair" in recs[3].flags and "pair" in recs[4].flags
    assert recs[5].height_m == pytest.approx(0.3, abs=0.03)
    assert len(frags) == 1 and frags[0].flags == ["fragment"] and frags[0].id in recs[-2].fragments + recs[-1].fragments
    assert row["direction"][0] > 0.99
    assert set(np.unique(ids)) == set(range(0, 8))
    with pytest.raises(stocks.StocksError):
        stocks.make_stocks(np.zeros((0, 3)))


def test_a_pair_whose_arm_crosses_the_midpoint_keeps_its_centroid() -> None:
    """A pair 0.24 m apart, the left stock's arm reaching 0.4 m right, over the neighbour's head: the
    stocks' points are cut at the midpoint (the cut the registration compares on every date), while each
    centroid is that of the share grown from its trunk through the wood, which keeps the arm home."""
    rng = np.random.default_rng(4)
    left = _stock(rng, 4.0, height=0.6, arms=(0.0, 0.4))
    right = _stock(rng, 4.24, height=0.4, arms=(0.0, 0.0))
    recs, _, _, vox, ids = stocks.make_stocks(np.concatenate([left, right]), voxel_m=0.02, eps_m=0.30)
    assert len(recs) == 2 and all("pair" in r.flags for r in recs)
    along = np.array([1.0, 0.0, 0.0])
    for rec, pts in zip(recs, (left, right), strict=True):
        truth = stocks.side_centroid(pts, along)
        assert np.linalg.norm(np.asarray(rec.centroid) - truth) < 0.03, (rec.centroid, truth)
    cut = stocks.side_centroid(vox[ids == recs[1].id], along)  # the right stock's points: with the arm's end
    assert np.linalg.norm(cut - stocks.side_centroid(right, along)) > 0.05
    assert vox[ids == recs[0].id][:, 0].max() < 4.12 + 0.02 < vox[ids == recs[1].id][:, 0].min() + 0.04


def test_a_trunk_whose_arms_joined_the_neighbours_cluster_gets_them_back() -> None:
    """Leaves hid the top of a trunk, so its arm, 0.4 m above it, joined the neighbour's cluster (its tip
    0.15 m from the neighbour's arm): the trunk stands inside that cluster's stretch of the row, on its
    ground, so it shares the cluster and its stock has its arm (not a trunk stump and a 'wide' neighbour)."""
    rng = np.random.default_rng(5)
    trunk = _tube(rng, np.array([0.0, 0.0, 0.0]), np.array([0.0, 0.0, 0.4]), 0.045, 3000)
    arm = _tube(rng, np.array([-0.1, 0.0, 0.8]), np.array([0.4, 0.0, 0.82]), 0.025, 2000)
    neighbour = _stock(rng, 0.9, height=0.8, arms=(0.35, 0.3))
    track = np.column_stack([np.linspace(-1, 2, 10), np.full(10, -1.5), np.full(10, 1.1)])
    recs, frags, _, vox, ids = stocks.make_stocks(np.concatenate([trunk, arm, neighbour]), voxel_m=0.02, eps_m=0.30, track=track)
    assert len(recs) == 2 and not frags
    along = np.array([1.0, 0.0, 0.0])
    want = stocks.side_centroid(np.concatenate([trunk, arm]), along)
    assert np.linalg.norm(np.asarray(recs[0].centroid) - want) < 0.03, (recs[0].centroid, want)
    high = vox[:, 2] > 0.6
    assert set(ids[high & (vox[:, 0] < 0.4)]) == {recs[0].id} and set(ids[high & (vox[:, 0] > 0.5)]) == {recs[1].id}
    assert "wide" not in recs[1].flags


def test_side_centroid_ignores_how_deep_a_trunk_is_reconstructed() -> None:
    """A trunk reconstructed as a flat strip or as its full front half has the same centroid."""
    rng = np.random.default_rng(1)
    half = _tube(rng, np.array([0.0, 0.0, 0.0]), np.array([0.0, 0.0, 0.6]), 0.045, 8000)
    flat = half * [1.0, 0.0, 1.0] + [0.0, -0.045, 0.0]  # all depth lost
    arm = _tube(rng, np.array([0.0, 0.0, 0.6]), np.array([0.4, 0.0, 0.62]), 0.01, 1500)
    along = np.array([1.0, 0.0, 0.0])
    a = stocks.side_centroid(np.concatenate([half, arm]), along)
    b = stocks.side_centroid(np.concatenate([flat, arm]), along)
    assert abs(a[2] - b[2]) < 0.01 and abs(a[0] - b[0]) < 0.01
    vox_a = stocks.voxel_downsample(np.concatenate([half, arm]), 0.02)[0].mean(axis=0)
    vox_b = stocks.voxel_downsample(np.concatenate([flat, arm]), 0.02)[0].mean(axis=0)
    assert abs(vox_a[2] - vox_b[2]) > 0.02  # what a voxel centroid makes of it


def test_stocks_of_the_row_behind_are_dropped() -> None:
    rng = np.random.default_rng(2)
    near = np.concatenate([_stock(rng, 0.0), _stock(rng, 1.1)])
    far = _stock(rng, 0.5) + [0.0, 2.2, 0.0]  # the next row, seen through the gaps
    plane = (np.array([0.0, 1.0, 0.0]), 0.0)  # the row at y = 0
    recs, _, row, _, _ = stocks.make_stocks(np.concatenate([near, far]), row_plane=plane)
    assert len(recs) == 2 and row["clusters_of_other_rows"] == 1
    recs, _, _, _, ids = stocks.make_stocks(far, row_plane=plane)
    assert recs == [] and not ids.any()


def test_pose_fit_holds_the_roll_that_collinear_centres_leave_free() -> None:
    """Cameras on a straight track, reconstructed with a 2 cm bow (as a metre-grade GNSS bends a model) and
    moved by a known rigid transform: the centres alone (Kabsch) roll the fit about the track to follow the
    bow; the attitudes hold it."""
    from scipy.spatial.transform import Rotation

    from processing import recon_eval as E

    rng = np.random.default_rng(4)
    true_c = np.column_stack([np.linspace(0, 10, 21), rng.normal(0, 0.002, 21), 1.0 + rng.normal(0, 0.002, 21)])
    true_R = Rotation.from_euler("xyz", rng.normal(0, 1.0, (21, 3)), degrees=True).as_matrix() @ _rot("x", -90.0)
    Q = Rotation.from_rotvec([0.2, 0.01, 0.05]).as_matrix()  # mostly a roll about the track (x)
    t = np.array([3.0, -2.0, 0.5])
    bow = 0.02 * np.sin(np.linspace(0, np.pi, 21))[:, None] * np.array([0.0, 0.6, 0.8])
    centres = (true_c - t) @ Q + bow  # the reconstruction: Q^T (x - t), bent
    attitudes = true_R @ Q  # x_cam = R (x - c) in both frames
    stock = np.array([5.0, 1.2, 0.3])  # 1.2 m off the track, in the truth's frame
    R, tt = E.pose_fit(attitudes, centres, true_R, true_c)
    assert np.degrees(np.arccos(np.clip((np.trace(R @ Q.T) - 1) / 2, -1, 1))) < 1e-6
    assert np.linalg.norm(R @ ((stock - t) @ Q) + tt - stock) < 0.015  # the bow's mean, no more
    Rk, tk = E.rigid_fit(centres, true_c)
    assert np.linalg.norm(Rk @ ((stock - t) @ Q) + tk - stock) > 0.05


def test_limit_blas_holds_numpy_and_scipy_blas() -> None:
    """Both OpenBLAS copies (numpy's and scipy's own, which loads later) run one thread inside the block and
    get their count back after it: the rolling-shutter refinement spent 52 CPU s spinning scipy's threads."""
    from processing import threads

    libs = threads._openblas_libs()
    assert any("/scipy.libs/" in lib._name for lib in libs)  # scipy wheel's own copy
    before = [threads._call(lib, threads._GETTERS) for lib in libs]
    with threads.limit_blas(1):
        assert [threads._call(lib, threads._GETTERS) for lib in libs] == [1] * len(libs)
    assert [threads._call(lib, threads._GETTERS) for lib in libs] == before
