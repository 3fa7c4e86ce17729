from __future__ import annotations

from pathlib import Path

from pydantic import BaseModel, Field


class Token(BaseModel):
    """One API token, stored hashed (``vinemap token create`` prints the secret once)."""

    name: str = Field(description="Who holds it.")
    role: str = Field(pattern="^(driver|office|admin)$", description="driver, office or admin.")
    sha256: str = Field(description="Hex SHA-256 of the secret.")


class ServerSettings(BaseModel):
    """The local REST API and pages."""

    host: str = Field("127.0.0.1", description="Listen address; plain HTTP is allowed only on loopback.")
    port: int = Field(8080, description="Listen port.")
    tls_cert: Path | None = Field(None, description="PEM certificate; HTTPS when set with tls_key.")
    tls_key: Path | None = Field(None, description="PEM private key.")
    tokens: list[Token] = Field(default_factory=list, description="Accepted bearer tokens (hashed).")
    max_body_bytes: int = Field(1_000_000, description="Larger request bodies are refused with 413.")
