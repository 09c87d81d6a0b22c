#!/usr/bin/env bash
# More training seeds of the `scripts/results.sh` protocol (docs/results.md): on
# the same data (and validation demos), K-UBM trained with `--seed S`, evaluated open loop on the test
# demos, KODex V2 on its autoencoder (also open loop), the reactive baselines on it, the replan rule tuned closed loop and
# `kubm eval` on every task and scenario. Steps whose outputs exist are skipped.
#
#   scripts/seeds.sh RESULTS [OUT] [SEEDS...]   (default OUT: seeds, SEEDS: 1 2)
set -euo pipefail
cd "$(dirname "$0")/.."
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-$HOME/.cache/kubm/target}"
results="$1"
out="${2:-seeds}"
shift $(( $# < 2 ? $# : 2 ))
seeds="${*:-1 2}"
episodes="${EVAL_EPISODES:-50}"
if [ -z "${KUBM:-}" ]; then
  cargo build --release --locked
fi
kubm="${KUBM:-$CARGO_TARGET_DIR/release/kubm}"
# shellcheck source=scripts/train_switches.sh
. scripts/train_switches.sh
for seed in $seeds; do
  for task in relocate reorient open; do
    data="$results/data/$task.mcap"
    m="$out/s$seed/models/$task"
    mkdir -p "$m"
    val=()
    [ -f "$results/data/${task}_val.mcap" ] && val=(--val-data "$results/data/${task}_val.mcap")
    # shellcheck disable=SC2046
    [ -f "$m/kubm/model.json" ] || "$kubm" train -q --data "$data" "${val[@]}" --seed "$seed" $(train_switches "$task") --out "$m/kubm"
    [ -f "$out/s$seed/open_loop/$task/report.json" ] ||
      "$kubm" eval-open-loop -q --model "$m/kubm" --data "$data" --out "$out/s$seed/open_loop/$task"
    [ -f "$m/kodex/kodex.json" ] ||
      "$kubm" train-kodex -q --data "$data" --flow-model "$m/kubm" --lift v2 --out "$m/kodex"
    for c in 1 5 10 20; do
      [ -f "$m/reactive-c$c/reactive.json" ] ||
        "$kubm" train-reactive -q --data "$data" --flow-model "$m/kubm" --chunk "$c" --out "$m/reactive-c$c"
    done
    [ -f "$out/s$seed/open_loop_kodex/$task/report.json" ] ||
      "$kubm" eval-open-loop -q --model "$m/kodex" --data "$data" --out "$out/s$seed/open_loop_kodex/$task"
    [ -f "$m/monitor.toml" ] ||
      # shellcheck disable=SC2046
      "$kubm" tune -q --model "$m/kubm" $(tune_switches "$task") --simulate 50 --seed 2000 --out "$out/s$seed/tune/$task" --write-config "$m/monitor.toml"
  done
  [ -f "$out/s$seed/eval/scores.csv" ] ||
    "$kubm" eval -q --model "$out/s$seed/models" --episodes "$episodes" --scenario nominal,perturb,blackout --out "$out/s$seed/eval"
done
