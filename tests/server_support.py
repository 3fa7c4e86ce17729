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

from logbook import Logbook
from server.app import create_app
from server.auth import hash_secret
from server.settings import ServerSettings, Token
from tests.hil_mocks.logbook_fill import Filled, fill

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
