"""Per-stock NDVI through the real Sequoia's optics on the synthetic vineyard, one JSON line.

The virtual Sequoia renders each band through its own fisheye, turned half a turn, from its own lens
position (``sim.optics``). A stock's pixels in the RGB (the renderer's stock ids) are read in the bands
(a) by plain scaling between the image sizes (what the reflectance stage does without a band model: the
"before"), (b) in 3D: the pixels' 3D points (the render's depth, standing in for the SfM's stock points)
projected through each band's factory lens and its rig pose estimated from the images (features matched
RGB <-> band by ``processing.band_align``, lifted to 3D by the depth, ``processing.band_rig``), and
(c) the same with the true rig pose. Truth: the same stock pixels in bands rendered from the RGB's own
view. NDVI = (NIR - RED) / (NIR + RED) of the per-stock band medians; errors are per stock, absolute.

    .venv/bin/python bench/band_ndvi.py [--captures 4] [--width 640]
"""

from __future__ import annotations

import argparse
import json
import time
from typing import Any

import numpy as np

from processing.band_align import RGB_CHANNEL, refine
from processing.band_rig import BandPose, estimate_pose, project
from processing.sequoia_camera import Fisheye, Perspective, SensorModel
from sim.acquire import make_renderer, plan_pass
from sim.optics import HALF_TURN, band_lens, band_to_rgb, render_bands
from sim.render import Pose
from sim.world import WorldParams, generate_world


def sensors(intr: Any, size: tuple[int, int]) -> tuple[SensorModel, dict[str, SensorModel]]:
    k1, k2, p1, p2 = intr.dist
    rgb = SensorModel("RGB", size, Perspective(intr.fx, intr.fy, intr.cx, intr.cy, (k1, k2, 0.0), (p1, p2)), 0.0, np.eye(3))
    bands = {}
    for b in ("RED", "NIR"):
        lens = band_lens(b, *size)
        bands[b] = SensorModel(b, size, Fisheye(lens.poly, lens.affine, lens.cx, lens.cy), 0.0, HALF_TURN)
    return rgb, bands


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--captures", type=int, default=4)
    ap.add_argument("--width", type=int, default=640)
    args = ap.parse_args()
    t0 = time.monotonic()
    size = (args.width, args.width * 3 // 4)
    world = generate_world(WorldParams(seed=4, rows=2, length_m=4.0))
    plan = plan_pass(world, "1", "reference", 1, width=size[0], height=size[1])
    renderer = make_renderer(plan)
    rgb_s, band_s = sensors(plan.intrinsics, size)
    rays = plan.intrinsics.ray_directions().astype(np.float64)
    seqs = np.linspace(0, len(plan.times) - 1, args.captures).round().astype(int)
    frames = []
    for seq in seqs:
        centre, R = plan.drive.pose(float(plan.times[seq]))
        pose = Pose(centre, R)
        frame = renderer.render(pose, plan.intrinsics, row_poses=None)
        frame["real"] = render_bands(renderer, pose, size, row_poses=None)
        frames.append(frame)
    # the rig pose of each band from the images: matched features lifted to 3D by the depth
    est: dict[str, BandPose] = {}
    for b, sensor in band_s.items():
        pts, uvs = [], []
        for f in frames:
            fit = refine(rgb_s, f["rgb"][:, :, RGB_CHANNEL[b]].astype(np.float32), sensor, f["real"][b])
            if fit.pairs is None:
                continue
            a, q = fit.pairs
            px = np.clip(np.rint(a).astype(int), 0, [size[0] - 1, size[1] - 1])
            z = f["depth"][px[:, 1], px[:, 0]].astype(float)
            ok = np.isfinite(z)
            pts.append(rays[px[ok, 1] * size[0] + px[ok, 0]] * z[ok, None])
            uvs.append(q[ok])
        est[b] = estimate_pose(sensor, np.concatenate(pts), np.concatenate(uvs))
    truth_pose = {b: BandPose(*band_to_rgb(b)) for b in band_s}
    result = {"before_scaling": _errors(frames, band_s, rays, size, None),
              "after_3d_estimated_pose": _errors(frames, band_s, rays, size, est),
              "after_3d_true_pose": _errors(frames, band_s, rays, size, truth_pose),
              "pose_residual_px": {b: p.residual_px for b, p in est.items()},
              "pose_matches": {b: p.matches for b, p in est.items()},
              "lever_error_mm": {b: round(1000 * float(np.linalg.norm(-est[b].R.T @ est[b].t + truth_pose[b].R.T @ truth_pose[b].t)), 2) for b in est},
              "rotation_error_deg": {b: round(float(np.degrees(np.arccos(np.clip((np.trace(est[b].R @ truth_pose[b].R.T) - 1) / 2, -1, 1)))), 4) for b in est}}
    print(json.dumps({"bench": "band_ndvi", "captures": len(frames), "size": list(size), **result,
                      "seconds": round(time.monotonic() - t0, 1)}))


def _errors(frames: list[dict[str, Any]], band_s: dict[str, SensorModel], rays: np.ndarray, size: tuple[int, int],
            rig: dict[str, BandPose] | None) -> dict[str, Any]:
    """Per-stock |NDVI - truth|: median, max and the number of stocks."""
    vals: dict[int, dict[str, list[np.ndarray]]] = {}
    for f in frames:
        ids = f["ids"].ravel()
        for sid in np.unique(ids[ids > 0]):
            idx = np.flatnonzero(ids == sid)
            if len(idx) < 20:
                continue
            per = vals.setdefault(int(sid), {k: [] for k in ("RED", "NIR", "tRED", "tNIR")})
            for b in ("RED", "NIR"):
                per["t" + b].append(f["bands"][b].ravel()[idx])
                if rig is None:
                    per[b].append(f["real"][b].ravel()[idx])  # same size: scaling is the identity
                    continue
                pts = rays[idx] * f["depth"].ravel()[idx, None].astype(float)
                uv, ok = project(band_s[b], rig[b], pts)
                q = np.rint(uv[ok]).astype(int)
                per[b].append(f["real"][b][q[:, 1], q[:, 0]])
    err = []
    for per in vals.values():
        m = {k: float(np.median(np.concatenate(v))) for k, v in per.items() if sum(len(x) for x in v)}
        if len(m) == 4:
            err.append(abs((m["NIR"] - m["RED"]) / (m["NIR"] + m["RED"]) - (m["tNIR"] - m["tRED"]) / (m["tNIR"] + m["tRED"])))
    return {"median_abs_error": round(float(np.median(err)), 4) if err else None,
            "max_abs_error": round(float(np.max(err)), 4) if err else None, "stocks": len(err)}


if __name__ == "__main__":
    main()
