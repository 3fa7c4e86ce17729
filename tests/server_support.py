"""Helpers for tests/test_server_*.py: tokens, a filled logbook, the app, a real uvicorn server."""

from __future__ import annotations

import socket
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import uvicorn
from fastapi import FastAPI

from bench.support.logbook_fill import Filled, fill
from logbook import Logbook
from server.app import create_app
from server.auth import hash_secret
from server.settings import ServerSettings, Token

SECRETS = {"driver": "vm_driver-secret", "office": "vm_office-secret", "admin": "vm_admin-secret"}


def auth(role: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {SECRETS[role]}"}


def settings(**kw: Any) -> ServerSettings:
    tokens = [Token(name=f"{role} token", role=role, sha256=hash_secret(s)) for role, s in SECRETS.items()]
    return ServerSettings(tokens=tokens, **kw)


@dataclass
class Env:
    root: Path
    logbook_path: Path
    data_dir: Path
    socket: Path
    filled: Filled


def make_env(root: Path, **fill_args: Any) -> Env:
    logbook_path = root / "logbook.sqlite"
    data_dir = root / "data"
    with Logbook(logbook_path) as lb:
        filled = fill(lb, data_dir, **fill_args)
    return Env(root, logbook_path, data_dir, root / "run" / "capture.sock", filled)


def make_app(env: Env, **kw: Any) -> FastAPI:
    return create_app(
        settings(**kw),
        logbook_path=env.logbook_path,
        data_dir=env.data_dir,
        control_socket=env.socket,
        work_dir=env.root / "work",
    )


def add_crop_and_report(env: Env, stock_id: int, rgb_path: str | None = None) -> int:
    """A crop of ``stock_id`` (its file at ``rgb_path`` under the work directory, default where publish
    writes it) and every acquisition's report, as the worker's publish step leaves them; returns the view id."""
    import json
    import sqlite3

    import cv2
    import numpy as np

    from logbook import stock_views

    conn = sqlite3.connect(env.logbook_path)
    try:
        acq, index = conn.execute(
            "SELECT acquisition_id, target_index FROM stock_observations WHERE stock_id=? AND target_index IS NOT NULL "
            "ORDER BY acquisition_id LIMIT 1", (stock_id,)).fetchone()  # fmt: skip
        uuid = conn.execute("SELECT uuid FROM acquisitions WHERE id=?", (acq,)).fetchone()[0]
        uuids = [r[0] for r in conn.execute("SELECT uuid FROM acquisitions")]
    finally:
        conn.close()
    ok, png = cv2.imencode(".png", np.zeros((4, 4), np.uint8))
    for u in uuids:
        folder = env.root / "work" / u / "publish"
        (folder / "crops").mkdir(parents=True, exist_ok=True)
        (folder / "track.png").write_bytes(png.tobytes())
        (folder / "report.html").write_text('<h1>Acquisition</h1><img src="track.png"><img src="../../x.png">')
    ok, jpg = cv2.imencode(".jpg", np.full((128, 64, 3), 90, np.uint8))
    (env.root / "work" / uuid / "publish" / "crops" / f"t{index}_r1.jpg").write_bytes(jpg.tobytes())
    view = {"target_index": index, "rank": 1, "image_name": "IMG_0001_RGB.JPG", "score": 0.9, "points": 120,
            "box": json.dumps([10, 20, 74, 148]), "width": 64, "height": 128,
            "outline": json.dumps([[5, 5], [60, 8], [40, 120]]), "rgb_path": rgb_path or f"{uuid}/publish/crops/t{index}_r1.jpg",
            "ndvi_path": None}  # fmt: skip
    with Logbook(env.logbook_path) as book:
        book.submit(lambda c: stock_views.replace(c, acq, [view])).result()
        return int(book.submit(lambda c: c.execute("SELECT max(id) FROM stock_views").fetchone()[0]).result())


class LiveServer:
    """The app under a real uvicorn on 127.0.0.1 (a free port), in a thread; a context manager."""

    def __init__(self, app: FastAPI, **config: Any) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.sock.bind(("127.0.0.1", 0))
        self.port = self.sock.getsockname()[1]
        self.server = uvicorn.Server(uvicorn.Config(app, log_level="warning", lifespan="on", **config))
        self.thread = threading.Thread(target=self.server.run, kwargs={"sockets": [self.sock]}, daemon=True)

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def __enter__(self) -> LiveServer:
        self.thread.start()
        deadline = time.monotonic() + 20
        while not self.server.started:  # uvicorn offers no event to wait on; poll its flag
            if not self.thread.is_alive() or time.monotonic() > deadline:
                raise RuntimeError("uvicorn did not start")
            time.sleep(0.02)
        return self

    def __exit__(self, *exc: object) -> None:
        self.server.should_exit = True
        self.thread.join(timeout=20)
        self.sock.close()
