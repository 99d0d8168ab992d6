#!/usr/bin/env bash
# Creates .venv/ and installs the project with every extra and dependency group.
# Installs the Debian libraries open3d needs when run as root (or with sudo) and they are missing.
set -euo pipefail
cd "$(dirname "$0")/.."

need=()
for p in libusb-1.0-0 libgomp1; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || need+=("$p")
done
if [ ${#need[@]} -gt 0 ] && command -v apt-get >/dev/null; then
  as_root() { if [ "$(id -u)" = 0 ]; then "$@"; elif command -v sudo >/dev/null; then sudo "$@"; else return 1; fi; }
  echo "bootstrap: installing ${need[*]}" >&2
  as_root apt-get update -qq || true
  as_root env DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${need[@]}" >/dev/null \
    || echo "bootstrap: could not install ${need[*]}; open3d may fail to import" >&2
fi

PYTHON=${PYTHON:-python3}
[ -x .venv/bin/python ] || "$PYTHON" -m venv .venv
.venv/bin/python -m pip install -q --upgrade "pip>=25.1"
.venv/bin/python -m pip install -q -e ".[registration]" --group test --group lint --group bench
echo "bootstrap: .venv ready"
