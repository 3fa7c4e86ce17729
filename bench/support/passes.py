"""Rendered passes for the benchmarks: rendered once into a cache, at the real RGB size, or their first
captures only (the cost of a shorter row without rendering it again)."""

from __future__ import annotations

import json
import os
import shutil
import sys
from pathlib import Path


def ensure_passes(cache: Path, length: float, seed: int, kinds: list[str]) -> dict[str, Path]:
    """World (3 rows) and the passes ``kinds`` of row 2 (reference: ``seed``, target: ``seed + 1``),
    rendered once into ``cache``, without the bands (the reconstruction does not read them; they are 4/5 of
    the ray casting)."""
    from sim.acquire import PassOptions, render_pass
    from sim.world import WorldParams, generate_world

    cache.mkdir(parents=True, exist_ok=True)
    world = cache / "world" / "world.json"
    if not world.is_file():
        generate_world(WorldParams(seed=seed, rows=3, length_m=length)).save(world)
    out = {}
    for kind in kinds:
        d = cache / kind
        if not (d / "truth.json").is_file():
            print(f"# rendering the {kind} pass into {d} (once)", file=sys.stderr)
            render_pass(world, "2", kind, seed if kind == "reference" else seed + 1, d, options=PassOptions(bands=False),
                        progress=lambda done, total: print(f"# {done}/{total}", file=sys.stderr) if done % 20 == 0 else None)
        out[kind] = d
    return out


def at_size(acq: Path, size: tuple[int, int] | None) -> Path:
    """The pass with its RGB at ``size`` (``sim.upscale``), made once beside it; ``acq`` itself when
    ``size`` is None or already the pass's."""
    from sim.upscale import upscale_pass

    cam = json.loads((acq / "camera.json").read_text())
    if size is None or (cam["width"], cam["height"]) == tuple(size):
        return acq
    out = acq.with_name(f"{acq.name}-{size[0]}x{size[1]}")
    if not (out / "truth.json").is_file():
        print(f"# upsampling the RGB of {acq} to {size[0]}x{size[1]} into {out} (once)", file=sys.stderr)
        upscale_pass(acq, out, size)
    return out


def first_captures(acq: Path, n: int | None) -> Path:
    """The pass cut to its first ``n`` captures (a shorter row, same world and drive): captures.json and
    truth.json cut, the RGB images linked, the rest shared. ``acq`` itself when ``n`` is None or all."""
    caps = json.loads((acq / "captures.json").read_text())
    if n is None or n >= len(caps):
        return acq
    out = acq.with_name(f"{acq.name}-first{n}")
    if (out / "truth.json").is_file():
        return out
    tmp = out.with_name(out.name + ".part")
    shutil.rmtree(tmp, ignore_errors=True)
    (tmp / "images").mkdir(parents=True)
    keep = caps[:n]
    names = {c["rgb"] for c in keep}
    for name in names:
        os.symlink((acq / "images" / name).resolve(), tmp / "images" / name)
    for sub in ("masks", "ids", "depth"):
        if (acq / sub).is_dir():
            os.symlink((acq / sub).resolve(), tmp / sub)
    for name in ("camera.json", "gnss.nmea", "world.json"):
        shutil.copyfile(acq / name, tmp / name)
    (tmp / "captures.json").write_text(json.dumps(keep, indent=1))
    truth = json.loads((acq / "truth.json").read_text())
    truth["cameras"] = [c for c in truth["cameras"] if c["name"] in names]
    for key in ("pixels", "visible"):
        truth[key] = {k: v for k, v in truth[key].items() if k in names}
    (tmp / "truth.json").write_text(json.dumps(truth, indent=1))
    shutil.rmtree(out, ignore_errors=True)
    tmp.rename(out)
    return out


def row_pose_cameras(acq: Path) -> list[dict] | None:
    """A rendered pass's truth cameras, each with the pose of every image row (``row_poses``) where its RGB
    has a rolling shutter, for ``recon_eval.pass_truth`` / ``seen_surfaces``; None for a global shutter."""
    from sim.acquire import plan_pass, row_pose_arrays

    truth = json.loads((acq / "truth.json").read_text())
    camera = json.loads((acq / "camera.json").read_text())
    if not any(float(c.get("readout_s") or 0.0) > 0 for c in truth["cameras"]):
        return None
    plan = plan_pass(acq / truth.get("world", "world.json"), truth["row"], truth["kind"], truth["seed"], width=camera["width"],
                     height=camera["height"])
    return [{**c, "row_poses": row_pose_arrays(plan.drive, float(c["t_s"]), float(c["readout_s"]), int(camera["height"]))}
            for c in truth["cameras"]]  # fmt: skip
