#!/usr/bin/env bash
# Installs the system packages dtp needs, when they are missing (Debian/Ubuntu).
# Vulkan loader + Mesa lavapipe (software Vulkan, so everything runs without a
# GPU), FFmpeg development libraries, and libclang/pkg-config for ffmpeg-next;
# the ffmpeg command-line tool makes the tests' corrupt and odd video fixtures.
# Packages named as arguments are added (`make test-references`: opencv-doc).
set -euo pipefail
pkgs=(mesa-vulkan-drivers libvulkan1 libavcodec-dev libavformat-dev libavutil-dev
      libswscale-dev libavfilter-dev libavdevice-dev libclang-dev pkg-config ffmpeg time "$@")
missing=()
for p in "${pkgs[@]}"; do
    dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done
if [ ${#missing[@]} -gt 0 ]; then
    echo "installing: ${missing[*]}" >&2
    SUDO=""
    [ "$(id -u)" -ne 0 ] && SUDO="sudo"
    $SUDO env DEBIAN_FRONTEND=noninteractive apt-get update -qq
    $SUDO env DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends "${missing[@]}"
fi
