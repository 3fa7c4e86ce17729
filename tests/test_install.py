"""``make install DESTDIR=...`` as a normal user: the staged tree, its units (``systemd-analyze verify``), the
udev rule's syntax, an upgrade that keeps an edited config, tokens and data, and ``make uninstall``.

The installer is told to reuse this test run's own site-packages (``REUSE_SITE``, ``PIP_ARGS=--no-deps``,
``VENV_ARGS=--without-pip``): the venv and the package are really built and installed, the heavy
dependencies are not downloaded again, so the whole module takes seconds. Run as root (CI), ``make`` runs as
``nobody`` that may read everything (CAP_DAC_READ_SEARCH, to reach the interpreter under /root) and write
nothing of root's: any step of a staged install that needs root fails the test.
"""

from __future__ import annotations

import importlib.metadata
import importlib.util
import os
import re
import shutil
import stat
import subprocess
import sys
import sysconfig
from dataclasses import dataclass
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
PREFIX = "/opt/vm"  # not the default, so the units' paths must follow PREFIX for verify to pass
UNITS = ("vinemap-capture.service", "vinemap-worker.service", "vinemap-server.service")
RULE = "99-vinemap-sequoia.rules"
NOBODY = 65534


@dataclass
class Tree:
    dest: Path
    env: dict[str, str]
    first_output: str

    def p(self, path: str) -> Path:
        return self.dest / path.lstrip("/")


def _mode(path: Path) -> int:
    return stat.S_IMODE(path.stat().st_mode)


def _unprivileged() -> list[str]:
    if os.geteuid() != 0:
        return []
    setpriv = shutil.which("setpriv")
    if setpriv is None:
        pytest.skip("running as root and setpriv (util-linux) is absent: cannot run make as a normal user")
    return [setpriv, f"--reuid={NOBODY}", f"--regid={NOBODY}", "--clear-groups",
            "--inh-caps=+dac_read_search", "--ambient-caps=+dac_read_search"]  # fmt: skip


def _can_build_offline() -> bool:
    # setuptools builds wheels itself from 70.1; older ones need the wheel package (no index in the test)
    try:
        version = tuple(int(x) for x in importlib.metadata.version("setuptools").split(".")[:2])
    except importlib.metadata.PackageNotFoundError:
        return False
    return version >= (70, 1) or importlib.util.find_spec("wheel") is not None


def _make(tree_env: dict[str, str], target: str, dest: Path) -> str:
    cmd = [*_unprivileged(), "make", "-C", str(REPO), "--no-print-directory", target, f"DESTDIR={dest}",
           f"PREFIX={PREFIX}", f"PYTHON={sys.executable}"]  # fmt: skip
    run = subprocess.run(cmd, env=tree_env, capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, f"make {target} failed:\n{run.stdout}\n{run.stderr}"
    return run.stdout


@pytest.fixture(scope="module")
def tree(tmp_path_factory: pytest.TempPathFactory) -> Tree:
    if shutil.which("make") is None:
        pytest.skip("make is not installed")
    if not _can_build_offline():
        pytest.skip("this environment's setuptools cannot build a wheel offline (needs >= 70.1 or wheel)")
    base = tmp_path_factory.mktemp("install")
    if os.geteuid() == 0:
        os.chown(base, NOBODY, NOBODY)
    env = {
        "PATH": os.environ.get("PATH", "/usr/bin:/bin"), "HOME": str(base), "LANG": "C.UTF-8",
        "VENV_ARGS": "--without-pip", "PIP_ARGS": "--no-deps --no-build-isolation --no-index",
        "REUSE_SITE": sysconfig.get_paths()["purelib"],
    }  # fmt: skip
    dest = base / "root"
    return Tree(dest, env, _make(env, "install", dest))


def test_tree_files_and_modes(tree: Tree) -> None:
    conf = tree.p("/etc/vinemap/vinemap.toml")
    assert _mode(tree.p("/etc/vinemap")) == 0o750 and _mode(conf) == 0o640
    for d in ("/var/lib/vinemap", "/var/lib/vinemap/data", "/var/lib/vinemap/work"):
        assert _mode(tree.p(d)) == 0o750, d
    for unit in UNITS:
        assert _mode(tree.p(f"/etc/systemd/system/{unit}")) == 0o644, unit
        assert f"ExecStart={PREFIX}/.venv/bin/vinemap" in tree.p(f"/etc/systemd/system/{unit}").read_text()
    assert _mode(tree.p(f"/etc/udev/rules.d/{RULE}")) == 0o644
    script = tree.p(f"{PREFIX}/.venv/bin/vinemap")
    assert _mode(script) & 0o111 and script.read_text().splitlines()[0] == f"#!{PREFIX}/.venv/bin/python"
    assert str(tree.dest) not in tree.p(f"{PREFIX}/.venv/pyvenv.cfg").read_text()
    assert "shown once" not in tree.first_output  # a staged tree (an image) carries no secret
    # the written config is the documented defaults, and the installed program reads it
    show = subprocess.run(
        [str(tree.p(f"{PREFIX}/.venv/bin/python")), "-m", "vinemap", "config", "show", "--json"],
        env={**tree.env, "VINEMAP_CONFIG": str(conf)}, capture_output=True, text=True, timeout=60, cwd="/",
    )  # fmt: skip
    assert show.returncode == 0, show.stderr
    assert '"port": "/dev/ttyACM0"' in show.stdout and '"url": "usb://19cf:5039"' in show.stdout
    assert "# Device path or pyserial URL" in conf.read_text()


def test_units_pass_systemd_analyze_verify(tree: Tree) -> None:
    analyze = shutil.which("systemd-analyze")
    if analyze is None:
        pytest.skip("systemd-analyze is not installed (Debian package systemd)")
    system_units = next((p for p in (Path("/usr/lib/systemd/system"), Path("/lib/systemd/system")) if
                         (p / "sysinit.target").exists()), None)  # fmt: skip
    if system_units is None:
        pytest.skip("no systemd unit library (sysinit.target) to verify against")
    # the staged tree holds only our units; systemd's own targets are copied in from this machine
    shutil.copytree(system_units, tree.dest / "usr/lib/systemd/system", symlinks=True, dirs_exist_ok=True)
    run = subprocess.run([analyze, "verify", "--man=no", f"--root={tree.dest}", *UNITS],
                         capture_output=True, text=True, timeout=120)  # fmt: skip
    # verify also checks that each ExecStart exists in the tree; unknown keys are only warnings: none allowed
    assert run.returncode == 0 and not run.stderr.strip() and not run.stdout.strip(), run.stderr + run.stdout


# udev rules(7): KEY[{attr}] OP "value", comma separated; match keys compare (== !=), the others assign
_MATCH = {"ACTION", "DEVPATH", "KERNEL", "KERNELS", "NAME", "SYMLINK", "SUBSYSTEM", "SUBSYSTEMS", "DRIVER",
          "DRIVERS", "ATTR", "ATTRS", "SYSCTL", "ENV", "CONST", "TAG", "TAGS", "TEST", "PROGRAM", "RESULT"}  # fmt: skip
_ASSIGN = {"NAME", "SYMLINK", "OWNER", "GROUP", "MODE", "SECLABEL", "ATTR", "SYSCTL", "ENV", "TAG", "RUN",
           "LABEL", "GOTO", "IMPORT", "OPTIONS"}  # fmt: skip
_TOKEN = re.compile(r'\s*([A-Z_]+)(\{[^}]+\})?\s*(==|!=|\+=|-=|:=|=)\s*"([^"]*)"\s*(,|$)')


def udev_rule_errors(text: str) -> list[str]:
    errors: list[str] = []
    labels: set[str] = set()
    gotos: set[str] = set()
    for n, line in enumerate(text.splitlines(), 1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        pos = 0
        while pos < len(line):
            m = _TOKEN.match(line, pos)
            if m is None:
                errors.append(f"line {n}: cannot parse at {line[pos:]!r}")
                break
            key, op, value = m.group(1), m.group(3), m.group(4)
            if op in ("==", "!=") and key not in _MATCH:
                errors.append(f"line {n}: {key} cannot be matched")
            if op not in ("==", "!=") and key not in _ASSIGN:
                errors.append(f"line {n}: {key} cannot be assigned")
            if key == "MODE" and not re.fullmatch(r"0?[0-7]{3}", value):
                errors.append(f"line {n}: MODE {value!r} is not octal")
            (labels if key == "LABEL" else gotos if key == "GOTO" else set()).add(value)
            pos = m.end()
    errors += [f"GOTO {g!r} has no LABEL" for g in sorted(gotos - labels)]
    return errors


def test_udev_rule_syntax(tree: Tree) -> None:
    rule = tree.p(f"/etc/udev/rules.d/{RULE}")
    assert udev_rule_errors(rule.read_text()) == []
    assert udev_rule_errors('ATTR{idVendor}=="19cf", MODE=="0660"\nGOTO="nowhere"\n') == [
        "line 1: MODE cannot be matched", "GOTO 'nowhere' has no LABEL"]  # the checker can fail  # fmt: skip
    udevadm = shutil.which("udevadm")
    if udevadm and subprocess.run([udevadm, "verify", "--help"], capture_output=True).returncode == 0:
        # systemd >= 254
        run = subprocess.run([udevadm, "verify", str(rule)], capture_output=True, text=True, timeout=60)
        assert run.returncode == 0, run.stdout + run.stderr


def test_rerun_keeps_config_tokens_data_then_uninstall_keeps_data(tree: Tree) -> None:
    conf = tree.p("/etc/vinemap/vinemap.toml")
    python = str(tree.p(f"{PREFIX}/.venv/bin/python"))
    token = subprocess.run([python, "-m", "vinemap", "token", "create", "--role", "admin", "--config-file",
                            str(conf)], env=tree.env, capture_output=True, text=True, timeout=60)  # fmt: skip
    assert token.returncode == 0, token.stderr
    assert "server.tokens" in conf.read_text()
    text = conf.read_text()
    assert 'port = "/dev/ttyACM0"' in text
    conf.write_text(text.replace('port = "/dev/ttyACM0"', '# edited on the tractor\nport = "/dev/ttyUSB0"'))
    edited = conf.read_bytes()
    row = tree.p("/var/lib/vinemap/data/row12/IMG_0001_RGB.JPG")
    row.parent.mkdir(parents=True)
    row.write_bytes(b"\xff\xd8 a capture")

    out = _make(tree.env, "install", tree.dest)
    assert "upgraded in place" in out and "kept /etc/vinemap/vinemap.toml" in out
    assert conf.read_bytes() == edited and _mode(conf) == 0o640
    assert row.read_bytes() == b"\xff\xd8 a capture"
    assert tree.p(f"{PREFIX}/.venv/bin/vinemap").exists()

    _make(tree.env, "uninstall", tree.dest)
    assert not tree.p(PREFIX).exists()
    for unit in UNITS:
        assert not tree.p(f"/etc/systemd/system/{unit}").exists()
    assert not tree.p(f"/etc/udev/rules.d/{RULE}").exists()
    assert conf.read_bytes() == edited and row.read_bytes() == b"\xff\xd8 a capture"


def test_install_on_the_system_needs_root(tree: Tree) -> None:
    cmd = [*_unprivileged(), "make", "-C", str(REPO), "--no-print-directory", "install", f"PYTHON={sys.executable}"]
    run = subprocess.run(cmd, env=tree.env, capture_output=True, text=True, timeout=120)
    assert run.returncode != 0 and "run as root: sudo make install" in run.stderr, run.stdout + run.stderr


# `sudo make install` itself, on this machine's real paths but in a private mount namespace whose /etc, /opt
# and /var/lib are copies on a tmpfs: the user, the ownerships and the token are real, nothing leaks out.
REAL = r"""
set -e
mount -t tmpfs tmpfs "$BASE"
cp -a /etc "$BASE/etc" && mount --bind "$BASE/etc" /etc
mkdir "$BASE/opt" "$BASE/varlib" && mount --bind "$BASE/opt" /opt && mount --bind "$BASE/varlib" /var/lib
make -C "$REPO" -s install "PYTHON=$PY" > "$BASE/first.log" 2>&1 || { cat "$BASE/first.log"; exit 1; }
cp /etc/vinemap/vinemap.toml "$BASE/before.toml"
make -C "$REPO" -s install "PYTHON=$PY" > "$BASE/second.log" 2>&1 || { cat "$BASE/second.log"; exit 1; }
cmp -s "$BASE/before.toml" /etc/vinemap/vinemap.toml && echo "config=unchanged"
echo "groups=$(id -nG vinemap)"
stat -c 'stat=%a %U:%G %n' /etc/vinemap /etc/vinemap/vinemap.toml /var/lib/vinemap /var/lib/vinemap/data
echo "tokens=$(grep -c '^sha256' /etc/vinemap/vinemap.toml)"
cat "$BASE/first.log" "$BASE/second.log" | grep -e 'vinemap install:' -e 'token (shown once'
make -C "$REPO" -s uninstall 2>&1 | grep 'vinemap install:'
test ! -e /opt/vinemap && echo "program=removed"
test -f /etc/vinemap/vinemap.toml && test -d /var/lib/vinemap/data && id vinemap >/dev/null && echo "kept=yes"
"""


@pytest.mark.slow
def test_sudo_make_install_for_real_in_a_private_mount_namespace(tree: Tree, tmp_path: Path) -> None:
    unshare = shutil.which("unshare")
    if os.geteuid() != 0 or unshare is None or shutil.which("useradd") is None:
        pytest.skip("needs root, unshare and useradd (the staged install above runs anywhere)")
    probe = subprocess.run([unshare, "--mount", "true"], capture_output=True)
    if probe.returncode != 0:
        pytest.skip(f"no mount namespaces here: {probe.stderr.decode().strip()}")
    base = tmp_path / "ns"
    base.mkdir()
    env = {**tree.env, "BASE": str(base), "REPO": str(REPO), "PY": sys.executable}
    run = subprocess.run([unshare, "--mount", "--propagation", "private", "bash", "-c", REAL], env=env,
                         capture_output=True, text=True, timeout=300)  # fmt: skip
    out = run.stdout
    assert run.returncode == 0, out + run.stderr
    assert "config=unchanged" in out and "program=removed" in out and "kept=yes" in out
    assert {"vinemap", "dialout", "plugdev", "input"} <= set(out.split("groups=")[1].split("\n")[0].split())
    assert "stat=750 root:vinemap /etc/vinemap\n" in out and "stat=640 root:vinemap /etc/vinemap/vinemap.toml" in out
    assert "stat=750 vinemap:vinemap /var/lib/vinemap\n" in out and "stat=750 vinemap:vinemap /var/lib/vinemap/data" in out
    assert out.count("give it to admin") == 1 and "tokens=1" in out  # printed once, kept by the upgrade
    assert "created system user vinemap" in out and "upgraded in place" in out
