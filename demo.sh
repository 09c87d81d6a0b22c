#!/usr/bin/env bash
# The main job on the bundled default: build kubm, generate demonstrations for
# each built-in task with the scripted experts and summarise them, then run
# `kubm demo`: train a model on simulated door-opening demonstrations (once;
# cached), run a perturbed closed-loop episode with the monitor and replanning,
# write it as annotated MCAP, MP4 and .rrd, and open the viewer on it (with
# no display it says so and stops after the files).
set -euo pipefail
cd "$(dirname "$0")"
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-$HOME/.cache/kubm/target}"
out="${1:-demo}"
mkdir -p "$out"
cargo build --release --locked
kubm="$CARGO_TARGET_DIR/release/kubm"
for task in relocate reorient open; do
  "$kubm" sim generate --task "$task" --episodes 50 --seed 0 --test-fraction 0.2 --out "$out/$task.mcap"
done
"$kubm" info "$out"/relocate.mcap "$out"/reorient.mcap "$out"/open.mcap
"$kubm" demo --out "$out/run"
