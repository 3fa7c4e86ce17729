"""The one place that knows the config file and the environment.

Sources, strongest first: keyword arguments, ``VINEMAP_*`` environment variables (nested with ``__``, e.g.
``VINEMAP_GNSS__PORT=/dev/ttyUSB0``), the TOML file (``VINEMAP_CONFIG`` or ``/etc/vinemap/vinemap.toml``),
the defaults. Each room receives its own section; no room imports this module.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any, ClassVar

from pydantic import BaseModel, Field, model_validator
from pydantic_settings import (
    BaseSettings,
    PydanticBaseSettingsSource,
    SettingsConfigDict,
    TomlConfigSettingsSource,
)

from capture.settings import CaptureSettings
from device.settings import CameraSettings, GnssSettings
from logbook.settings import LogbookSettings
from processing.settings import ProcessingSettings
from server.settings import ServerSettings

DEFAULT_CONFIG = Path("/etc/vinemap/vinemap.toml")


def config_path() -> Path:
    return Path(os.environ.get("VINEMAP_CONFIG", DEFAULT_CONFIG))


class DoctorSettings(BaseModel):
    """``vinemap doctor``: what a field install needs, in numbers."""

    day_bytes: int = Field(
        80_000_000_000,
        ge=0,
        description="Free space a day of rows needs in capture.data_dir: about 16 MB per capture (RGB JPEG and "
        "four 16-bit TIFF bands), 250 captures per 100 m row, 20 rows.",
    )
    camera_free_bytes: int = Field(
        4_000_000_000, ge=0, description="Free space a row of captures needs on the camera's own storage."
    )
    gnss_seconds: float = Field(2.0, gt=0, description="How long the doctor listens to the GNSS receiver.")
    gnss_min_rate_hz: float = Field(
        1.0, gt=0, description="Slowest fix rate the distance trigger can work with (10 Hz is best)."
    )
    clock_tolerance_s: float = Field(
        1.0, gt=0, description="Largest difference between GNSS time and the system clock."
    )


class VinemapConfig(BaseSettings):
    """The appliance's effective configuration."""

    model_config = SettingsConfigDict(env_prefix="VINEMAP_", env_nested_delimiter="__", extra="forbid")
    defaults_only: ClassVar[bool] = False  # True: neither file nor environment (see defaults())

    root: Path = Field(
        Path("/var/lib/vinemap"),
        description="State directory; logbook, data and work paths default below it unless set themselves.",
    )
    logbook: LogbookSettings = Field(default_factory=LogbookSettings)  # type: ignore[arg-type]
    gnss: GnssSettings = Field(default_factory=GnssSettings)  # type: ignore[arg-type]
    camera: CameraSettings = Field(default_factory=CameraSettings)  # type: ignore[arg-type]
    capture: CaptureSettings = Field(default_factory=CaptureSettings)  # type: ignore[arg-type]
    processing: ProcessingSettings = Field(default_factory=ProcessingSettings)  # type: ignore[arg-type]
    server: ServerSettings = Field(default_factory=ServerSettings)  # type: ignore[arg-type]
    doctor: DoctorSettings = Field(default_factory=DoctorSettings)  # type: ignore[arg-type]

    @model_validator(mode="after")
    def _paths_below_root(self) -> VinemapConfig:
        derived = [
            (self.logbook, "path", "logbook.sqlite"),
            (self.capture, "data_dir", "data"),
            (self.capture, "socket", "capture.sock"),
            (self.processing, "work_dir", "work"),
        ]
        if "root" in self.model_fields_set:
            for section, name, leaf in derived:
                if name not in section.model_fields_set:
                    setattr(section, name, self.root / leaf)
        return self

    @classmethod
    def settings_customise_sources(
        cls,
        settings_cls: type[BaseSettings],
        init_settings: PydanticBaseSettingsSource,
        env_settings: PydanticBaseSettingsSource,
        dotenv_settings: PydanticBaseSettingsSource,
        file_secret_settings: PydanticBaseSettingsSource,
    ) -> tuple[PydanticBaseSettingsSource, ...]:
        if cls.defaults_only:
            return (init_settings,)
        return (init_settings, env_settings, TomlConfigSettingsSource(settings_cls, toml_file=config_path()))


def load(**overrides: Any) -> VinemapConfig:
    """The effective config; ``overrides`` win over environment and file."""
    return VinemapConfig(**overrides)


class _Defaults(VinemapConfig):
    defaults_only: ClassVar[bool] = True


def defaults() -> VinemapConfig:
    """The documented defaults alone, neither file nor environment (what ``make install`` writes)."""
    return _Defaults()  # type: ignore[call-arg]  # every field has a default


def to_toml(config: BaseModel) -> str:
    """The config as TOML, each setting preceded by its description, so the output documents itself."""
    lines: list[str] = []
    _emit(config, [], lines)
    return "\n".join(lines).strip() + "\n"


def _emit(model: BaseModel, prefix: list[str], lines: list[str]) -> None:
    fields = type(model).model_fields
    scalars = [(n, f) for n, f in fields.items() if not isinstance(getattr(model, n), BaseModel | list)]
    tables = [(n, f) for n, f in fields.items() if isinstance(getattr(model, n), BaseModel)]
    arrays = [(n, f) for n, f in fields.items() if isinstance(getattr(model, n), list)]
    if prefix and (scalars or arrays):
        lines += ["", f"[{'.'.join(prefix)}]"]
    for name, field in scalars:
        value = getattr(model, name)
        if field.description:
            lines.append(f"# {field.description}")
        lines.append(f"{name} = {_toml_value(value)}" if value is not None else f"# {name} = (unset)")
    for name, field in arrays:
        items = getattr(model, name)
        if field.description:
            lines += ["", f"# {field.description}"]
        for item in items:
            lines.append(f"[[{'.'.join([*prefix, name])}]]")
            for key, val in item.model_dump(mode="json").items():
                lines.append(f"{key} = {_toml_value(val)}")
        if not items:
            lines.append(f"# [[{'.'.join([*prefix, name])}]] (none)")
    for name, _ in tables:
        _emit(getattr(model, name), [*prefix, name], lines)


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int | float):
        return repr(value)
    return json.dumps(str(value))
