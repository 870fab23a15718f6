#!/bin/sh
# Install the cuttage cell as a system service on a Jetson (JetPack 6), from this checkout. Idempotent: a
# second run updates the code, the venv and the units, and keeps the configuration and the tray book.
#
#   sudo systemd/install.sh [--sim]       --sim: a new configuration runs the simulated cell
#
# Afterwards: systemctl start cuttage; journalctl -u cuttage -f; python -m app ctl status
set -eu

SRC=$(cd "$(dirname "$0")/.." && pwd)
PREFIX=/opt/cuttage
ETC=/etc/cuttage
DATA=/var/lib/cuttage
USER_NAME=cuttage
MODE=hardware
[ "${1:-}" = "--sim" ] && MODE=sim

[ "$(id -u)" -eq 0 ] || { echo "install.sh: run as root (sudo)" >&2; exit 2; }
say() { echo "install.sh: $*" >&2; }

# The service user, and the groups the unit names (video exists on JetPack; gpio comes with Jetson.GPIO).
for g in video gpio; do getent group "$g" >/dev/null || { groupadd --system "$g"; say "group $g created"; }; done
if ! id "$USER_NAME" >/dev/null 2>&1; then
    useradd --system --user-group --home-dir "$DATA" --no-create-home --shell /usr/sbin/nologin "$USER_NAME"
    say "user $USER_NAME created"
fi

# The code: a copy of this checkout without its own venv, build outputs and git metadata.
install -d -m 0755 "$PREFIX"
tar -C "$SRC" --exclude=./.git --exclude=./.venv --exclude=./out --exclude='*.so' --exclude=__pycache__ -cf - . \
    | tar -C "$PREFIX" -xf -
# The venv sees the system's packages: NVIDIA's CUDA torch for JetPack 6 is installed there, not from PyPI.
[ -x "$PREFIX/.venv/bin/python" ] || python3 -m venv --system-site-packages "$PREFIX/.venv"
"$PREFIX/.venv/bin/python" -c "import torch" 2>/dev/null \
    || { say "no torch: install NVIDIA's torch wheel for JetPack 6 into the system python first"; exit 1; }
"$PREFIX/.venv/bin/pip" install --quiet -r "$PREFIX/requirements.txt"
(cd "$PREFIX" && .venv/bin/python -m app.build)

# The configuration with the cell's defaults, written once: the operator's edits survive reinstalls.
install -d -m 0750 -o root -g "$USER_NAME" "$ETC"
for f in camera.yaml handeye.yaml; do
    [ -f "$ETC/$f" ] || install -m 0640 -o root -g "$USER_NAME" "$PREFIX/calib/$f" "$ETC/$f"
done
if [ ! -f "$ETC/cell.toml" ]; then
    sed -e "s/^mode = \"sim\"/mode = \"$MODE\"/" \
        -e 's/^# calibration = "camera.yaml"/calibration = "camera.yaml"/' \
        -e 's/^# handeye = "handeye.yaml"/handeye = "handeye.yaml"/' \
        "$PREFIX/app/cell.toml" > "$ETC/cell.toml.new"
    chown root:"$USER_NAME" "$ETC/cell.toml.new"; chmod 0640 "$ETC/cell.toml.new"
    mv "$ETC/cell.toml.new" "$ETC/cell.toml"
    say "$ETC/cell.toml written (mode $MODE)"
fi
(cd "$PREFIX" && .venv/bin/python -m app config check "$ETC/cell.toml")

# can0: the bitrate the configuration names, and the Jetson's CAN modules at boot.
BITRATE=$(cd "$PREFIX" && .venv/bin/python -c "
import sys; from app import config; print(config.load(sys.argv[1]).section('bus').integer('bitrate'))" "$ETC/cell.toml")
echo "BITRATE=$BITRATE" > "$ETC/can.env"
if modinfo mttcan >/dev/null 2>&1; then
    printf 'can\ncan_raw\nmttcan\n' > /etc/modules-load.d/cuttage-can.conf
    modprobe -a can can_raw mttcan
fi

# State: the tray book and the recordings, the service's own.
install -d -m 0750 -o "$USER_NAME" -g "$USER_NAME" "$DATA" "$DATA/recordings"

install -m 0644 "$PREFIX/systemd/cuttage.service" "$PREFIX/systemd/cuttage-can0.service" /etc/systemd/system/
# The operator's panel: systemd listens where [panel] says and hands the socket to the service (cuttage.socket),
# so the service itself never opens an IP socket. No panel, no socket unit (one we did not write stays).
SOCKET_UNIT=/etc/systemd/system/cuttage.socket
(cd "$PREFIX" && .venv/bin/python -m app --config "$ETC/cell.toml" panel socket-unit) > "$SOCKET_UNIT.new"
if [ -s "$SOCKET_UNIT.new" ]; then
    chmod 0644 "$SOCKET_UNIT.new"; mv "$SOCKET_UNIT.new" "$SOCKET_UNIT"
    PANEL=yes
else
    rm -f "$SOCKET_UNIT.new"
    if [ -f "$SOCKET_UNIT" ] && head -n 1 "$SOCKET_UNIT" | grep -q '^# Written by systemd/install.sh'; then
        systemctl disable --now cuttage.socket 2>/dev/null || true
        rm -f "$SOCKET_UNIT"; say "panel disabled: $SOCKET_UNIT removed"
    fi
    PANEL=no
fi
systemctl daemon-reload
systemctl enable cuttage.service
[ "$PANEL" = yes ] && systemctl enable cuttage.socket && say "panel: $(grep '^ListenStream=' "$SOCKET_UNIT")"
say "installed; start with: systemctl start cuttage (operators: usermod -aG $USER_NAME NAME for ctl)"
