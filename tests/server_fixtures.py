"""Pytest fixtures for tests/test_server_*.py (load with ``pytest_plugins = ("tests.server_fixtures",)``)."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest
from fastapi.testclient import TestClient

from bench.support.logbook_fill import RecordingDaemon
from capture.control import ControlServer
from logbook import Logbook
from tests.server_support import Env, make_app, make_env


@pytest.fixture
def env(tmp_path: Path) -> Env:
    return make_env(tmp_path)


@pytest.fixture
def client(env: Env) -> Iterator[TestClient]:
    with TestClient(make_app(env)) as c:
        yield c


@pytest.fixture
def daemon(env: Env) -> Iterator[RecordingDaemon]:
    """A real control socket served by a recording stand-in that writes the same logbook file."""
    with Logbook(env.logbook_path) as lb:
        recorder = RecordingDaemon(lb, env.data_dir, interval_s=0.1)
        with ControlServer(env.socket, recorder):
            yield recorder
        recorder.close()
