"""Security: tokens on every route, roles, no file outside the data directory, the body limit."""

from __future__ import annotations

import builtins
import http.client
import io
import os
import re
import sqlite3
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient

from server import auth as server_auth
from server.auth import authenticate, hash_secret
from server.settings import Token
from tests.server_support import SECRETS, Env, LiveServer, auth, make_app

pytest_plugins = ("tests.server_fixtures",)

ROLES = ("driver", "office", "admin")
# Who may call what, written out here independently of server/auth.py; every route must be listed.
STATUS, CONTROL, READ, ADMIN = (
    {"driver", "office", "admin"},
    {"driver", "admin"},
    {"office", "admin"},
    {"admin"},
)
EXPECTED: dict[tuple[str, str], set[str]] = {
    ("GET", "/api/v1/status"): STATUS,
    ("POST", "/api/v1/acquisitions/start"): CONTROL,
    ("POST", "/api/v1/acquisitions/stop"): CONTROL,
    ("POST", "/api/v1/acquisitions/{acquisition_id}/promote"): ADMIN,
    ("GET", "/metrics"): READ,
    ("HEAD", "/api/v1/images/{image_id}/file"): READ,
    **{
        ("GET", p): READ
        for p in (
            "/api/v1/acquisitions",
            "/api/v1/acquisitions/{acquisition_id}",
            "/api/v1/acquisitions/{acquisition_id}/report",
            "/api/v1/captures",
            "/api/v1/captures/{capture_id}",
            "/api/v1/images",
            "/api/v1/images/{image_id}",
            "/api/v1/images/{image_id}/file",
            "/api/v1/images/{image_id}/thumbnail",
            "/api/v1/track/{acquisition_id}",
            "/api/v1/rows",
            "/api/v1/rows/{row}",
            "/api/v1/rows/{row}/stocks",
            "/api/v1/stocks",
            "/api/v1/stocks/{stock_id}",
            "/api/v1/stocks/{stock_id}/history",
            "/api/v1/stocks/{stock_id}/images",
            "/api/v1/stocks/{stock_id}/images/{view_id}/{kind}",
            "/api/v1/jobs",
            "/api/v1/jobs/{job_id}",
            "/api/v1/exports/stocks.geojson",
            "/api/v1/exports/stocks.csv",
            "/api/v1/exports/captures.csv",
        )
    },
}
PUBLIC = {("GET", "/api/v1/health")}


def operations(client: TestClient) -> list[tuple[str, str]]:
    schema = client.get("/openapi.json", headers=auth("office")).json()
    return sorted((m.upper(), p) for p, ops in schema["paths"].items() for m in ops)


def concrete(env: Env, path: str) -> str:
    f = env.filled
    image = next(iter(f.files))
    values = {
        "acquisition_id": f.target_id,
        "capture_id": f.capture_ids[0],
        "image_id": image,
        "stock_id": f.stock_ids[0],
        "job_id": f.job_ids[0],
        "row": f.row,
        "view_id": 1,
        "kind": "rgb",
    }
    url = re.sub(r"\{(\w+)\}", lambda m: str(values[m.group(1)]), path)
    return url + (f"?acquisition_id={f.reference_id}" if path.endswith("captures.csv") else "")


def test_every_route_is_classified(client: TestClient) -> None:
    assert set(operations(client)) == set(EXPECTED) | PUBLIC


def test_every_route_needs_a_token(client: TestClient, env: Env) -> None:
    for method, path in operations(client):
        if (method, path) in PUBLIC:
            continue
        url = concrete(env, path)
        for headers in (
            {},
            {"Authorization": "Bearer vm_wrong"},
            {"Authorization": "Basic YWRtaW46YWRtaW4="},
            {"Authorization": "Bearer "},
            {"Authorization": f"bearer{SECRETS['admin']}"},
        ):
            r = client.request(method, url, headers=headers)
            assert r.status_code == 401, (method, url, headers, r.text)
            assert r.headers["www-authenticate"] == "Bearer"
            assert method == "HEAD" or r.json()["error"]["code"] == "unauthorized"  # HEAD has no body
    assert client.get("/openapi.json").status_code == 401
    assert client.get("/api/v1/health").status_code == 200


def test_weaker_roles_are_forbidden(client: TestClient, env: Env) -> None:
    checked = 0
    for (method, path), allowed in sorted(EXPECTED.items()):
        url = concrete(env, path)
        for role in ROLES:
            r = client.request(method, url, headers=auth(role))
            if role in allowed:
                assert r.status_code not in (401, 403), (role, method, url, r.text)
            else:
                assert r.status_code == 403, (role, method, url, r.text)
                assert method == "HEAD" or r.json()["error"]["code"] == "forbidden"
                checked += 1
    assert checked >= 25  # driver on every read, office on start/stop/promote


def test_pages_and_assets_are_the_only_open_doors(client: TestClient) -> None:
    for url in ("/", "/driver", "/office", "/static/style.css", "/api/v1/health"):
        assert client.get(url, follow_redirects=False).status_code in (200, 307), url
    for url in ("/docs", "/redoc", "/openapi.json", "/metrics", "/api/v1/status"):
        assert client.get(url).status_code in (401, 404), url  # no Swagger page (it would need a CDN)


def test_tokens_compared_in_constant_time_over_all(monkeypatch: pytest.MonkeyPatch) -> None:
    tokens = [Token(name=f"t{i}", role="office", sha256=hash_secret(f"s{i}")) for i in range(5)]
    calls = []
    real = server_auth.hmac.compare_digest

    def counting(a: Any, b: Any) -> bool:
        calls.append((a, b))
        return real(a, b)

    monkeypatch.setattr(server_auth.hmac, "compare_digest", counting)
    assert authenticate(tokens, "s0") is tokens[0]
    assert len(calls) == 5  # no early exit on the first match
    assert authenticate(tokens, "s9") is None and authenticate([], "s0") is None
    stored = Token(name="upper", role="admin", sha256=hash_secret("x").upper().lower())
    assert authenticate([stored], "x") is stored


# -- files ------------------------------------------------------------------------------------------------
SECRET_TEXT = "TOP-SECRET-CONTENT-do-not-serve"


@pytest.fixture
def secret(env: Env) -> Path:
    path = env.root / "secret.txt"  # beside the data directory, not in it
    path.write_text(SECRET_TEXT)
    return path


@pytest.fixture
def opened(monkeypatch: pytest.MonkeyPatch) -> Iterator[list[str]]:
    """Every path opened by Python code while the test runs (builtins.open, io.open, os.open)."""
    seen: list[str] = []
    real_open, real_os_open = builtins.open, os.open

    def spy_open(file: Any, *args: Any, **kwargs: Any) -> Any:
        if isinstance(file, str | bytes | os.PathLike):
            seen.append(os.fsdecode(os.path.abspath(file)))
        return real_open(file, *args, **kwargs)

    def spy_os_open(path: Any, *args: Any, **kwargs: Any) -> int:
        seen.append(os.fsdecode(os.path.abspath(path)))
        return real_os_open(path, *args, **kwargs)

    monkeypatch.setattr(builtins, "open", spy_open)
    monkeypatch.setattr(io, "open", spy_open)
    monkeypatch.setattr(os, "open", spy_os_open)
    yield seen


def test_logbook_paths_leading_out_are_refused_unread(env: Env, secret: Path, opened: list[str]) -> None:
    data = env.data_dir
    (data / "link.txt").symlink_to(secret)
    (data / "linkdir").symlink_to(env.root, target_is_directory=True)
    (data / "sub").mkdir()
    crafted = [
        str(secret),
        "../secret.txt",
        "sub/../../secret.txt",
        "link.txt",
        "linkdir/secret.txt",
        ".",
        "sub",
        "",
        "x\x00y",
        "/etc/passwd",
        "../../../../../../etc/passwd",
    ]
    image_ids = list(env.filled.files)[: len(crafted)]
    conn = sqlite3.connect(env.logbook_path)
    for image_id, path in zip(image_ids, crafted, strict=True):
        conn.execute("UPDATE images SET path = ?, sha256 = NULL WHERE id = ?", [path, image_id])
    conn.commit()
    conn.close()
    with TestClient(make_app(env)) as client:
        for image_id, path in zip(image_ids, crafted, strict=True):
            for url in (f"/api/v1/images/{image_id}/file", f"/api/v1/images/{image_id}/thumbnail"):
                r = client.get(url, headers=auth("office"))
                assert r.status_code == 404, (path, url, r.status_code)
                assert SECRET_TEXT not in r.text and "root:" not in r.text
        good_id, good_path = list(env.filled.files.items())[-1]
        assert client.get(f"/api/v1/images/{good_id}/file", headers=auth("office")).status_code == 200
    assert str(good_path) in opened  # the spy sees opens...
    assert str(secret) not in opened and "/etc/passwd" not in opened  # ...and the secret was never one


RAW_PATHS = [
    "/static/../server/app.py",
    "/static/..%2f..%2fserver%2fapp.py",
    "/static/%2e%2e/%2e%2e/etc/passwd",
    "/static/%2e%2e%2f%2e%2e%2fsecret.txt",
    "/static/....//....//etc/passwd",
    "/static/..",
    "/static/%00",
    "/static/style.css%00.html",
    "/static/~root",
    "/driver/../../etc/passwd",
    "/office/%2e%2e/secret.txt",
    "/api/v1/images/..%2f..%2f..%2fsecret.txt/file",
    "/api/v1/images/1/file/../../../../secret.txt",
    "/api/v1/images/%2e%2e/file",
    "/api/v1/images/-1/file",
    "/api/v1/images/0x1/thumbnail",
    "/api/v1/images/1e3/file",
    "/api/v1/images/99999999999999999999999/file",
    "/api/v1/rows/..%2f..%2fsecret.txt/stocks",
    "//etc/passwd",
    "/%2e%2e/%2e%2e/etc/passwd",
]


def test_raw_traversal_urls_over_real_http(env: Env, secret: Path, opened: list[str]) -> None:
    with LiveServer(make_app(env)) as live:
        for raw in RAW_PATHS:
            conn = http.client.HTTPConnection("127.0.0.1", live.port, timeout=10)
            conn.putrequest("GET", raw, skip_accept_encoding=True)  # sent byte for byte, not normalised
            conn.putheader("Authorization", auth("admin")["Authorization"])
            conn.endheaders()
            r = conn.getresponse()
            body = r.read().decode("latin-1")
            conn.close()
            assert r.status in (400, 404), (raw, r.status, body[:200])
            assert SECRET_TEXT not in body and "root:x:0" not in body and "def create_app" not in body, raw
    assert str(secret) not in opened and "/etc/passwd" not in opened


# -- body size --------------------------------------------------------------------------------------------
def test_oversized_bodies_get_413(env: Env) -> None:
    with TestClient(make_app(env, max_body_bytes=1024)) as client:
        big = b'{"row": "' + b"1" * 5000 + b'"}'
        for headers in (auth("driver"), {}):
            r = client.post(
                "/api/v1/acquisitions/start",
                headers={**headers, "Content-Type": "application/json"},
                content=big,
            )
            assert r.status_code == 413 and r.json()["error"]["code"] == "payload_too_large"
        r = client.request(
            "GET", "/api/v1/status", headers=auth("driver"), content=b"x" * 2048
        )  # none is read
        assert r.status_code == 413

        def chunks() -> Iterator[bytes]:  # no Content-Length: counted as it streams in
            yield b'{"row": "'
            for _ in range(8):
                yield b"2" * 512
            yield b'"}'

        r = client.post("/api/v1/acquisitions/start", headers=auth("driver"), content=chunks())
        assert r.status_code == 413 and r.json()["error"]["status"] == 413
        small = client.post("/api/v1/acquisitions/start", headers=auth("driver"), json={"row": "9" * 100})
        assert small.status_code == 422  # under the limit it reaches validation (row too long)
        bad_length = client.post(
            "/api/v1/acquisitions/stop", headers={**auth("driver"), "Content-Length": "abc"}
        )
        assert bad_length.status_code in (400, 413)


def test_oversized_chunked_body_over_real_http(env: Env) -> None:
    with LiveServer(make_app(env, max_body_bytes=4096)) as live:
        conn = http.client.HTTPConnection("127.0.0.1", live.port, timeout=10)
        body = (b"x" * 1024 for _ in range(64))
        conn.request(
            "POST",
            "/api/v1/acquisitions/start",
            body=body,
            encode_chunked=True,
            headers={**auth("driver"), "Content-Type": "application/json"},
        )
        r = conn.getresponse()
        assert r.status == 413 and b"payload_too_large" in r.read()
        conn.close()
