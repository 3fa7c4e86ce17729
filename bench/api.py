"""REST API throughput: requests/s of GET /api/v1/status and of a row's 200-stock GeoJSON, one JSON line.

A real uvicorn server (its own process, 127.0.0.1) over a filled logbook; the capture daemon's control
socket is served from this process by the recording stand-in (idle), so /status makes its real socket
round trip. The client is httpx with keep-alive: one connection in turn, then ``--concurrency``
connections from threads. Each measurement is bounded by ``--requests`` and ``--seconds``. On a 2-core
machine the client competes with the server for the CPUs, so requests/s are a floor; ``*_server_cpu_ms``
(the server process's CPU time per request) depends much less on what else the machine runs.

    .venv/bin/python bench/api.py [--stocks 200] [--requests 2000] [--seconds 8] [--concurrency 4]
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import httpx

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.support.logbook_fill import RecordingDaemon, fill  # noqa: E402
from capture.control import ControlServer  # noqa: E402
from logbook import Logbook  # noqa: E402

SECRET = "vm_bench-secret"


def serve(root: Path, port: int) -> None:
    """Child process: the app under uvicorn, as `vinemap serve` runs it."""
    import uvicorn

    from server.app import create_app
    from server.auth import hash_secret
    from server.settings import ServerSettings, Token

    settings = ServerSettings(
        port=port, tokens=[Token(name="bench", role="admin", sha256=hash_secret(SECRET))]
    )
    app = create_app(settings, logbook_path=root / "logbook.sqlite", data_dir=root / "data",
                     control_socket=root / "capture.sock")  # fmt: skip
    uvicorn.run(app, host="127.0.0.1", port=port, log_level="warning", server_header=False)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def wait_ready(url: str, proc: subprocess.Popen[bytes], timeout: float = 60) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"server exited with {proc.returncode}")
        try:
            if httpx.get(f"{url}/api/v1/health", timeout=1).status_code == 200:
                return
        except httpx.HTTPError:
            pass
        time.sleep(0.1)  # polling the child's readiness: there is nothing to await across processes
    raise RuntimeError("server did not become ready")


def cpu_seconds(pid: int) -> float:
    """User + system CPU time of a process (Linux /proc), to tell server cost apart from machine load."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def sequential(url: str, path: str, *, requests: int, seconds: float, pid: int) -> dict[str, Any]:
    headers = {"Authorization": f"Bearer {SECRET}"}
    latencies: list[float] = []
    size = 0
    with httpx.Client(base_url=url, headers=headers, timeout=30) as client:
        for _ in range(20):  # warm up: connection, caches, first-use imports
            client.get(path).raise_for_status()
        t0, cpu0 = time.perf_counter(), cpu_seconds(pid)
        while len(latencies) < requests and time.perf_counter() - t0 < seconds:
            t = time.perf_counter()
            r = client.get(path)
            latencies.append(time.perf_counter() - t)
            r.raise_for_status()
            size = len(r.content)
        wall, cpu = time.perf_counter() - t0, cpu_seconds(pid) - cpu0
    latencies.sort()
    return {
        "rps": round(len(latencies) / wall, 1),
        "requests": len(latencies),
        "p50_ms": round(1000 * statistics.median(latencies), 2),
        "p99_ms": round(1000 * latencies[min(len(latencies) - 1, int(0.99 * len(latencies)))], 2),
        "bytes": size,
        "server_cpu_ms": round(1000 * cpu / len(latencies), 2),
    }


def concurrent(url: str, path: str, *, threads: int, requests: int, seconds: float) -> float:
    headers = {"Authorization": f"Bearer {SECRET}"}
    done = [0] * threads
    t0 = time.perf_counter()

    def worker(i: int) -> None:
        with httpx.Client(base_url=url, headers=headers, timeout=30) as client:
            while done[i] < requests // threads and time.perf_counter() - t0 < seconds:
                client.get(path).raise_for_status()
                done[i] += 1

    pool = [threading.Thread(target=worker, args=(i,)) for i in range(threads)]
    for t in pool:
        t.start()
    for t in pool:
        t.join()
    return round(sum(done) / (time.perf_counter() - t0), 1)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--stocks", type=int, default=200)
    ap.add_argument("--requests", type=int, default=2000, help="most requests per measurement")
    ap.add_argument("--seconds", type=float, default=8.0, help="longest time per measurement")
    ap.add_argument("--concurrency", type=int, default=4)
    ap.add_argument("--serve", nargs=2, metavar=("ROOT", "PORT"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.serve:
        serve(Path(args.serve[0]), int(args.serve[1]))
        return

    with tempfile.TemporaryDirectory(prefix="vinemap-bench-api-") as tmp:
        root = Path(tmp)
        with Logbook(root / "logbook.sqlite") as lb:
            filled = fill(lb, root / "data", stocks=args.stocks)
            recorder = RecordingDaemon(lb, root / "data")
            with ControlServer(root / "capture.sock", recorder):
                port = free_port()
                proc = subprocess.Popen(
                    [sys.executable, __file__, "--serve", str(root), str(port)],
                    env={**os.environ, "PYTHONPATH": str(ROOT)},
                )
                url = f"http://127.0.0.1:{port}"
                try:
                    wait_ready(url, proc)
                    geojson = f"/api/v1/rows/{filled.row}/stocks"
                    limits = {"requests": args.requests, "seconds": args.seconds, "pid": proc.pid}
                    status = sequential(url, "/api/v1/status", **limits)
                    stocks = sequential(url, geojson, **limits)
                    status_c = concurrent(url, "/api/v1/status", threads=args.concurrency,
                                          requests=args.requests, seconds=args.seconds)  # fmt: skip
                    stocks_c = concurrent(url, geojson, threads=args.concurrency,
                                          requests=args.requests, seconds=args.seconds)  # fmt: skip
                    n_features = len(httpx.get(f"{url}{geojson}", headers={"Authorization": f"Bearer {SECRET}"})
                                     .json()["features"])  # fmt: skip
                finally:
                    proc.terminate()
                    proc.wait(timeout=30)
    print(
        json.dumps(
            {
                "bench": "api",
                "cpus": os.cpu_count(),
                "status_rps": status["rps"],
                "status_p50_ms": status["p50_ms"],
                "status_p99_ms": status["p99_ms"],
                "status_server_cpu_ms": status["server_cpu_ms"],
                f"status_rps_{args.concurrency}conn": status_c,
                "stocks_geojson_rps": stocks["rps"],
                "stocks_geojson_p50_ms": stocks["p50_ms"],
                "stocks_geojson_p99_ms": stocks["p99_ms"],
                "stocks_geojson_server_cpu_ms": stocks["server_cpu_ms"],
                f"stocks_geojson_rps_{args.concurrency}conn": stocks_c,
                "stocks_geojson_features": n_features,
                "stocks_geojson_bytes": stocks["bytes"],
                "requests_per_measurement": {"status": status["requests"], "stocks": stocks["requests"]},
            }
        )
    )


if __name__ == "__main__":
    main()
