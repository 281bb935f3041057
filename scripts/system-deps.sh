#!/usr/bin/env bash
# Installs the system packages darf builds and tests against (Debian/Ubuntu): FFmpeg's
# libraries for the `video` feature (found through pkg-config, bound through clang), the
# ffmpeg tool the video tests use to make clips in other codecs, and Chromium with its
# WebDriver, which the viewer's browser test drives headless, and nats-server (JetStream), which
# the cluster test starts on loopback.
set -euo pipefail

packages=(pkg-config clang libavcodec-dev libavformat-dev libavutil-dev libswscale-dev ffmpeg chromium chromium-driver nats-server)
missing=()
for p in "${packages[@]}"; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done
if [[ ${#missing[@]} -eq 0 ]]; then
  echo "system packages present"
  exit 0
fi
sudo=""
[[ $(id -u) -ne 0 ]] && sudo="sudo"
export DEBIAN_FRONTEND=noninteractive
$sudo apt-get update -q
$sudo apt-get install -y -q --no-install-recommends "${missing[@]}"
