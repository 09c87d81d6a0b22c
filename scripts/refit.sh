#!/usr/bin/env bash
# The refit of docs/results.md: every K-UBM of a results folder (from
# `scripts/results.sh` or `scripts/seeds.sh`) with K refitted by least squares on
# its own lift (`kubm refit-koopman`), its replan rule tuned closed loop
# (seed-2000 scenes), then `kubm eval` beside the folder's baselines (seed-1000
# scenes). Steps whose outputs exist are skipped.
#
#   scripts/refit.sh MODELS DATA [OUT]   e.g. scripts/refit.sh results/models results/data refit
set -euo pipefail
cd "$(dirname "$0")/.."
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-$HOME/.cache/kubm/target}"
models="$1"
data="$2"
out="${3:-refit}"
episodes="${EVAL_EPISODES:-50}"
if [ -z "${KUBM:-}" ]; then
  cargo build --release --locked
fi
kubm="${KUBM:-$CARGO_TARGET_DIR/release/kubm}"
for task in relocate reorient open; do
  m="$out/models/$task"
  mkdir -p "$m"
  [ -f "$m/kubm/model.json" ] ||
    "$kubm" refit-koopman -q --model "$models/$task/kubm" --data "$data/$task.mcap" --out "$m/kubm"
  [ -f "$out/open_loop/$task/report.json" ] ||
    "$kubm" eval-open-loop -q --model "$m/kubm" --data "$data/$task.mcap" --out "$out/open_loop/$task"
  for baseline in "$models/$task"/kodex "$models/$task"/reactive-c*; do
    if [ -d "$baseline" ] && [ ! -e "$m/$(basename "$baseline")" ]; then
      cp -r "$baseline" "$m/"
    fi
  done
  [ -f "$m/monitor.toml" ] ||
    "$kubm" tune -q --model "$m/kubm" --simulate 50 --seed 2000 --out "$out/tune/$task" --write-config "$m/monitor.toml"
done
[ -f "$out/eval/scores.csv" ] ||
  "$kubm" eval -q --model "$out/models" --episodes "$episodes" --scenario nominal,perturb,blackout --out "$out/eval"
