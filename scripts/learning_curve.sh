#!/usr/bin/env bash
# The learning curve of docs/results.md: K-UBM (the paper's defaults) and KODex V2
# trained on N relocate demonstrations (N = 10, 25, 50, 100, 200; scenes from seed
# 5000, 10 more as the validation split), each evaluated open loop on the 10 test
# demos of `scripts/results.sh` (RESULTS/data/relocate.mcap), its replanning tuned
# closed loop as in `scripts/results.sh` (`kubm tune`, seed-2000 scenes), and run
# closed loop with `kubm eval` (seed-1000 scenes, nominal and perturbed). Steps
# whose outputs exist are skipped.
#
#   scripts/learning_curve.sh RESULTS [OUT]     (default OUT: learning_curve)
#   TASK=reorient COUNTS="10 25" CONFIG=train.toml scripts/learning_curve.sh RESULTS OUT
set -euo pipefail
cd "$(dirname "$0")/.."
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-$HOME/.cache/kubm/target}"
results="$1"
out="${2:-learning_curve}"
task="${TASK:-relocate}"
episodes="${EVAL_EPISODES:-50}"
if [ -z "${KUBM:-}" ]; then
  cargo build --release --locked
fi
kubm="${KUBM:-$CARGO_TARGET_DIR/release/kubm}"
test_data="$results/data/$task.mcap"
[ -f "$test_data" ] || { echo "no $test_data: run scripts/results.sh $results first" >&2; exit 2; }
config=()
[ -z "${CONFIG:-}" ] || config=(--config "$CONFIG")
for n in ${COUNTS:-10 25 50 100 200}; do
  d="$out/$task-$n"
  m="$d/models/$task"
  mkdir -p "$m"
  total=$((n + 10))
  fraction=$(awk "BEGIN { print 10 / $total }")
  [ -f "$d/data.mcap" ] || "$kubm" sim generate -q --task "$task" --episodes "$total" --seed 5000 \
    --test-fraction "$fraction" --no-frames --out "$d/data.mcap"
  [ -f "$m/kubm/model.json" ] || "$kubm" train -q "${config[@]}" --data "$d/data.mcap" --out "$m/kubm"
  [ -f "$d/open_loop/report.json" ] || "$kubm" eval-open-loop -q --model "$m/kubm" --data "$test_data" --out "$d/open_loop"
  [ -f "$m/kodex/kodex.json" ] || "$kubm" train-kodex -q --data "$d/data.mcap" --flow-model "$m/kubm" --lift v2 --out "$m/kodex"
  [ -f "$d/open_loop_kodex/report.json" ] || "$kubm" eval-open-loop -q --model "$m/kodex" --data "$test_data" --out "$d/open_loop_kodex"
  [ -f "$m/monitor.toml" ] || "$kubm" tune -q --model "$m/kubm" --simulate 50 --seed 2000 \
    --out "$d/tune" --write-config "$m/monitor.toml"
  [ -f "$d/eval/scores.csv" ] || "$kubm" eval -q --model "$d/models" --tasks "$task" --episodes "$episodes" \
    --scenario nominal,perturb --out "$d/eval"
done
