"""The capture daemon's control socket: one JSON object per line over a Unix domain socket.

Request: ``{"cmd": "start"|"stop"|"status", ...arguments}``. Reply: ``{"ok": true, ...}`` or
``{"ok": false, "error": "message"}``. The CLI (``vinemap start/stop/status``) and the server use
:class:`ControlClient`; the daemon serves a handler with :class:`ControlServer`.
"""

from __future__ import annotations

import json
import logging
import os
import socket
import socketserver
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any

logger = logging.getLogger(__name__)

MAX_LINE = 64 * 1024
Handler = Callable[[dict[str, Any]], dict[str, Any]]


class ControlError(Exception):
    """The daemon could not be reached or refused the command."""


class ControlClient:
    def __init__(self, path: str | Path, timeout: float = 10.0) -> None:
        self.path = Path(path)
        self.timeout = timeout

    def request(self, cmd: str, **args: Any) -> dict[str, Any]:
        """Send one command, return the daemon's reply; raise ``ControlError`` on failure or refusal."""
        try:
            with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as sock:
                sock.settimeout(self.timeout)
                sock.connect(str(self.path))
                sock.sendall(json.dumps({"cmd": cmd, **args}).encode() + b"\n")
                data = b""
                while not data.endswith(b"\n"):
                    chunk = sock.recv(65536)
                    if not chunk:
                        break
                    data += chunk
        except (FileNotFoundError, ConnectionRefusedError) as err:
            raise ControlError(f"capture daemon not running (no socket at {self.path})") from err
        except OSError as err:
            raise ControlError(f"capture daemon at {self.path}: {err}") from err
        try:
            reply = json.loads(data)
        except json.JSONDecodeError as err:
            raise ControlError(f"capture daemon sent an unreadable reply: {data[:200]!r}") from err
        if not reply.get("ok"):
            raise ControlError(reply.get("error") or "command refused")
        return reply

    def start(self, row: str | None = None, role: str | None = None) -> dict[str, Any]:
        return self.request("start", row=row, role=role)

    def stop(self) -> dict[str, Any]:
        return self.request("stop")

    def status(self) -> dict[str, Any]:
        return self.request("status")


class ControlServer:
    """Serves ``handler(request) -> reply`` on a Unix socket, one thread per connection."""

    def __init__(self, path: str | Path, handler: Handler) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        if self.path.exists() or self.path.is_symlink():
            self.path.unlink()  # a stale socket from a killed daemon
        outer = self

        class _Conn(socketserver.StreamRequestHandler):
            def handle(self) -> None:
                line = self.rfile.readline(MAX_LINE + 1)
                self.wfile.write(json.dumps(outer._dispatch(line)).encode() + b"\n")

        self._server = socketserver.ThreadingUnixStreamServer(str(self.path), _Conn)
        self._server.daemon_threads = True
        os.chmod(self.path, 0o660)
        self._handler = handler
        self._thread = threading.Thread(target=self._server.serve_forever, name="control", daemon=True)

    def _dispatch(self, line: bytes) -> dict[str, Any]:
        if len(line) > MAX_LINE:
            return {"ok": False, "error": f"request longer than {MAX_LINE} bytes"}
        try:
            request = json.loads(line)
        except (json.JSONDecodeError, UnicodeDecodeError):
            return {"ok": False, "error": "request is not one JSON object on a line"}
        if not isinstance(request, dict) or not isinstance(request.get("cmd"), str):
            return {"ok": False, "error": 'request needs a "cmd" string'}
        try:
            reply = self._handler(request)
        except ControlError as err:
            return {"ok": False, "error": str(err)}
        except Exception as err:  # the daemon stays up whatever one command does
            logger.exception("control command %s failed", request.get("cmd"))
            return {"ok": False, "error": f"{type(err).__name__}: {err}"}
        return {"ok": True, **reply}

    def start(self) -> ControlServer:
        self._thread.start()
        return self

    def close(self) -> None:
        if self._thread.is_alive():
            self._server.shutdown()
        self._server.server_close()
        if self.path.exists():
            self.path.unlink()

    def __enter__(self) -> ControlServer:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()
