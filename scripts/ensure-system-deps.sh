#!/usr/bin/env bash
# Installs the Debian packages napari needs to draw under Xvfb (Qt 6 + Mesa llvmpipe) and what
# `python3 -m venv` needs on Debian's Python; installs only what is missing, so a re-run is instant.
set -euo pipefail
mode="${1:-all}"   # "venv": only what a virtual environment needs; "all": Qt/OpenGL too
pkgs=()
if ! python3 -c 'import ensurepip, venv' >/dev/null 2>&1; then
    pkgs+=(python3-venv python3-pip)
fi
if [ "$mode" = "all" ]; then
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
echo "Installing Debian packages: ${pkgs[*]}"
SUDO=""
if [ "$(id -u)" -ne 0 ]; then SUDO="sudo"; fi
export DEBIAN_FRONTEND=noninteractive
$SUDO apt-get update -qq
$SUDO apt-get install -y -qq --no-install-recommends "${pkgs[@]}"
