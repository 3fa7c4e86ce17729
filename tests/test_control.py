from __future__ import annotations

import socket

import pytest

from capture.control import ControlClient, ControlError, ControlServer


def _handler(req):
    if req["cmd"] == "status":
        return {"state": "idle"}
    if req["cmd"] == "start":
        raise ControlError("camera not connected")
    raise ValueError("boom")


def test_round_trip_and_errors(tmp_path) -> None:
    path = tmp_path / "c.sock"
    with ControlServer(path, _handler):
        client = ControlClient(path)
        assert client.status() == {"ok": True, "state": "idle"}
        with pytest.raises(ControlError, match="camera not connected"):
            client.start(row="3")
        with pytest.raises(ControlError, match="ValueError: boom"):
            client.stop()
        with socket.socket(socket.AF_UNIX) as s:  # garbage gets an error reply, the server lives on
            s.connect(str(path))
            s.sendall(b"\xff\xfe not json\n")
            assert b'"ok": false' in s.recv(4096)
        assert client.status()["state"] == "idle"
    assert not path.exists()


def test_no_daemon_is_a_clear_error(tmp_path) -> None:
    with pytest.raises(ControlError, match="not running"):
        ControlClient(tmp_path / "absent.sock").status()
