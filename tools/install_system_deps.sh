#!/usr/bin/env bash
# Installs the system libraries supportmap's Python dependencies load at run time.
# open3d needs libusb-1.0 on Linux; nothing to do elsewhere.
set -eu
[ "$(uname -s)" = Linux ] || exit 0
if ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then exit 0; fi
echo "installing libusb-1.0-0 (needed by open3d)"
SUDO=""
if [ "$(id -u)" != 0 ]; then SUDO="sudo"; fi
if command -v apt-get >/dev/null 2>&1; then
    $SUDO apt-get update -qq
    DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq libusb-1.0-0
elif command -v dnf >/dev/null 2>&1; then
    $SUDO dnf install -y libusb1
else
    echo "please install libusb-1.0 with your system's package manager" >&2
    exit 1
fi
