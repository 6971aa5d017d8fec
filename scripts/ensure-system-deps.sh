#!/usr/bin/env bash
# Installs the Debian packages napari needs to draw under Xvfb (Qt 6 + Mesa llvmpipe) and what
# `python3 -m venv` needs on Debian's Python; installs only what is missing, so a re-run is instant.
#
#   NAPARI_VLFE_NO_APT=1   install nothing: only report what is missing (for machines you do not
#                          administer, containers built elsewhere, or CI images with the packages)
set -euo pipefail
mode="${1:-all}"   # "venv": only what a virtual environment needs; "all": Qt/OpenGL too
pkgs=()
if ! python3 -c 'import ensurepip, venv' >/dev/null 2>&1; then
    pkgs+=(python3-venv python3-pip)
fi
if [ "$mode" = "all" ]; then
    if ! command -v dpkg-query >/dev/null 2>&1; then
        echo "ensure-system-deps: not a Debian-based system (no dpkg-query); install Xvfb, Mesa (libGL, libEGL) and" \
             "the Qt 6 xcb libraries with your package manager" >&2
        exit 0
    fi
    for p in xvfb xauth libgl1 libegl1 libglx-mesa0 libgl1-mesa-dri libdbus-1-3 libfontconfig1 \
             libxkbcommon-x11-0 libxcb-cursor0 libxcb-icccm4 libxcb-image0 libxcb-keysyms1 \
             libxcb-randr0 libxcb-render-util0 libxcb-shape0 libxcb-xfixes0 libxcb-xkb1 \
             libx11-xcb1 libglib2.0-0; do
        if ! dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed"; then
            pkgs+=("$p")
        fi
    done
fi
if [ "${#pkgs[@]}" -eq 0 ]; then
    exit 0
fi
if [ -n "${NAPARI_VLFE_NO_APT:-}" ]; then
    echo "ensure-system-deps: NAPARI_VLFE_NO_APT is set; not installing these missing Debian packages: ${pkgs[*]}" >&2
    exit 0
fi
if ! command -v apt-get >/dev/null 2>&1; then
    echo "ensure-system-deps: apt-get not found; install these packages yourself: ${pkgs[*]}" >&2
    exit 1
fi
SUDO=""
if [ "$(id -u)" -ne 0 ]; then
    if command -v sudo >/dev/null 2>&1; then
        SUDO="sudo"
    else
        echo "ensure-system-deps: these Debian packages are missing and installing them needs root: ${pkgs[*]}" >&2
        echo "  run 'apt-get install ${pkgs[*]}' as root, or set NAPARI_VLFE_NO_APT=1 to skip this step" >&2
        exit 1
    fi
fi
echo "Installing Debian packages: ${pkgs[*]}"
export DEBIAN_FRONTEND=noninteractive
$SUDO apt-get update -qq
$SUDO apt-get install -y -qq --no-install-recommends "${pkgs[@]}"
