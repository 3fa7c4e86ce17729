"""``vinemap serve`` (the REST API and pages under uvicorn) and ``vinemap token create``."""

from __future__ import annotations

import ipaddress
import json
import os
import tempfile
import tomllib
from pathlib import Path
from typing import Any

import click

from server.settings import ServerSettings, Token


class ServeError(Exception):
    """A configuration the server refuses to run with."""


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


def uvicorn_options(settings: ServerSettings) -> dict[str, Any]:
    """uvicorn.run keyword arguments; raises :class:`ServeError` for an unsafe or broken setup.

    HTTPS when tls_cert and tls_key are both set; plain HTTP only on a loopback address (the farm Wi-Fi is
    shared, and a token sent in clear there is a token given away). No token configured: refused too.
    """
    if (settings.tls_cert is None) != (settings.tls_key is None):
        raise ServeError("set both server.tls_cert and server.tls_key, or neither")
    tls = settings.tls_cert is not None and settings.tls_key is not None
    if not tls and not is_loopback(settings.host):
        raise ServeError(
            f"refusing plain HTTP on {settings.host}: set server.tls_cert and server.tls_key for HTTPS, "
            "or listen on 127.0.0.1"
        )
    for path in (settings.tls_cert, settings.tls_key):
        if path is not None and not Path(path).is_file():
            raise ServeError(f"TLS file not found: {path}")
    if not settings.tokens:
        raise ServeError("no API tokens configured; create one with `vinemap token create --role admin`")
    options: dict[str, Any] = {
        "host": settings.host,
        "port": settings.port,
        "server_header": False,
        "proxy_headers": False,
        "log_config": None,  # the CLI's logging (-v) applies
    }
    if tls:
        options |= {"ssl_certfile": str(settings.tls_cert), "ssl_keyfile": str(settings.tls_key)}
    return options


@click.command()
@click.option("--host", default=None, help="Listen address (default: server.host).")
@click.option("--port", type=int, default=None, help="Listen port (default: server.port).")
def serve(host: str | None, port: int | None) -> None:
    """Serve the REST API and the driver's and office's pages (HTTPS when a certificate is configured)."""
    import uvicorn

    from server.app import create_app
    from vinemap import config as cfg

    try:
        effective = cfg.load()
    except Exception as err:  # pydantic ValidationError or a TOML syntax error: say which file
        raise click.ClickException(f"invalid configuration ({cfg.config_path()}): {err}") from err
    updates = {k: v for k, v in (("host", host), ("port", port)) if v is not None}
    settings = effective.server.model_copy(update=updates)
    try:
        options = uvicorn_options(settings)
    except ServeError as err:
        raise click.ClickException(str(err)) from err
    app = create_app(
        settings,
        logbook_path=effective.logbook.path,
        data_dir=effective.capture.data_dir,
        control_socket=effective.capture.socket,
        work_dir=effective.processing.work_dir,
    )
    scheme = "https" if "ssl_certfile" in options else "http"
    click.echo(
        f"vinemap server on {scheme}://{settings.host}:{settings.port}/ ({len(settings.tokens)} tokens)",
        err=True,
    )
    uvicorn.run(app, **options)


@click.group()
def token() -> None:
    """Create API tokens."""


def _toml_str(text: str) -> str:
    # JSON string escapes are TOML basic-string escapes; DEL is the one control JSON leaves raw
    return json.dumps(text, ensure_ascii=False).replace("\x7f", "\\u007f")


def token_snippet(tok: Token) -> str:
    return f"[[server.tokens]]\nname = {_toml_str(tok.name)}\nrole = {_toml_str(tok.role)}\nsha256 = {_toml_str(tok.sha256)}\n"


def append_token(path: Path, tok: Token) -> None:
    """Append the token to a TOML config file, only if the result still parses and validates."""
    old = path.read_text() if path.exists() else ""
    new = old + ("" if not old or old.endswith("\n") else "\n") + "\n" + token_snippet(tok)
    try:
        data = tomllib.loads(new)
        settings = ServerSettings.model_validate(data.get("server", {}))
    except Exception as err:  # TOMLDecodeError or ValidationError: the file keeps its old content
        raise click.ClickException(
            f"{path}: adding the token would break the file ({err}); add it by hand"
        ) from err
    if tok.sha256 not in {t.sha256 for t in settings.tokens}:
        raise click.ClickException(f"{path}: the token did not land in server.tokens; add it by hand")
    mode = path.stat().st_mode & 0o777 if path.exists() else 0o600
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.")
    try:
        with os.fdopen(fd, "w") as f:
            f.write(new)
        os.chmod(tmp, mode)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


@token.command("create")
@click.option(
    "--role", type=click.Choice(["driver", "office", "admin"]), required=True, help="What it may do."
)
@click.option("--name", default=None, help="Who holds it (default: the role).")
@click.option(
    "--config-file",
    type=click.Path(dir_okay=False, path_type=Path),
    default=None,
    help="Append the hashed token to this TOML config file.",
)
def create(role: str, name: str | None, config_file: Path | None) -> None:
    """Make a token: the secret is printed once (only its SHA-256 is kept), with the TOML to add."""
    from server.auth import hash_secret, new_secret

    secret = new_secret()
    tok = Token(name=name or role, role=role, sha256=hash_secret(secret))
    if config_file is not None:
        append_token(config_file, tok)
    click.echo(f"token (shown once, give it to {tok.name}): {secret}")
    if config_file is not None:
        click.echo(f"added to {config_file}; restart vinemap-server to use it")
    else:
        click.echo("add to the config file (/etc/vinemap/vinemap.toml), then restart vinemap-server:\n")
        click.echo(token_snippet(tok), nl=False)
