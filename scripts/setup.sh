#!/usr/bin/env bash
# Set up deepcloth on a Debian/Ubuntu machine: the system libraries open3d needs (and Mesa's
# Vulkan driver for CPU rendering), a virtual environment in .venv, deepcloth installed into it
# (editable) with its test extras. Safe to run again: it only does what is missing.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."

APT_PACKAGES=(libusb-1.0-0 libgl1 libegl1 libgomp1 libvulkan1 mesa-vulkan-drivers)
# node + npm run the Khronos glTF validator (tests of deepcloth.export); Debian's, only when missing.
command -v node >/dev/null 2>&1 || APT_PACKAGES+=(nodejs)
command -v npm >/dev/null 2>&1 || APT_PACKAGES+=(npm)
missing=()
for p in "${APT_PACKAGES[@]}"; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done
if [ ${#missing[@]} -gt 0 ]; then
  echo "==> installing Debian packages: ${missing[*]}"
  SUDO=""; [ "$(id -u)" -eq 0 ] || SUDO="sudo"
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null
fi

PY=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
  echo "==> creating .venv with $($PY --version)"
  $PY -m venv .venv
fi
.venv/bin/python -m pip install -q --upgrade pip setuptools wheel
if ! .venv/bin/python -c "import torch" 2>/dev/null; then
  # 2.13.0 is the release this project is tested with; machines of this project's kind carry its
  # CPU build on disk (pip's find-links), elsewhere pip downloads it from PyPI.
  echo "==> installing torch (a few minutes the first time)"
  .venv/bin/python -m pip install -q "torch==2.13.0"
fi
echo "==> installing deepcloth and its dependencies"
.venv/bin/python -m pip install -q -e ".[test]"
# The Khronos glTF validator (npm gltf-validator, pinned) in the repo-local, ignored .tools/ for
# tools/gltf_validate.mjs and deepcloth.export.validate_glb; skipped when that version is there.
GLTF_VALIDATOR_VERSION=2.0.0-dev.3.10
if command -v npm >/dev/null 2>&1; then
  have=$(node -p "require('./.tools/node_modules/gltf-validator/package.json').version" 2>/dev/null || true)
  if [ "$have" != "$GLTF_VALIDATOR_VERSION" ]; then
    echo "==> installing the glTF validator (npm gltf-validator@$GLTF_VALIDATOR_VERSION) into .tools/"
    mkdir -p .tools
    npm install --prefix .tools --no-save --no-audit --no-fund --loglevel=error "gltf-validator@$GLTF_VALIDATOR_VERSION" >/dev/null
  fi
else
  echo "==> npm not found: the glTF validator tests will be skipped"
fi
echo "==> checking the body model (the first load builds Anny's cache, about a minute)"
WARP_QUIET=1 .venv/bin/python -c "from deepcloth.body import load_body; b = load_body('anny'); print(f'anny ready: {len(b.tpose_vertices())} vertices')"
echo "==> ready: .venv/bin/deepcloth --help"
