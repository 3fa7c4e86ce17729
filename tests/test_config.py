from __future__ import annotations

from pathlib import Path

import pytest
from click.testing import CliRunner

from vinemap import config as cfg
from vinemap.cli import main


def test_file_then_env_then_overrides(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    path = tmp_path / "vinemap.toml"
    path.write_text('root = "/srv/vm"\n[gnss]\nport = "/dev/ttyUSB3"\nbaudrate = 9600\n')
    monkeypatch.setenv("VINEMAP_CONFIG", str(path))
    monkeypatch.setenv("VINEMAP_GNSS__BAUDRATE", "38400")
    c = cfg.load()
    assert c.gnss.port == "/dev/ttyUSB3" and c.gnss.baudrate == 38400
    assert c.logbook.path == Path("/srv/vm/logbook.sqlite")
    assert cfg.load(root=tmp_path).capture.data_dir == tmp_path / "data"


def test_invalid_config_is_a_clear_error(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    path = tmp_path / "vinemap.toml"
    path.write_text("[camera]\nsensors = 99\n")
    monkeypatch.setenv("VINEMAP_CONFIG", str(path))
    result = CliRunner().invoke(main, ["config", "show"])
    assert result.exit_code != 0 and "invalid configuration" in result.output and "sensors" in result.output


def test_config_show_documents_every_setting(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.setenv("VINEMAP_CONFIG", str(tmp_path / "absent.toml"))
    out = CliRunner().invoke(main, ["config", "show"]).output
    settings = [ln for ln in out.splitlines() if " = " in ln and not ln.startswith("#")]
    lines = out.splitlines()
    for ln in settings:
        assert lines[lines.index(ln) - 1].startswith("# "), f"undocumented setting: {ln}"
    assert "[gnss]" in out and "[server]" in out


def test_every_command_has_help() -> None:
    runner = CliRunner()
    top = runner.invoke(main, ["--help"])
    assert top.exit_code == 0
    from vinemap.cli import COMMANDS, LazyGroup

    group = main
    assert isinstance(group, LazyGroup)
    for name in COMMANDS:
        cmd = group.get_command(None, name)  # type: ignore[arg-type]
        if cmd is None:
            continue
        res = runner.invoke(main, [name, "--help"])
        assert res.exit_code == 0 and "Usage" in res.output, name
        for sub in getattr(cmd, "commands", {}):
            res = runner.invoke(main, [name, sub, "--help"])
            assert res.exit_code == 0 and "Usage" in res.output, f"{name} {sub}"


def test_config_show_defaults_ignores_file_and_environment(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    path = tmp_path / "vinemap.toml"
    path.write_text('[gnss]\nport = "/dev/ttyUSB3"\n')
    monkeypatch.setenv("VINEMAP_CONFIG", str(path))
    monkeypatch.setenv("VINEMAP_CAMERA__URL", "sim://sequoia")
    assert cfg.load().gnss.port == "/dev/ttyUSB3"
    out = CliRunner().invoke(main, ["config", "show", "--defaults"]).output
    assert 'port = "/dev/ttyACM0"' in out and 'url = "usb://19cf:5039"' in out and "[doctor]" in out
    assert cfg.defaults().camera.url == "usb://19cf:5039"
