#!/usr/bin/env bash
# Installs the system libraries supportmap's Python dependencies load at run time.
# open3d needs libusb-1.0 on Linux; `python3 -m venv` needs ensurepip (Debian/Ubuntu: python3-venv).
# Nothing to do elsewhere.
set -eu
[ "$(uname -s)" = Linux ] || exit 0
PYTHON="${PYTHON:-python3}"

have_libusb() {
    # ldconfig lives in /sbin on Debian and is not on a normal user's PATH
    for ldc in "$(command -v ldconfig 2>/dev/null || true)" /sbin/ldconfig /usr/sbin/ldconfig; do
        if [ -n "$ldc" ] && [ -x "$ldc" ] && "$ldc" -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then return 0; fi
    done
    ls /lib/*/libusb-1.0.so.0 /usr/lib/*/libusb-1.0.so.0 /usr/lib64/libusb-1.0.so.0 /usr/lib/libusb-1.0.so.0 \
        >/dev/null 2>&1
}
have_venv() { [ -x .venv/bin/python ] || "$PYTHON" -c 'import ensurepip, venv' >/dev/null 2>&1; }

APT_PKGS=""; DNF_PKGS=""
if ! have_libusb; then APT_PKGS="libusb-1.0-0"; DNF_PKGS="libusb1"; fi
if ! have_venv; then APT_PKGS="$APT_PKGS python3-venv"; fi
[ -n "$APT_PKGS$DNF_PKGS" ] || exit 0

echo "installing system packages needed by supportmap:${APT_PKGS:+ $APT_PKGS}"
SUDO=""
if [ "$(id -u)" != 0 ]; then
    if command -v sudo >/dev/null 2>&1; then SUDO="sudo"; else
        echo "please install (as root):$APT_PKGS" >&2; exit 1
    fi
fi
if command -v apt-get >/dev/null 2>&1; then
    $SUDO apt-get update -qq
    # shellcheck disable=SC2086
    DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq $APT_PKGS
elif command -v dnf >/dev/null 2>&1; then
    [ -z "$DNF_PKGS" ] || $SUDO dnf install -y $DNF_PKGS
else
    echo "please install libusb-1.0 with your system's package manager" >&2
    exit 1
fi
