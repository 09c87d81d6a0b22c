#!/usr/bin/env bash
# Reproduces the Adroit tables in bridges/adroit/README.md: for each task with a
# scripted expert, start the Adroit bridge on loopback, record 50 expert
# demonstrations through it (seeds 0-49, 40 train and 10 test), train K-UBM
# (100 flow-autoencoder and 100 K-UBM epochs), KODex (V2) and the reactive
# baseline (chunk 10), then run `kubm bridge eval` on 30 scenes from seed 1000,
# nominal and perturbed, with the expert and the mean of the training commands
# as reference rows. Steps whose outputs exist are skipped, so an interrupted
# run continues where it stopped.
#
#   scripts/adroit.sh [OUT] [TASK...]     (default OUT: adroit; tasks: relocate door)
#   KUBM=path/to/kubm EVAL_EPISODES=10 scripts/adroit.sh OUT door
set -euo pipefail
cd "$(dirname "$0")/.."
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-$HOME/.cache/kubm/target}"
export MUJOCO_GL="${MUJOCO_GL:-egl}"
out="${1:-adroit}"
shift || true
tasks=("$@")
[ "${#tasks[@]}" -gt 0 ] || tasks=(relocate door)
episodes="${EVAL_EPISODES:-30}"
if [ -z "${KUBM:-}" ]; then
  cargo build --release --locked
fi
kubm="${KUBM:-$CARGO_TARGET_DIR/release/kubm}"
export KUBM_BRIDGE_TOKEN="adroit-$$"
port=50071
bridge_pid=""
stop_bridge() { [ -z "$bridge_pid" ] || { kill "$bridge_pid" 2>/dev/null || true; wait "$bridge_pid" 2>/dev/null || true; }; bridge_pid=""; }
trap stop_bridge EXIT

# What each task's perturbed scenario does: relocate's goal moves once the ball
# is in the hand; the door moves while the hand reaches for its handle.
perturbation() {
  case "$1" in
    relocate) echo goal@60 ;;
    door) echo object@30 ;;
    *) echo "no perturbed scenario for $1" >&2; exit 1 ;;
  esac
}

# The bridge of a task on $port (extra flags after the task), once it listens.
start_bridge() {
  local task="$1" log="$out/logs/bridge-$1.log"
  shift
  python3 bridges/adroit/adroit_bridge.py --task "$task" --token "$KUBM_BRIDGE_TOKEN" \
    --listen "127.0.0.1:$port" "$@" >"$log" 2>&1 &
  bridge_pid=$!
  for _ in $(seq 150); do
    grep -q "listening" "$log" 2>/dev/null && return
    sleep 0.2
  done
  echo "the $task bridge did not start: $log" >&2
  exit 1
}

mkdir -p "$out/data" "$out/models" "$out/eval" "$out/logs"
for task in "${tasks[@]}"; do
  endpoint="http://127.0.0.1:$port"
  data="$out/data/$task.mcap"
  m="$out/models/$task"
  if [ ! -f "$data" ]; then
    # Demonstrations with 128 px frames.
    start_bridge "$task"
    "$kubm" bridge record --endpoint "$endpoint" --episodes 50 --seed 0 \
      --test-fraction 0.2 --out "$data" | tee "$out/logs/record-$task.txt"
    stop_bridge
  fi
  [ -f "$m/kubm/model.json" ] || "$kubm" train --data "$data" --out "$m/kubm" --epochs 100 --ae-epochs 100
  [ -f "$m/kodex/kodex.json" ] || "$kubm" train-kodex --data "$data" --flow-model "$m/kubm" --lift v2 --out "$m/kodex"
  [ -f "$m/reactive-c10/reactive.json" ] ||
    "$kubm" train-reactive --data "$data" --flow-model "$m/kubm" --chunk 10 --out "$m/reactive-c10"
  # The evaluation needs no frames (the monitor reads the tracked points).
  start_bridge "$task" --frame-size 0
  common=(--model "$m/kubm" --kodex "$m/kodex" --mean-of "$data" --reactive "$m/reactive-c10"
    --endpoint "$endpoint" --episodes "$episodes" --seed 1000 --expert --clamp)
  [ -f "$out/eval/$task-nominal/run.json" ] ||
    "$kubm" bridge eval "${common[@]}" --out "$out/eval/$task-nominal" -q
  [ -f "$out/eval/$task-perturbed/run.json" ] ||
    "$kubm" bridge eval "${common[@]}" --perturb "$(perturbation "$task")" --out "$out/eval/$task-perturbed" -q
  stop_bridge
  port=$((port + 1))
done
for f in "$out"/eval/*/report.md; do
  echo "== $f"
  cat "$f"
done
