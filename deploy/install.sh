#!/usr/bin/env bash
# Install pantilt on a Debian host as a systemd service. docs/deploy.md walks through it.
#
#   sudo deploy/install.sh [--config deploy/config/flir-ptu.toml]
#
# Environment: DESTDIR (stage into a folder instead of /, as the CI test does),
# PREFIX (default /opt/pantilt), NO_SYSTEM=1 (skip useradd, apt, udev and systemctl).
set -euo pipefail

src=$(cd "$(dirname "$0")/.." && pwd)
config="$src/deploy/config/flir-ptu.toml"
while [ $# -gt 0 ]; do
  case "$1" in
    --config) config=$2; shift 2 ;;
    -h|--help) sed -n '2,9p' "$0"; exit 0 ;;
    *) echo "install.sh: unknown option $1" >&2; exit 2 ;;
  esac
done
DESTDIR=${DESTDIR:-}
PREFIX=${PREFIX:-/opt/pantilt}
NO_SYSTEM=${NO_SYSTEM:-}

step() { printf '==> %s\n' "$*"; }

if [ -z "$NO_SYSTEM" ]; then
  step "packages: python3-venv"
  apt-get install -y -qq python3-venv >/dev/null
  step "user pantilt (system, in dialout and video)"
  id pantilt >/dev/null 2>&1 || useradd --system --home-dir /var/lib/pantilt --shell /usr/sbin/nologin pantilt
  usermod -a -G dialout,video pantilt
fi

step "virtual environment in $DESTDIR$PREFIX"
python3 -m venv "$DESTDIR$PREFIX"
"$DESTDIR$PREFIX/bin/pip" install -q --upgrade pip
"$DESTDIR$PREFIX/bin/pip" install -q "$src"

step "configuration /etc/pantilt/pantilt.toml (kept if present)"
install -d -m 0750 "$DESTDIR/etc/pantilt"
[ -e "$DESTDIR/etc/pantilt/pantilt.toml" ] || install -m 0640 "$config" "$DESTDIR/etc/pantilt/pantilt.toml"
"$DESTDIR$PREFIX/bin/python" -c "import sys; from pantilt_service.config_file import load_config; c = load_config(sys.argv[1]); print('    config ok:', ', '.join(h.id for h in c.heads))" "$DESTDIR/etc/pantilt/pantilt.toml"

step "systemd unit and udev rule"
install -D -m 0644 "$src/deploy/pantilt.service" "$DESTDIR/etc/systemd/system/pantilt.service"
install -D -m 0644 "$src/deploy/99-pantilt-serial.rules" "$DESTDIR/etc/udev/rules.d/99-pantilt-serial.rules"
if [ -n "$DESTDIR" ] || [ "$PREFIX" != /opt/pantilt ]; then
  sed -i "s#/opt/pantilt/bin/pantilt#$DESTDIR$PREFIX/bin/pantilt#" "$DESTDIR/etc/systemd/system/pantilt.service"
fi

if [ -z "$NO_SYSTEM" ]; then
  chgrp pantilt /etc/pantilt /etc/pantilt/pantilt.toml
  udevadm control --reload && udevadm trigger --subsystem-match=tty || true
  systemctl daemon-reload
  systemctl enable --now pantilt
  step "started: systemctl status pantilt; journalctl -u pantilt -f"
else
  step "staged in ${DESTDIR:-/} (no system changes)"
fi
