#!/usr/bin/env bash
# deploy/install.sh: install sanav on the robot as systemd services; `--uninstall` takes it all away.
#
#   sudo deploy/install.sh [--extras hw] [--router-san LIST]          install or update
#   sudo deploy/install.sh --uninstall [--keep-config]                 undo it
#   deploy/install.sh --root DIR --skip-python [...]                   stage the files under DIR only
#
# Installs: a virtual environment /opt/sanav/venv with sanav (and the `hw` extra: pyrealsense2), the
# helpers in /opt/sanav/bin, the config in /etc/sanav (sanav.env, profile.toml, zenoh configs, TLS
# certificates), the units in /etc/systemd/system (enabled: sanav.target and every unit in it), the
# RealSense udev rule, and a `sanav` system user in plugdev, video and dialout (USB camera, USB-serial).
# SocketCAN needs no group; sanav-can.service sets the link up as root.
#
# Running it twice is harmless: what the site edits (sanav.env, profile.toml) and the certificates are kept;
# the shipped files (units, zenoh configs, helpers, sanav itself) are replaced by this checkout's.
# A unit you masked (say the dashboard, run on the laptop instead) stays masked.
# --root DIR writes below DIR and leaves users, systemd and udev alone (for tests and image builds).
set -euo pipefail
umask 022  # the venv and config must be readable by the sanav user whatever root's umask is

src="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
root=""
uninstall=0
keep_config=0
skip_python=0
extras="hw"
router_san=""
while (($#)); do
  case "$1" in
    --uninstall) uninstall=1; shift ;;
    --keep-config) keep_config=1; shift ;;
    --root) root="$(realpath -m "$2")"; shift 2 ;;
    --skip-python) skip_python=1; shift ;;
    --extras) extras="$2"; shift 2 ;;
    --router-san) router_san="$2"; shift 2 ;;
    -h|--help) sed -n '2,18p' "$0" | sed 's/^# \{0,1\}//'; exit 0 ;;
    *) echo "install.sh: unknown argument $1 (see --help)" >&2; exit 2 ;;
  esac
done

opt="$root/opt/sanav"
etc="$root/etc/sanav"
units_dir="$root/etc/systemd/system"
udev_rule="$root/etc/udev/rules.d/99-sanav-realsense.rules"
state="$root/var/lib/sanav"
nodes=(base ultrasonic realsense safety policy dashboard)
units=(sanav-router.service sanav-can.service)
for node in "${nodes[@]}"; do units+=("sanav-$node.service"); done
system=1
[ -z "$root" ] || system=0

say() { echo "sanav install: $*" >&2; }
if ((system)) && [ "$(id -u)" -ne 0 ]; then
  echo "install.sh: run as root (sudo), or stage with --root DIR" >&2
  exit 1
fi

# --- uninstall -------------------------------------------------------------------------------------------
if ((uninstall)); then
  if ((system)) && command -v systemctl >/dev/null; then
    systemctl disable --now sanav.target "${units[@]}" >/dev/null 2>&1 || true
  fi
  for unit in sanav.target "${units[@]}"; do
    rm -f "$units_dir/$unit"
  done
  if ((system)) && command -v systemctl >/dev/null; then
    systemctl daemon-reload
    systemctl reset-failed "${units[@]}" >/dev/null 2>&1 || true
  fi
  rm -f "$udev_rule"
  if ((system)) && command -v udevadm >/dev/null; then
    udevadm control --reload-rules || true
  fi
  rm -rf "$opt" "$state"
  if ((keep_config)); then
    say "kept $etc"
  else
    rm -rf "$etc"
  fi
  if ((system)); then
    if getent passwd sanav >/dev/null; then userdel sanav; fi
    if getent group sanav >/dev/null; then groupdel sanav; fi
  fi
  say "uninstalled"
  exit 0
fi

# --- prerequisites ---------------------------------------------------------------------------------------
command -v openssl >/dev/null || { echo "install.sh: needs openssl (apt-get install openssl)" >&2; exit 1; }
if ((!skip_python)); then
  python="${PYTHON:-python3}"
  "$python" -c 'import sys; sys.exit(sys.version_info < (3, 11))' 2>/dev/null \
    || { echo "install.sh: needs Python 3.11+ as $python (or PYTHON=...)" >&2; exit 1; }
  "$python" -c 'import ensurepip, venv' 2>/dev/null \
    || { echo "install.sh: needs the venv module (apt-get install python3-venv)" >&2; exit 1; }
fi
if ((system)); then
  command -v systemctl >/dev/null || { echo "install.sh: needs systemd" >&2; exit 1; }
fi

# --- the sanav user --------------------------------------------------------------------------------------
if ((system)); then
  getent group sanav >/dev/null || groupadd --system sanav
  if ! getent passwd sanav >/dev/null; then
    useradd --system --gid sanav --home-dir /var/lib/sanav --no-create-home --shell /usr/sbin/nologin \
      --comment "sanav robot stack" sanav
    say "created system user sanav"
  fi
  for group in plugdev video dialout; do
    getent group "$group" >/dev/null || groupadd --system "$group"
  done
  usermod --append --groups plugdev,video,dialout sanav
fi

# --- files: helpers, docs, config, units, udev ------------------------------------------------------------
# install(1) replaces a file only by writing it anew, so an unchanged re-run leaves identical content.
install -d -m 0755 "$opt" "$opt/bin" "$opt/share" "$units_dir" "$(dirname "$udev_rule")"
for helper in "$src"/deploy/bin/*; do
  install -m 0755 "$helper" "$opt/bin/$(basename "$helper")"
done
install -m 0644 "$src/deploy/README.md" "$opt/share/README.md"

install -d -m 0755 "$etc" "$etc/zenoh"
keep_or_install() { # source target mode: a file the site may edit is installed once, never overwritten
  if [ -e "$2" ]; then
    cmp -s "$1" "$2" || say "kept your $2 (the shipped version is $1)"
  else
    install -m "$3" "$1" "$2"
  fi
}
keep_or_install "$src/deploy/sanav.env" "$etc/sanav.env" 0644
keep_or_install "$src/robot/profiles/real.toml" "$etc/profile.toml" 0644
install -m 0644 "$src/deploy/zenoh/router.json5" "$etc/zenoh/router.json5"
install -m 0644 "$src/deploy/zenoh/router-loopback.json5" "$etc/zenoh/router-loopback.json5"
for node in "${nodes[@]}"; do
  sed -e "s|@NODE@|$node|g" -e "s|@TLS_DIR@|/etc/sanav/tls|g" -e "s|@ROUTER@|tls/127.0.0.1:7447|g" \
    "$src/deploy/zenoh/client.json5.in" >"$etc/zenoh/$node.json5.tmp"
  chmod 0644 "$etc/zenoh/$node.json5.tmp"
  mv -f "$etc/zenoh/$node.json5.tmp" "$etc/zenoh/$node.json5"
done

# Certificates: made once (sanav-make-certs keeps what exists). Keys readable by the sanav group only,
# the CA's key by root only.
cert_args=("$etc/tls")
[ -z "$router_san" ] || cert_args+=(--router-san "$router_san")
"$src/deploy/bin/sanav-make-certs" "${cert_args[@]}" router "${nodes[@]}"
chmod 0750 "$etc/tls"
chmod 0644 "$etc"/tls/*.pem
chmod 0640 "$etc"/tls/*.key
chmod 0600 "$etc/tls/ca.key"
if ((system)); then
  chown root:sanav "$etc/tls" "$etc"/tls/*.key
  chown root:root "$etc/tls/ca.key"
fi

for unit in sanav.target "${units[@]}"; do
  install -m 0644 "$src/deploy/systemd/$unit" "$units_dir/$unit"
done
install -m 0644 "$src/deploy/udev/99-sanav-realsense.rules" "$udev_rule"

# --- the virtual environment -----------------------------------------------------------------------------
if ((!skip_python)); then
  if [ ! -x "$opt/venv/bin/python" ]; then
    "$python" -m venv "$opt/venv"
    say "created $opt/venv"
  fi
  spec="$src"
  [ -z "$extras" ] || spec="$src[$extras]"
  say "installing sanav into $opt/venv (the first time takes a few minutes)"
  "$opt/venv/bin/python" -m pip install --quiet --upgrade pip
  "$opt/venv/bin/python" -m pip install --quiet --upgrade "$spec"
fi

# --- systemd and udev ------------------------------------------------------------------------------------
if ((system)); then
  systemctl daemon-reload
  for unit in "${units[@]}" sanav.target; do
    if [ "$(systemctl is-enabled "$unit" 2>/dev/null || true)" = masked ]; then
      say "$unit is masked: left alone"
    else
      systemctl enable --quiet "$unit"
    fi
  done
  if command -v udevadm >/dev/null; then
    udevadm control --reload-rules
    udevadm trigger --subsystem-match=usb --attr-match=idVendor=8086 || true
  fi
  say "installed; start with: systemctl start sanav.target   (logs: journalctl -u 'sanav-*' -f)"
else
  say "staged under $root"
fi
