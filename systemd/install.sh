#!/usr/bin/env bash
# vinemap appliance installer, behind `sudo make install` and `sudo make uninstall` (run from a checkout).
#
#   install.sh install     the vinemap user and groups, PREFIX/.venv with the package, /etc/vinemap/vinemap.toml
#                          from the documented defaults (0640 root:vinemap), /var/lib/vinemap, the three units
#                          and the udev rule; enabled and started where systemd runs; a first admin token
#                          printed once. Run again: upgrades the program in place, keeps config, tokens, data.
#   install.sh uninstall   removes the program, the units and the udev rule; keeps config, data and the user.
#
# Environment (the Makefile passes its variables):
#   DESTDIR      stage into this tree instead of /: no root needed, no user, no chown, no systemctl, no token
#                (a token baked into an image would be the same on every machine); for packaging and tests
#   PREFIX       program folder (default /opt/vinemap); the units' paths follow it
#   PYTHON       interpreter for the venv (default python3, 3.11 or newer)
#   WHEELS       a folder of wheels (`pip wheel -w DIR . setuptools wheel` on a connected machine, same
#                platform): offline install from it
#   VENV_ARGS    extra `python -m venv` arguments (e.g. --system-site-packages)
#   PIP_ARGS     extra `pip install` arguments (e.g. --no-deps --no-build-isolation)
#   REUSE_SITE   a site-packages folder the new venv also sees (one .pth line): with PIP_ARGS=--no-deps the
#                heavy dependencies (open3d, pycolmap, onnxruntime) are not installed again. The install
#                test uses it with the test run's own site-packages, so it takes seconds, not minutes.
set -euo pipefail

ACTION=${1:-install}
SRC=$(cd "$(dirname "$0")/.." && pwd)
DESTDIR=${DESTDIR:-}
PREFIX=${PREFIX:-/opt/vinemap}
PYTHON=${PYTHON:-python3}
ETC=/etc/vinemap
STATE=/var/lib/vinemap
UNIT_DIR=/etc/systemd/system
UDEV_DIR=/etc/udev/rules.d
USER_NAME=vinemap
GROUPS_EXTRA=(dialout plugdev input)  # GNSS serial port, camera (udev rule), Start/Stop key (evdev)
UNITS=(vinemap-capture.service vinemap-worker.service vinemap-server.service)
RULE=99-vinemap-sequoia.rules
ROOT="$DESTDIR$PREFIX"
VENV="$ROOT/.venv"
export PIP_DISABLE_PIP_VERSION_CHECK=1

say() { printf 'vinemap install: %s\n' "$*"; }
die() { printf 'vinemap install: %s\n' "$*" >&2; exit 1; }
staged() { [ -n "$DESTDIR" ]; }
systemd_running() { ! staged && [ -d /run/systemd/system ] && command -v systemctl >/dev/null; }
udev_running() { ! staged && [ -S /run/udev/control ] && command -v udevadm >/dev/null; }

preflight() {
  case "$PREFIX" in /*) ;; *) die "PREFIX must be an absolute path, not '$PREFIX'" ;; esac
  [ "$PREFIX" != / ] || die "PREFIX=/ would mix the program into the system; use /opt/vinemap"
  if ! staged && [ "$(id -u)" != 0 ]; then
    die "run as root: sudo make install (or make install DESTDIR=DIR to stage a tree without root)"
  fi
  "$PYTHON" -c 'import sys; sys.exit(sys.version_info < (3, 11))' 2>/dev/null \
    || die "$PYTHON is missing or older than 3.11; give another one: make install PYTHON=/usr/bin/python3.11"
  case " ${VENV_ARGS:-} " in
    *" --without-pip "*) ;;
    *) "$PYTHON" -c 'import ensurepip, venv' 2>/dev/null \
         || die "$PYTHON cannot create a venv: sudo apt-get install python3-venv" ;;
  esac
}

make_user() {
  local g
  for g in "${GROUPS_EXTRA[@]}"; do
    getent group "$g" >/dev/null || groupadd --system "$g"
  done
  if ! getent passwd "$USER_NAME" >/dev/null; then
    useradd --system --user-group --home-dir "$STATE" --no-create-home --shell /usr/sbin/nologin \
      --comment "vinemap appliance" "$USER_NAME"
    say "created system user $USER_NAME"
  fi
  usermod -a -G "$(IFS=,; echo "${GROUPS_EXTRA[*]}")" "$USER_NAME"
}

# The package's sources copied out of the checkout, so the build never writes into it (root-owned build/
# folders in a user's clone) and a read-only checkout installs too.
stage_sources() {
  local stage=$1 packages
  packages=$("$PYTHON" -c 'import sys, tomllib; d = tomllib.load(open(sys.argv[1], "rb"))
print(" ".join(p.rstrip("*") for p in d["tool"]["setuptools"]["packages"]["find"]["include"]))' \
    "$SRC/pyproject.toml")
  # shellcheck disable=SC2086  # the package names are words
  tar -C "$SRC" --exclude=__pycache__ --exclude='*.pyc' -cf - pyproject.toml README.md $packages \
    | tar -C "$stage" -xf -
}

install_program() {
  local stage fresh=0
  mkdir -p "$ROOT"
  if [ ! -x "$VENV/bin/python" ]; then
    fresh=1
    # shellcheck disable=SC2086  # VENV_ARGS are words
    "$PYTHON" -m venv ${VENV_ARGS:-} "$VENV"
  fi
  if [ -n "${REUSE_SITE:-}" ]; then
    "$VENV/bin/python" -c 'import site, sys; open(site.getsitepackages()[0] + "/vinemap-reuse.pth", "w").write(sys.argv[1] + "\n")' "$REUSE_SITE"
  fi
  stage=$(mktemp -d)
  stage_sources "$stage"
  # same version number on an upgrade from a newer checkout: pip would keep the old files without this
  [ "$fresh" = 1 ] || "$VENV/bin/python" -m pip uninstall -q -y vinemap >/dev/null 2>&1 || true
  local args=()
  [ -z "${WHEELS:-}" ] || args+=(--no-index --find-links "$WHEELS")
  # shellcheck disable=SC2086  # PIP_ARGS are words
  "$VENV/bin/python" -m pip install -q "${args[@]}" ${PIP_ARGS:-} "$stage" || { rm -rf "$stage"; exit 1; }
  rm -rf "$stage"
  install -m 0644 "$SRC/README.md" "$ROOT/README.md"
  if staged; then
    # scripts and pyvenv.cfg name the staging path; the tree runs from PREFIX once unpacked
    { find "$VENV/bin" "$VENV/pyvenv.cfg" -maxdepth 1 -type f -exec grep -lIZ -- "$ROOT" {} + || true; } \
      | xargs -0 -r sed -i "s|$ROOT|$PREFIX|g"
  fi
  say "program in $PREFIX ($([ "$fresh" = 1 ] && echo installed || echo upgraded in place))"
}

vinemap_py() { "$VENV/bin/python" -m vinemap "$@"; }

install_config() {
  local etc="$DESTDIR$ETC" conf="$DESTDIR$ETC/vinemap.toml" tmp
  install -d -m 0750 "$etc"
  tmp=$(mktemp)
  {
    echo "# vinemap configuration, written by 'make install' from the documented defaults."
    echo "# Edit, then: sudo systemctl restart vinemap-capture vinemap-worker vinemap-server."
    echo "# 'vinemap config show' prints the effective settings; 'vinemap doctor' checks the install."
    vinemap_py config show --defaults | sed 1d
  } >"$tmp"
  # this version's defaults beside the file, to compare with after an upgrade
  install -m 0644 "$tmp" "$etc/vinemap.toml.defaults"
  if [ -e "$conf" ]; then
    say "kept $ETC/vinemap.toml (this version's defaults: $ETC/vinemap.toml.defaults)"
  else
    install -m 0640 "$tmp" "$conf"
    say "wrote $ETC/vinemap.toml"
  fi
  rm -f "$tmp"
  if ! staged; then
    first_token "$conf"
    chown root:"$USER_NAME" "$etc" "$conf"
    chmod 0640 "$conf"
  fi
}

first_token() {
  local conf=$1
  if "$VENV/bin/python" -c 'import sys, tomllib
sys.exit(0 if tomllib.load(open(sys.argv[1], "rb")).get("server", {}).get("tokens") else 1)' "$conf"; then
    say "kept the API tokens in $ETC/vinemap.toml"
    return
  fi
  say "first admin token (shown once: keep it; more with 'vinemap token create'):"
  vinemap_py token create --role admin --name admin --config-file "$conf"
}

install_state() {
  local d
  for d in "$STATE" "$STATE/data" "$STATE/work"; do
    install -d -m 0750 "$DESTDIR$d"
    staged || chown "$USER_NAME:$USER_NAME" "$DESTDIR$d"
  done
}

install_units() {
  local unit
  install -d -m 0755 "$DESTDIR$UNIT_DIR" "$DESTDIR$UDEV_DIR"
  for unit in "${UNITS[@]}"; do
    sed "s|/opt/vinemap|$PREFIX|g" "$SRC/systemd/$unit" >"$DESTDIR$UNIT_DIR/$unit"
    chmod 0644 "$DESTDIR$UNIT_DIR/$unit"
  done
  install -m 0644 "$SRC/systemd/$RULE" "$DESTDIR$UDEV_DIR/$RULE"
  if udev_running; then
    udevadm control --reload
    udevadm trigger --subsystem-match=usb --attr-match=idVendor=19cf  # a camera already plugged in
  fi
  if systemd_running; then
    systemctl daemon-reload
    systemctl enable "${UNITS[@]}"
    systemctl restart "${UNITS[@]}"  # starts them the first time, runs the new program on an upgrade
    say "services enabled and (re)started: ${UNITS[*]}"
  elif staged; then
    say "staged in $DESTDIR: on the machine create the user, chown $ETC/vinemap.toml root:$USER_NAME and"
    say "$STATE $USER_NAME:$USER_NAME, create an admin token, then systemctl enable --now ${UNITS[*]}"
  else
    say "systemd is not running here: start the services with systemctl enable --now ${UNITS[*]} once it does"
  fi
}

do_install() {
  preflight
  staged || make_user
  install_program
  install_config
  install_state
  install_units
  say "done; check the install with: $PREFIX/.venv/bin/vinemap doctor"
}

do_uninstall() {
  preflight
  local unit
  if systemd_running; then
    systemctl disable --now "${UNITS[@]}" || true
  fi
  for unit in "${UNITS[@]}"; do rm -f "$DESTDIR$UNIT_DIR/$unit"; done
  rm -f "$DESTDIR$UDEV_DIR/$RULE"
  if systemd_running; then systemctl daemon-reload; fi
  if udev_running; then udevadm control --reload; fi
  rm -rf "$VENV"
  rm -f "$ROOT/README.md"
  rmdir "$ROOT" 2>/dev/null || say "left $PREFIX: it holds files not installed by vinemap"
  say "removed the program; kept $ETC (config, tokens), $STATE (logbook, data) and the $USER_NAME user"
}

case "$ACTION" in
  install) do_install ;;
  uninstall) do_uninstall ;;
  *) die "usage: $0 install|uninstall" ;;
esac
