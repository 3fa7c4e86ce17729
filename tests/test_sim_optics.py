"""The virtual Sequoia's real optics: band fisheyes turned half a turn, from their own lens positions, with
the tags the real camera writes; read back by ``processing.sequoia_camera`` they describe the render."""

from __future__ import annotations

import datetime as dt
from pathlib import Path

import numpy as np
import pytest

from processing.sequoia_camera import Fisheye, read_sensor
from sim.metadata import ImageMeta, encode_tiff
from sim.optics import BAND_SIZE, band_lens, band_pose, band_to_rgb, render_bands, xmp_fisheye
from sim.render import Pose


def _band_file(tmp_path: Path, band: str, size: tuple[int, int]) -> Path:
    meta = ImageMeta(time=dt.datetime(2026, 6, 1, tzinfo=dt.UTC), capture_uuid="0" * 32, band=band,
                     pixel_mm=0.00375 * BAND_SIZE[0] / size[0], optics=xmp_fisheye(band, *size))
    path = tmp_path / f"IMG_260601_000000_0000_{band}.TIF"
    path.write_bytes(encode_tiff(np.zeros((size[1], size[0]), np.uint16), meta))
    return path


@pytest.mark.parametrize("band", ["GRE", "NIR"])
def test_written_tags_describe_the_rendered_lens(tmp_path: Path, band: str) -> None:
    size = (640, 480)
    sensor = read_sensor(_band_file(tmp_path, band, size))
    lens = band_lens(band, *size)
    assert isinstance(sensor.lens, Fisheye) and sensor.size == size
    assert sensor.lens.poly == pytest.approx(lens.poly) and sensor.lens.affine == pytest.approx(lens.affine)
    np.testing.assert_array_equal(sensor.stored_rotation, np.diag([-1.0, -1.0, 1.0]))
    assert (sensor.rig_relatives is None) == (band == "GRE")
    # the rays the renderer casts for each pixel land back on that pixel through the processing model
    rays = lens.ray_directions().astype(np.float64)
    uv = np.column_stack([c.ravel() for c in np.meshgrid(np.arange(size[0], dtype=float), np.arange(size[1], dtype=float))])
    pick = np.arange(0, len(uv), 97)
    assert np.max(np.linalg.norm(sensor.project(rays[pick]) - uv[pick], axis=1)) < 0.01


def test_band_pose_is_the_rig_pose_relative_to_the_rgb() -> None:
    rgb = Pose(np.array([10.0, 20.0, 1.2]), np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]]))
    pts = np.array([[11.5, 20.3, 1.0], [11.2, 19.6, 0.4]])
    for band in ("GRE", "RED", "REG", "NIR"):
        R, t = band_to_rgb(band)
        via_rgb = rgb.to_cam(pts) @ R.T + t
        assert np.allclose(band_pose(rgb, band).to_cam(pts), via_rgb)
        assert np.linalg.det(R) == pytest.approx(1.0) and R[0, 0] < -0.99 and R[1, 1] < -0.99  # half a turn
        assert 0.01 < np.linalg.norm(t) < 0.05  # centimetres beside the RGB


def test_bands_render_turned_half_a_turn(tmp_path: Path) -> None:
    from sim.acquire import make_renderer, plan_pass
    from sim.world import WorldParams, generate_world

    world = generate_world(WorldParams(seed=4, rows=2, length_m=2.0))
    plan = plan_pass(world, "1", "reference", 1, width=160, height=120)
    renderer = make_renderer(plan)
    centre, R = plan.drive.pose(float(plan.times[1]))
    pose = Pose(centre, R)
    same_view = renderer.render(pose, plan.intrinsics)["bands"]["NIR"]
    stored = render_bands(renderer, pose, (160, 120))["NIR"]
    assert stored.shape == (120, 160)

    def corr(a: np.ndarray, b: np.ndarray) -> float:
        return float(np.corrcoef(a.ravel(), b.ravel())[0, 1])

    assert corr(stored[::-1, ::-1], same_view) > 0.5 > corr(stored, same_view)
