#!/usr/bin/env bash
# Idempotent set-up on a fresh Debian machine with Python 3.11: system packages, then the project.
#   scripts/setup.sh         runtime (console on the simulated cell)
#   scripts/setup.sh --dev   runtime + tests (chromium for browser tests, franky-sim, reference libraries)
set -euo pipefail
cd "$(dirname "$0")/.."
dev=0; [ "${1:-}" = "--dev" ] && dev=1
PY=${PYTHON:-python3}

need=(libusb-1.0-0 libgomp1 libgl1)
[ $dev = 1 ] && need+=(chromium)
missing=()
for p in "${need[@]}"; do dpkg -s "$p" >/dev/null 2>&1 || missing+=("$p"); done
if [ ${#missing[@]} -gt 0 ]; then
  echo "[setup] installing system packages: ${missing[*]}"
  SUDO=""; [ "$(id -u)" != 0 ] && SUDO=sudo
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq "${missing[@]}" >/dev/null
fi

"$PY" -c 'import sys; assert sys.version_info[:2] == (3, 11), sys.version' \
  || { echo "[setup] Python 3.11 is required (found $($PY --version))"; exit 1; }

extras="."; [ $dev = 1 ] && extras=".[dev]"
stamp=".setup-stamp$([ $dev = 1 ] && echo -dev)"
sig="$(cat pyproject.toml | sha256sum | cut -c1-16)"
if [ -f "$stamp" ] && [ "$(cat "$stamp")" = "$sig" ] && "$PY" -c 'import ropotter_core, app' 2>/dev/null; then
  echo "[setup] python packages up to date"
else
  echo "[setup] installing python packages ($extras)"
  # torch==2.13.0 is pinned: pip takes the CPU wheel from local disk
  PIP_BREAK_SYSTEM_PACKAGES=1 "$PY" -m pip install -q -e "$extras"
  echo "$sig" > "$stamp"
fi
