"""Frames per second of the synthetic-vineyard renderer at 1280x960, RGB + 4 bands; prints one JSON line.

Two figures: ``render_fps`` (in-memory frames: one ray cast, shadows, RGB and four bands, ids, depth, on
one thread) and ``pass_fps`` (a whole ``render_pass`` written to disk: images with EXIF/XMP, masks, ids,
NMEA, truth; ``--workers`` frames at once). ``pass_60_s`` is the time a 60-capture pass takes at that rate
(the budget is 180 s on 2 cores). The machine's load average is reported: other work on the cores slows it.

    .venv/bin/python bench/sim_render.py [--captures 60] [--width 1280 --height 960] [--workers 2]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--captures", type=int, default=60, help="captures of the pass (0.5 m apart)")
    ap.add_argument("--width", type=int, default=1280)
    ap.add_argument("--height", type=int, default=960)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--render-frames", type=int, default=4, help="in-memory frames for render_fps")
    ap.add_argument("--kind", default="target", choices=["reference", "target"])
    args = ap.parse_args()

    from sim.acquire import PassOptions, make_renderer, plan_pass, render_pass
    from sim.render import Pose
    from sim.world import WorldParams, generate_world

    spacing = 0.5
    length = max(2.0, (args.captures - 1) * spacing - 2 * 0.5)  # trigger margins of 0.5 m at both ends
    world = generate_world(WorldParams(seed=7, rows=3, length_m=length))
    load0 = os.getloadavg()

    plan = plan_pass(world, "2", args.kind, 3, width=args.width, height=args.height, spacing_m=spacing)
    t0 = time.perf_counter()
    renderer = make_renderer(plan)
    scene_s = time.perf_counter() - t0
    renderer.render(Pose(*plan.drive.pose(float(plan.times[0]))), plan.intrinsics, light=plan.light(0.0))
    n = min(args.render_frames, len(plan.times))
    t0, c0 = time.perf_counter(), time.process_time()
    for i in range(n):
        t = float(plan.times[i * len(plan.times) // n])
        out = renderer.render(Pose(*plan.drive.pose(t)), plan.intrinsics, light=plan.light(t))
        assert out["rgb"].shape == (args.height, args.width, 3) and len(out["bands"]) == 4
    render_s = (time.perf_counter() - t0) / n
    render_cpu = (time.process_time() - c0) / n

    with tempfile.TemporaryDirectory() as tmp:
        t0, c0 = time.perf_counter(), time.process_time()
        acq = render_pass(world, "2", args.kind, 3, Path(tmp) / "acq", width=args.width, height=args.height,
                          spacing_m=spacing, options=PassOptions(workers=args.workers))
        wall = time.perf_counter() - t0
        cpu = time.process_time() - c0
        captures = len(json.loads((acq / "captures.json").read_text()))
        size_mb = sum(f.stat().st_size for f in acq.rglob("*") if f.is_file()) / 1e6
    print(json.dumps({
        "bench": "sim_render",
        "width": args.width,
        "height": args.height,
        "bands": ["RGB", "GRE", "RED", "REG", "NIR"],
        "triangles": renderer.mesh.n_triangles,
        "scene_build_s": round(scene_s, 3),
        "render_fps": round(1.0 / render_s, 3),
        "render_cpu_s_per_frame": round(render_cpu, 3),
        "captures": captures,
        "pass_wall_s": round(wall, 2),
        "pass_fps": round(captures / wall, 3),
        "pass_cpu_s_per_capture": round(cpu / captures, 3),
        "pass_60_s": round(60 * wall / captures, 1),
        "pass_mb": round(size_mb, 1),
        "workers": args.workers,
        "cores": os.cpu_count(),
        "loadavg_before": [round(v, 2) for v in load0],
        "loadavg_after": [round(v, 2) for v in os.getloadavg()],
    }))


if __name__ == "__main__":
    main()
