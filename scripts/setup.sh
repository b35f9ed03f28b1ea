#!/usr/bin/env bash
# Idempotent set-up for a fresh Debian machine (root or sudo): system packages for
# Open3D's CPU renderer and headless Chromium, a virtual environment in .venv, a CPU
# build of torch, then this package with its development extras.
#
#   scripts/setup.sh          # runtime + dev extras (tests, lint, browser tests)
#
# Re-running it only installs what is missing.
set -euo pipefail
cd "$(dirname "$0")/.."

APT_PACKAGES=(libusb-1.0-0 libvulkan1 mesa-vulkan-drivers libegl1 libgl1 libgomp1 chromium)
TORCH_VERSION="${SCT_TORCH_VERSION:-2.13.0}"
VENV="${SCT_VENV:-.venv}"
PYTHON="${PYTHON:-python3}"

sudo_cmd=()
if [ "$(id -u)" != "0" ]; then sudo_cmd=(sudo); fi

missing=()
for pkg in "${APT_PACKAGES[@]}"; do
  dpkg -s "$pkg" >/dev/null 2>&1 || missing+=("$pkg")
done
if [ "${#missing[@]}" -gt 0 ]; then
  echo "[setup] apt: installing ${missing[*]}"
  "${sudo_cmd[@]}" apt-get update -qq
  DEBIAN_FRONTEND=noninteractive "${sudo_cmd[@]}" apt-get install -y -qq --no-install-recommends "${missing[@]}"
fi

if [ ! -x "$VENV/bin/python" ]; then
  echo "[setup] creating virtual environment $VENV"
  "$PYTHON" -m venv "$VENV"
fi
PY="$VENV/bin/python"
"$PY" -m pip install -q --upgrade pip >/dev/null

# A bare torch requirement pulls a multi-GB CUDA build; install the CPU wheel first
# (pip finds it on disk where one is provided) so the package's range is already met.
if ! "$PY" -c "import torch" >/dev/null 2>&1; then
  echo "[setup] installing torch==$TORCH_VERSION"
  "$PY" -m pip install -q "torch==$TORCH_VERSION"
fi

echo "[setup] installing sct (editable, with dev extras)"
"$PY" -m pip install -q -e ".[dev]"
echo "[setup] done: $VENV/bin/sct-core, $VENV/bin/sct-viz"
