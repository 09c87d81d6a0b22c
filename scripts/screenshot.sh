#!/usr/bin/env bash
# A screenshot of `kubm view` running under a real X server (Xvfb, Mesa's
# OpenGL): the picture in README.
#
#   scripts/screenshot.sh MODEL_DIR [RECORDING] [OUT_PNG]
#   scripts/screenshot.sh demo [OUT_PNG]     # the window `kubm demo` opens
#   HEALTH=1 EPISODE=45 FRAME=0 scripts/screenshot.sh results/models/relocate/kubm \
#       results/data/relocate.mcap docs/health.png   # with the model-health panel
# Needs the Debian packages xvfb, libgl1-mesa-dri and imagemagick.
set -euo pipefail
cd "$(dirname "$0")/.."
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-$HOME/.cache/kubm/target}"
model="$1"
if [ "$model" = demo ]; then
  out="${2:-docs/demo.png}"
else
  recording="${2:-recordings/relocate_sample.mcap}"
  out="${3:-docs/viewer.png}"
fi
kubm="${KUBM:-$CARGO_TARGET_DIR/release/kubm}"
[ -n "${KUBM:-}" ] || cargo build --release --locked
mkdir -p "$(dirname "$out")"
display=":$((90 + RANDOM % 9))"
Xvfb "$display" -screen 0 1280x800x24 >/dev/null 2>&1 &
xvfb=$!
trap 'kill "$view" "$xvfb" 2>/dev/null || true' EXIT
sleep 1
if [ "$model" = demo ]; then
  DISPLAY="$display" "$kubm" demo --out "$(mktemp -d)" &
else
  DISPLAY="$display" "$kubm" view "$recording" --model "$model" --episode "${EPISODE:-1}" \
    --frame "${FRAME:-60}" ${HEALTH:+--health} &
fi
view=$!
sleep "${WAIT_SECS:-8}"
DISPLAY="$display" import -window root "$out.tmp.png"
mv "$out.tmp.png" "$out"
echo "wrote $out"
