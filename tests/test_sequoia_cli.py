"""``vinemap camera`` against the virtual Sequoia (by URL, in-process)."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

from click.testing import CliRunner

from sim.sequoia import VirtualSequoia
from tests.hil_mocks import sequoia as hil
from vinemap.cli import main


def test_info() -> None:
    res = CliRunner().invoke(main, ["camera", "info", "--camera", "sim://sequoia"])
    assert res.exit_code == 0, res.output
    assert "Parrot S.A. Sequoia  firmware 1.2.0" in res.output and "SetGeotag: no" in res.output
    assert "0xD201 PhotoSensorEnableMask = 31" in res.output
    js = json.loads(
        CliRunner().invoke(main, ["camera", "info", "--camera", "sim://sequoia", "--json"]).output
    )
    assert js["device"]["vendor_extension_id"] == 0x1B and len(js["storages"]) == 2


def test_capture_and_download_with_progress(tmp_path: Path) -> None:
    vs = VirtualSequoia(name="cli-cam", image_source=hil.sized_source(200_000, 50_000))
    res = CliRunner().invoke(
        main, ["camera", "capture", "--camera", "sim://sequoia?id=cli-cam", "--count", "2"]
    )
    assert res.exit_code == 0, res.output
    assert res.output.count("5 files") == 2 and "_RGB.JPG" in res.output
    res = CliRunner().invoke(
        main,
        [
            "camera",
            "download",
            "--camera",
            "sim://sequoia?id=cli-cam&chunk=65536",
            "--last",
            "5",
            "--dest",
            str(tmp_path),
        ],
    )
    assert res.exit_code == 0, res.output
    files = sorted(tmp_path.iterdir())
    assert len(files) == 5 and all("_0001_" in f.name for f in files)
    for f in files:
        assert f"sha256 {hashlib.sha256(f.read_bytes()).hexdigest()}" in res.output
        assert f.read_bytes() == vs.file_bytes(f.name)


def test_capture_with_download(tmp_path: Path) -> None:
    res = CliRunner().invoke(
        main,
        ["camera", "capture", "--camera", "sim://sequoia", "--sensors", "3", "--download", str(tmp_path)],
    )
    assert res.exit_code == 0, res.output
    assert sorted(f.name[-7:] for f in tmp_path.iterdir()) == ["GRE.TIF", "RGB.JPG"]


def test_sunshine() -> None:
    res = CliRunner().invoke(
        main, ["camera", "sunshine", "--camera", "sim://sequoia", "--count", "2", "--interval", "0", "--json"]
    )
    assert res.exit_code == 0, res.output
    rows = [json.loads(line) for line in res.output.splitlines()]
    assert len(rows) == 2 and len(rows[0]["sunshine"]) == 8 and rows[0]["temperatures_c"][3] is None


def test_clear_errors() -> None:
    res = CliRunner().invoke(main, ["camera", "info", "--camera", "sim://sequoia?bogus=1"])
    assert res.exit_code != 0 and "cannot open camera" in res.output and "bogus" in res.output
    res = CliRunner().invoke(main, ["camera", "download", "--camera", "sim://sequoia", "--dest", "/tmp/x"])
    assert res.exit_code != 0 and "--all or --last" in res.output
    vs = VirtualSequoia(name="cli-full")
    vs.store_full()
    res = CliRunner().invoke(main, ["camera", "capture", "--camera", "sim://sequoia?id=cli-full"])
    assert res.exit_code != 0 and "storage is full" in res.output
