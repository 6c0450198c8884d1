#!/usr/bin/env bash
# Installs everything scanmap needs on a fresh Debian machine with Python 3.10+:
# system packages (libusb for open3d/pyusb, the SDF and URDF validators and headless Chromium for the
# export and report tests) and a virtual
# environment in .venv with scanmap and its test dependencies.
set -euo pipefail
cd "$(dirname "$0")/.."
SUDO=""
[ "$(id -u)" -eq 0 ] || SUDO="sudo"
PKGS="libusb-1.0-0 ignition-tools libsdformat-dev ruby liburdfdom-tools chromium"
missing=""
for p in $PKGS; do dpkg -s "$p" >/dev/null 2>&1 || missing="$missing $p"; done
python3 -m venv --help >/dev/null 2>&1 || missing="$missing python3-venv"
if [ -n "$missing" ]; then
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq $missing >/dev/null
fi
[ -x .venv/bin/python ] || python3 -m venv .venv
.venv/bin/python -m pip install -q --upgrade pip >/dev/null
.venv/bin/python -m pip install -q -e ".[test]"
