#!/usr/bin/env bash
# System libraries and programs gsrecon needs that pip cannot provide.
# open3d's compiled module links against libusb-1.0 (Debian package libusb-1.0-0).
# The cfd stage calls OpenFOAM's programs (Debian package openfoam: OpenFOAM v1912 with OpenMPI).
# The viewer's CesiumJS comes from npm (Debian nodejs, npm); its browser test drives Debian's chromium
# through chromium-driver.
set -euo pipefail
missing=()
if ! ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then
  missing+=(libusb-1.0-0)
fi
if ! command -v simpleFoam >/dev/null 2>&1; then
  missing+=(openfoam)
fi
command -v npm >/dev/null 2>&1 || missing+=(nodejs npm)
command -v chromium >/dev/null 2>&1 || missing+=(chromium)
command -v chromedriver >/dev/null 2>&1 || missing+=(chromium-driver)
if [ ${#missing[@]} -eq 0 ]; then
  exit 0
fi
echo "gsrecon: installing system packages: ${missing[*]}"
if [ "$(id -u)" -ne 0 ]; then
  if command -v sudo >/dev/null 2>&1; then SUDO=sudo; else
    echo "gsrecon: need root to install ${missing[*]} (apt-get install -y ${missing[*]})" >&2; exit 1
  fi
else
  SUDO=
fi
export DEBIAN_FRONTEND=noninteractive
$SUDO apt-get update -qq
$SUDO apt-get install -y -qq "${missing[@]}"
