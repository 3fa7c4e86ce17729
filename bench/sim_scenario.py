"""Live scenario through the real drivers: capture time at full size, and what rendering does to the GNSS.

Opens ``sim://gnss?scenario=`` with ``device.gnss.GnssReceiver`` and ``sim://sequoia?scenario=`` with
``device.sequoia.Sequoia`` in one process (as the capture daemon does), mid-row, and fires ``--captures``
back to back. Prints one JSON line: driver ``capture()`` seconds and render seconds (p50, max), the delivery
lateness of NMEA epochs (``recv_wall - fix time``) while captures render and while idle (p50, p99, max),
and the position error at the trigger of a fix interpolated on the host monotonic clock (as the daemon
does) against the truth antenna at the record's scenario time.

    .venv/bin/python bench/sim_scenario.py [--width 1280 --height 960 --captures 6 --time-scale 0.1]
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--width", type=int, default=1280)
    ap.add_argument("--height", type=int, default=960)
    ap.add_argument("--captures", type=int, default=6)
    ap.add_argument("--time-scale", type=float, default=0.1)
    ap.add_argument("--length", type=float, default=60.0)
    args = ap.parse_args()
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from pyproj import Transformer

    from device.gnss import Fix, GnssReceiver, interpolate
    from device.sequoia import Sequoia
    from sim.scenario import Scenario, read_truth
    from sim.scenario_camera import release_camera
    from sim.world import WorldParams, generate_world
    from vinemap.devices import register_virtual_devices

    register_virtual_devices()
    work = Path(tempfile.mkdtemp(prefix="bench-scenario-"))
    generate_world(WorldParams(seed=1, length_m=args.length)).save(work / "world.json")
    # the tractor 8 simulated seconds into its drive: in the row, moving
    start = dt.datetime.now(dt.UTC).replace(microsecond=0) - dt.timedelta(seconds=8.0 / args.time_scale)
    sc = Scenario.new(work / "world.json", "1", "reference", seed=1, start=start, width=args.width,
                      height=args.height, time_scale=args.time_scale)
    sc.save(work / "scenario.json")
    got: list[Fix] = []
    heard = threading.Event()
    windows: list[tuple[float, float]] = []
    triggers: list[float] = []
    t0 = time.monotonic()
    def on_fix(f: Fix) -> None:
        got.append(f)
        heard.set()

    with GnssReceiver(sc.gnss_url(), on_fix=on_fix) as rx, Sequoia.open(sc.camera_url(id="bench")) as cam:
        opened_s = time.monotonic() - t0
        cap_s = []
        for _ in range(args.captures):
            a = time.monotonic()
            triggers.append(a)
            cam.capture(timeout=120.0)
            b = time.monotonic()
            windows.append((a, b))
            cap_s.append(b - a)
        idle_from = time.monotonic()
        while rx.counts["fixes"] < 1 or time.monotonic() - idle_from < 3.0:  # 3 s of idle epochs
            heard.clear()
            heard.wait(2.0)
    release_camera("bench")
    got = [f for f in got if f.time is not None and f.lat is not None]

    def late(f: Fix) -> float:
        assert f.time is not None
        return (dt.datetime.fromisoformat(f.recv_wall.replace("Z", "+00:00")) - f.time).total_seconds()

    busy = [late(f) for f in got if any(a <= f.recv_mono <= b for a, b in windows)]
    idle = [late(f) for f in got if f.recv_mono > idle_from]
    truth = read_truth(sc.truth_path)
    tf = Transformer.from_crs("EPSG:4326", sc.plan().world.crs, always_xy=True)
    errs = []
    for t_mono, rec in zip(triggers, truth, strict=False):
        f = interpolate(got, t_mono)
        lat, lon, _ = sc.antenna(rec["t_s"])
        assert f.lat is not None and f.lon is not None
        errs.append(float(np.hypot(*np.subtract(tf.transform(f.lon, f.lat), tf.transform(lon, lat)))))

    def q(v: list[float], p: float) -> float | None:
        return round(float(np.percentile(v, p)), 4) if v else None

    print(json.dumps({
        "size": f"{args.width}x{args.height}", "captures": len(cap_s), "time_scale": args.time_scale,
        "open_s": round(opened_s, 3), "capture_s_p50": q(cap_s, 50), "capture_s_max": q(cap_s, 100),
        "render_s_p50": q([r["render_s"] for r in truth], 50), "render_s_max": q([r["render_s"] for r in truth], 100),
        "nmea_late_busy_s": {"p50": q(busy, 50), "p99": q(busy, 99), "max": q(busy, 100), "n": len(busy)},
        "nmea_late_idle_s": {"p50": q(idle, 50), "p99": q(idle, 99), "max": q(idle, 100), "n": len(idle)},
        "trigger_fix_error_m": {"p50": q(errs, 50), "max": q(errs, 100)},
        "speed_mps_wall": round(sc.plan().drive.speed(truth[0]["t_s"]) * args.time_scale, 4) if truth else None,
    }))


if __name__ == "__main__":
    main()
