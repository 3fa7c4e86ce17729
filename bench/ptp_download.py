"""Capture-to-files time and download throughput through the virtual Sequoia with instant timings.

The virtual camera serves files of the real sizes (RGB JPEG ~6 MB, four 1280x960 16-bit TIFFs ~2.5 MB),
so what is measured is our PTP code: containers, GetPartialObject chunks, file writes, sha256, fsync and
the on-disk verification. Prints one JSON line; ``download_mb_per_cpu_s`` divides by this process's CPU
time, which stays meaningful when other jobs share the cores.

    .venv/bin/python bench/ptp_download.py [--captures 8] [--chunk 1048576] [--no-verify]
"""

from __future__ import annotations

import argparse
import io
import json
import statistics
import sys
import tempfile
import time
from datetime import datetime
from pathlib import Path

import numpy as np
import tifffile

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from device.sequoia import Sequoia  # noqa: E402
from device.usb import PtpUsb  # noqa: E402
from sim.sequoia import VirtualSequoia  # noqa: E402


def real_sized_images() -> dict[str, bytes]:
    rng = np.random.default_rng(0)
    rgb = b"\xff\xd8\xff\xe1" + rng.integers(0, 256, size=6_000_000, dtype=np.uint8).tobytes() + b"\xff\xd9"
    out = {"RGB": rgb}
    for band in ("GRE", "RED", "REG", "NIR"):
        buf = io.BytesIO()
        tifffile.imwrite(buf, rng.integers(0, 1024, size=(960, 1280), dtype=np.uint16))
        out[band] = buf.getvalue()
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--captures", type=int, default=8)
    ap.add_argument("--chunk", type=int, default=1 << 20, help="GetPartialObject bytes per transaction")
    ap.add_argument("--no-verify", action="store_true", help="skip re-reading each file to check its sha256")
    args = ap.parse_args()

    images = real_sized_images()

    def source(seq: int, when: datetime) -> dict[str, bytes]:
        return images

    cam_v = VirtualSequoia(image_source=source)
    transport = PtpUsb.open(0x19CF, 0x5039, backend=cam_v.backend, read_size=args.chunk + 512)
    per_capture: list[float] = []
    download_s = 0.0
    download_cpu_s = 0.0
    total_bytes = 0
    with Sequoia(transport, chunk_size=args.chunk) as cam, tempfile.TemporaryDirectory() as tmp:
        cam.set_sensors(31)
        for i in range(args.captures + 1):  # the first one warms caches and is not counted
            out = Path(tmp) / f"c{i}"
            t0 = time.perf_counter()
            cap = cam.capture(timeout=10)
            t1 = time.perf_counter()
            c1 = time.process_time()
            size = 0
            for handle, info in zip(cap.handles, cap.objects, strict=True):
                size += cam.download(handle, out / info.filename, verify=not args.no_verify).size
            t2 = time.perf_counter()
            c2 = time.process_time()
            if len(cap.handles) != 5:
                raise SystemExit(f"capture {i} gave {len(cap.handles)} files")
            if i:
                per_capture.append(t2 - t0)
                download_s += t2 - t1
                download_cpu_s += c2 - c1
                total_bytes += size
    print(
        json.dumps(
            {
                "capture_to_files_s": round(statistics.median(per_capture), 4),
                "download_mb_per_s": round(total_bytes / download_s / 1e6, 1),
                # per second of this process's CPU: what the figure would be on an otherwise idle machine
                "download_mb_per_cpu_s": round(total_bytes / download_cpu_s / 1e6, 1),
                "bytes_per_capture": total_bytes // args.captures,
                "captures": args.captures,
                "chunk_bytes": args.chunk,
                "verify": not args.no_verify,
            }
        )
    )


if __name__ == "__main__":
    main()
