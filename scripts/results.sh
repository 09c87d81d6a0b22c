#!/usr/bin/env bash
# Reproduces the closed-loop results table in README: for each built-in task,
# generate 50 demonstrations (40 train, 10 test) and 10 validation demonstrations
# (seed 7000; on relocate and reorient from the smoothed expert,
# scripts/train_switches.sh), train K-UBM with kubm's defaults (validated on those
# 10: the validation loss and the choice of K; on reorient with the whole skill
# horizon in the loss and the trained K, scripts/train_switches.sh), fit KODex
# (V2) and the reactive baseline (chunk sizes 1, 5, 10, 20), score K-UBM and
# KODex open loop on the 10 test demos, tune the replan threshold on freshly simulated episodes (the monitor
# comparing motions, `--metric motion`, within a jerk budget; scripts/train_switches.sh), then run
# `kubm eval` on every task and scenario. Steps whose outputs exist are skipped,
# so an interrupted run continues where it stopped.
#
#   scripts/results.sh [OUT]      (default OUT: results)
#   KUBM=path/to/kubm EVAL_EPISODES=20 scripts/results.sh OUT   (a given binary, fewer episodes)
set -euo pipefail
cd "$(dirname "$0")/.."
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-$HOME/.cache/kubm/target}"
out="${1:-results}"
episodes="${EVAL_EPISODES:-50}"
if [ -z "${KUBM:-}" ]; then
  cargo build --release --locked
fi
kubm="${KUBM:-$CARGO_TARGET_DIR/release/kubm}"
# shellcheck source=scripts/train_switches.sh
. scripts/train_switches.sh
mkdir -p "$out/data" "$out/models"
for task in relocate reorient open; do
  data="$out/data/$task.mcap"
  m="$out/models/$task"
  # shellcheck disable=SC2046
  [ -f "$data" ] || "$kubm" sim generate --task "$task" --episodes 50 --seed 0 --test-fraction 0.2 $(demo_switches "$task") --out "$data"
  val="$out/data/${task}_val.mcap"
  # shellcheck disable=SC2046
  [ -f "$val" ] || "$kubm" sim generate --task "$task" --episodes 10 --seed 7000 $(demo_switches "$task") --out "$val"
  # shellcheck disable=SC2046
  [ -f "$m/kubm/model.json" ] || "$kubm" train --data "$data" --val-data "$val" $(train_switches "$task") --out "$m/kubm"
  [ -f "$m/kodex/kodex.json" ] || "$kubm" train-kodex --data "$data" --flow-model "$m/kubm" --lift v2 --out "$m/kodex"
  for model in kubm kodex; do
    [ -f "$out/open_loop/$task/$model/report.json" ] ||
      "$kubm" eval-open-loop -q --model "$m/$model" --data "$data" --out "$out/open_loop/$task/$model"
  done
  for c in 1 5 10 20; do
    [ -f "$m/reactive-c$c/reactive.json" ] ||
      "$kubm" train-reactive --data "$data" --flow-model "$m/kubm" --chunk "$c" --out "$m/reactive-c$c"
  done
  [ -f "$m/monitor.toml" ] ||
    # shellcheck disable=SC2046
    "$kubm" tune --model "$m/kubm" $(tune_switches "$task") --simulate 50 --seed 2000 --out "$out/tune/$task" --write-config "$m/monitor.toml"
done
"$kubm" eval --model "$out/models" --episodes "$episodes" --scenario nominal,perturb,blackout --out "$out/eval"
