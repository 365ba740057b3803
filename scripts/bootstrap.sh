#!/usr/bin/env bash
# Set-up on a fresh machine, and a no-op when nothing changed: Debian libraries, a virtual environment,
# sanav and its pinned Python packages. Sourced by run.sh and test.sh.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
venv="${SANAV_VENV:-$root/.venv}"

# MuJoCo's EGL rendering needs libegl1 + libgl1-mesa-dri; pyrealsense2 needs libusb-1.0-0;
# systemd-analyze (deployment tests) comes with systemd; the deployment's certificates use openssl.
debs=(libegl1 libgl1-mesa-dri libusb-1.0-0 systemd openssl)
missing=()
for pkg in "${debs[@]}"; do
  dpkg -s "$pkg" >/dev/null 2>&1 || missing+=("$pkg")
done
if ((${#missing[@]})); then
  echo "sanav setup: installing Debian packages: ${missing[*]}" >&2
  sudo=""
  [ "$(id -u)" -eq 0 ] || sudo="sudo"
  $sudo apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $sudo apt-get install -y -qq "${missing[@]}" >/dev/null
fi

python="${PYTHON:-python3}"
if [ ! -x "$venv/bin/python" ]; then
  echo "sanav setup: creating virtual environment $venv" >&2
  "$python" -m venv "$venv"
fi
stamp="$venv/.sanav-installed"
want="$(cat "$root/pyproject.toml" | sha256sum | cut -d' ' -f1)"
if [ ! -f "$stamp" ] || [ "$(cat "$stamp")" != "$want" ]; then
  echo "sanav setup: installing sanav and its pinned dependencies (first run takes a few minutes)" >&2
  "$venv/bin/python" -m pip install -q --upgrade pip >/dev/null
  "$venv/bin/python" -m pip install -q -e "$root[dev]"
  echo "$want" > "$stamp"
fi
export PATH="$venv/bin:$PATH"
export MUJOCO_GL="${MUJOCO_GL:-egl}"
