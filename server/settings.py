from __future__ import annotations

from pathlib import Path

from pydantic import BaseModel, Field


class Token(BaseModel):
    """One API token, stored hashed (``vinemap token create`` prints the secret once)."""

    name: str = Field(description="Who holds it.")
    role: str = Field(pattern="^(driver|office|admin)$", description="driver, office or admin.")
    sha256: str = Field(pattern="^[0-9a-f]{64}$", description="Hex SHA-256 of the secret.")


class ServerSettings(BaseModel):
    """The local REST API and pages."""

    host: str = Field(
        default="127.0.0.1", description="Listen address; plain HTTP is allowed only on loopback."
    )
    port: int = Field(default=8080, ge=1, le=65535, description="Listen port.")
    tls_cert: Path | None = Field(default=None, description="PEM certificate; HTTPS when set with tls_key.")
    tls_key: Path | None = Field(default=None, description="PEM private key.")
    tokens: list[Token] = Field(default_factory=list, description="Accepted bearer tokens (hashed).")
    max_body_bytes: int = Field(
        default=1_000_000, ge=1, description="Larger request bodies are refused with 413."
    )
    status_timeout_s: float = Field(
        default=2.0,
        gt=0,
        description="Longest wait for the capture daemon's status (the driver page polls it).",
    )
    control_timeout_s: float = Field(
        default=15.0, gt=0, description="Longest wait for the daemon to start or stop a row."
    )
    gnss_stale_s: float = Field(
        default=3.0, gt=0, description="A GNSS fix older than this shows the red light."
    )
    disk_warn_bytes: int = Field(
        default=5_000_000_000, ge=0, description="Free space under this shows the amber light."
    )
    disk_low_bytes: int = Field(
        default=1_000_000_000, ge=0, description="Free space under this shows the red light."
    )
