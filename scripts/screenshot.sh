#!/usr/bin/env bash
# A screenshot of `kubm view` running under a real X server (Xvfb, Mesa's
# OpenGL): the picture in README.
#
#   scripts/screenshot.sh MODEL_DIR [RECORDING] [OUT_PNG]
# Needs the Debian packages xvfb, libgl1-mesa-dri and imagemagick.
set -euo pipefail
cd "$(dirname "$0")/.."
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-$HOME/.cache/kubm/target}"
model="$1"
recording="${2:-recordings/relocate_sample.mcap}"
out="${3:-docs/viewer.png}"
kubm="${KUBM:-$CARGO_TARGET_DIR/release/kubm}"
[ -n "${KUBM:-}" ] || cargo build --release --locked
mkdir -p "$(dirname "$out")"
display=":$((90 + RANDOM % 9))"
Xvfb "$display" -screen 0 1280x800x24 >/dev/null 2>&1 &
xvfb=$!
trap 'kill "$view" "$xvfb" 2>/dev/null || true' EXIT
sleep 1
DISPLAY="$display" "$kubm" view "$recording" --model "$model" --episode 1 --frame "${FRAME:-60}" &
view=$!
sleep "${WAIT_SECS:-8}"
DISPLAY="$display" import -window root "$out.tmp.png"
mv "$out.tmp.png" "$out"
echo "wrote $out"
