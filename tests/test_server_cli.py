"""`vinemap serve` (HTTPS, refusing plain HTTP off loopback) and `vinemap token create`."""

from __future__ import annotations

import re
import shutil
import ssl
import subprocess
import tomllib
from pathlib import Path

import httpx
import pytest
from click.testing import CliRunner

from server.auth import authenticate, hash_secret
from server.settings import ServerSettings, Token
from tests.server_support import Env, LiveServer, make_app
from vinemap import config as cfg
from vinemap.cli import main
from vinemap.commands.serve import ServeError, is_loopback, uvicorn_options

pytest_plugins = ("tests.server_fixtures",)
TOKEN = Token(name="t", role="admin", sha256=hash_secret("s"))


def test_loopback_names() -> None:
    assert all(is_loopback(h) for h in ("127.0.0.1", "127.3.4.5", "::1", "[::1]", "localhost"))
    assert not any(is_loopback(h) for h in ("0.0.0.0", "::", "192.168.1.20", "vinemap.local", ""))


def test_plain_http_only_on_loopback(tmp_path: Path) -> None:
    assert "ssl_certfile" not in uvicorn_options(ServerSettings(tokens=[TOKEN]))
    with pytest.raises(ServeError, match="refusing plain HTTP on 0.0.0.0"):
        uvicorn_options(ServerSettings(host="0.0.0.0", tokens=[TOKEN]))
    with pytest.raises(ServeError, match="both"):
        uvicorn_options(ServerSettings(host="0.0.0.0", tls_cert=tmp_path / "c.pem", tokens=[TOKEN]))
    with pytest.raises(ServeError, match="not found"):
        uvicorn_options(
            ServerSettings(host="0.0.0.0", tls_cert=tmp_path / "c", tls_key=tmp_path / "k", tokens=[TOKEN])
        )
    with pytest.raises(ServeError, match="no API tokens"):
        uvicorn_options(ServerSettings())
    (tmp_path / "c").write_text("cert")
    (tmp_path / "k").write_text("key")
    opts = uvicorn_options(
        ServerSettings(host="0.0.0.0", tls_cert=tmp_path / "c", tls_key=tmp_path / "k", tokens=[TOKEN])
    )
    assert opts["ssl_certfile"] == str(tmp_path / "c") and opts["host"] == "0.0.0.0"


def test_serve_command_refuses_and_says_why(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    conf = tmp_path / "vinemap.toml"
    conf.write_text(f'root = "{tmp_path}"\n[server]\nhost = "0.0.0.0"\n')
    monkeypatch.setenv("VINEMAP_CONFIG", str(conf))
    result = CliRunner().invoke(main, ["serve"])
    assert result.exit_code != 0 and "refusing plain HTTP" in result.output
    result = CliRunner().invoke(main, ["serve", "--host", "127.0.0.1"])
    assert result.exit_code != 0 and "no API tokens" in result.output


def test_token_create_prints_secret_once_and_toml(tmp_path: Path) -> None:
    result = CliRunner().invoke(main, ["token", "create", "--role", "driver", "--name", 'Cab "tablet"'])
    assert result.exit_code == 0, result.output
    secret = re.search(r"(vm_\S+)", result.output).group(1)  # type: ignore[union-attr]
    assert result.output.count(secret) == 1
    snippet = result.output[result.output.index("[[server.tokens]]") :]
    tokens = ServerSettings.model_validate(tomllib.loads(snippet)["server"]).tokens
    assert tokens[0].name == 'Cab "tablet"' and tokens[0].role == "driver"
    assert authenticate(tokens, secret) is tokens[0] and tokens[0].sha256 == hash_secret(secret)
    assert CliRunner().invoke(main, ["token", "create", "--role", "boss"]).exit_code != 0


def test_token_create_appends_to_the_config(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    conf = tmp_path / "vinemap.toml"
    conf.write_text(
        f'root = "{tmp_path}"\n[server]\nport = 8443\n[[server.tokens]]\nname = "old"\nrole = "office"\nsha256 = "{"0" * 64}"\n[gnss]\nbaudrate = 9600'
    )
    conf.chmod(0o640)
    result = CliRunner().invoke(main, ["token", "create", "--role", "admin", "--config-file", str(conf)])
    assert result.exit_code == 0, result.output
    secret = re.search(r"(vm_\S+)", result.output).group(1)  # type: ignore[union-attr]
    monkeypatch.setenv("VINEMAP_CONFIG", str(conf))
    loaded = cfg.load()
    assert [t.name for t in loaded.server.tokens] == ["old", "admin"] and loaded.server.port == 8443
    assert loaded.gnss.baudrate == 9600 and authenticate(loaded.server.tokens, secret) is not None
    assert conf.stat().st_mode & 0o777 == 0o640


def test_token_append_refused_when_it_would_break_the_file(tmp_path: Path) -> None:
    conf = tmp_path / "vinemap.toml"
    before = "[server]\ntokens = []\n"  # an inline array cannot take [[server.tokens]] after it
    conf.write_text(before)
    result = CliRunner().invoke(main, ["token", "create", "--role", "office", "--config-file", str(conf)])
    assert result.exit_code != 0 and "add it by hand" in result.output
    assert conf.read_text() == before and "vm_" not in result.output  # no secret handed out for nothing


@pytest.mark.skipif(shutil.which("openssl") is None, reason="openssl not installed")
def test_https_with_a_configured_certificate(env: Env, tmp_path: Path) -> None:
    cert, key = tmp_path / "cert.pem", tmp_path / "key.pem"
    subprocess.run(
        ["openssl", "req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", str(key), "-out", str(cert),
         "-days", "1", "-subj", "/CN=127.0.0.1", "-addext", "subjectAltName=IP:127.0.0.1"],
        check=True, capture_output=True,
    )  # fmt: skip
    settings = ServerSettings(host="0.0.0.0", tls_cert=cert, tls_key=key, tokens=[TOKEN])
    opts = uvicorn_options(settings)
    tls = {k: opts[k] for k in ("ssl_certfile", "ssl_keyfile")}
    with LiveServer(make_app(env), **tls) as live:
        url = f"https://127.0.0.1:{live.port}"
        trust = ssl.create_default_context(cafile=str(cert))
        r = httpx.get(f"{url}/api/v1/health", verify=trust)
        assert r.status_code == 200 and r.json()["status"] == "ok"
        with pytest.raises(httpx.HTTPError):  # the certificate is not trusted by default
            httpx.get(f"{url}/api/v1/health")
        with pytest.raises(httpx.HTTPError):  # and no plain HTTP on that port
            httpx.get(f"http://127.0.0.1:{live.port}/api/v1/health", timeout=5)


def test_vinemap_serve_runs_the_app(env: Env, tmp_path: Path) -> None:
    """The real command in its own process, on loopback, against the filled logbook."""
    import os
    import socket
    import sys
    import time

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    conf = tmp_path / "vinemap.toml"
    conf.write_text(
        f'[logbook]\npath = "{env.logbook_path}"\n[capture]\ndata_dir = "{env.data_dir}"\nsocket = "{env.socket}"\n'
        f'[server]\nport = {port}\n[[server.tokens]]\nname = "t"\nrole = "office"\nsha256 = "{hash_secret("s")}"\n'
    )
    exe = Path(sys.executable).with_name("vinemap")
    proc = subprocess.Popen([str(exe), "serve"], env={**os.environ, "VINEMAP_CONFIG": str(conf)},
                            stderr=subprocess.PIPE, text=True)  # fmt: skip
    try:
        deadline = time.monotonic() + 60
        while True:  # the child's readiness cannot be awaited across processes: poll it
            assert proc.poll() is None, proc.stderr.read() if proc.stderr else ""
            try:
                r = httpx.get(
                    f"http://127.0.0.1:{port}/api/v1/acquisitions", headers={"Authorization": "Bearer s"}
                )
                break
            except httpx.ConnectError:
                assert time.monotonic() < deadline, "vinemap serve did not come up"
                time.sleep(0.1)
        assert r.status_code == 200 and r.json()["total"] == 3
    finally:
        proc.terminate()
        proc.wait(timeout=30)
    assert proc.returncode in (0, -15)
