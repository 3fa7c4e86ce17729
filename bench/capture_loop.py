"""Trigger-to-commit latency of the capture daemon while downloads run; one JSON line on stdout.

The real daemon (trigger loop, downloader, logbook writer, GNSS reader) drives a row through the test rig:
a virtual receiver on a pty (10 Hz x scale) and a virtual Sequoia with Sequoia-sized files over a USB of
``--usb-mbps``, so the downloader is busy for the whole row and every trigger has to get past it.
Latency = host trigger time (just before InitiateCapture) -> the capture row committed (fsync'd), split
into capture (InitiateCapture -> CaptureComplete and the five ObjectInfos: the camera's time), readings
(sunshine, status, temperatures, angles) and commit. Target: p99 < 50 ms. Also reported: lateness (the
track reached the trigger position -> InitiateCapture sent: waiting for the downloader's chunk and the
loop's wake-up), host = lateness + readings + commit (the daemon's own share), spacing error against the
truth, files downloaded while driving.

    .venv/bin/python bench/capture_loop.py                  # 30 m at 1-1.5 m/s in real time
    .venv/bin/python bench/capture_loop.py --length 100 --scale 4 --rgb-mb 0.05 --band-mb 0.025
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.support.capture_rig import Row, percentile, rig, sized_source  # noqa: E402
from capture.machine import State  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--length", type=float, default=30.0, help="row length, m")
    ap.add_argument("--scale", type=float, default=1.0, help="time scale (1 = real time)")
    ap.add_argument("--spacing", type=float, default=0.5, help="trigger spacing, m")
    ap.add_argument("--rgb-mb", type=float, default=6.0, help="RGB file size, MB")
    ap.add_argument("--band-mb", type=float, default=2.4, help="band file size, MB")
    ap.add_argument("--usb-mbps", type=float, default=20.0, help="virtual USB bulk-IN speed, MB/s (0: instant)")
    ap.add_argument("--latency", type=float, default=0.0, help="camera capture latency, s")
    ap.add_argument("--chunk-kb", type=int, default=256, help="GetPartialObject chunk, KiB")
    ap.add_argument("--distinct", action="store_true",
                    help="distinct bytes per capture (the virtual camera then copies ~15 MB per capture)")
    args = ap.parse_args()
    logging.basicConfig(level=logging.ERROR)

    row = Row(length_m=args.length, scale=args.scale)
    source = sized_source(int(args.rgb_mb * 1e6), int(args.band_mb * 1e6), distinct=args.distinct)
    camera = {"image_source": source, "usb_mb_per_s": args.usb_mbps or None, "capture_latency_s": args.latency}
    with tempfile.TemporaryDirectory(prefix="vmbench") as tmp, rig(
        row, camera=camera, tmp=Path(tmp), spacing_m=args.spacing, download_chunk_bytes=args.chunk_kb * 1024,
        min_free_mb=0.0,
    ) as r:  # fmt: skip
        d = r.daemon
        d.start_recording("bench")
        t0 = time.monotonic()
        r.drive(timeout=row.duration() + 60)
        drive_s = time.monotonic() - t0
        files_during = d.downloader.stats.files
        bytes_during = d.downloader.stats.bytes
        d.stop_recording()
        if d.sm.state == State.FINISHING:  # the files still on the camera are not this bench's business
            d.stop_recording(force=True)
        caps = r.captures()
        lat = [x * 1e3 for x in d.recorder.latencies]
        late = [x * 1e3 for x in d.recorder.lateness]
        truth = [r.feed.truth(c["trigger_mono"]) for c in caps]
        err = [abs(b - a - args.spacing) for a, b in zip(truth, truth[1:], strict=False)]
        out = {
            "bench": "capture_loop",
            "row_m": args.length, "scale": args.scale, "spacing_m": args.spacing, "captures": len(caps),
            "expected": math.floor(args.length / args.spacing) + 1,
            "latency_p50_ms": round(percentile(lat, 0.5), 2), "latency_p99_ms": round(percentile(lat, 0.99), 2),
            "latency_max_ms": round(max(lat), 2), "target_p99_ms": 50.0,
            "lateness_p50_ms": round(percentile(late, 0.5), 2), "lateness_p99_ms": round(percentile(late, 0.99), 2),
            "spacing_err_p95_m": round(percentile(err, 0.95), 4), "spacing_err_max_m": round(max(err), 4),
            "files_downloaded_while_driving": files_during,
            "download_mb_s_while_driving": round(bytes_during / 1e6 / drive_s, 2),
            "download_yields": d.downloader.stats.yields,
            "missed_triggers": (d.last_acq or {}).get("missed_triggers"),
            "failed_triggers": (d.last_acq or {}).get("failed_triggers"), "usb_mbps": args.usb_mbps,
            "rgb_mb": args.rgb_mb, "band_mb": args.band_mb, "chunk_kb": args.chunk_kb,
        }  # fmt: skip
        host = [(lt + p[1] + p[2]) * 1e3 for lt, p in zip(d.recorder.lateness, d.recorder.phases, strict=False)]
        out["host_p50_ms"] = round(percentile(host, 0.5), 2)  # lateness + readings + commit: the daemon's part
        out["host_p99_ms"] = round(percentile(host, 0.99), 2)
        for i, name in enumerate(("capture", "readings", "commit")):
            ph = [p[i] * 1e3 for p in d.recorder.phases]
            out[f"{name}_p50_ms"] = round(percentile(ph, 0.5), 2)
            out[f"{name}_p99_ms"] = round(percentile(ph, 0.99), 2)
        out["pass"] = out["latency_p99_ms"] < 50.0
        print(json.dumps(out))


if __name__ == "__main__":
    main()
