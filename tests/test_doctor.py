"""``vinemap doctor`` against the virtual Sequoia and GNSS receiver, a real logbook and a real server: all
green; a wrong camera URL, a missing GNSS port, a nearly full disk, a damaged logbook: each a red line
naming the fix, exit status 1."""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from click.testing import CliRunner

from capture.downloader import free_bytes
from tests.server_support import LiveServer, make_app, make_env
from vinemap.cli import main
from vinemap.commands.doctor import FAIL, OK, SKIP, _service, clock_checks

SYSTEMD = Path("/run/systemd/system").is_dir()


@pytest.fixture
def field(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Iterator[Path]:
    """A config naming the virtual devices, a filled logbook and a live server; yields the data folder."""
    env = make_env(tmp_path)
    with LiveServer(make_app(env)) as live:
        conf = tmp_path / "vinemap.toml"
        conf.write_text(
            f'root = "{tmp_path}"\n'
            f'[logbook]\npath = "{env.logbook_path}"\n'
            '[camera]\nurl = "sim://sequoia?latency=0&mbps=0"\n'
            '[gnss]\nport = "sim://gnss?rate=10&errors=rtk"\n'
            f'[capture]\ndata_dir = "{env.data_dir}"\nsocket = "{tmp_path / "run" / "capture.sock"}"\n'
            f"[server]\nport = {live.port}\n"
            # the virtual receiver's clock starts at the whole second before now (sim/gnss.py): up to 1 s late
            "[doctor]\nday_bytes = 1000000\ngnss_seconds = 1.0\nclock_tolerance_s = 2.0\n"
        )
        monkeypatch.setenv("VINEMAP_CONFIG", str(conf))
        yield env.data_dir


def doctor(*args: str, env: dict[str, str] | None = None) -> tuple[int, dict[str, Any]]:
    result = CliRunner().invoke(main, ["doctor", "--json", *args], env=env)
    assert result.exception is None or isinstance(result.exception, SystemExit), result.output
    report = json.loads(result.stdout.strip().splitlines()[-1])
    return result.exit_code, {c["name"]: c for c in report["checks"]} | {"_ok": report["ok"]}


def red(checks: dict[str, Any]) -> set[str]:
    return {n for n, c in checks.items() if n != "_ok" and c["status"] == FAIL}


def test_all_green_against_the_virtual_devices(field: Path) -> None:
    code, checks = doctor()
    expected = {"config", "camera", "camera storage", "gnss port", "gnss sentences", "gnss fix", "gnss accuracy",
                "clock sync", "clock vs gnss", "disk", "server", "logbook", "detection model"}  # fmt: skip
    for name in expected:
        assert checks[name]["status"] == OK, checks[name]
    assert checks["camera usb"]["status"] == SKIP  # a virtual camera has no USB node
    assert "PTP session open" in checks["camera"]["detail"] and "GST" in checks["gnss accuracy"]["detail"]
    assert "integrity_check ok" in checks["logbook"]["detail"]
    services = [c for n, c in checks.items() if n.startswith("service ")]
    assert len(services) == 3
    if not SYSTEMD:  # on a machine with systemd and no install they are red: "not installed"
        assert all(c["status"] == SKIP and "not installed" in c["detail"] for c in services)
        assert code == 0 and checks["_ok"] is True


@pytest.mark.parametrize(
    ("url", "line", "fix_words"),
    [
        ("http://camera.local", "camera", "set camera.url"),
        ("usb://sequoia", "camera", "set camera.url"),
        ("usb://19cf:5039", "camera usb", "plug the camera's USB cable"),
    ],
)
def test_wrong_camera_url_is_red_with_the_fix(field: Path, url: str, line: str, fix_words: str) -> None:
    code, checks = doctor("--camera", url)
    assert code == 1 and checks["_ok"] is False
    assert checks[line]["status"] == FAIL and fix_words in checks[line]["fix"]
    assert checks["camera"]["status"] == FAIL and "camera.url" in checks["camera"]["fix"]
    assert checks["gnss fix"]["status"] == OK  # the rest is still checked


def test_missing_gnss_port_is_red_with_the_fix(field: Path) -> None:
    result = CliRunner().invoke(main, ["doctor", "--gnss", "/dev/ttyNOSUCH0"])
    assert result.exit_code == 1
    lines = [ln for ln in result.output.splitlines() if "gnss port" in ln]
    assert len(lines) == 1 and lines[0].startswith("FAIL") and "/dev/ttyNOSUCH0" in lines[0]
    assert "-> plug the GNSS receiver in" in lines[0] and "gnss.port" in lines[0]
    # without GNSS time an undisciplined system clock (as in a container) is unconfirmed: red too
    others = {
        ln.split()[1] + " " + ln.split()[2] for ln in result.output.splitlines() if ln.startswith("FAIL")
    }
    assert others - {"gnss port", "clock sync"} == set()


def test_nearly_full_disk_is_red_with_the_fix(field: Path) -> None:
    # twice what there is: the disk is too full for a day of rows (other writers on it move free space a little)
    need = 2 * free_bytes(field) + 1
    code, checks = doctor(env={"VINEMAP_DOCTOR__DAY_BYTES": str(need)})
    assert code == 1 and red(checks) == {"disk"}, checks
    assert "make room" in checks["disk"]["fix"] and "doctor.day_bytes" in checks["disk"]["detail"]


def test_damaged_logbook_is_red(field: Path, tmp_path: Path) -> None:
    broken = tmp_path / "broken.sqlite"
    broken.write_bytes(b"SQLite format 3\x00" + b"\x13" * 4096)
    code, checks = doctor(env={"VINEMAP_LOGBOOK__PATH": str(broken)})
    assert code == 1 and red(checks) == {"logbook"} and ".recover" in checks["logbook"]["fix"]


def test_invalid_config_is_one_red_line(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    (tmp_path / "bad.toml").write_text("[camera]\nsensors = 99\n")
    monkeypatch.setenv("VINEMAP_CONFIG", str(tmp_path / "bad.toml"))
    code, checks = doctor()
    assert code == 1 and red(checks) == {"config"} and "sensors" in checks["config"]["detail"]


@pytest.mark.parametrize(
    ("show", "status", "fix_words"),
    [
        ("LoadState=loaded\nActiveState=active\nSubState=running\nUnitFileState=enabled\n", OK, ""),
        (
            "LoadState=loaded\nActiveState=failed\nSubState=failed\nUnitFileState=enabled\n",
            FAIL,
            "journalctl",
        ),
        (
            "LoadState=loaded\nActiveState=inactive\nSubState=dead\nUnitFileState=disabled\n",
            FAIL,
            "enable --now",
        ),
        ("LoadState=not-found\nActiveState=inactive\nSubState=dead\nUnitFileState=\n", FAIL, "make install"),
    ],
)
def test_service_states(show: str, status: str, fix_words: str) -> None:
    check = _service("vinemap-worker", show)
    assert check.status == status and fix_words in check.fix


def test_clock_off_from_gnss_is_red() -> None:
    sync, vs = clock_checks(False, 4.2, 1.0)
    assert vs.status == FAIL and "+4.20 s" in vs.detail and "chrony" in vs.fix
    assert sync.status == FAIL
    assert [c.status for c in clock_checks(True, None, 1.0)] == [OK, SKIP]


def test_devices_held_by_a_running_capture_daemon_are_judged_from_its_status(field: Path) -> None:
    from bench.support.capture_rig import rig

    with rig() as r:
        r.db().close()  # the daemon's queued fixes are committed
        env = {"VINEMAP_CAPTURE__SOCKET": str(r.daemon.settings.socket),
               "VINEMAP_LOGBOOK__PATH": str(r.tmp / "logbook.sqlite")}  # fmt: skip
        code, checks = doctor(env=env)
        assert r.daemon.link.connected  # the doctor did not take the camera away from the daemon
    assert checks["camera"]["status"] == OK and "held by the capture daemon" in checks["camera"]["detail"]
    assert "serial PISIMULATED" in checks["camera"]["detail"]
    assert checks["gnss port"]["status"] == OK and checks["gnss fix"]["status"] == OK
    assert checks["camera storage"]["status"] == SKIP
    # the clock and the accuracy from the fixes the daemon logged (its receiver's NMEA is dated)
    assert checks["clock vs gnss"]["status"] == OK and checks["gnss accuracy"]["status"] == OK
    assert code == (1 if red(checks) else 0)
