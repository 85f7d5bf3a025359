#!/usr/bin/env bash
# System libraries the Python packages need at import time (run by `make`, so `make demo` and `make test` work
# on a fresh Debian/Ubuntu machine on their own): open3d loads libusb-1.0 and libgomp.
set -euo pipefail
missing=()
for lib in libusb-1.0.so.0:libusb-1.0-0 libgomp.so.1:libgomp1; do
  ldconfig -p 2>/dev/null | grep -q "${lib%%:*}" || missing+=("${lib##*:}")
done
[ ${#missing[@]} -eq 0 ] && exit 0
source "$(dirname "$0")/apt_install.sh"
if ! command -v apt-get >/dev/null 2>&1; then
  echo "warning: missing ${missing[*]} (no apt-get here): install them with your package manager for open3d" >&2
  exit 0
fi
apt_install "needed by open3d" "${missing[@]}" \
  || echo "warning: could not install ${missing[*]}; open3d-based features may fail" >&2
