# The switches `scripts/results.sh` and `scripts/seeds.sh` give a task
# beyond kubm's defaults (the paper's recipe), sourced by both so every seed
# trains the same way. Reorient scores each demo's whole plan (horizon 99: the
# two 100-state windows of every demo, 3000 epochs of 10 batches of 8) and keeps
# the trained K (scripts/train_reorient.toml). The choice is per task and was
# made on closed-loop results (docs/results.md, "The whole skill horizon in the
# loss"): the validation demos prefer the whole-horizon model on all three tasks,
# but only on reorient does it succeed more often; on relocate and open it does
# not, at several times the training time, so they keep the paper's 15-step loss.
# KUBM_DEFAULTS_ONLY=1 trains every task with the defaults.
train_switches() {
  if [ -n "${KUBM_DEFAULTS_ONLY:-}" ]; then
    return
  fi
  case "$1" in
    reorient) echo "--config scripts/train_reorient.toml" ;;
  esac
}

# The tuning switches both scripts give `kubm tune`. On every task the monitor
# compares each point's motion since the last step with the plan's predicted
# motion (`--metric motion`) instead of the paper's centroid distance: the
# plan's slow drift cancels out of a one-step motion, a moved object does not;
# over three seeds it detects the moves on every task with fewer false triggers
# (docs/results.md, "The motion metric"). On every task the settings kept to
# replan with may cost at most twice the plan alone's RMS arm jerk
# (`--max-jerk-ratio 2`), with a 30-step blend among those tried. On relocate
# the splice leaves the last commands' motion for the new plan's along a
# least-jerk quintic (`--blend-shape min-jerk`): its regrasp after a move then
# recovers as often within the budget as the default splice did at 8.6x the
# jerk (docs/results.md, "A jerk budget and a least-jerk splice").
# KUBM_DEFAULTS_ONLY=1 tunes with the defaults too.
tune_switches() {
  if [ -n "${KUBM_DEFAULTS_ONLY:-}" ]; then
    return
  fi
  echo "--metric motion --max-jerk-ratio 2 --blend-steps 10,20,30,40"
  case "$1" in
    relocate) echo "--blend-shape min-jerk" ;;
  esac
}

# The demonstrations' switch: on relocate and reorient the scripted expert
# low-passes its commands (`kubm sim generate --expert-smoothing S`: a_t = S
# a_(t-1) + (1 - S) raw_t; relocate at 0.7 succeeds in 100 of 100 scenes,
# reorient at 0.5 in 95), so its phases (reach, close the fingers, carry or turn)
# blend instead of switching in one step. Over three seeds the relocate K-UBM
# then succeeds in 95 % of nominal episodes (89 % on the raw expert's demos) and
# 47 % after a move (33 %). On reorient, made from nothing with the same code and
# seeds either way, the smoothed demos with the trained K predict the test demos
# to 14.9 px at the end (21.9 px on the raw expert's with the validated K) and
# succeed more often with replanning: 61 % nominal (50 %) and 52 % after a move
# (37 %) (docs/results.md, "A smoother expert"). Open keeps the raw expert.
# KUBM_DEFAULTS_ONLY=1 records every task with the raw expert.
demo_switches() {
  if [ -n "${KUBM_DEFAULTS_ONLY:-}" ]; then
    return
  fi
  case "$1" in
    relocate) echo "--expert-smoothing 0.7" ;;
    reorient) echo "--expert-smoothing 0.5" ;;
  esac
}
