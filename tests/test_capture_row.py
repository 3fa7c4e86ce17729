"""The issue's row: 100 m at 1-1.5 m/s, 0.5 m spacing, against the virtual Sequoia and a virtual RTK
receiver, time-scaled x2 (~45 s). Figures are in the assertion messages; bench/capture_loop.py prints them."""

from __future__ import annotations

import hashlib
import math

import pytest

from bench.support.capture_rig import BANDS, Row, percentile, rig
from sim.gnss_errors import rtk


@pytest.mark.slow
def test_100_m_row_at_half_metre_spacing() -> None:
    row = Row(length_m=100.0, v_min=1.0, v_max=1.5, scale=2.0)
    with rig(row, errors=rtk(7)) as r:
        r.daemon.start_recording("100m", "reference")
        r.drive(timeout=120)
        r.finish(timeout=120)
        caps, images = r.captures(), r.images()
        acq = r.daemon.status()
        late = sorted(r.daemon.recorder.lateness)
        stop = r.events("capture", "stop")
        truth = [r.feed.truth(c["trigger_mono"]) for c in caps]
        logged = [row.along(c["lat"], c["lon"]) for c in caps]
        for im in images:
            body = (r.daemon.data_dir / im["path"]).read_bytes()
            assert hashlib.sha256(body).hexdigest() == im["sha256"] == hashlib.sha256(r.vs.file_bytes(im["name"])).hexdigest()
    expected = math.floor(100.0 / 0.5) + 1
    holes = [(round(a, 2), round(b - a, 3)) for a, b in zip(truth, truth[1:], strict=False) if abs(b - a - 0.5) > 0.1]
    assert abs(len(caps) - expected) <= 1, (
        f"{len(caps)} captures, expected {expected}; first at {truth[0]:.2f} m, last at {truth[-1]:.2f} m, "
        f"spacing errors > 10 cm at {holes}; trigger lateness max {late[-1] * 1e3:.0f} ms"
    )
    assert all(c["objects"] == 5 and c["state"] == "downloaded" for c in caps)
    assert len(images) == 5 * len(caps) and all(im["downloaded"] == 1 for im in images)
    assert sorted({im["band"] for im in images}) == sorted(BANDS)
    err_truth = [abs(b - a - 0.5) for a, b in zip(truth, truth[1:], strict=False)]
    err_logged = [abs(b - a - 0.5) for a, b in zip(logged, logged[1:], strict=False)]
    p95_truth, p95_logged = percentile(err_truth, 0.95), percentile(err_logged, 0.95)
    assert p95_truth < 0.10, f"spacing error p95 {p95_truth:.3f} m against the truth"
    assert p95_logged < 0.10, f"spacing error p95 {p95_logged:.3f} m from the logged fixes"
    # zero lost: every trigger became a capture with its five files
    import json

    counts = json.loads(stop[0]["data"])
    assert counts["missed_triggers"] == 0 and counts["failed_triggers"] == 0
    assert counts["trigger_counts"]["distance"] == len(caps) and counts["trigger_counts"]["time"] == 0
    assert acq["downloads"]["given_up"] == 0
    assert all(c["fix_quality"] == 4 and c["fix_age_s"] is not None for c in caps)
