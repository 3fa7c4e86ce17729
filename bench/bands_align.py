"""``vinemap bands align`` on the real Sequoia capture: per-band residual medians (band px), one JSON line.

    .venv/bin/python bench/bands_align.py [--fixture ../shared/fixtures/sequoia_capture] [--width 1280]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from processing.band_align import align_capture, group_captures

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--fixture", type=Path, default=ROOT.parent / "shared" / "fixtures" / "sequoia_capture")
    ap.add_argument("--width", type=int, default=1280)
    args = ap.parse_args()
    out: dict[str, object] = {}
    t0 = time.monotonic()
    for stem, files in group_captures(sorted(args.fixture.glob("IMG_*"))).items():
        _, fits = align_capture(files, (args.width, round(args.width * 3 / 4)))
        out[Path(stem).name] = {b: {"median_px": f.summary()["median_px"], "matches": f.matches} for b, f in fits.items()}
    print(json.dumps({"bench": "bands_align", "captures": out, "seconds": round(time.monotonic() - t0, 1)}))


if __name__ == "__main__":
    main()
