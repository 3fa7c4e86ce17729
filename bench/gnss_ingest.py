"""GNSS ingest throughput: NMEA bytes -> NmeaParser -> FixLogger -> committed SQLite rows.

Prints one JSON line; ``sentences_per_s`` counts sentences parsed *and* their fixes committed (WAL,
synchronous=FULL), timed from the first byte fed to the last commit. The input is the virtual receiver's
stream (GGA, RMC, GST, VTG per epoch, metric errors), fed in 4 KiB reads as a serial port delivers it.
Target: >= 20,000 sentences/s (400 times a 10 Hz receiver).
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from device.gnss import NmeaParser  # noqa: E402
from logbook.db import Logbook, connect  # noqa: E402
from logbook.gnss import FixLogger  # noqa: E402
from sim.gnss import VirtualReceiver  # noqa: E402
from sim.gnss_errors import metric  # noqa: E402


def stream(epochs: int) -> bytes:
    rx = VirtualReceiver(rate_hz=10, errors=metric(7), start=dt.datetime(2026, 5, 4, 10, 0, tzinfo=dt.UTC))
    return b"".join(e.data for e in rx.epochs(epochs))


def run(epochs: int, engine: str, chunk: int) -> dict[str, object]:
    data = stream(epochs)
    with tempfile.TemporaryDirectory() as tmp:
        db = Path(tmp) / "bench.sqlite"
        with Logbook(db) as book:
            log = FixLogger(book, max_rows=1)
            parser = NmeaParser(engine=engine)  # type: ignore[arg-type]
            t0 = time.perf_counter()
            for i in range(0, len(data), chunk):
                log.add_many(parser.feed(data[i : i + chunk], recv_mono=time.monotonic(), recv_wall=""))
            log.add_many(parser.flush())
            log.write_counts(parser.counts)
            log.flush()
            seconds = time.perf_counter() - t0
        rows = connect(db, readonly=True).execute("SELECT count(*) FROM gnss_fixes").fetchone()[0]
    sentences = parser.counts["sentences"]
    assert rows == parser.counts["fixes"] == epochs, (rows, parser.counts["fixes"], epochs)
    return {
        "bench": "gnss_ingest",
        "engine": engine,
        "sentences": sentences,
        "fixes_committed": rows,
        "bytes": len(data),
        "seconds": round(seconds, 3),
        "sentences_per_s": round(sentences / seconds),
        "fixes_per_s": round(rows / seconds),
        "target_sentences_per_s": 20000,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--epochs", type=int, default=50_000, help="10 Hz epochs of 4 sentences each")
    ap.add_argument("--engine", choices=["fast", "pynmea2"], default="fast")
    ap.add_argument("--chunk", type=int, default=4096, help="bytes per read")
    args = ap.parse_args()
    print(json.dumps(run(args.epochs, args.engine, args.chunk)))


if __name__ == "__main__":
    main()
