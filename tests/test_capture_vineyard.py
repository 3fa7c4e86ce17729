"""The daemon recording a pass of the synthetic vineyard (sim.scenario): rendered images from the virtual
Sequoia, the planned drive (with its stop) from the virtual receiver, both on the wall clock (x2)."""

from __future__ import annotations

import datetime as dt
import math
from pathlib import Path

import cv2
import numpy as np
import pytest
import tifffile

from bench.support.capture_rig import percentile, wait_until
from capture.daemon import State
from sim.scenario import Scenario, read_truth
from sim.scenario_camera import release_camera
from sim.world import WorldParams, generate_world


@pytest.mark.slow
def test_a_rendered_pass_with_a_stop(tmp_path: Path) -> None:
    from bench.support.capture_rig import config_for
    from capture.daemon import Daemon

    generate_world(WorldParams(seed=4, rows=1, length_m=12.0)).save(tmp_path / "world.json")
    scale = 2.0
    sc = Scenario.new(tmp_path / "world.json", "1", "reference", seed=3, start_in_s=2.0, width=160, height=120,
                      time_scale=scale, truth=str(tmp_path / "truth"), options={"sensor_noise": False})  # fmt: skip
    sc.save(tmp_path / "scenario.json")
    assert sc.drive.stops == 1
    cfg = config_for(tmp_path, sc.gnss_url(), sc.camera_url(id="vineyard"), scale=scale, fix_timeout_s=0.5)
    daemon = Daemon(cfg).start()
    try:
        wait_until(lambda: daemon.gnss_now() is not None, 10, "a first fix")
        daemon.start_recording("1", "reference")
        end = sc.end_time + dt.timedelta(seconds=0.5)
        wait_until(lambda: dt.datetime.now(dt.UTC) > end, sc.duration_wall_s + 30, "the end of the pass", poll=0.2)
        daemon.stop_recording()
        assert daemon.sm.wait_for({State.IDLE}, 60), daemon.status_line()
        db = daemon.logbook.reader()
        caps = db.execute("SELECT * FROM captures ORDER BY seq").fetchall()
        rgb = db.execute("SELECT name, path, capture_id FROM images WHERE band='RGB' ORDER BY capture_id").fetchall()
        bands = db.execute("SELECT path FROM images WHERE band!='RGB'").fetchall()
        db.conn.close()
    finally:
        daemon.close()
        release_camera("vineyard")
    truth = {rec["rgb"]: rec for rec in read_truth(tmp_path / "truth")}
    assert len(rgb) == len(caps) and all(name in truth for name, _, _ in rgb)
    centers = [np.array(truth[name]["center"][:2]) for name, _, _ in rgb]
    steps = [float(np.linalg.norm(b - a)) for a, b in zip(centers, centers[1:], strict=False)]
    err = [abs(s - 0.5) for s in steps]
    assert percentile(err, 0.95) < 0.10, f"spacing error p95 {percentile(err, 0.95):.3f} m (truth camera centres)"
    assert min(steps) > 0.25, "no double capture while the tractor stood still"
    travelled = sum(steps)
    assert abs(len(caps) - (math.floor(travelled / 0.5) + 1)) <= 1
    assert len(caps) >= 20
    data = cfg.capture.data_dir
    img = cv2.imdecode(np.frombuffer((data / rgb[len(rgb) // 2][1]).read_bytes(), np.uint8), cv2.IMREAD_COLOR)
    assert img is not None and img.shape[:2] == (120, 160) and img.std() > 5  # a rendered row, not a blank
    band = tifffile.imread(data / bands[0][0])
    assert band.dtype == np.uint16 and band.size > 0
